"""The CAN / serial drive backend: ``kind: can`` (CiA 402 or MIT on python-can buses) and
``kind: serial`` (ODrive ASCII over pyserial), optionally against simulated drives.

One tick: :meth:`write` sends one command per drive and then starts the next measurement
(CiA 402: SYNC on every bus); :meth:`read` collects the TPDOs / replies it brings. So the drives'
answers travel while the control loop waits for its next period, and a paced tick does not wait
a round trip at its start. The data are those of a read that sends SYNC first: the drives step
on SYNC with the commands just written (lockstep in simulation), and ``read`` returns the state
that SYNC measured. Any fault (missing TPDO or reply for
``timing.missed_cycles`` cycles, drive fault bit or EMCY, bus error / bus-off, heartbeat lost,
a drive that does not enable within ``timing.enable_timeout``) raises :class:`HalError` with
the reason. Nothing moves before every drive reported "operation enabled" (activate waits), and
the target torque is zeroed at activation and at deactivation, so no stale command is replayed.

With ``simulate: true`` the backend builds the simulated arm (``plant_factory()`` or an
:class:`ArmPlant` from the run config's robot) and starts the simulated drives on the virtual
bus / a pty; time is lockstep (one period per cycle), so ``--fast`` runs are deterministic.
The run config's ``objects:`` are then seen by an ideal camera and contact surfaces act on
the simulated arm (:mod:`hal.can.simworld`); ``backend.simulation.faults`` injects drive and
bus faults at given controller times (:class:`hal.can.config.FaultInjection`).

From a run (``ncic run``) the factory gets the validated section (the run config's schema
validates it: ``backend.buses[0].bitrate: ...``), checks that the drives match the robot's
joints and that every bus stays under ``bus_load_limit`` at the loop rate, and raises
:class:`hal.errors.ConfigError` with the key path. What differs between drive protocols is the
profile's (:mod:`hal.can.profile`): this module names none.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from hal.base import Backend, HalError, JointState, Lifecycle, ObjectReading, TorqueCommand
from hal.can.busload import BusLoad, bus_load
from hal.can.config import CanBackendConfig, FaultInjection
from hal.can.profile import PROFILES, DriveLink
from hal.errors import ConfigError
from hal.registry import BackendContext, register_backend

log = logging.getLogger(__name__)


class CanBackend(Backend):
    """Drives grouped per bus (or serial port); controller joint order is ``joint_names``."""

    def __init__(self, cfg: CanBackendConfig, joint_names, period: float,
                 plant_factory: Callable[[], Any] | None = None, world: Any | None = None) -> None:
        super().__init__()
        self.cfg, self.period = cfg, float(period)
        self.joint_names = tuple(joint_names)
        driven = [d.joint for d in cfg.drives()]
        missing = [j for j in self.joint_names if j not in driven]
        extra = [j for j in driven if j not in self.joint_names]
        if missing or extra:
            raise HalError(f"backend drives {driven} do not match the robot's joints {list(self.joint_names)}"
                           f" (undriven {missing}, unknown {extra})")
        self._plant_factory = plant_factory
        #: the drive profile (:mod:`hal.can.profile`): the links, the simulated drives, the checks
        self.profile = PROFILES.get(cfg.profile)
        self.links: list[DriveLink] = []
        #: the running simulated drives (simulate: true; tests look into them)
        self.sim = None
        self.arm = None  # SimArm
        self._adapters: list = []
        self._n = len(self.joint_names)
        self._q, self._dq, self._tau = np.zeros(self._n), np.zeros(self._n), np.zeros(self._n)
        self._cycles = 0
        self._t0 = time.monotonic()
        #: a SYNC went out with the last write and its replies are not yet collected
        self._pending = False
        #: when they are due (monotonic s): the SYNC's time + timing.reply_timeout
        self._deadline = 0.0
        self._sync_error: HalError | None = None
        self._t = 0.0
        self._keepalive: tuple[threading.Event, threading.Thread] | None = None
        #: what the last deactivation could not send (drive or bus unreachable)
        self.disable_errors: list[str] = []
        #: simulated world (objects seen by an ideal camera, contact); only with simulate
        self.world = world
        self._faults: list[FaultInjection] = sorted(
            (f for f in cfg.simulation.faults if f.kind != "refuse_enable"), key=lambda f: f.at)
        #: per-bus utilisation at the loop rate (CAN profiles)
        self.bus_loads: list[BusLoad] = bus_load(cfg, 1.0 / self.period) if cfg.buses else []

    # --- simulated drives -----------------------------------------------------------------
    def _start_sim(self) -> list[str]:
        """Build the simulated arm and its profile's drives; return the serial devices they answer on."""
        from hal.can.simdrive import SimArm

        if self._plant_factory is None:
            raise HalError("simulate: true needs a plant (plant_factory or the run config's robot)")
        self.arm = SimArm(self._plant_factory(), self.period, self.joint_names)
        if self.world is not None and self.world.contact_planes:
            self.arm.external = self.world.external_torque
        self.sim = self.profile.simulate(self.arm, self.cfg)
        for f in self.cfg.simulation.faults:
            if f.kind == "refuse_enable":
                self._sim_drive(f.joint).inject(f.kind, f.code)
        self.sim.start()
        return list(self.sim.devices)

    def _sim_drive(self, joint: str):
        return next(d for d in self.arm.drives if d.joint == joint)

    def _inject_due(self, t: float) -> None:
        """Start the injected faults whose time has come (before measuring the cycle at ``t``)."""
        while self._faults and self._faults[0].at <= t + 1e-12:
            f = self._faults.pop(0)
            log.warning("simulation: injecting %s fault (%s) at t=%.4f s", f.kind, f.joint or f.bus or "bus 0", t)
            if f.kind in ("bus_error", "bus_off"):
                names = [b.name for b in self.cfg.buses]
                k = names.index(f.bus) if f.bus is not None else 0
                if f.kind == "bus_error":  # an error frame on the wire
                    self.sim.send_error_frame(k)
                else:  # the master's adapter is gone: every later send fails
                    self.links[k].bus.shutdown()
                continue
            self._sim_drive(f.joint).inject(f.kind, f.code)

    # --- lifecycle hooks ------------------------------------------------------------------
    def _on_configure(self) -> None:
        idx = {j: i for i, j in enumerate(self.joint_names)}
        devices = self._start_sim() if self.cfg.simulate else []
        try:
            self.links = self.profile.open_links(self.cfg, idx, devices)
            for link in self.links:
                link.configure()
        except BaseException:
            self._on_close()
            raise

    def _on_activate(self) -> None:
        self._q[:] = self._dq[:] = self._tau[:] = 0.0
        if self.profile.enable_keepalive:
            self._enable_keeping_alive()
        else:
            for link in self.links:
                link.enable()
        self._cycles = 0
        self._t0 = time.monotonic()
        if self.profile.first_cycle_after_enable:
            for link in self.links:  # e.g. CiA 402: enable-operation + zero torque in the RPDO before the 1st SYNC
                link.write(np.zeros(self._n))
            self._exchange(require_enabled=True)
        else:
            for link in self.links:
                link.collect(time.monotonic(), self._q, self._dq, self._tau, False)
        self._pending = False

    def _enable_keeping_alive(self) -> None:
        """Enable every drive (CiA 402: over SDO) while a helper thread sends zero-torque RPDOs to
        those already enabled, at a quarter of their watchdog (RPDO timeout 0x1400:05).

        Enabling the drives one by one over SDO, and the controller's start-up before its first
        command, take longer than a short watchdog (measured: 30 ms and 24 ms for 4 drives on
        two buses). The thread runs until the first :meth:`write` (which joins it *before*
        sending, so no zero RPDO overtakes a command) or deactivation. It sends no SYNC: the
        drives hold zero torque and the cycle (and the simulated arm) does not start.
        """
        self._stop_keepalive()
        stop = threading.Event()
        every = self.cfg.timing.watchdog / 4.0
        links = list(self.links)

        def keep() -> None:
            while not stop.wait(every):
                for link in links:
                    try:
                        link.keepalive()
                    except HalError:  # the bus is gone: the enabling / cyclic path reports it
                        pass

        thread = threading.Thread(target=keep, name="cia402-keepalive", daemon=True)
        self._keepalive = (stop, thread)
        thread.start()
        try:
            for link in self.links:
                link.enable()
        except BaseException:
            self._stop_keepalive()
            raise

    def _stop_keepalive(self) -> None:
        keepalive, self._keepalive = getattr(self, "_keepalive", None), None
        if keepalive is not None:
            keepalive[0].set()
            keepalive[1].join(1.0)

    def _sync(self) -> None:
        for link in self.links:
            link.sync()
        self._deadline = time.monotonic() + self.cfg.timing.reply_timeout

    def _collect(self, require_enabled: bool) -> None:
        for link in self.links:
            link.collect(self._deadline, self._q, self._dq, self._tau, require_enabled)

    def _exchange(self, require_enabled: bool) -> None:
        self._sync()
        self._collect(require_enabled)

    def _start_cycle(self) -> None:
        """After the commands: the injected faults due now, then the measurement (SYNC). A
        failure to start it (bus-off) is the next read's fault: the measurement it wanted."""
        if self._faults:
            self._inject_due((self._cycles + 1) * self.period)
        self._cycles += 1
        self._pending = True
        try:
            self._sync()
        except HalError as exc:
            self._sync_error = exc

    def _on_read(self) -> JointState:
        if self.lifecycle is not Lifecycle.ACTIVE:
            self._exchange(require_enabled=False)
            self._cycles += 1
        elif self._pending:
            # lockstep like the simulator: a new cycle only after a command was written; a second
            # read() without write() returns the state already measured (e.g. right after activate)
            self._pending = False
            if self._sync_error is not None:
                exc, self._sync_error = self._sync_error, None
                raise exc
            self._collect(require_enabled=True)
        else:
            for link in self.links:
                link.check()
        t = self._cycles * self.period if self.cfg.simulate else time.monotonic() - self._t0
        self._t = t
        tau = self._tau.copy() if self.profile.measures_torque else None
        f_ext = self.contact_force()
        return JointState(t=t, q=self._q.copy(), dq=self._dq.copy(), tau=tau,
                          f_ext=np.zeros(3) if f_ext is None else f_ext)

    def _on_read_objects(self) -> ObjectReading:
        if self.world is None:
            return ObjectReading.empty(self._t)
        return self.world.objects(self._t)

    def contact_force(self) -> np.ndarray | None:
        """The simulated wrist force sensor (simulate with contact surfaces only)."""
        if self.world is None or not self.world.contact_planes or self.arm is None:
            return None
        with self.arm.cond:
            q, v = self.arm.plant.q.copy(), self.arm.plant.v.copy()
        return self.world.contact_force(q, v)

    # --- ncic check -----------------------------------------------------------------------
    def check_lines(self) -> list[str]:
        """What ``ncic check`` prints: profile, each bus's load at the loop rate, units, timing."""
        from hal.can.checklines import backend_check_lines

        return backend_check_lines(self)

    def _on_write(self, cmd: TorqueCommand) -> None:
        tau = cmd.tau  # one finite value per joint: checked by Backend.write
        if self._keepalive is not None:
            self._stop_keepalive()
        for link in self.links:
            link.write(tau)
        if not self._pending:  # (a second write before the read replaces the command the next SYNC applies)
            self._start_cycle()

    def _on_deactivate(self) -> None:
        """Zero torque and disable on every link, best effort (never raises: close() calls it);
        what could not be sent is kept in ``disable_errors``."""
        self._pending, self._sync_error = False, None
        self._stop_keepalive()
        self.disable_errors = []
        for link in self.links:
            try:
                self.disable_errors += link.disable() or []
            except Exception as exc:  # noqa: BLE001 - one broken link must not spare the others
                self.disable_errors.append(f"{link}: {exc}")

    def _on_emergency_stop(self) -> None:
        """Disable every drive; raise :class:`HalError` naming those that could not be reached
        (a bus that is gone): they stop by their own watchdog (``timing.watchdog``)."""
        self._on_deactivate()
        if self.disable_errors:
            raise HalError(f"{'; '.join(self.disable_errors)} — unreached drives zero their torque by "
                           f"their own watchdog within timing.watchdog = {self.cfg.timing.watchdog:g} s")

    def _on_close(self) -> None:
        self._stop_keepalive()
        for link in self.links:
            try:
                link.close()
            except Exception:  # noqa: BLE001 - close must not throw
                log.exception("closing %s", link)
        self.links = []
        if self.sim is not None:
            self.sim.stop()
            self.sim = None


