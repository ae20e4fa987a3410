"""ODrive over its ASCII protocol on a serial port (pyserial), and a simulated ODrive on a pty.

Protocol (ODrive firmware 0.5 "ASCII protocol"), one command per ``\\n``-terminated line:
``c <axis> <torque>`` torque set-point [N·m, motor side]; ``u <axis>`` watchdog feed;
``f <axis>`` → ``"<pos> <vel>"`` in turns and turns/s; ``r <property>`` → value;
``w <property> <value>``. The axis enters closed loop with ``axisN.requested_state = 8`` in
torque control (``controller.config.control_mode = 1``); its watchdog
(``config.watchdog_timeout``, ``config.enable_watchdog``) drops it to IDLE with error
``0x800`` (WATCHDOG_TIMER_EXPIRED) when not fed.
"""

from __future__ import annotations

import math
import os
import threading
import time

import serial

from hal.base import HalError
from hal.can.config import CanBackendConfig, DriveConfig, SerialPortConfig, Timing
from hal.can.profile import PROFILES, DriveLink, DriveProfile
from hal.can.pty_lines import pty_lines
from hal.can.simdrive import SimArm, SimulatedDrive
from hal.can.units import JointUnits

AXIS_STATE_IDLE, AXIS_STATE_CLOSED_LOOP = 1, 8
ERROR_WATCHDOG_TIMER_EXPIRED = 0x800
TWO_PI = 2 * math.pi


class _Axis:
    def __init__(self, cfg, index: int) -> None:
        self.cfg, self.index, self.axis = cfg, index, cfg.node_id
        self.units = JointUnits.from_drive(cfg)
        self.q = self.dq = 0.0

    @property
    def name(self) -> str:
        return f"odrive axis{self.axis} ({self.cfg.joint})"


class OdrivePort(DriveLink):
    """The axes of one ODrive board; ``channel`` is the device (or pty slave) to open."""

    def __init__(self, cfg: SerialPortConfig, channel: str, joint_index: dict[str, int], timing: Timing) -> None:
        self.cfg, self.timing = cfg, timing
        self.axes = [_Axis(d, joint_index[d.joint]) for d in cfg.drives]
        try:
            self.ser = serial.serial_for_url(channel, baudrate=cfg.baudrate, timeout=timing.reply_timeout)
        except (serial.SerialException, OSError) as exc:
            raise HalError(f"serial {cfg.port}: cannot open ({exc})") from exc
        self.cycle = 0

    # --- line I/O -------------------------------------------------------------------------
    def _tx(self, line: str) -> None:
        try:
            self.ser.write(line.encode() + b"\n")
        except (serial.SerialException, OSError) as exc:
            raise HalError(f"serial {self.cfg.port}: write failed ({exc})") from exc

    def _query(self, line: str, what: str, timeout: float | None = None) -> str:
        self._tx(line)
        if timeout is not None:
            self.ser.timeout = timeout
        try:
            reply = self.ser.readline()
        except (serial.SerialException, OSError) as exc:
            raise HalError(f"serial {self.cfg.port}: read failed ({exc})") from exc
        finally:
            self.ser.timeout = self.timing.reply_timeout
        if not reply.endswith(b"\n"):
            raise HalError(f"serial {self.cfg.port}: no reply to {what!r}")
        return reply.decode(errors="replace").strip()

    def _read_int(self, prop: str) -> int:
        txt = self._query(f"r {prop}", prop, self.timing.sdo_timeout)
        try:
            return int(float(txt))
        except ValueError:
            raise HalError(f"serial {self.cfg.port}: bad reply {txt!r} to r {prop}") from None

    # --- lifecycle ------------------------------------------------------------------------
    def configure(self) -> None:
        self.ser.reset_input_buffer()
        for a in self.axes:
            self._tx(f"w axis{a.axis}.controller.config.control_mode 1")
            self._tx(f"w axis{a.axis}.config.watchdog_timeout {self.timing.watchdog:g}")
            self._tx(f"w axis{a.axis}.config.enable_watchdog 1")
            err = self._read_int(f"axis{a.axis}.error")
            if err:
                raise HalError(f"{a.name}: error 0x{err:X} at configure")

    def enable(self) -> None:
        for a in self.axes:
            # no stale torque; a property write, not `c`, which a multi-board lockstep sim counts as a cycle
            self._tx(f"w axis{a.axis}.controller.input_torque 0")
            self._tx(f"u {a.axis}")
            self._tx(f"w axis{a.axis}.requested_state {AXIS_STATE_CLOSED_LOOP}")
        deadline = time.monotonic() + self.timing.enable_timeout
        for a in self.axes:
            while (state := self._read_int(f"axis{a.axis}.current_state")) != AXIS_STATE_CLOSED_LOOP:
                if time.monotonic() > deadline:
                    err = self._read_int(f"axis{a.axis}.error")
                    raise HalError(f"{a.name} did not enter closed loop within {self.timing.enable_timeout} s "
                                   f"(state {state}, error 0x{err:X})")
                time.sleep(0.005)
        for a in self.axes:
            a.q, a.dq = self._feedback(a)

    def disable(self) -> list[str]:
        """Zero torque and IDLE on every axis; returns what could not be sent."""
        errors = []
        for a in self.axes:
            try:
                self._tx(f"c {a.axis} 0")
                self._tx(f"w axis{a.axis}.requested_state {AXIS_STATE_IDLE}")
            except HalError as exc:
                errors.append(f"{a.name}: {exc.reason}")
        return errors

    def close(self) -> None:
        self.ser.close()

    # --- cyclic ---------------------------------------------------------------------------
    def write(self, tau) -> None:
        for a in self.axes:
            self._tx(f"c {a.axis} {a.units.motor_torque(tau[a.index]):.6g}")
            self._tx(f"u {a.axis}")

    def sync(self) -> None:
        pass

    def _feedback(self, a: _Axis) -> tuple[float, float]:
        try:
            txt = self._query(f"f {a.axis}", f"f {a.axis}")
        except HalError as exc:  # name the axis: the port alone does not say which drive is silent
            raise HalError(f"{a.name}: {exc.reason}") from None
        try:
            pos, vel = (float(x) for x in txt.split()[:2])
        except ValueError:
            raise HalError(f"{a.name}: bad feedback {txt!r}") from None
        return a.units.joint_angle(TWO_PI * pos), a.units.joint_velocity(TWO_PI * vel)

    def collect(self, deadline: float, q, dq, tau, require_enabled: bool) -> None:
        self.cycle += 1
        for a in self.axes:
            a.q, a.dq = self._feedback(a)
            q[a.index], dq[a.index] = a.q, a.dq
        if require_enabled and self.cycle % self.timing.status_every == 0:
            for a in self.axes:
                state = self._read_int(f"axis{a.axis}.current_state")
                if state != AXIS_STATE_CLOSED_LOOP:
                    err = self._read_int(f"axis{a.axis}.error")
                    why = " (watchdog expired)" if err & ERROR_WATCHDOG_TIMER_EXPIRED else ""
                    raise HalError(f"{a.name} left closed loop: state {state}, error 0x{err:X}{why}")


