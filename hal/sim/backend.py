"""The simulated direct-drive robot behind the HAL (``backend: {kind: sim}``).

The plant is the *true* arm (URDF masses, inertias and viscous friction — the controller's
model may differ, ``robot.model_error``). Time advances by one loop period per
:meth:`SimBackend.write` (lockstep): the commanded torque is held (zero-order hold) and the
plant integrated by ``integrator`` (``rk4``, default, or ``euler``: semi-implicit, one
dynamics evaluation per step) with ``substeps`` sub-steps. Contact with surfaces follows
:mod:`hal.sim.dynamics`. This backend only steps its plant from torques: the ``ideal``
acceleration mode, where the law is evaluated inside the integrator, is the closed-loop
simulator :class:`ncic.closed_loop.ClosedLoopSim`, which drives the same plant
(:meth:`SimBackend.sim_world`).

Sensors: encoders with optional quantisation (counts per revolution), exact joint
velocities (as a drive reports them) unless ``measure_velocity: false``, a camera for the
object points with its own rate, latency and noise (seeded), and the end-effector contact
force as a force sensor would read it. Actuators saturate at ``torque_limit``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from hal.base import Backend, HalError, JointState, ObjectReading, TorqueCommand
from hal.registry import BackendContext, register_backend
from hal.sim.config import SimCfg, torque_limits
from hal.sim.dynamics import PlantDynamics
from hal.sim.environment import Observer, Plane, PointObject, build_environment
from hal.sim.plant import ArmPlant, true_model


@dataclass
class SimWorld:
    """What the closed-loop simulator of the ``ideal`` mode drives (:mod:`ncic.closed_loop`):
    the plant the backend senses, its dynamics with the environment, the exact object
    kinematics at a time, the actuator limit, whether :meth:`Backend.read` returns the plant
    state exactly (no encoder quantisation, measured velocities), and the callback that
    updates the backend's sensors after the plant was stepped with torque ``tau``."""

    plant: ArmPlant
    dynamics: PlantDynamics
    objects_at: Callable[[float], ObjectReading]
    tau_limit: np.ndarray
    exact_state: bool
    stepped: Callable[[np.ndarray], None]


