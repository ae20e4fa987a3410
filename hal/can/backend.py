"""The CAN / serial drive backend: ``kind: can`` (CiA 402 or MIT on python-can buses) and
``kind: serial`` (ODrive ASCII over pyserial), optionally against simulated drives.

One tick: :meth:`read` sends SYNC on every bus (CiA 402) and collects the TPDOs / replies;
:meth:`write` sends one command per drive. Any fault (missing TPDO or reply for
``timing.missed_cycles`` cycles, drive fault bit or EMCY, bus error / bus-off, heartbeat lost,
a drive that does not enable within ``timing.enable_timeout``) raises :class:`HalError` with
the reason. Nothing moves before every drive reported "operation enabled" (activate waits), and
the target torque is zeroed at activation and at deactivation, so no stale command is replayed.

With ``simulate: true`` the backend builds the simulated arm (``plant_factory()`` or an
:class:`ArmPlant` from the run config's robot) and starts the simulated drives on the virtual
bus / a pty; time is lockstep (one period per cycle), so ``--fast`` runs are deterministic.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from hal.base import Backend, HalError, JointState, TorqueCommand
from hal.can.config import CanBackendConfig
from hal.can.units import JointUnits
from hal.registry import BackendContext, register_backend

log = logging.getLogger(__name__)


class CanBackend(Backend):
    """Drives grouped per bus (or serial port); controller joint order is ``joint_names``."""

    def __init__(self, cfg: CanBackendConfig, joint_names, period: float,
                 plant_factory: Callable[[], Any] | None = None) -> None:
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
        self.links: list = []
        self.sim = None  # SimDriveEngine (can) or list[SimOdrive] (serial), for tests
        self.arm = None  # SimArm
        self._adapters: list = []
        self._n = len(self.joint_names)
        self._q, self._dq, self._tau = np.zeros(self._n), np.zeros(self._n), np.zeros(self._n)
        self._cycles = 0
        self._t0 = time.monotonic()
        self._fresh = False

    # --- simulated drives -----------------------------------------------------------------
    def _start_sim(self) -> list[str]:
        """Build the simulated arm and its drives; return each serial port's device name."""
        from hal.can.simdrive import SimArm, SimDriveEngine

        if self._plant_factory is None:
            raise HalError("simulate: true needs a plant (plant_factory or the run config's robot)")
        self.arm = SimArm(self._plant_factory(), self.period, self.joint_names)
        devices = []
        if self.cfg.profile == "odrive":
            from hal.can.odrive import SimOdrive

            self.sim = [SimOdrive(self.arm, p) for p in self.cfg.serial]
            return [s.device for s in self.sim]
        eng = SimDriveEngine(self.arm, self.cfg.profile)
        for b in self.cfg.buses:
            link = eng.add_bus(b.channel)
            for d in b.drives:
                u = JointUnits.from_drive(d)
                if self.cfg.profile == "cia402":
                    eng.add_cia402(link, d.joint, d.node_id, u)
                else:
                    eng.add_mit(link, d.joint, d.node_id, u, d.mit, self.cfg.master_id, self.cfg.timing.watchdog)
        self.sim = eng.start()
        return devices

    # --- lifecycle hooks ------------------------------------------------------------------
    def _on_configure(self) -> None:
        idx = {j: i for i, j in enumerate(self.joint_names)}
        devices = self._start_sim() if self.cfg.simulate else []
        try:
            if self.cfg.profile == "cia402":
                from hal.can.cia402 import Cia402Bus

                for b in self.cfg.buses:
                    self.links.append(Cia402Bus(b, idx, self.cfg.timing, self.cfg.mode, self.cfg.fault_reset))
            elif self.cfg.profile == "mit":
                from hal.can.mit import MitBus

                for b in self.cfg.buses:
                    self.links.append(MitBus(b, idx, self.cfg.timing, self.cfg.master_id))
            else:
                from hal.can.odrive import OdrivePort

                for k, p in enumerate(self.cfg.serial):
                    self.links.append(OdrivePort(p, devices[k] if devices else p.port, idx, self.cfg.timing))
            for link in self.links:
                if hasattr(link, "configure"):
                    link.configure()
        except BaseException:
            self._on_close()
            raise

    def _on_activate(self) -> None:
        self._q[:] = self._dq[:] = self._tau[:] = 0.0
        for link in self.links:
            link.enable()
        self._cycles = 0
        self._t0 = time.monotonic()
        if self.cfg.profile == "cia402":
            for link in self.links:  # enable-operation + zero torque in the cyclic RPDO before the 1st SYNC
                link.write(np.zeros(self._n))
            self._exchange(require_enabled=True)
        else:
            for link in self.links:
                link.collect(time.monotonic(), self._q, self._dq, self._tau, False)
        self._fresh = True

    def _exchange(self, require_enabled: bool) -> None:
        for link in self.links:
            link.sync()
        deadline = time.monotonic() + self.cfg.timing.reply_timeout
        for link in self.links:
            link.collect(deadline, self._q, self._dq, self._tau, require_enabled)

    def _on_read(self) -> JointState:
        from hal.base import Lifecycle

        active = self.lifecycle is Lifecycle.ACTIVE
        if not (active and self._fresh):
            # lockstep like the simulator: a new cycle only after a command was written; a second
            # read() without write() returns the state already measured (e.g. right after activate)
            self._exchange(require_enabled=active)
            self._cycles += 1
            self._fresh = active
        else:
            for link in self.links:
                if hasattr(link, "check"):
                    link.check()
        t = self._cycles * self.period if self.cfg.simulate else time.monotonic() - self._t0
        tau = None if self.cfg.profile == "odrive" else self._tau.copy()
        return JointState(t=t, q=self._q.copy(), dq=self._dq.copy(), tau=tau)

    def _on_write(self, cmd: TorqueCommand) -> None:
        tau = np.asarray(cmd.tau, dtype=float)
        if tau.shape != (self._n,) or not np.all(np.isfinite(tau)):
            raise HalError(f"torque command must be {self._n} finite values, got {tau!r}")
        self._fresh = False
        for link in self.links:
            link.write(tau)

    def _on_deactivate(self) -> None:
        self._fresh = False
        for link in self.links:
            link.disable()

    def _on_close(self) -> None:
        for link in self.links:
            try:
                link.close()
            except Exception:  # noqa: BLE001 - close must not throw
                log.exception("closing %s", link)
        self.links = []
        if self.sim is not None:
            for s in self.sim if isinstance(self.sim, list) else [self.sim]:
                s.stop()
            self.sim = None