# --- simulated ODrive ----------------------------------------------------------------------


class _SimAxis(SimulatedDrive):
    def __init__(self, arm, joint: str, axis: int, units: JointUnits) -> None:
        self.arm, self.joint, self.axis, self.units = arm, joint, axis, units
        self.joint_index = arm.index(joint)
        self.state = AXIS_STATE_IDLE
        self.error = 0
        self.control_mode = 1
        self.torque = 0.0
        self.watchdog_timeout = 0.0
        self.watchdog_enabled = False
        self.last_feed = time.monotonic()
        self.refuse_closed_loop = False
        self.mute = False  # fault injection: no feedback replies

    def joint_torque(self) -> float:
        return self.units.joint_torque(self.torque) if self.state == AXIS_STATE_CLOSED_LOOP else 0.0

    def inject(self, kind: str, code: int = 0) -> None:
        if kind == "mute":
            self.mute = True
        elif kind == "refuse_enable":
            self.refuse_closed_loop = True
        else:  # fault: an axis error drops the axis to IDLE (seen at the next status poll)
            self.state, self.error = AXIS_STATE_IDLE, self.error | code

    def check_watchdog(self, now: float) -> None:
        if (self.state == AXIS_STATE_CLOSED_LOOP and self.watchdog_enabled and self.watchdog_timeout > 0
                and now - self.last_feed > self.watchdog_timeout):
            self.state, self.error = AXIS_STATE_IDLE, self.error | ERROR_WATCHDOG_TIMER_EXPIRED


