"""Simulated drives on python-can's ``virtual`` bus, moving the simulated arm (:class:`ArmPlant`).

A :class:`SimArm` owns the plant; every simulated drive maps one joint. Time is lockstep, so a
``--fast`` run is deterministic:

* CiA 402 — a SYNC closes the period opened by the previous SYNC: the plant advances by one
  period with the torques the drives applied during it (the last RPDO target before the SYNC),
  then every drive samples its joint and sends its TPDOs. The very first SYNC only starts the
  clock (the state of the activation exchange is the initial state).
* MIT / ODrive — the plant advances by one period once every actuator has received a new
  command; the replies then carry the new state.

Every drive has its own watchdog (as real drives do): when commands stop for longer than its
timeout while it applies torque, it drops the torque by itself (CiA 402: FAULT + EMCY 0x8250
"RPDO timeout", the timeout being the RPDO event timer 0x1400:05; MIT: leaves motor mode).

One engine thread polls every simulated bus itself (no notifier threads) so that, when a SYNC
arrives on one bus, the frames the master sent before it on the other buses are applied first.
"""

from __future__ import annotations

import logging
import struct
import threading
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import can
import canopen
import numpy as np
from canopen.sdo import SdoAbortedError

from hal.can import codec
from hal.can.codec import PdoLayout
from hal.can.config import MitLimits
from hal.can.units import JointUnits

log = logging.getLogger(__name__)

EDS_PATH = Path(__file__).with_name("eds") / "ncic_sim_drive.eds"

# CiA 402 power states -> statusword (bit 9 "remote" set; bit 5 "quick stop" = 1 means inactive)
SW = {
    "NOT READY TO SWITCH ON": 0x0200, "SWITCH ON DISABLED": 0x0240, "READY TO SWITCH ON": 0x0231,
    "SWITCHED ON": 0x0233, "OPERATION ENABLED": 0x0237, "QUICK STOP ACTIVE": 0x0217,
    "FAULT REACTION ACTIVE": 0x021F, "FAULT": 0x0218,
}
EMCY_RPDO_TIMEOUT = 0x8250
EMCY_HEARTBEAT = 0x8130


def next_state(state: str, cw: int, fault_edge: bool) -> str:
    """CiA 402 drive state machine (CiA 402-2 §6.3, transitions 2–16) for controlword ``cw``."""
    if state == "FAULT":
        return "SWITCH ON DISABLED" if fault_edge else state  # 15: fault reset, rising edge of bit 7
    if not cw & 0x02:  # disable voltage: 7, 9, 10, 12
        return "SWITCH ON DISABLED"
    if not cw & 0x04:  # quick stop: 11 from enabled, 7/10 otherwise
        return "QUICK STOP ACTIVE" if state in ("OPERATION ENABLED", "QUICK STOP ACTIVE") else "SWITCH ON DISABLED"
    if not cw & 0x01:  # shutdown: 2, 6, 8
        return "READY TO SWITCH ON" if state != "QUICK STOP ACTIVE" else "SWITCH ON DISABLED"
    if not cw & 0x08:  # switch on: 3, 5
        return "SWITCHED ON" if state in ("READY TO SWITCH ON", "SWITCHED ON", "OPERATION ENABLED") else state
    # enable operation: 4 (from switched on), 16 (from quick stop)
    if state in ("SWITCHED ON", "OPERATION ENABLED", "QUICK STOP ACTIVE"):
        return "OPERATION ENABLED"
    return state


class SimulatedDrive(ABC):
    """One simulated drive of any profile, moving joint ``joint`` (index ``joint_index``) of a
    :class:`SimArm`: the torque it applies, its own command watchdog, and the faults of
    ``backend.simulation.faults`` it can show (its profile's ``faults``)."""

    joint: str
    joint_index: int

    @abstractmethod
    def joint_torque(self) -> float:
        """The joint torque [N m] the drive applies now (0 when not enabled)."""

    @abstractmethod
    def check_watchdog(self, now: float) -> None:
        """Drop the torque when commands stopped for longer than the drive's watchdog."""

    @abstractmethod
    def inject(self, kind: str, code: int = 0) -> None:
        """Show fault ``kind`` (mute, fault, heartbeat_lost, refuse_enable) from now on."""


