"""CiA 402 master for the drives of one CAN bus: canopen for NMT/SDO/state machine, lean PDOs.

configure: NMT pre-operational, heartbeat producer time 0x1017, modes of operation 0x6060 = 10
(cyclic synchronous torque; 4 profile torque if the drive refuses), rated torque 0x6076 checked
against config, PDO mapping through canopen's PDO API (RPDO1 = controlword 0x6040 + target
torque 0x6071; TPDO1/2 = statusword 0x6041, position 0x6064, torque 0x6077 / velocity 0x606C,
all transmission type 1 = every SYNC), RPDO timeout 0x1400:05 = the drive's watchdog, NMT start.
activate: target torque 0, then canopen's :class:`BaseNode402` walks shutdown → switch on →
enable operation over SDO (fault reset only when configured), then one SYNC exchange.
Cyclic: RPDOs and SYNC are ``struct``-packed raw frames; TPDOs are decoded by lean callbacks on
the very COB-IDs that were mapped, called by the bus's one listener before canopen's dispatch
(canopen's own PDO decoding is unsubscribed). From the first SYNC on, the calling thread
receives: :meth:`Cia402Bus.collect` drains the bus itself and feeds every other frame (heartbeat,
EMCY, error frames) to canopen and the bus watch, and canopen's Notifier thread is stopped. A
receive thread cost every cycle two thread wakes and a cross-thread event (measured on a 2-core
VM: ≈ 16–22 µs of CPU each, as much as receiving and decoding all 14 TPDOs of 7 drives); SDO
traffic (enable, disable) starts the Notifier again.
"""

from __future__ import annotations

import logging
import threading
import time

import can
import canopen
from canopen.emcy import EmcyError
from canopen.profiles.p402 import BaseNode402
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from hal.base import HalError
from hal.can import codec
from hal.can.codec import PdoLayout
from hal.can.config import BusConfig, CanBackendConfig, DriveConfig, Timing
from hal.can.profile import PROFILES, CycleFrames, DriveLink, DriveProfile
from hal.can.simdrive import EDS_PATH, SimArm, SimDriveEngine, engine_for
from hal.can.transport import BusWatch, frame, open_bus, send_frame
from hal.can.units import JointUnits

log = logging.getLogger(__name__)


class _FdPdoSizeFilter(logging.Filter):
    """canopen's PDO map assumes classic CAN (≤ 64 bits) and warns for every 12-byte FD TPDO."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not record.getMessage().startswith("Max size of PDO exceeded")


logging.getLogger("canopen.pdo.base").addFilter(_FdPdoSizeFilter())

CW_ENABLE_OPERATION, CW_SWITCH_ON, CW_SHUTDOWN = 0x000F, 0x0007, 0x0006
MODE_CST, MODE_PT = 10, 4


class _Node402(BaseNode402):
    """canopen's CiA 402 state machine, reading the statusword over SDO (no PDO needed yet)."""

    @property
    def statusword(self) -> int:
        return self.sdo[codec.STATUSWORD].raw

    def check_statusword(self, timeout=None) -> int:
        return self.statusword


class _Slot:
    """Master-side state of one drive: last decoded TPDO values, misses, errors."""

    def __init__(self, cfg: DriveConfig, index: int) -> None:
        self.cfg, self.index = cfg, index
        self.units = JointUnits.from_drive(cfg)
        #: the last decoded values of each TPDO (configure maps them), and where statusword,
        #: position, velocity and torque are in their concatenation
        self.raw: list[tuple[int, ...]] = [(0, 0, 0, 0)]
        self.order = (0, 1, 2, 3)
        self.got = 0
        self.need = 0
        self.misses = 0
        self.last_heartbeat = time.monotonic()
        self.nmt_state: int | None = None
        self.emcy: EmcyError | None = None
        self.rpdo: PdoLayout | None = None
        self.rpdo_frame = None  # rpdo's frame (transport.frame), filled in place each cycle
        self.tpdos: list[PdoLayout] = []
        self.mode = MODE_CST

    @property
    def name(self) -> str:
        return f"drive {self.cfg.joint} (node {self.cfg.node_id})"


