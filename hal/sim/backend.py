"""The simulated direct-drive robot behind the HAL (``backend: {kind: sim}``).

The plant is the *true* arm (URDF masses, inertias and viscous friction — the controller's
model may differ, ``robot.model_error``). Time advances by one loop period per
:meth:`SimBackend.write` (lockstep), integrated by RK4 with ``substeps`` sub-steps and the
torque held (zero-order hold) — or, in the controller's ``ideal`` acceleration mode, with
the law evaluated at every RK4 stage and the algebraic loop in θ̈ solved exactly
(PAPER_NOTES §7.1):

    (M − T + (S + Jᵀ) n Mw nᵀ J) θ̈ = τ0 − h − D θ̇ + (S + Jᵀ) n Fn0 − S f_used

Sensors: encoders with optional quantisation (counts per revolution), exact joint
velocities (as a drive reports them) unless ``measure_velocity: false``, a camera for the
object points with its own rate, latency and noise (seeded), and the end-effector contact
force as a force sensor would read it. Actuators saturate at ``torque_limit``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import numpy as np
import pinocchio as pin
from pydantic import BaseModel, ConfigDict, Field

from hal.base import Backend, HalError, JointState, ObjectReading, TorqueCommand
from hal.registry import BackendContext, register_backend
from hal.sim.environment import Plane, PointObject, build_environment, observe
from hal.sim.plant import ArmPlant
from ncic.linalg import solve

Policy = Callable[[float, np.ndarray, np.ndarray, ObjectReading, np.ndarray], TorqueCommand]
_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


class CameraCfg(BaseModel):
    """Simulated camera for object points (the paper's PSD camera: error within ±3 mm)."""

    model_config = ConfigDict(extra="forbid")
    rate_hz: float | None = Field(None, gt=0)
    latency_s: float = Field(0.0, ge=0)
    noise: float = Field(0.0, ge=0)
    noise_kind: Literal["uniform", "gaussian"] = "uniform"
    dropouts: list[tuple[float, float]] = []

    @property
    def ideal(self) -> bool:
        return self.rate_hz is None and self.latency_s == 0.0 and self.noise == 0.0 and not self.dropouts


class SimCfg(BaseModel):
    model_config = ConfigDict(extra="forbid")
    kind: Literal["sim"] = "sim"
    substeps: int = Field(1, ge=1)
    encoder_cpr: int | None = Field(None, ge=4)
    measure_velocity: bool = True
    torque_limit: list[float] | float | None = None
    camera: CameraCfg = CameraCfg()


class SimBackend(Backend):
    def __init__(self, model: pin.Model, damping: np.ndarray, ee_frame: str, q0: np.ndarray,
                 period: float, cfg: SimCfg, points: list[PointObject], planes: list[Plane],
                 seed: int = 0, joint_names: tuple[str, ...] = ()) -> None:
        super().__init__()
        self.cfg = cfg
        self.period = period
        self.joint_names = joint_names
        self.plant = ArmPlant(model, q0, damping=damping, substeps=cfg.substeps)
        self.model, self.data = model, model.createData()
        if not model.existFrame(ee_frame):
            raise HalError(f"end-effector frame {ee_frame!r} not in the model")
        self.ee = model.getFrameId(ee_frame)
        self.points, self.planes = points, planes
        self._contact = any(pl.contact for pl in planes)
        self.rng = np.random.default_rng(seed)
        nv = model.nv
        if cfg.torque_limit is None:
            self.tau_limit = np.full(nv, np.inf)
        else:
            self.tau_limit = np.broadcast_to(np.asarray(cfg.torque_limit, dtype=float), (nv,)).copy()
        self._tau = np.zeros(nv)
        self._policy: Policy | None = None
        self._stage1: TorqueCommand | None = None
        self._stage_limit = self.tau_limit
        self._f_contact = np.zeros(3)
        self._cam_next = 0.0
        self._cam_reading = ObjectReading.empty()
        self._enabled = False

    # --- capabilities ---------------------------------------------------------------------
    @property
    def supports_ideal_mode(self) -> bool:
        return True

    def attach_policy(self, policy: Policy | None, tau_max: np.ndarray | None = None) -> None:
        """Ideal mode: evaluate ``policy(t, q, v, objects_exact, f_ext)`` at every RK4 stage.

        The torque evaluated inside the integrator bypasses the controller's stateful safety
        filter; ``tau_max`` (the safety layer's saturation) is applied to it at every stage, and
        a non-finite torque raises :class:`HalError` (the daemon's safe stop).
        """
        self._policy = policy
        if tau_max is not None:
            self._stage_limit = np.minimum(self.tau_limit, np.asarray(tau_max, dtype=float))
        else:
            self._stage_limit = self.tau_limit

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
        return observe(self.points, self.planes, t)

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
                r.positions = r.positions + noise
            dropped = any(a <= t < b for a, b in cam.dropouts)
            valid = r.valid & (not dropped)  # stays a bool array (~ on a Python bool is an int)
            self._cam_reading = ObjectReading(stamp, r.positions, valid, None, None, r.planes)
            self._cam_next = (self._cam_next if self._cam_next > 0 else t) + period
            while self._cam_next <= t + tol:
                self._cam_next += period
        return self._cam_reading

    def _on_write(self, cmd: TorqueCommand) -> None:
        tau = np.asarray(cmd.tau, dtype=float)
        if tau.shape != (self.model.nv,) or not np.all(np.isfinite(tau)):
            raise HalError(f"sim: torque command must be {self.model.nv} finite values")
        self._tau = np.clip(tau, -self.tau_limit, self.tau_limit)
        if self._policy is not None:
            # The tick's own command was computed at exactly this state (lockstep, no encoder
            # quantisation): reuse it for the first RK4 stage instead of evaluating the law again.
            exact = (cmd.d_tau_d_qdd is not None and cmd.t == self.plant.t and not self.cfg.encoder_cpr
                     and self.cfg.measure_velocity)
            self._stage1 = cmd if exact else None
            self.plant.step_policy(self._ideal_acceleration, self.period)
        elif self._contact:
            held = self._tau
            self.plant.step_policy(lambda t, q, v: self._solve(q, v, held, None, None, None), self.period)
        else:  # no surface to touch: plain forward dynamics (ABA + friction) with the torque held
            self.plant.step(self._tau, self.period)
        self._update_contact_reading()

    # --- dynamics -------------------------------------------------------------------------
    def _ee_terms(self, q: np.ndarray, v: np.ndarray):
        m, d = self.model, self.data
        pin.computeAllTerms(m, d, q, v)
        pin.forwardKinematics(m, d, q, v, np.zeros(m.nv))
        pin.updateFramePlacements(m, d)
        J = pin.getFrameJacobian(m, d, self.ee, _LWA)[:3]
        X = d.oMf[self.ee].translation.copy()
        Jdv = pin.getFrameClassicalAcceleration(m, d, self.ee, _LWA).linear.copy()
        return d.M.copy(), d.nle + self.plant.damping * v, J, X, J @ v, Jdv

    def _solve(self, q, v, tau, T, S, f_used, M=None, h=None, J=None, X=None, Xdot=None, Jdv=None):
        if M is None:
            M, h, J, X, Xdot, Jdv = self._ee_terms(q, v)
        A = M.copy()
        rhs = tau - h
        if T is not None:
            A -= T
        if S is not None:
            rhs = rhs - S @ f_used
        SJ = J.T if S is None else S + J.T
        for pl in self.planes:
            terms = pl.contact_terms(X, Xdot, Jdv)
            if terms is None:
                continue
            Fn0, Mw = terms
            n = pl.normal
            A_c = A + Mw * np.outer(SJ @ n, n @ J)
            qdd = solve(A_c, rhs + SJ @ n * Fn0)
            if Fn0 - Mw * float(n @ (J @ qdd)) >= 0.0:  # still pushing: contact holds
                A, rhs = A_c, rhs + SJ @ n * Fn0
        return solve(A, rhs)

    def _ideal_acceleration(self, t: float, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        M, h, J, X, Xdot, Jdv = self._ee_terms(q, v)
        f0 = np.zeros(3)
        for pl in self.planes:
            terms = pl.contact_terms(X, Xdot, Jdv)
            if terms is not None:
                f0 += pl.normal * max(terms[0], 0.0)
        if self._stage1 is not None and t == self._stage1.t:
            cmd, self._stage1 = self._stage1, None
        else:
            cmd = self._policy(t, q, v, self.exact_objects(t), f0)
        tau = np.clip(cmd.tau, -self._stage_limit, self._stage_limit)
        if not np.all(np.isfinite(tau)):
            raise HalError("sim: the law returned a non-finite torque inside the integrator")
        return self._solve(q, v, tau, cmd.d_tau_d_qdd, cmd.d_tau_d_fext, cmd.f_used, M, h, J, X, Xdot, Jdv)

    def _update_contact_reading(self) -> None:
        if not self._contact:  # nothing to touch: the force sensor reads zero, no model pass needed
            return
        q, v = self.plant.q, self.plant.v
        _, _, J, X, Xdot, Jdv = self._ee_terms(q, v)
        f = np.zeros(3)
        acc = J @ self.plant.last_qdd + Jdv
        for pl in self.planes:
            terms = pl.contact_terms(X, Xdot, Jdv)
            if terms is not None:
                f += pl.normal * max(0.0, terms[0] - pl.Mw * float(pl.normal @ (acc - Jdv)))
        self._f_contact = f


@register_backend("sim")
def _make_sim(ctx: BackendContext) -> SimBackend:
    cfg = ctx.config
    sim_cfg = SimCfg.model_validate(cfg.backend)
    robot = ctx.robot
    model = robot.model.copy()
    if cfg.robot.gravity is not None:
        model.gravity = pin.Motion(np.asarray(cfg.robot.gravity, dtype=float), np.zeros(3))
    q0 = np.asarray(cfg.robot.q0, dtype=float) if cfg.robot.q0 is not None else robot.q_neutral.copy()
    points, planes = build_environment(cfg.objects)
    return SimBackend(model, robot.damping, cfg.robot.end_effector or robot.end_effector, q0, ctx.period,
                      sim_cfg, points, planes, seed=cfg.seed, joint_names=tuple(robot.joint_names))