def build_can_backend(cfg: CanBackendConfig, joint_names, period: float,
                      plant_factory: Callable[[], Any] | None = None) -> CanBackend:
    """Construct the backend without the run config (tests, tools)."""
    if isinstance(cfg, dict):
        cfg = CanBackendConfig.model_validate(cfg)
    return CanBackend(cfg, joint_names, period, plant_factory)


def _plant_factory(ctx: BackendContext) -> Callable[[], Any]:
    """The simulated arm, exactly as the sim backend builds it: the true model (URDF masses,
    friction), the run's gravity, its initial posture (``robot.q0``, else the neutral one)."""
    from hal.sim.plant import ArmPlant, true_model

    robot = ctx.robot
    model = true_model(robot.model, ctx.gravity)
    q0 = np.asarray(robot.q_neutral if ctx.q0 is None else ctx.q0, dtype=float)
    damping = np.asarray(robot.damping, dtype=float)
    return lambda: ArmPlant(model, q0, damping=damping)


def _world(ctx: BackendContext, cfg: CanBackendConfig):
    """Objects and contact surfaces of the run, for the simulated arm (None if there are none)."""
    if not ctx.world:
        return None
    if not cfg.simulate and ctx.sensor_objects:
        return None  # a live sensor sees the objects; world planes are geometry for the virtual force only
    if not cfg.simulate:
        raise ConfigError("objects: the CAN/serial backend has no camera; objects are only seen by the "
                          "simulated arm (backend.simulate: true) — remove them to run on hardware")
    for i, o in enumerate(ctx.world):
        if o.kind == "plane" and o.contact and o.Mw > 0:
            raise ConfigError(f"objects[{i}].Mw: the simulated drives' arm supports contact with Mw = 0 only")
    from hal.can.simworld import SimWorld
    from hal.sim.environment import build_environment

    points, planes = build_environment(ctx.world)
    end_effector = ctx.end_effector or ctx.robot.end_effector
    if not ctx.robot.model.existFrame(end_effector):
        raise ConfigError(f"robot.end_effector: frame {end_effector!r} not in the model")
    return SimWorld(ctx.robot.model, end_effector, points, planes)