class _CyclicDispatch(can.Listener):
    """The one listener on a CiA 402 bus (of the Notifier, or called by :meth:`Cia402Bus.collect`):
    a cyclic TPDO (its COB-ID in ``decoders``) is decoded at once; every other frame goes to
    canopen's listener and the bus watch.

    python-can calls each listener of the Notifier for each frame, and canopen's then looks the
    COB-ID up among its subscribers: for the 14 TPDOs a cycle of 7 drives that dispatch was a
    fifth of the master's receive thread."""

    def __init__(self, decoders: dict, others: list) -> None:
        self.decoders, self.others = decoders, others

    def on_message_received(self, msg: can.Message) -> None:
        decode = self.decoders.get(msg.arbitration_id)
        if decode is not None and not (msg.is_error_frame or msg.is_remote_frame):
            decode(msg.data)
            return
        for listener in self.others:
            listener.on_message_received(msg)

    def on_error(self, exc: Exception) -> None:
        for listener in self.others:
            try:
                listener.on_error(exc)
            except NotImplementedError:  # (can.Listener's default)
                pass


class Cia402Bus(DriveLink):
    """The CiA 402 drives of one bus, in config order; ``index`` maps each to a controller joint."""

    #: canopen's Notifier's receive timeout [s] (its default 1 s would make the first SYNC wait)
    NOTIFIER_CYCLE = 0.02

    def __init__(self, cfg: BusConfig, joint_index: dict[str, int], timing: Timing, mode: str,
                 fault_reset: bool) -> None:
        self.cfg, self.timing, self.fault_reset = cfg, timing, fault_reset
        self.want_mode = MODE_CST if mode == "cst" else MODE_PT
        self.slots = [_Slot(d, joint_index[d.joint]) for d in cfg.drives]
        self.watch = BusWatch(cfg.name)
        self.bus = open_bus(cfg)
        self.network = canopen.Network(self.bus)
        #: COB-ID -> decoder of the cyclic TPDOs (configure maps them; _CyclicDispatch calls them)
        self.cyclic_decoders: dict = {}
        listeners = self.network.listeners  # (canopen's own; its Notifier is made from this list at connect)
        self._dispatch = _CyclicDispatch(self.cyclic_decoders, [*listeners, self.watch])
        listeners[:] = [self._dispatch]
        # the Notifier's receive timeout: how long stopping it at the first SYNC can take
        self.network.NOTIFIER_CYCLE = self.NOTIFIER_CYCLE
        self.network.connect()
        self.nodes: list[_Node402] = []
        self._notifier_lock = threading.Lock()
        #: the cyclic phase: canopen's Notifier is stopped and collect() receives
        self._receiving_here = False
        self._sync_frame = frame(0x80, 0)
        self._outstanding = 0
        self._frames_per_sync = 0
        #: drives already in OPERATION ENABLED during activate(): kept alive by :meth:`keepalive`
        self.live: list[_Slot] = []
        for s in self.slots:
            node = _Node402(s.cfg.node_id, str(EDS_PATH))
            node.sdo.RESPONSE_TIMEOUT = timing.sdo_timeout
            node.TIMEOUT_SWITCH_STATE_FINAL = timing.enable_timeout
            node.TIMEOUT_SWITCH_STATE_SINGLE = timing.enable_timeout
            self.network.add_node(node)
            node.emcy.add_callback(lambda err, s=s: self._on_emcy(s, err))
            self.network.subscribe(0x700 + s.cfg.node_id, lambda cid, data, ts, s=s: self._on_heartbeat(s, data))
            self.nodes.append(node)

    # --- callbacks (notifier thread) ------------------------------------------------------
    def _on_emcy(self, s: _Slot, err: EmcyError) -> None:
        if err.code != 0 and s.emcy is None:
            s.emcy = err

    def _on_heartbeat(self, s: _Slot, data: bytes) -> None:
        s.last_heartbeat = time.monotonic()
        s.nmt_state = data[0] & 0x7F if data else None

    def _tpdo_callback(self, s: _Slot, k: int):
        unpack, raw, bit = s.tpdos[k].fmt.unpack_from, s.raw, 1 << k

        def on_tpdo(data: bytes) -> None:
            # (no lock: in the cyclic phase only the thread in collect() receives)
            raw[k] = unpack(data)
            if not s.got & bit:
                s.got |= bit
                self._outstanding -= 1
        return on_tpdo

    # --- who receives ---------------------------------------------------------------------
    def _receive_here(self) -> None:
        """From now on the caller of :meth:`collect` receives: stop canopen's Notifier thread
        (it returns within ``NOTIFIER_CYCLE``)."""
        if self._receiving_here:
            return
        with self._notifier_lock:
            self._receiving_here = True
            notifier = self.network.notifier
            if notifier is not None and not notifier.stopped:
                notifier.stop(timeout=10 * self.NOTIFIER_CYCLE)
                if notifier.exception is not None:
                    self.watch.on_error(notifier.exception)

    def receive_in_thread(self) -> None:
        """Hand receiving back to canopen's Notifier thread, e.g. for SDO, whose answers must be
        received while the caller waits (any thread; the watchdog's emergency stop disables from
        its own). The next SYNC takes it back (:meth:`_receive_here`)."""
        with self._notifier_lock:
            self._receiving_here = False
            notifier = self.network.notifier
            if self.network.bus is not None and (notifier is None or notifier.stopped):
                self.network.notifier = can.Notifier(self.bus, self.network.listeners, self.NOTIFIER_CYCLE)

    # --- configure ------------------------------------------------------------------------
    def _sdo(self, s: _Slot, what: str, fn):
        try:
            return fn()
        except SdoAbortedError as exc:
            raise HalError(f"{s.name}: SDO {what} refused ({exc})") from exc
        except SdoCommunicationError as exc:
            raise HalError(f"{s.name}: no SDO answer to {what} ({exc})") from exc

    def configure(self) -> None:
        hb_ms = max(1, round(self.timing.heartbeat_period * 1000))
        wd_ms = max(1, round(self.timing.watchdog * 1000))
        for s, node in zip(self.slots, self.nodes):
            node.nmt.state = "PRE-OPERATIONAL"
            self._sdo(s, "0x1017 heartbeat", lambda node=node: setattr(node.sdo[0x1017], "raw", hb_ms))
            s.mode = self._set_mode(s, node)
            rated = self._sdo(s, "0x6076 rated torque", lambda node=node: node.sdo[codec.RATED_TORQUE].raw) / 1000.0
            if abs(rated - s.units.rated_torque) > 1e-3 * max(rated, s.units.rated_torque):
                raise HalError(f"{s.name}: rated torque 0x6076 is {rated} N·m, config says {s.units.rated_torque}")
            self._sdo(s, "PDO mapping", lambda s=s, node=node: self._map_pdos(s, node))
            self._sdo(s, "0x1400:05 RPDO timeout", lambda node=node: setattr(node.sdo[0x1400][5], "raw", wd_ms))
            node.nmt.state = "OPERATIONAL"
            s.last_heartbeat = time.monotonic()
        # heartbeats sent before the NMT start still say pre-operational: wait for a fresh one
        deadline = time.monotonic() + self.timing.heartbeat_timeout
        for s in self.slots:
            s.nmt_state = None
        while any(s.nmt_state != 5 for s in self.slots):
            if time.monotonic() > deadline:
                bad = [s.name for s in self.slots if s.nmt_state != 5]
                raise HalError(f"{', '.join(bad)}: no OPERATIONAL heartbeat within {self.timing.heartbeat_timeout} s")
            time.sleep(0.002)

    def _set_mode(self, s: _Slot, node: _Node402) -> int:
        modes = [self.want_mode] + ([MODE_PT] if self.want_mode == MODE_CST else [])
        for m in modes:
            try:
                node.sdo[codec.MODES].raw = m
            except SdoAbortedError:
                log.warning("%s refused mode %d", s.name, m)
                continue
            except SdoCommunicationError as exc:
                raise HalError(f"{s.name}: no SDO answer to 0x6060 ({exc})") from exc
            shown = self._sdo(s, "0x6061", lambda: node.sdo[codec.MODES_DISPLAY].raw)
            if shown == m:
                return m
        raise HalError(f"{s.name}: refuses torque modes {modes} (0x6060)")

    def _map_pdos(self, s: _Slot, node: _Node402) -> None:
        nid = s.cfg.node_id
        node.rpdo.read()
        node.tpdo.read()
        r = node.rpdo[1]
        r.clear()
        for idx, _ in codec.RPDO_MAP:
            r.add_variable(idx)
        r.cob_id, r.trans_type, r.enabled = 0x200 + nid, 1, True
        node.rpdo[2].enabled = False
        maps = codec.TPDO_MAPS_FD if self.cfg.fd else codec.TPDO_MAPS_CLASSIC
        for k in (1, 2):
            t = node.tpdo[k]
            t.clear()
            t.enabled = k <= len(maps)
            if t.enabled:
                for idx, _ in maps[k - 1]:
                    t.add_variable(idx)
                t.cob_id, t.trans_type = 0x180 + 0x100 * (k - 1) + nid, 1
        node.rpdo.save()
        node.tpdo.save()
        # the cyclic path decodes TPDOs itself: drop canopen's PdoMap subscriptions
        for t in node.tpdo.map.values():
            if t.cob_id in self.network.subscribers and t.on_message in self.network.subscribers[t.cob_id]:
                self.network.unsubscribe(t.cob_id, t.on_message)
        s.rpdo = PdoLayout(0x200 + nid, codec.RPDO_MAP)
        s.rpdo_frame = frame(s.rpdo.cob_id, s.rpdo.fmt.size, self.cfg.fd)
        s.tpdos = [PdoLayout(0x180 + 0x100 * k + nid, m) for k, m in enumerate(maps)]
        s.need = (1 << len(s.tpdos)) - 1
        self._frames_per_sync = sum(len(x.tpdos) for x in self.slots)  # (TPDOs a SYNC must bring back)
        assert 1 <= len(s.tpdos) <= 2  # (collect() joins at most two)
        s.raw = [(0,) * len(p.indices) for p in s.tpdos]
        flat = [i for p in s.tpdos for i in p.indices]
        s.order = tuple(flat.index(i) for i in (codec.STATUSWORD, codec.POSITION_ACTUAL,
                                                codec.VELOCITY_ACTUAL, codec.TORQUE_ACTUAL))
        for k, p in enumerate(s.tpdos):
            self.cyclic_decoders[p.cob_id] = self._tpdo_callback(s, k)

    # --- activate / deactivate ------------------------------------------------------------
    def enable(self) -> None:
        self.receive_in_thread()
        self.live = []
        for s, node in zip(self.slots, self.nodes):
            self._sdo(s, "0x6071 := 0", lambda node=node: setattr(node.sdo[codec.TARGET_TORQUE], "raw", 0))
            self.send_rpdo(s, CW_SHUTDOWN, 0)  # a stale RPDO target is overwritten
            try:
                if node.state == "FAULT":
                    if not self.fault_reset:
                        code = self._sdo(s, "0x603F", lambda node=node: node.sdo[0x603F].raw)
                        raise HalError(f"{s.name} is in FAULT (error code 0x{code:04X}); "
                                       "set backend.fault_reset: true to reset it at activation")
                    node.reset_from_fault()
                s.emcy = None
                node.emcy.reset()
                node.state = "OPERATION ENABLED"
                self.live.append(s)
            except RuntimeError as exc:
                if isinstance(exc, HalError):
                    raise
                state = self._safe_state(node)
                raise HalError(f"{s.name} did not reach OPERATION ENABLED within "
                               f"{self.timing.enable_timeout} s (state {state})") from exc
            except SdoCommunicationError as exc:
                raise HalError(f"{s.name}: no SDO answer while enabling ({exc})") from exc

    def _safe_state(self, node: _Node402) -> str:
        try:
            return node.state
        except Exception:  # noqa: BLE001 - only for the message
            return "unknown"

    def keepalive(self) -> None:
        """Zero-torque RPDO to every drive enabled so far (activation of the others can take longer
        than their RPDO timeout 0x1400:05; without it they would fault before the first cycle)."""
        for s in list(self.live):
            self.send_rpdo(s, CW_ENABLE_OPERATION, 0)

    def disable(self) -> list[str]:
        """Zero torque and shut down every drive; best effort, one dead drive does not stop the rest.
        Returns what could not be sent (empty when every drive got its shutdown)."""
        self.live = []
        errors = []
        self.receive_in_thread()
        for s, node in zip(self.slots, self.nodes):
            try:
                self.send_rpdo(s, CW_SHUTDOWN, 0)
                node.sdo[codec.TARGET_TORQUE].raw = 0
                node.sdo[codec.CONTROLWORD].raw = CW_SHUTDOWN
            except Exception as exc:  # noqa: BLE001
                errors.append(f"{s.name}: {exc}")
        if errors:
            log.warning("disable: %s", "; ".join(errors))
        return errors

    def close(self) -> None:
        try:
            self.network.nmt.state = "PRE-OPERATIONAL"
        except Exception:  # noqa: BLE001
            pass
        self.network.disconnect()

    # --- cyclic ---------------------------------------------------------------------------
    def send_rpdo(self, s: _Slot, cw: int, permille: int) -> None:
        msg = s.rpdo_frame
        if msg is not None:
            s.rpdo.fmt.pack_into(msg.data, 0, cw, permille)
            send_frame(self.bus, self.cfg.name, msg)

    def write(self, tau) -> None:
        """RPDO per drive: enable operation + target torque (per mille of rated motor torque)."""
        self.watch.check()
        tau = tau.tolist() if hasattr(tau, "tolist") else tau  # (Python floats: numpy scalar arithmetic is slow)
        for s in self.slots:
            self.send_rpdo(s, CW_ENABLE_OPERATION, s.units.torque_to_permille(tau[s.index]))

    def sync(self) -> None:
        """Send SYNC; the TPDOs it triggers are received and decoded by :meth:`collect`."""
        self.watch.check()
        self._receive_here()
        for s in self.slots:
            s.got = 0
        self._outstanding = self._frames_per_sync
        send_frame(self.bus, self.cfg.name, self._sync_frame)

    def check(self) -> None:
        """Faults that arrived since the last cycle (a read without a new SYNC): what is queued
        is received first (while this thread receives)."""
        if self._receiving_here:
            self._drain(0.0)
        self._check()

    def _check(self) -> None:
        """Faults that arrive asynchronously: bus errors, EMCY, heartbeat lost or not operational."""
        now = time.monotonic()
        hb_timeout = self.timing.heartbeat_timeout
        self.watch.check()
        for s in self.slots:
            if s.emcy is not None:
                raise HalError(f"{s.name}: EMCY 0x{s.emcy.code:04X} ({s.emcy.get_desc() or 'no description'})")
            if now - s.last_heartbeat > hb_timeout:
                raise HalError(f"{s.name}: heartbeat lost (none for {now - s.last_heartbeat:.3f} s)")
            if s.nmt_state is not None and s.nmt_state != 5:
                raise HalError(f"{s.name}: left NMT OPERATIONAL (heartbeat state {s.nmt_state})")

    def _drain(self, deadline: float) -> None:
        """Receive until every TPDO of the last SYNC is in or ``deadline`` (monotonic s) has
        passed, then what else is queued without waiting; the other frames (heartbeat, EMCY,
        error frames) go to canopen and the bus watch, so every fault that arrived before the
        read is seen by it."""
        recv, dispatch, mono = self.bus.recv, self._dispatch.on_message_received, time.monotonic
        try:
            while self._outstanding > 0:
                msg = recv(max(0.0, deadline - mono()))
                if msg is None:
                    return
                dispatch(msg)
            while (msg := recv(0.0)) is not None:
                dispatch(msg)
        except (can.CanError, OSError, ValueError) as exc:
            self.watch.on_error(exc)

    def collect(self, deadline: float, q, dq, tau, require_enabled: bool) -> None:
        """Receive this cycle's TPDOs, decode into q/dq/tau (joint side), raise on any fault."""
        self._drain(deadline)
        self._check()
        for s in self.slots:
            if s.got != s.need:
                s.misses += 1
                if s.misses >= self.timing.missed_cycles:
                    raise HalError(f"{s.name}: no TPDO for {s.misses} cycles")
            elif s.misses:
                s.misses = 0
            raw = s.raw
            v = raw[0] if len(raw) == 1 else raw[0] + raw[1]  # (one TPDO on FD, two on classic CAN)
            o_sw, o_pos, o_vel, o_tq = s.order
            sw = v[o_sw]
            if sw & 0x0008:
                raise HalError(f"{s.name}: drive fault (statusword 0x{sw:04X})")
            if require_enabled and (sw & 0x6F) != 0x27:
                raise HalError(f"{s.name}: not operation enabled (statusword 0x{sw:04X})")
            i = s.index
            q[i], dq[i], tau[i] = s.units.joint_values(v[o_pos], v[o_vel], v[o_tq])