class DriveSimulation(Protocol):
    """Running simulated drives of one profile (:meth:`hal.can.profile.DriveProfile.simulate`)."""

    #: the serial devices the simulated boards answer on (empty for CAN)
    devices: list[str]

    def start(self) -> object: ...

    def stop(self) -> None: ...

    def send_error_frame(self, bus: int) -> None: ...


class SimArm:
    """The simulated arm and the lockstep clock shared by all its drives."""

    def __init__(self, plant, period: float, joint_names: tuple[str, ...]) -> None:
        self.plant = plant
        self.period = float(period)
        self.joint_names = tuple(joint_names)
        self.drives: list = []
        self.cycle = 0
        self.cond = threading.Condition(threading.RLock())
        self._pending: set[int] = set()
        #: optional extra joint torque (t, q, v) -> τ_ext, e.g. surface contact mapped by Jᵀ
        self.external = None

    def index(self, joint: str) -> int:
        return self.joint_names.index(joint)

    def advance(self) -> None:
        """Step the plant one period with every drive's applied joint torque (zero-order hold)."""
        with self.cond:
            tau = np.zeros(len(self.joint_names))
            for d in self.drives:
                tau[d.joint_index] += d.joint_torque()
            self.plant.step(tau, self.period, self.external)
            self.cycle += 1
            self._pending.clear()
            self.cond.notify_all()

    def joint_state(self, i: int) -> tuple[float, float]:
        with self.cond:
            return float(self.plant.q[i]), float(self.plant.v[i])

    def commanded(self, drive) -> bool:
        """Record that ``drive`` got this cycle's command; advance once all drives have one."""
        with self.cond:
            self._pending.add(id(drive))
            if len(self._pending) == len(self.drives):
                self.advance()
                return True
            return False

    def wait_commanded(self, drive, timeout: float) -> None:
        """Block until ``drive``'s pending command has been integrated (multi-port lockstep)."""
        with self.cond:
            self.cond.wait_for(lambda: id(drive) not in self._pending, timeout)


# --- CiA 402 ------------------------------------------------------------------------------