@register_backend("can")
@register_backend("serial")
def _from_context(ctx: BackendContext) -> CanBackend:
    """The backend of the validated section ``ctx.section``, checked against the robot's joints
    and, per bus, the load at the loop rate (:class:`ConfigError` with the key path)."""
    cfg: CanBackendConfig = ctx.section
    names = tuple(ctx.robot.joint_names)
    driven = [d.joint for d in cfg.drives()]
    key = f"backend.{'serial' if PROFILES.get(cfg.profile).transport == 'serial' else 'buses'}"
    missing = [j for j in names if j not in driven]
    extra = [j for j in driven if j not in names]
    if missing or extra:
        raise ConfigError(f"{key}: the drives' joints {driven} do not match the robot's {list(names)}"
                          + (f"; no drive for {missing}" if missing else "")
                          + (f"; not in the robot: {extra}" if extra else ""))
    rate = 1.0 / ctx.period
    for i, load in enumerate(bus_load(cfg, rate) if cfg.buses else []):
        if not load.ok:
            raise ConfigError(f"backend.buses[{i}]: bus {load.bus} would be {100 * load.load:.1f} % loaded at "
                              f"{rate:g} Hz ({load.busy_per_cycle * 1e6:.0f} µs per cycle), over bus_load_limit "
                              f"{100 * load.limit:.0f} % — move drives to another bus, use CAN FD or lower "
                              "loop.rate_hz")
    world = _world(ctx, cfg)
    plant_factory = _plant_factory(ctx) if cfg.simulate else None
    return CanBackend(cfg, names, ctx.period, plant_factory, world)