def build_can_backend(cfg: CanBackendConfig, joint_names, period: float,
                      plant_factory: Callable[[], Any] | None = None) -> CanBackend:
    """Construct the backend without the run config (tests, tools)."""
    if isinstance(cfg, dict):
        cfg = CanBackendConfig.model_validate(cfg)
    return CanBackend(cfg, joint_names, period, plant_factory)


def _q0_from_run_config(config: Any, n: int) -> np.ndarray:
    """Initial joint angles from the run config: ``robot.q0`` / ``q0`` / ``initial.q`` (else zeros)."""
    for path in (("robot", "q0"), ("q0",), ("initial", "q"), ("scenario", "q0")):
        obj = config
        for key in path:
            obj = obj.get(key) if isinstance(obj, dict) else getattr(obj, key, None)
            if obj is None:
                break
        if obj is not None:
            return np.asarray(obj, dtype=float)
    return np.zeros(n)


def _from_context(ctx: BackendContext) -> CanBackend:
    section = ctx.config.get("backend") if isinstance(ctx.config, dict) else getattr(ctx.config, "backend", None)
    if isinstance(section, CanBackendConfig):
        cfg = section
    elif isinstance(section, dict):
        cfg = CanBackendConfig.model_validate({k: v for k, v in section.items() if k != "kind"})
    elif hasattr(section, "model_dump"):
        cfg = CanBackendConfig.model_validate({k: v for k, v in section.model_dump().items() if k != "kind"})
    else:
        raise HalError("backend: section missing for kind can/serial")
    model = ctx.robot.model
    names = tuple(getattr(ctx.robot, "joint_names", None) or list(model.names)[1:])
    plant_factory = None
    if cfg.simulate:
        from hal.sim.plant import ArmPlant

        damping = getattr(ctx.robot, "damping", None)
        q0 = _q0_from_run_config(ctx.config, model.nq)
        plant_factory = lambda: ArmPlant(model, q0, damping=damping)
    return CanBackend(cfg, names, ctx.period, plant_factory)


@register_backend("can")
def _make_can(ctx: BackendContext) -> Backend:
    return _from_context(ctx)


@register_backend("serial")
def _make_serial(ctx: BackendContext) -> Backend:
    return _from_context(ctx)