class SimCia402Drive(SimulatedDrive):
    """A CiA 402 torque drive: canopen ``LocalNode`` (SDO server, NMT, heartbeat, EMCY) + lean PDOs.

    Fault injection for tests: :attr:`mute_tpdo`, :attr:`refuse_enable`, :attr:`supported_modes`,
    :meth:`inject_fault`, :meth:`stop_heartbeat`.
    """

    def __init__(self, arm: SimArm, joint: str, node_id: int, units: JointUnits, link: SimLink) -> None:
        self.arm, self.joint, self.units, self.link = arm, joint, units, link
        self.joint_index = arm.index(joint)
        self.node = canopen.LocalNode(node_id, str(EDS_PATH))
        self.state = "SWITCH ON DISABLED"
        self.mode = 0
        self.target = 0  # per mille
        self._cw = 0
        self.last_rx = time.monotonic()
        self.mute_tpdo = False
        self.refuse_enable = False
        self.supported_modes = {4, 10}
        self.rpdo: PdoLayout | None = None
        self.tpdos: list[PdoLayout] = []
        self.rpdo_timeout = 0.0
        self.error_code = 0
        self.node.data_store.setdefault(codec.RATED_TORQUE, {})[0] = struct.pack(
            "<I", round(units.rated_torque * 1000))
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)
        link.network.add_node(self.node)
        link.network.subscribe(0, self._on_nmt)
        self.node.nmt.state = "PRE-OPERATIONAL"
        link.network.send_message(0x700 + node_id, b"\x00")  # boot-up

    # --- object dictionary hooks (SDO) ----------------------------------------------------
    def _on_read(self, index: int, subindex: int, od) -> int | None:
        if index == codec.STATUSWORD:
            return SW[self.state]
        if index == codec.MODES_DISPLAY:
            return self.mode
        if index == codec.POSITION_ACTUAL:
            return self._sample()[0]
        if index == codec.VELOCITY_ACTUAL:
            return self._sample()[1]
        if index == codec.TORQUE_ACTUAL:
            return self._sample()[2]
        if index == 0x603F:
            return self.error_code
        return None

    def _on_write(self, index: int, subindex: int, od, data: bytes) -> None:
        if index == codec.CONTROLWORD:
            self.controlword(struct.unpack("<H", data)[0])
        elif index == codec.MODES:
            mode = struct.unpack("<b", data)[0]
            if mode not in self.supported_modes:
                raise SdoAbortedError(0x06090030)  # value range of parameter exceeded
            self.mode = mode
        elif index == codec.TARGET_TORQUE:
            self.target = struct.unpack("<h", data)[0]

    def _on_nmt(self, can_id: int, data: bytes, timestamp: float) -> None:
        if self.node.nmt.state == "OPERATIONAL":
            self._build_pdos()
        else:
            self.rpdo, self.tpdos = None, []
        self.link.routes_changed()

    def _u32(self, index: int, sub: int) -> int:
        return int.from_bytes(self.node.get_data(index, sub), "little")

    def _build_pdos(self) -> None:
        """Lean codecs from the mapping the master wrote into this node's OD (0x1400/0x1600, 0x1800/0x1A00)."""
        def layout(com: int, mapping: int) -> PdoLayout | None:
            cob = self._u32(com, 1)
            if cob & 0x80000000:
                return None
            n = self._u32(mapping, 0)
            return PdoLayout.from_mapping(cob & 0x7FF, [self._u32(mapping, k) for k in range(1, n + 1)])
        self.rpdo = layout(0x1400, 0x1600)
        self.rpdo_timeout = self._u32(0x1400, 5) / 1000.0
        self.tpdos = [p for p in (layout(0x1800 + k, 0x1A00 + k) for k in range(2)) if p is not None]

    # --- state machine ----------------------------------------------------------------------
    def controlword(self, cw: int) -> None:
        edge = bool(cw & 0x80) and not self._cw & 0x80
        self._cw = cw
        new = next_state(self.state, cw, edge)
        if new == "OPERATION ENABLED" and self.state != new:
            if self.refuse_enable:
                return
            self.last_rx = time.monotonic()
        if new == "SWITCH ON DISABLED" and self.state == "FAULT":
            self.error_code = 0
            self.node.emcy.reset()
        self.state = new

    def inject_fault(self, code: int = 0x2310) -> None:
        """Enter FAULT (torque off) and send EMCY ``code`` (default 0x2310: overcurrent)."""
        self.state = "FAULT"
        self.error_code = code
        self.node.emcy.send(code, register=0x01)

    def stop_heartbeat(self) -> None:
        self.node.nmt.stop_heartbeat()

    def inject(self, kind: str, code: int = 0x2310) -> None:
        if kind == "mute":
            self.mute_tpdo = True
        elif kind == "refuse_enable":
            self.refuse_enable = True
        elif kind == "heartbeat_lost":
            self.stop_heartbeat()
        else:  # fault
            self.inject_fault(code)
            time.sleep(0.002)  # the EMCY is on the bus (the master's next read, or its Notifier, receives it)

    @property
    def enabled(self) -> bool:
        return self.state == "OPERATION ENABLED" and self.mode in (4, 10)

    def joint_torque(self) -> float:
        return self.units.permille_to_torque(self.target) if self.enabled else 0.0

    def _sample(self) -> tuple[int, int, int]:
        q, v = self.arm.joint_state(self.joint_index)
        return self.units.q_to_counts(q), self.units.dq_to_counts(v), self.target if self.enabled else 0

    # --- cyclic -----------------------------------------------------------------------------
    def on_rpdo(self, data: bytes) -> None:
        vals = self.rpdo.fmt.unpack_from(data)
        for idx, v in zip(self.rpdo.indices, vals):
            if idx == codec.CONTROLWORD:
                self.controlword(v)
            elif idx == codec.TARGET_TORQUE:
                self.target = v
        self.last_rx = time.monotonic()

    def send_tpdos(self) -> None:
        if self.mute_tpdo or not self.tpdos:
            return
        pos, vel, torque = self._sample()
        values = {codec.STATUSWORD: SW[self.state], codec.POSITION_ACTUAL: pos, codec.VELOCITY_ACTUAL: vel,
                  codec.TORQUE_ACTUAL: torque, codec.MODES_DISPLAY: self.mode}
        for p in self.tpdos:
            self.link.send(p.cob_id, p.fmt.pack(*(values[i] for i in p.indices)))

    def check_watchdog(self, now: float) -> None:
        if self.enabled and self.rpdo_timeout > 0 and now - self.last_rx > self.rpdo_timeout:
            log.warning("sim drive %s: RPDO timeout, torque off", self.joint)
            self.inject_fault(EMCY_RPDO_TIMEOUT)