class SimBackend(Backend):
    def __init__(self, model: pin.Model, damping: np.ndarray, ee_frame: str, q0: np.ndarray,
                 period: float, cfg: SimCfg, points: list[PointObject], planes: list[Plane],
                 seed: int = 0, joint_names: tuple[str, ...] = ()) -> None:
        super().__init__()
        self.cfg = cfg
        self.period = period
        self.joint_names = joint_names or tuple(model.names[1:])
        self.plant = ArmPlant(model, q0, damping=damping, substeps=cfg.substeps, integrator=cfg.integrator)
        self.model = model
        if not model.existFrame(ee_frame):
            raise HalError(f"end-effector frame {ee_frame!r} not in the model")
        self.ee = model.getFrameId(ee_frame)
        self.points, self.planes = points, planes
        self._observe = Observer(points, planes)
        self.dynamics = PlantDynamics(model, self.plant.damping, self.ee, planes)
        self._contact = self.dynamics.contact
        self.rng = np.random.default_rng(seed)
        n_joints = model.nv
        self.tau_limit = torque_limits(cfg, n_joints)
        self._tau = np.zeros(n_joints)
        self._f_contact = np.zeros(3)
        self._cam_next = 0.0
        self._cam_reading = ObjectReading.empty()
        self._exact_t: float | None = None
        self._exact: ObjectReading | None = None
        self._enabled = False

    # --- capabilities ---------------------------------------------------------------------
    @property
    def supports_ideal_mode(self) -> bool:
        return True

    def sim_world(self) -> SimWorld:
        """The plant and environment, for the closed-loop simulator (``ideal`` mode)."""
        return SimWorld(self.plant, self.dynamics, self.exact_objects, self.tau_limit,
                        not self.cfg.encoder_cpr and self.cfg.measure_velocity, self._stepped)

    def contact_force(self) -> np.ndarray:
        return self._f_contact.copy()

    # --- lifecycle hooks ------------------------------------------------------------------
    def _on_configure(self) -> None:
        pass

    def _on_activate(self) -> None:
        self._enabled = True
        self._tau[:] = 0.0

    def _on_deactivate(self) -> None:
        self._enabled = False
        self._tau[:] = 0.0

    def _on_read(self) -> JointState:
        p = self.plant
        q = p.q.copy()
        if self.cfg.encoder_cpr:
            step = 2.0 * np.pi / self.cfg.encoder_cpr
            q = np.round(q / step) * step
        dq = p.v.copy() if self.cfg.measure_velocity else None
        return JointState(t=p.t, q=q, dq=dq, tau=self._tau.copy(), f_ext=self._f_contact.copy())

    def exact_objects(self, t: float) -> ObjectReading:
        # the closed-loop integrator's last stage reads the world at t_k + dt and the next tick's
        # camera at the same float t: one reading serves both (readings are never changed in place)
        if t != self._exact_t:
            self._exact, self._exact_t = self._observe(t), t
        return self._exact

    def _on_read_objects(self) -> ObjectReading:
        t = self.plant.t
        cam = self.cfg.camera
        if cam.ideal:
            return self.exact_objects(t)
        period = 1.0 / cam.rate_hz if cam.rate_hz else self.period
        # t and the frame schedule are both sums of float steps: after ~6000 frames they differ by
        # more than 1e-12 s, a frame was skipped and the next came 2 periods late — which restarts
        # the FIR object estimator (a ~100 N virtual-force spike). A tolerance of 1e-6 period is
        # robust for any run length and far below any real frame spacing.
        tol = 1e-6 * period
        if t + tol >= self._cam_next:  # a new frame, of the world as it was latency_s ago
            stamp = max(0.0, t - cam.latency_s)
            r = self.exact_objects(stamp)
            n = r.positions.shape[0]
            if cam.noise > 0.0:
                if cam.noise_kind == "uniform":
                    noise = self.rng.uniform(-cam.noise, cam.noise, (n, 3))
                else:
                    noise = self.rng.normal(0.0, cam.noise, (n, 3))
                noise[:, 2] *= 0.0 if np.allclose(r.positions[:, 2], 0.0) else 1.0
                pos = r.positions + noise  # a new array: the exact reading r is shared (exact_objects)
            else:
                pos = r.positions
            dropped = any(a <= t < b for a, b in cam.dropouts)
            valid = r.valid & (not dropped)  # stays a bool array (~ on a Python bool is an int)
            self._cam_reading = ObjectReading(stamp, pos, valid, None, None, r.planes)
            self._cam_next = (self._cam_next if self._cam_next > 0 else t) + period
            while self._cam_next <= t + tol:
                self._cam_next += period
        return self._cam_reading

    def _on_write(self, cmd: TorqueCommand) -> None:
        held = np.clip(cmd.tau, -self.tau_limit, self.tau_limit)  # finite, one per joint: Backend.write
        acc = self.dynamics.acceleration
        self.plant.step_policy(lambda t, q, v: acc(q, v, held), self.period)
        self._stepped(held)

    def _stepped(self, tau: np.ndarray) -> None:
        """After one period of the plant with ``tau`` applied at its start: the sensors."""
        self._tau = tau
        if self._contact:  # nothing to touch: the force sensor reads zero, no model pass needed
            p = self.plant
            self._f_contact = self.dynamics.contact_force(p.q, p.v, p.last_qdd)

    # --- dynamics (kept for tools and tests) -----------------------------------------------
    def _ee_terms(self, q: np.ndarray, v: np.ndarray):
        """(M, h, J, X, Ẋ, J̇θ̇) of the true arm at (q, v)."""
        terms = self.dynamics.terms(q, v, ee=True)
        return terms.M, terms.h, terms.J, terms.X, terms.Xdot, terms.Jdv


@register_backend("sim")
def _make_sim(ctx: BackendContext) -> SimBackend:
    sim_cfg: SimCfg = ctx.section
    robot = ctx.robot
    model = true_model(robot.model, ctx.gravity)
    q0 = robot.q_neutral.copy() if ctx.q0 is None else np.asarray(ctx.q0, dtype=float)
    torque_limits(sim_cfg, model.nv)  # (its ConfigError before the environment is built; the backend keeps its own)
    points, planes = build_environment(ctx.world)
    return SimBackend(model, robot.damping, ctx.end_effector or robot.end_effector, q0, ctx.period,
                      sim_cfg, points, planes, seed=ctx.seed, joint_names=tuple(robot.joint_names))