class SimOdrive:
    """A simulated ODrive board answering the ASCII protocol on a pty; its axes move a SimArm."""

    def __init__(self, arm, port_cfg: SerialPortConfig) -> None:
        self.arm = arm
        self.axes = {d.node_id: _SimAxis(arm, d.joint, d.node_id, JointUnits.from_drive(d)) for d in port_cfg.drives}
        for axis in self.axes.values():
            arm.drives.append(axis)
        self.master_fd, self.slave_fd = os.openpty()
        import tty

        tty.setraw(self.slave_fd)
        self.device = os.ttyname(self.slave_fd)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sim-odrive", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        for fd in (self.master_fd, self.slave_fd):
            try:
                os.close(fd)
            except OSError:
                pass

    def _run(self) -> None:
        def watchdogs() -> None:
            now = time.monotonic()
            for axis in self.axes.values():
                axis.check_watchdog(now)

        for line in pty_lines(self.master_fd, b"\n", self._stop, 0.002, watchdogs):
            reply = self.handle(line.strip())
            if reply is not None:
                os.write(self.master_fd, reply.encode() + b"\n")

    def _prop(self, name: str):
        head, _, rest = name.partition(".")
        if not head.startswith("axis"):
            raise KeyError(name)
        return self.axes[int(head[4:])], rest

    def handle(self, line: str) -> str | None:
        parts = line.split()
        if not parts:
            return None
        cmd, args = parts[0], parts[1:]
        try:
            if cmd == "c":
                axis = self.axes[int(args[0])]
                axis.torque, axis.last_feed = float(args[1]), time.monotonic()
                self.arm.commanded(axis)
                return None
            if cmd == "u":
                self.axes[int(args[0])].last_feed = time.monotonic()
                return None
            if cmd == "f":
                axis = self.axes[int(args[0])]
                if axis.mute:
                    return None
                self.arm.wait_commanded(axis, 0.5)
                q, v = self.arm.joint_state(axis.joint_index)
                return f"{axis.units.motor_angle(q) / TWO_PI:.9f} {axis.units.motor_velocity(v) / TWO_PI:.9f}"
            if cmd == "r":
                axis, prop = self._prop(args[0])
                return str({"current_state": axis.state, "error": axis.error,
                            "controller.config.control_mode": axis.control_mode}[prop])
            if cmd == "w":
                axis, prop = self._prop(args[0])
                val = float(args[1])
                if prop == "requested_state":
                    if int(val) == AXIS_STATE_CLOSED_LOOP and not axis.refuse_closed_loop and not axis.error:
                        axis.state, axis.last_feed = AXIS_STATE_CLOSED_LOOP, time.monotonic()
                    elif int(val) == AXIS_STATE_IDLE:
                        axis.state = AXIS_STATE_IDLE
                elif prop == "config.watchdog_timeout":
                    axis.watchdog_timeout = val
                elif prop == "config.enable_watchdog":
                    axis.watchdog_enabled = bool(val)
                elif prop == "controller.input_torque":
                    axis.torque = val
                elif prop == "controller.config.control_mode":
                    axis.control_mode = int(val)
                elif prop == "error":
                    axis.error = int(val)
                return None
        except (KeyError, IndexError, ValueError):
            return "invalid command format" if cmd in ("r", "f") else None
        return None


class SimOdriveBoards(list):
    """The simulated boards of one backend (a list of :class:`SimOdrive`, one per port)."""

    @property
    def devices(self) -> list[str]:
        return [board.device for board in self]

    def start(self) -> SimOdriveBoards:
        return self  # each board's thread runs from its construction

    def stop(self) -> None:
        for board in self:
            board.stop()

    def send_error_frame(self, bus: int) -> None:
        raise NotImplementedError("a serial port has no bus errors")


#: bytes per axis and cycle of the ASCII protocol: "c 0 -1.23457\n" + "u 0\n" + "f 0\n" out,
#: "0.123456789 -0.123456789\n" back (typical lengths)
LINE_TX, LINE_RX = 13 + 4 + 4, 26


class OdriveProfile(DriveProfile):
    """ODrive boards (firmware 0.5 ASCII protocol) on serial ports, torque control."""

    name = "odrive"
    transport = "serial"
    faults = frozenset(("mute", "fault", "refuse_enable"))
    measures_torque = False

    def open_links(self, cfg: CanBackendConfig, joint_index: dict[str, int], devices: list[str]) -> list[DriveLink]:
        return [OdrivePort(port, devices[k] if devices else port.port, joint_index, cfg.timing)
                for k, port in enumerate(cfg.serial)]

    def mode_text(self, cfg: CanBackendConfig) -> str:
        return ", torque control"

    def drive_text(self, drive: DriveConfig) -> str:
        return "feedback in turns (9 decimals), torque set-point 6 significant digits"

    def port_text(self, port: SerialPortConfig, rate_hz: float) -> str:
        axes = len(port.drives)
        bytes_per_s = port.baudrate / 10.0  # 8N1
        load = max(LINE_TX, LINE_RX) * axes * rate_hz / bytes_per_s
        return (f"serial {port.port} at {port.baudrate} baud: {axes} axes, ~{LINE_TX * axes} B out / "
                f"{LINE_RX * axes} B in per cycle = {100 * load:.0f} % of a UART at this rate "
                "(USB CDC ignores the baud rate)")

    def simulate(self, arm: SimArm, cfg: CanBackendConfig) -> SimOdriveBoards:
        return SimOdriveBoards(SimOdrive(arm, port) for port in cfg.serial)


PROFILES.add("odrive", OdriveProfile())