# --- MIT ----------------------------------------------------------------------------------


class SimMitMotor(SimulatedDrive):
    """An MIT-protocol actuator (its output is the joint side of ``units``' gear).

    Torque = kp(p_des − p) + kd(v_des − v) + t_ff, clipped to ±T_MAX, in motor mode only.
    Fault injection: :attr:`mute`.
    """

    def __init__(self, arm: SimArm, joint: str, motor_id: int, units: JointUnits, lim: MitLimits,
                 master_id: int, link: SimLink, watchdog: float) -> None:
        self.arm, self.joint, self.units, self.lim, self.link = arm, joint, units, lim, link
        self.joint_index = arm.index(joint)
        self.motor_id, self.master_id, self.watchdog = motor_id, master_id, watchdog
        self.motor_mode = False
        self.cmd = (0.0, 0.0, 0.0, 0.0, 0.0)
        self.zero = 0.0
        self.last_rx = time.monotonic()
        self.mute = False

    def _pv(self) -> tuple[float, float]:
        q, v = self.arm.joint_state(self.joint_index)
        return self.units.motor_angle(q) - self.zero, self.units.motor_velocity(v)

    def motor_torque(self) -> float:
        if not self.motor_mode:
            return 0.0
        p, v = self._pv()
        pd, vd, kp, kd, tff = self.cmd
        return float(np.clip(kp * (pd - p) + kd * (vd - v) + tff, -self.lim.t_max, self.lim.t_max))

    def joint_torque(self) -> float:
        return self.units.joint_torque(self.motor_torque())

    def on_frame(self, data: bytes) -> bool:
        """Handle a frame; True when it is a cyclic command (counts for the lockstep)."""
        self.last_rx = time.monotonic()
        if data == codec.MIT_ENTER:
            self.motor_mode = True
            self.cmd = (0.0, 0.0, 0.0, 0.0, 0.0)
        elif data == codec.MIT_EXIT:
            self.motor_mode = False
        elif data == codec.MIT_ZERO:
            self.zero += self._pv()[0]
        else:
            self.cmd = codec.mit_unpack_command(self.lim, data)
            return True
        self.reply()
        return False

    def reply(self) -> None:
        if self.mute:
            return
        p, v = self._pv()
        self.link.send(self.master_id, codec.mit_pack_reply(self.lim, self.motor_id, p, v, self.motor_torque()))

    def inject(self, kind: str, code: int = 0) -> None:
        """mute: no reply from now on; refuse_enable: never answers "enter motor mode" (mute too)."""
        self.mute = True

    def check_watchdog(self, now: float) -> None:
        if self.motor_mode and self.watchdog > 0 and now - self.last_rx > self.watchdog:
            log.warning("sim motor %s: command timeout, leaving motor mode", self.joint)
            self.motor_mode = False


# --- the engine ---------------------------------------------------------------------------