class Cia402Profile(DriveProfile):
    """CANopen drives (CiA 402) in cyclic synchronous torque (fallback profile torque) on CAN buses."""

    name = "cia402"
    transport = "can"
    faults = frozenset(("mute", "fault", "bus_error", "bus_off", "refuse_enable", "heartbeat_lost"))
    enable_keepalive = True
    first_cycle_after_enable = True

    def check_config(self, cfg: CanBackendConfig) -> None:
        for bus_at, bus in enumerate(cfg.buses):
            for drive_at, drive in enumerate(bus.drives):
                where = f"buses[{bus_at}].drives[{drive_at}]"
                if drive.rated_torque is None:
                    raise ValueError(f"{where}.rated_torque: required for cia402 (0x6076, N·m)")
                if (drive.counts_per_rad is None) == (drive.counts_per_rev is None):
                    raise ValueError(f"{where}: give exactly one of counts_per_rad, counts_per_rev")
                if not 1 <= drive.node_id <= 127:
                    raise ValueError(f"{where}.node_id: CANopen node_id must be 1..127")

    def open_links(self, cfg: CanBackendConfig, joint_index: dict[str, int], devices: list[str]) -> list[DriveLink]:
        return [Cia402Bus(bus, joint_index, cfg.timing, cfg.mode, cfg.fault_reset) for bus in cfg.buses]

    def cycle_frames(self, bus: BusConfig, cfg: CanBackendConfig) -> CycleFrames:
        """SYNC; per drive the RPDO (4 bytes) and the TPDOs (8 + 4 bytes classic, 12 bytes FD);
        per drive a 1-byte heartbeat every ``timing.heartbeat_period``."""
        tpdos = tuple(sum(bits for _, bits in m) // 8 for m in (codec.TPDO_MAPS_FD if bus.fd
                                                                  else codec.TPDO_MAPS_CLASSIC))
        return CycleFrames(per_bus=(0,), per_drive=(4, *tpdos), periodic=((1, cfg.timing.heartbeat_period),))

    def mode_text(self, cfg: CanBackendConfig) -> str:
        return f", 0x6060 mode {'10 cyclic synchronous torque' if cfg.mode == 'cst' else '4 profile torque'}"

    def drive_text(self, drive: DriveConfig) -> str:
        units = JointUnits.from_drive(drive)
        dq_step = 1.0 / (units.velocity_counts_per_rad_s * units.gear_ratio)
        return (f"encoder {units.counts_per_rad:.6g} counts/rad -> "
                f"{1.0 / (units.counts_per_rad * units.gear_ratio):.3g} rad, velocity step {dq_step:.3g} rad/s; "
                f"torque step {units.torque_step():.3g} N m (rated {units.rated_torque:g} N m, int16 range "
                f"±{32.767 * units.gear_ratio * units.rated_torque:.4g} N m)")

    def timing_text(self, timing: Timing) -> str:
        return (f", heartbeat {timing.heartbeat_period * 1e3:g} ms (lost after "
                f"{timing.heartbeat_timeout * 1e3:g} ms)")

    def simulate(self, arm: SimArm, cfg: CanBackendConfig) -> SimDriveEngine:
        return engine_for(arm, cfg, True, lambda engine, link, drive: engine.add_cia402(
            link, drive.joint, drive.node_id, JointUnits.from_drive(drive)))


PROFILES.add("cia402", Cia402Profile())
