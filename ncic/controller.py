"""The controller: config + model + estimators + law, one :meth:`Controller.step` per tick.

It owns no I/O and no clock (DESIGN.md): it gets a :class:`hal.base.JointState` and an
:class:`hal.base.ObjectReading` and returns a :class:`hal.base.TorqueCommand`. What it
computed on the last tick is kept in :attr:`Controller.out` for the recorder.

Acceleration modes (docs/paper.md §7.1): ``ideal`` — the closed-loop simulator
(:mod:`ncic.closed_loop`) calls :meth:`policy` inside its integrator and solves the algebraic
loop in θ̈ exactly; ``measured`` — θ̈ comes
from the estimator (Usui–Amidror 3f3 cascade) or, with exact joint velocities, from the
previous tick (a one-sample-delayed acceleration).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from hal.base import JointState, ObjectReading, TorqueCommand
from ncic.closed_loop import AffineTorque
from ncic.config import ConfigError, RunConfig, SphereCfg, as_matrix, as_vector
from ncic.design import DesignError, common_modes, rotation
from ncic.impedance import OperationalSpace, operational_space
from ncic.law import Gains, Reference, ncic_torque
from ncic.model import Kinematics, ModelError, PointSpec, RobotModel
from ncic.trajectory import Hold, Quintic
from ncic.virtual import SphereForces, SphereSet, virtual_forces


@dataclass
class TickOutput:
    """What the last tick computed, as 3-D world vectors where spatial (for the log)."""

    t: float
    X3: np.ndarray
    Xd3: np.ndarray
    Xdot3: np.ndarray
    centres3: np.ndarray
    forces3: np.ndarray
    active: np.ndarray
    distance: np.ndarray
    qdd: np.ndarray
    tau: np.ndarray
    f_ext3: np.ndarray
    regularised: bool
    Mo_eff: np.ndarray


def controller_model(robot, cfg: RunConfig) -> pin.Model:
    """The controller's model: the true arm with the configured parameter errors
    (masses × mass_scale, rotational inertias × inertia_scale)."""
    err = cfg.robot.model_error
    model = robot.model.copy()
    if err.mass_scale != 1.0 or err.inertia_scale != 1.0:
        for j in range(1, model.njoints):
            I = model.inertias[j]
            model.inertias[j] = pin.Inertia(I.mass * err.mass_scale, I.lever, I.inertia * err.inertia_scale)
    _apply_gravity(model, cfg)
    return model


def _apply_gravity(model: pin.Model, cfg: RunConfig) -> None:
    if cfg.robot.gravity is not None:
        model.gravity = pin.Motion(np.asarray(cfg.robot.gravity, dtype=float), np.zeros(3))


def point_spec(s: SphereCfg) -> PointSpec:
    if s.at == "end_effector":
        return PointSpec("end_effector")
    if hasattr(s.at, "frame"):
        return PointSpec("frame", s.at.frame, offset=tuple(s.at.offset))
    return PointSpec("link", s.at.link, fraction=s.at.fraction, to=s.at.to)


class Controller:
    """NCIC (eq. 15) or robust impedance control (eqs. 48–51) over a :class:`RobotModel`."""

    def __init__(self, cfg: RunConfig, robot) -> None:
        self.cfg = cfg
        c = cfg.controller
        damping = robot.damping if cfg.robot.model_error.friction == "known" else np.zeros(robot.model.nv)
        ee = cfg.robot.end_effector or robot.end_effector
        try:
            self.model = RobotModel(controller_model(robot, cfg), ee, [point_spec(s) for s in c.spheres],
                                    cfg.robot.task_space, damping)
        except ModelError as e:
            raise ConfigError(f"controller.spheres: {e}") from None
        # the ideal-mode policy's own model and buffers: evaluating it inside the integrator
        # must not overwrite what this tick computed (built now: not on the first paced tick)
        self._policy_model_args = (controller_model(robot, cfg), ee, [point_spec(s) for s in c.spheres],
                                   cfg.robot.task_space, damping)
        self._policy_model = RobotModel(*self._policy_model_args) if c.acceleration == "ideal" else None
        m, l = self.model.m, self.model.l
        self.m, self.l, self.lp = m, l, self.model.lp
        if c.kind == "robust" and l != self.lp:
            raise ConfigError("controller.kind: the robust law supports the planar_xy and translation task spaces")
        self.dt = 1.0 / cfg.loop.rate_hz
        self.control_period = 1.0 / c.rate_hz if c.rate_hz else self.dt
        self.gains = Gains(
            Me=as_matrix(c.Me, l, "controller.Me", "spd"),
            Be=as_matrix(c.Be, l, "controller.Be", "psd"),
            Ke=as_matrix(c.Ke, l, "controller.Ke", "psd"),
            Mj=as_matrix(c.joint.Mj, m, "controller.joint.Mj", "psd"),
            Bj=as_matrix(c.joint.Bj, m, "controller.joint.Bj", "psd"),
            Kj=as_matrix(c.joint.Kj, m, "controller.joint.Kj", "psd"),
            alpha=c.alpha,
            full_compensation=False,
            joint_impedance=c.joint.enabled,
        )
        self.spheres = self._sphere_set(c.spheres)
        self.sphere_names = [s.name for s in c.spheres]
        ee_idx = [i for i, s in enumerate(c.spheres) if s.at == "end_effector"]
        self.ee_index = ee_idx[0] if ee_idx else None
        self.q_start: np.ndarray | None = None
        self.ref: Reference | None = None
        self.trajectory = None
        self._robust = None
        self._joint_est = None
        self._obj_est = None
        self._prev_dq: np.ndarray | None = None
        self._qdd = np.zeros(m)
        self._next_control = -np.inf
        self._held: TorqueCommand | None = None
        self.out: TickOutput | None = None
        #: ideal mode: the last control tick's torque, affine in θ̈ and F_ext (else None)
        self.affine: AffineTorque | None = None
        self.min_eig = 0.0
        #: the object fade factor the last :meth:`step` was given (an input of each step)
        self.fade = 1.0
        #: object sample period [s] the estimators were started with (an input of :meth:`start`)
        self.object_dt = self.dt

    # --- construction ---------------------------------------------------------------------
    def _sphere_set(self, spheres: list[SphereCfg]) -> SphereSet:
        """Sphere impedances live in point coordinates (lp); in the ``pose`` task space the
        design rule uses the translational block of Me, Be, Ke."""
        l, k = self.lp, len(spheres)
        Mo, Bo, Ko = np.zeros((k, l, l)), np.zeros((k, l, l)), np.zeros((k, l, l))
        design = np.zeros(k, dtype=bool)
        zeta, omega, M_max = np.zeros((k, l)), np.zeros((k, l)), np.zeros((k, l))
        g = self.gains
        try:
            Me_m, Be_m, Ke_m, T = common_modes(g.Me[:l, :l], g.Be[:l, :l], g.Ke[:l, :l])
        except DesignError:
            Me_m = Be_m = Ke_m = np.zeros(l)
            T = np.eye(l)
        for i, s in enumerate(spheres):
            p = f"controller.spheres[{i}]"
            R = rotation(np.deg2rad(s.rotation_deg), l)
            Mo[i] = as_matrix(s.Mo, l, f"{p}.Mo", "psd") @ R
            Bo[i] = as_matrix(s.Bo, l, f"{p}.Bo", "psd") @ R
            Ko[i] = as_matrix(s.Ko, l, f"{p}.Ko", "psd") @ R
            if s.design is not None:
                if not np.any(Me_m):
                    raise ConfigError(f"{p}.design: Me, Be, Ke do not commute: no common modes (eqs. 20-25)")
                design[i] = True
                zeta[i] = as_vector(s.design.zeta, l, f"{p}.design.zeta")
                omega[i] = as_vector(s.design.omega, l, f"{p}.design.omega")
                M_max[i] = as_vector(s.design.M_max, l, f"{p}.design.M_max")
                if np.any(M_max[i] < 0) or np.any(omega[i] <= 0) or np.any(zeta[i] <= 0):
                    raise ConfigError(f"{p}.design: zeta, omega must be > 0 and M_max >= 0")
        return SphereSet(radius=np.array([s.radius for s in spheres], dtype=float), Mo=Mo, Bo=Bo, Ko=Ko,
                         design=design, zeta=zeta, omega=omega, M_max=M_max, Me_modes=Me_m, Be_modes=Be_m,
                         Ke_modes=Ke_m, T=T, exact_direction=self.cfg.controller.direction == "exact")

    # --- lifecycle ------------------------------------------------------------------------
    def start(self, state: JointState, objects: ObjectReading, object_dt: float | None = None) -> None:
        """Bumpless start: θ_d and X_d(0) are the measured posture and end-effector position.

        ``object_dt``: the object sample period [s] (the camera's frame period), which the
        object estimators assume; default the loop period."""
        c = self.cfg.controller
        self.object_dt = self.dt if object_dt is None else float(object_dt)
        q = np.asarray(state.q, dtype=float)
        v = np.zeros(self.m) if state.dq is None else np.asarray(state.dq, dtype=float)
        self.q_start = q.copy()
        kin = self.model.update(q, v)
        if self.cfg.controller.compensation == "auto":
            self.gains.full_compensation = bool(np.max(np.abs(kin.g)) > 1e-9)
        else:
            self.gains.full_compensation = c.compensation == "full"
        X0 = kin.X.copy() if c.trajectory.start is None else as_vector(c.trajectory.start, self.lp,
                                                                       "controller.trajectory.start")
        if c.trajectory.kind == "hold":
            self.trajectory = Hold(X0)
        else:
            X1 = as_vector(c.trajectory.goal, self.lp, "controller.trajectory.goal")
            self.trajectory = Quintic(X0, X1, c.trajectory.duration, c.trajectory.t0)
        Xd, Xdd, Xddd = self.trajectory(state.t)
        self.ref = Reference(Xd.copy(), Xdd.copy(), Xddd.copy(), q.copy(),
                             kin.R.copy() if self.model.pose else None)
        self.min_eig = 0.0
        if c.estimator.joints == "fir":
            from ncic.filters import JointEstimator

            self._joint_est = JointEstimator(self.m, dt=self.dt, n=c.estimator.n, m=c.estimator.m)
            self._joint_est.reset(q)
        if c.estimator.objects in ("fir", "kalman") and objects.positions.shape[0]:
            from ncic.filters import make_object_estimator

            params = {}
            if c.estimator.objects == "kalman":
                params = {"jerk_psd": c.estimator.kalman_jerk_psd, "meas_std": c.estimator.kalman_noise_std}
            rate = c.estimator.rate_hz
            dt = 1.0 / rate if rate else self.object_dt  # the FIR assumes one sample per camera frame
            self._obj_est = make_object_estimator(c.estimator.objects, objects.positions.shape[0], dt, **params)
        if c.kind == "robust":
            from ncic.robust import RobustLaw

            self._robust = RobustLaw.from_config(c, self.gains, self.control_period)
        self._prev_dq = v.copy()
        self._next_control = -np.inf
        self._held = None
        self.affine = None

    # --- the tick -------------------------------------------------------------------------
    def _reference(self, t: float, theta_d: np.ndarray) -> Reference:
        Xd, Xdd, Xddd = self.trajectory(t)
        return Reference(Xd, Xdd, Xddd, theta_d, self.ref.Rd)

    def _objects_task(self, obj: ObjectReading, estimate: bool):
        model = self.model
        pos = model.to_task(obj.positions)
        if obj.velocities is not None and obj.accelerations is not None and self._obj_est is None:
            vel, acc = model.to_task(obj.velocities), model.to_task(obj.accelerations)
        elif self._obj_est is not None and estimate:
            pos3, vel3, acc3 = self._obj_est.update(obj.stamp, obj.positions, obj.valid)
            pos, vel, acc = model.to_task(pos3), model.to_task(vel3), model.to_task(acc3)
            known = np.isfinite(pos).all(axis=1) & np.isfinite(vel).all(axis=1) & np.isfinite(acc).all(axis=1)
            valid = np.asarray(obj.valid, dtype=bool) & known
            pos, vel, acc = (np.where(known[:, None], x, 0.0) for x in (pos, vel, acc))
            return pos, vel, acc, valid, self._planes(obj)
        else:
            vel = np.zeros_like(pos)
            acc = np.zeros_like(pos)
        return pos, vel, acc, np.asarray(obj.valid, dtype=bool), self._planes(obj)

    def _planes(self, obj: ObjectReading) -> tuple:
        model = self.model
        planes = []
        for point, normal in obj.planes:
            n = model.to_task(normal)
            norm = np.linalg.norm(n)
            if norm > 1e-12:
                planes.append((model.to_task(point), n / norm))
        return tuple(planes)

    def _forces(self, kin: Kinematics, obj, model: RobotModel | None = None) -> SphereForces:
        pos, vel, acc, valid, planes = obj
        return virtual_forces(self.spheres, kin.C, kin.Cdot, kin.Jcdv, pos, vel, acc, valid, planes,
                              rates=(model or self.model).point_rates)

    def _os(self, kin: Kinematics) -> OperationalSpace:
        return operational_space(kin.M, kin.J, self.min_eig)

    def policy(self, t: float, q: np.ndarray, v: np.ndarray, objects: ObjectReading,
               f_ext3: np.ndarray, fade: float = 1.0) -> AffineTorque:
        """Ideal mode: the law at (t, q, v) with exact object kinematics, affine in θ̈ and F_ext,
        the virtual forces scaled by ``fade``.

        Pure in its arguments (no estimator or filter state advances, its own model buffers);
        the closed-loop simulator calls it at every integrator stage.
        """
        if self._policy_model is None:
            self._policy_model = RobotModel(*self._policy_model_args)
        model = self._policy_model
        kin = model.update(q, v, rates=False)
        os = self._os(kin)
        sf = self._forces(kin, self._objects_task(objects, estimate=False), model)
        f = model.to_task(f_ext3)
        res = ncic_torque(kin, os, self.gains, self._reference(t, self.ref.theta_d), sf, self.ee_index, f,
                          np.zeros(self.m), scale=fade, sensitivities=True)
        S3 = np.zeros((self.m, 3))
        S3[:, : self.lp] = res.S
        return AffineTorque(res.tau.copy(), res.T.copy(), S3, np.asarray(f_ext3, dtype=float).copy(), t)

    def step(self, state: JointState, objects: ObjectReading, fade: float = 1.0) -> TorqueCommand:
        """One control tick (measured or ideal mode), the virtual forces scaled by ``fade`` (the
        object data's freshness, :class:`ncic.safety.ObjectFade`); the result is also in
        :attr:`out`, and in ideal mode the torque affine in θ̈ and F_ext in :attr:`affine`."""
        self.fade = fade
        q = np.asarray(state.q, dtype=float)
        dq, qdd = self._joint_rates(state)
        # an object estimator must see every sample, even on the ticks that only hold the torque
        obj = self._objects_task(objects, estimate=True) if self._obj_est is not None else None
        if state.t + 1e-12 < self._next_control and self._held is not None:
            return self._held  # multi-rate: torque held between control ticks
        if obj is None:
            obj = self._objects_task(objects, estimate=True)
        # absolute control schedule: on average exactly one control period apart
        self._next_control = state.t if not np.isfinite(self._next_control) else self._next_control
        while self._next_control <= state.t + 1e-12:
            self._next_control += self.control_period
        kin = self.model.update(q, dq, rates=False)
        os = self._os(kin)
        sf = self._forces(kin, obj)
        ref = self._reference(state.t, self.ref.theta_d)
        f = self.model.to_task(state.f_ext)
        ideal = self.cfg.controller.acceleration == "ideal"
        qdd_used = np.zeros(self.m) if ideal else qdd
        if self._robust is not None:
            res = self._robust.torque(kin, os, self.gains, ref, sf, self.ee_index, f, qdd_used, fade)
        else:
            res = ncic_torque(kin, os, self.gains, ref, sf, self.ee_index, f, qdd_used, scale=fade,
                              sensitivities=ideal)
        cmd = TorqueCommand(res.tau)
        if ideal and res.T is not None:
            S3 = np.zeros((self.m, 3))
            S3[:, : self.lp] = res.S
            self.affine = AffineTorque(res.tau.copy(), res.T.copy(), S3,
                                       np.asarray(state.f_ext, dtype=float).copy(), state.t)
        self._held = cmd
        model = self.model
        self.out = TickOutput(
            t=state.t, X3=kin.X3.copy(), Xd3=model.to_world(ref.Xd), Xdot3=model.to_world(kin.Xdot[: self.lp]),
            centres3=kin.C3.copy(), forces3=model.to_world(res.F), active=sf.active.copy(),
            distance=sf.distance.copy(), qdd=qdd.copy(), tau=res.tau.copy(),
            f_ext3=np.asarray(state.f_ext, dtype=float).copy(), regularised=os.regularised,
            Mo_eff=sf.Mo_eff.copy(),
        )
        return cmd

    @property
    def robust_state(self):
        """The robust law's filter/feedback state (X_v, e, E_V) of the last control tick, or None."""
        return None if self._robust is None else self._robust.state

    def _joint_rates(self, state: JointState) -> tuple[np.ndarray, np.ndarray]:
        q = np.asarray(state.q, dtype=float)
        if self._joint_est is not None:
            dq, qdd = self._joint_est.update(q)
            return np.asarray(dq, dtype=float), np.asarray(qdd, dtype=float)
        dq = np.zeros(self.m) if state.dq is None else np.asarray(state.dq, dtype=float)
        # previous-tick acceleration: backward difference of measured velocities
        qdd = (dq - self._prev_dq) / self.dt if self._prev_dq is not None else np.zeros(self.m)
        self._prev_dq = dq.copy()
        return dq, qdd