@dataclass
class SimLink:
    """One simulated bus: its own ``virtual`` Bus object, the canopen network for its LocalNodes."""

    bus: can.BusABC
    network: canopen.Network | None = None
    drives: list = field(default_factory=list)
    inbox: list = field(default_factory=list)
    routes: dict = field(default_factory=dict)

    def send(self, can_id: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

    def routes_changed(self) -> None:
        self.routes = {d.rpdo.cob_id: d for d in self.drives if getattr(d, "rpdo", None) is not None}

    def pull(self) -> None:
        while (m := self.bus.recv(0)) is not None:
            self.inbox.append(m)


def engine_for(arm: SimArm, cfg, canopen: bool, add_drive) -> SimDriveEngine:
    """A :class:`SimDriveEngine` with one simulated bus per configured bus and
    ``add_drive(engine, link, drive)`` for each of its drives (a CAN profile's ``simulate``)."""
    engine = SimDriveEngine(arm, canopen=canopen)
    for bus in cfg.buses:
        link = engine.add_bus(bus.channel)
        for drive in bus.drives:
            add_drive(engine, link, drive)
    return engine


class SimDriveEngine:
    """Runs the simulated drives of one :class:`SimArm` on one or more virtual channels.

    ``canopen``: the drives are CANopen nodes (SDO, NMT, heartbeat; a SYNC closes each period);
    otherwise every frame is routed by its CAN id to one drive's ``on_frame`` and the arm advances
    once all drives have their command (MIT-style request/reply).
    """

    devices: list[str] = []

    def __init__(self, arm: SimArm, canopen: bool) -> None:
        self.arm, self.canopen = arm, canopen
        self.links: list[SimLink] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._syncs_seen = 0
        self._lock = threading.Lock()

    def add_bus(self, channel: str | int) -> SimLink:
        bus = can.Bus(interface="virtual", channel=channel)
        net = None
        if self.canopen:
            net = canopen.Network(bus)  # not connect()ed: the engine thread feeds it
        link = SimLink(bus, net)
        self.links.append(link)
        return link

    def add_cia402(self, link: SimLink, joint: str, node_id: int, units: JointUnits) -> SimCia402Drive:
        with self._lock:
            d = SimCia402Drive(self.arm, joint, node_id, units, link)
            link.drives.append(d)
            self.arm.drives.append(d)
        return d

    def add_mit(self, link: SimLink, joint: str, motor_id: int, units: JointUnits, lim: MitLimits,
                master_id: int, watchdog: float) -> SimMitMotor:
        d = SimMitMotor(self.arm, joint, motor_id, units, lim, master_id, link, watchdog)
        link.drives.append(d)
        link.routes[motor_id] = d
        self.arm.drives.append(d)
        return d

    def drive(self, joint: str):
        return next(d for d in self.arm.drives if d.joint == joint)

    def send_error_frame(self, bus: int) -> None:
        """An error frame on simulated bus ``bus`` (SocketCAN: CAN_ERR_BUSERROR), as a drive sees it."""
        self.links[bus].bus.send(can.Message(arbitration_id=0x20000080, is_extended_id=True,
                                             is_error_frame=True, data=bytes(8)))
        time.sleep(0.002)  # on the bus before what follows (the master's next read, or its Notifier, receives it)

    def start(self) -> SimDriveEngine:
        self._thread = threading.Thread(target=self._run, name="sim-drives", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        for link in self.links:
            for d in link.drives:
                if isinstance(d, SimCia402Drive):
                    d.node.nmt.stop_heartbeat()
            link.bus.shutdown()

    # --- loop -------------------------------------------------------------------------------
    def _run(self) -> None:
        single = len(self.links) == 1
        while not self._stop.is_set():
            got = False
            for link in self.links:
                if single and not link.inbox:
                    m = link.bus.recv(0.001)
                    if m is not None:
                        link.inbox.append(m)
                link.pull()
                got |= bool(link.inbox)
            try:
                for link in self.links:
                    while link.inbox:
                        self._dispatch(link, link.inbox.pop(0))
                now = time.monotonic()
                for d in self.arm.drives:
                    d.check_watchdog(now)
            except Exception:  # a simulated drive must never kill the engine
                log.exception("sim drive engine")
            if not got and not single:
                time.sleep(5e-5)

    def _drain_others(self, link: SimLink, stop_at_sync: bool) -> None:
        """Apply what the master sent on the other buses before this frame (lockstep across buses)."""
        for other in self.links:
            if other is link:
                continue
            other.pull()
            while other.inbox and not (stop_at_sync and other.inbox[0].arbitration_id == 0x80):
                self._dispatch(other, other.inbox.pop(0), drained=True)

    def _dispatch(self, link: SimLink, m: can.Message, drained: bool = False) -> None:
        if m.is_error_frame or m.is_remote_frame:
            return
        cid, data = m.arbitration_id, bytes(m.data)
        if self.canopen:
            if cid == 0x80:
                self._on_sync(link)
            elif cid in link.routes:
                link.routes[cid].on_rpdo(data)
            else:
                link.network.notify(cid, data, m.timestamp)
        else:
            d = link.routes.get(cid)
            if d is None:
                return
            if d.on_frame(data):
                if not drained:
                    self._drain_others(link, stop_at_sync=False)
                if self.arm.commanded(d):
                    for each_link in self.links:
                        for x in each_link.drives:
                            x.reply()

    def _on_sync(self, link: SimLink) -> None:
        link_syncs = getattr(link, "_syncs", 0) + 1
        link._syncs = link_syncs  # type: ignore[attr-defined]
        if link_syncs > self._syncs_seen:
            self._drain_others(link, stop_at_sync=True)
            if self._syncs_seen > 0:  # the first SYNC only starts the clock
                self.arm.advance()
            self._syncs_seen = link_syncs
        for d in link.drives:
            d.send_tpdos()
