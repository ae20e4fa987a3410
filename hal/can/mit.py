"""MIT-protocol master (mini-cheetah, CubeMars AK, T-motor) for the actuators of one CAN bus.

Pure torque mode: every command has kp = kd = 0, so the actuator applies the feed-forward
torque t = s τ / N (output side of its own gearbox; N is an *external* gear ratio). Replies
come on ``master_id`` with the motor id in byte 0. The protocol has no fault word: faults are
missing replies, bus errors, and a motor that does not answer "enter motor mode".
"""

from __future__ import annotations

import time

import can

from hal.base import HalError
from hal.can import codec
from hal.can.config import BusConfig, CanBackendConfig, DriveConfig, MitLimits, Timing
from hal.can.profile import PROFILES, CycleFrames, DriveLink, DriveProfile
from hal.can.simdrive import SimArm, SimDriveEngine, engine_for
from hal.can.transport import open_bus, send
from hal.can.units import JointUnits


class _Motor:
    def __init__(self, cfg, index: int) -> None:
        self.cfg, self.index = cfg, index
        self.units = JointUnits.from_drive(cfg)
        self.lim: MitLimits = cfg.mit or MitLimits()
        self.p = self.v = self.t = 0.0
        self.got = False
        self.misses = 0

    @property
    def name(self) -> str:
        return f"motor {self.cfg.joint} (id {self.cfg.node_id})"


class MitBus(DriveLink):
    """The MIT actuators of one bus, in config order; ``joint_index`` maps each to a controller joint."""

    def __init__(self, cfg: BusConfig, joint_index: dict[str, int], timing: Timing, master_id: int) -> None:
        self.cfg, self.timing, self.master_id = cfg, timing, master_id
        self.motors = [_Motor(d, joint_index[d.joint]) for d in cfg.drives]
        self.by_id = {m.cfg.node_id: m for m in self.motors}
        self.bus = open_bus(cfg)
        self.error: str | None = None

    def _send(self, m: _Motor, data: bytes) -> None:
        send(self.bus, self.cfg.name, m.cfg.node_id, data)

    def _receive(self, deadline: float) -> None:
        """Read replies until every motor answered or the deadline passed; replies already
        queued are read even after it (a loop slower than the reply timeout collects them late)."""
        while not all(m.got for m in self.motors):
            try:
                msg = self.bus.recv(max(0.0, deadline - time.monotonic()))
            except (can.CanError, OSError) as exc:
                raise HalError(f"bus {self.cfg.name}: receive failed ({exc})") from exc
            if msg is None:
                return
            if msg.is_error_frame:
                raise HalError(f"bus {self.cfg.name}: error frame received (data {msg.data.hex()})")
            if msg.arbitration_id != self.master_id or len(msg.data) < 6:
                continue
            m = self.by_id.get(msg.data[0])
            if m is None:
                continue
            _, m.p, m.v, m.t = codec.mit_unpack_reply(m.lim, bytes(msg.data))
            m.got = True

    def _start_cycle(self) -> None:
        for m in self.motors:
            m.got = False

    def enable(self) -> None:
        """Enter motor mode (after a zero-torque command: no stale torque) and wait for every reply."""
        self._start_cycle()
        for m in self.motors:
            self._send(m, codec.MIT_ENTER)
        self._receive(time.monotonic() + self.timing.enable_timeout)
        dead = [m.name for m in self.motors if not m.got]
        if dead:
            raise HalError(f"{', '.join(dead)}: no answer to enter-motor-mode within {self.timing.enable_timeout} s")

    def zero(self) -> None:
        """Set the actuators' current position as their zero (only on request)."""
        self._start_cycle()
        for m in self.motors:
            self._send(m, codec.MIT_ZERO)
        self._receive(time.monotonic() + self.timing.reply_timeout)

    def disable(self) -> list[str]:
        """Zero torque and leave motor mode on every motor; returns what could not be sent."""
        errors = []
        for m in self.motors:
            try:
                self._send(m, codec.mit_pack_command(m.lim, 0.0, 0.0, 0.0, 0.0, 0.0))
                self._send(m, codec.MIT_EXIT)
            except HalError as exc:
                errors.append(f"{m.name}: {exc.reason}")
        return errors

    def close(self) -> None:
        self.bus.shutdown()

    def write(self, tau) -> None:
        self._start_cycle()
        for m in self.motors:
            t = m.units.motor_torque(tau[m.index])
            self._send(m, codec.mit_pack_command(m.lim, 0.0, 0.0, 0.0, 0.0, t))

    def sync(self) -> None:
        pass

    def collect(self, deadline: float, q, dq, tau, require_enabled: bool) -> None:
        self._receive(deadline)
        for m in self.motors:
            if not m.got:
                m.misses += 1
                if m.misses >= self.timing.missed_cycles:
                    raise HalError(f"{m.name}: no reply for {m.misses} cycles")
            else:
                m.misses = 0
            q[m.index] = m.units.joint_angle(m.p)
            dq[m.index] = m.units.joint_velocity(m.v)
            tau[m.index] = m.units.joint_torque(m.t)


class MitProfile(DriveProfile):
    """MIT-protocol actuators on CAN buses, pure torque mode (kp = kd = 0)."""

    name = "mit"
    transport = "can"
    faults = frozenset(("mute", "bus_error", "bus_off", "refuse_enable"))
    classic_can_only = True

    def complete_drive(self, drive: DriveConfig) -> None:
        if drive.mit is None:
            drive.mit = MitLimits()

    def open_links(self, cfg: CanBackendConfig, joint_index: dict[str, int], devices: list[str]) -> list[DriveLink]:
        return [MitBus(bus, joint_index, cfg.timing, cfg.master_id) for bus in cfg.buses]

    def cycle_frames(self, bus: BusConfig, cfg: CanBackendConfig) -> CycleFrames:
        return CycleFrames(per_drive=(8, 6))  # command 8 B, reply 6 B

    def mode_text(self, cfg: CanBackendConfig) -> str:
        return f", pure torque (kp = kd = 0), replies on id 0x{cfg.master_id:X}"

    def drive_text(self, drive: DriveConfig) -> str:
        lim, gear = drive.mit, drive.gear_ratio
        return (f"position step {codec.quantum(-lim.p_max, lim.p_max, 16) / gear:.3g} rad "
                f"(±{lim.p_max / gear:g}), velocity step {codec.quantum(-lim.v_max, lim.v_max, 12) / gear:.3g} "
                f"rad/s, torque step {codec.quantum(-lim.t_max, lim.t_max, 12) * gear:.3g} N m "
                f"(±{lim.t_max * gear:g})")

    def simulate(self, arm: SimArm, cfg: CanBackendConfig) -> SimDriveEngine:
        return engine_for(arm, cfg, False, lambda engine, link, drive: engine.add_mit(
            link, drive.joint, drive.node_id, JointUnits.from_drive(drive), drive.mit, cfg.master_id,
            cfg.timing.watchdog))


PROFILES.add("mit", MitProfile())
