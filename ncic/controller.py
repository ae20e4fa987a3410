"""The controller: config + model + estimators + law, one :meth:`Controller.step` per tick.

It owns no I/O and no clock: it gets a :class:`hal.base.JointState` and an
:class:`hal.base.ObjectReading` and returns a :class:`hal.base.TorqueCommand`. What it
computed on the last tick is kept in :attr:`Controller.out` for the recorder.

Acceleration modes (docs/paper.md §7.1): ``ideal`` — the closed-loop simulator
(:mod:`ncic.closed_loop`) calls :meth:`policy` inside its integrator and solves the algebraic
loop in θ̈ exactly; ``measured`` — θ̈ comes
from the estimator (Usui–Amidror 3f3 cascade) or, with exact joint velocities, from the
previous tick (a one-sample-delayed acceleration).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from hal.base import JointState, ObjectReading, TorqueCommand
from ncic.config import ConfigError, RunConfig
from ncic.impedance import OperationalSpace, operational_space
from ncic.kernel import F_W, N_SLOTS, TickKernel, prepare_kernels
from ncic.kernel import H_SLOT as _H_SLOT
from ncic.kernel import safety_filter_addr as _safety_filter_addr
from ncic.kernel import tick as _tick
from ncic.kernel_loop import R_FILTER as _R_FILTER
from ncic.kernel_loop import S_ALL as _S_ALL
from ncic.kernel_loop import S_DDQ as _S_DDQ
from ncic.kernel_loop import S_LAW as _S_LAW
from ncic.kernel_loop import S_PRE as _S_PRE
from ncic.kernel_loop import tick_loop as _tick_loop
from ncic.kernel_loop import tick_pre as _tick_pre
from ncic.law import AffineTorque, Reference, ncic_torque
from ncic.model import Kinematics, ModelError, RobotModel
from ncic.record.layout import TickLayout
from ncic.resolve import ResolvedRun, RobotSettings, resolve
from ncic.robots import LoadedRobot
from ncic.trajectory import Hold, Quintic
from ncic.virtual import SphereForces, virtual_forces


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


_F64 = np.dtype(np.float64)
_cat = pin.computeAllTerms
_jjtv = pin.computeJointJacobiansTimeVariation


def _f64(x) -> np.ndarray:
    """x as a float64 array without a copy when it already is one (the tick's inputs)."""
    if type(x) is np.ndarray and x.dtype is _F64:
        return x
    return np.ascontiguousarray(x, dtype=np.float64)


_BOOL = np.dtype(np.bool_)


def _valid(x) -> np.ndarray:
    if type(x) is np.ndarray and x.dtype is _BOOL:
        return x
    return np.asarray(x, dtype=bool)


def controller_model(robot, settings: RobotSettings) -> pin.Model:
    """The controller's model: the true arm with the configured parameter errors
    (masses × mass_scale, rotational inertias × inertia_scale) and gravity."""
    model = robot.model.copy()
    if settings.mass_scale != 1.0 or settings.inertia_scale != 1.0:
        for j in range(1, model.njoints):
            inertia = model.inertias[j]
            model.inertias[j] = pin.Inertia(inertia.mass * settings.mass_scale, inertia.lever,
                                            inertia.inertia * settings.inertia_scale)
    if settings.gravity is not None:
        model.gravity = pin.Motion(settings.gravity, np.zeros(3))
    return model


class Controller:
    """NCIC (eq. 15) or robust impedance control (eqs. 48–51) over a :class:`RobotModel`."""

    def __init__(self, cfg: RunConfig, robot: LoadedRobot, run: ResolvedRun | None = None) -> None:
        """``run``: the resolved settings (:func:`ncic.resolve.resolve`), resolved here when not given."""
        if run is None:
            run = resolve(cfg, robot)
        self.cfg = cfg
        #: the resolved run this controller was built from (gains, spheres, estimator, trajectory)
        self.run = run
        c = run.controller
        arm = run.robot
        try:
            self.model = RobotModel(controller_model(robot, arm), arm.end_effector, list(run.spheres.points),
                                    arm.task_space, arm.damping)
        except ModelError as e:
            raise ConfigError(f"controller.spheres: {e}") from None
        m, l = self.model.m, self.model.l
        self.m, self.l, self.lp = m, l, self.model.lp
        self.dt = run.loop.period
        self.control_period = c.control_period
        # own copy: start() decides full_compensation from the start posture
        self.gains = dataclasses.replace(run.gains, full_compensation=False)
        self.spheres = run.spheres.set
        self.sphere_names = list(run.spheres.names)
        self.ee_index = run.spheres.ee_index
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
        self.out_reference: TickOutput | None = None
        #: the manipulability w = √det(J Jᵀ) below which the operational space is regularised
        #: (``safety.manipulability_min``; 0: never), in both the compiled tick and the oracle
        self.manipulability_min = float(c.manipulability_min)
        #: the object fade factor the last :meth:`step` was given (an input of each step)
        self.fade = 1.0
        #: ideal mode: the last control tick's torque, affine in θ̈ and F_ext (else None)
        self.affine: AffineTorque | None = None
        #: object sample period [s] the estimators were started with (an input of :meth:`start`)
        self.object_dt = self.dt
        # the compiled tick (ncic.kernel): one for step, one for the pure ideal-mode policy
        prepare_kernels()
        self._tk = TickKernel(self.model, self.spheres, self.ee_index, robust=c.kind == "robust", own_data=False)
        self._pk = TickKernel(self.model, self.spheres, self.ee_index)
        self._sens = c.acceleration == "ideal" and c.kind != "robust"
        self._mode = 2 if c.acceleration == "ideal" else 0
        self._zero_m = np.zeros(m)
        self._zero_obj = np.zeros((0, 3))
        self._out: TickOutput | None = None
        self._out_fresh = False
        #: the last :meth:`step` ran the law (False: it held the torque between control ticks)
        self.recomputed = False
        #: the last :meth:`step` also ran the safety filter (see its ``filter_addr``)
        self.filtered = False
        self._oe_in_kernel = False
        self._oe_outside = False
        #: how many times :meth:`start` ran (what :meth:`loop_step` binds is one start's)
        self.starts = 0
        #: the per-tick record row (ncic.record.layout) and its layout, set by :meth:`start`
        self.layout: TickLayout | None = None
        self.row: np.ndarray | None = None

    # --- lifecycle ------------------------------------------------------------------------
    def start(self, state: JointState, objects: ObjectReading, object_dt: float | None = None) -> None:
        """Bumpless start: θ_d and X_d(0) are the measured posture and end-effector position.

        ``object_dt``: the object sample period [s] (the camera's frame period), which the
        object estimators assume; default the loop period."""
        self.starts += 1
        c, est = self.run.controller, self.run.estimator
        self.object_dt = self.dt if object_dt is None else float(object_dt)
        q = np.asarray(state.q, dtype=float)
        v = np.zeros(self.m) if state.dq is None else np.asarray(state.dq, dtype=float)
        self.q_start = q.copy()
        kin = self.model.update(q, v)
        if c.compensation == "auto":
            self.gains.full_compensation = bool(np.max(np.abs(kin.g)) > 1e-9)
        else:
            self.gains.full_compensation = c.compensation == "full"
        traj = c.trajectory
        X0 = kin.X.copy() if traj.start is None else traj.start.copy()
        if traj.kind == "hold":
            self.trajectory = Hold(X0)
        else:
            self.trajectory = Quintic(X0, traj.goal.copy(), traj.duration, traj.t0)
        Xd, Xdd, Xddd = self.trajectory(state.t)
        self.ref = Reference(Xd.copy(), Xdd.copy(), Xddd.copy(), q.copy(),
                             kin.R.copy() if self.model.pose else None)
        if est.joints == "fir":
            from ncic.filters import JointEstimator

            self._joint_est = JointEstimator(self.m, dt=self.dt, n=est.n, m=est.m)
            self._joint_est.reset(q)
        if est.objects in ("fir", "kalman") and objects.positions.shape[0]:
            from ncic.filters import make_object_estimator

            params = {}
            if est.objects == "kalman":
                params = {"jerk_psd": est.kalman_jerk_psd, "meas_std": est.kalman_noise_std}
            # the FIR assumes one sample per camera frame
            dt = est.object_period if est.object_period else self.object_dt
            self._obj_est = make_object_estimator(est.objects, objects.positions.shape[0], dt, **params)
        if c.kind == "robust":
            from ncic.robust import RobustLaw

            self._robust = RobustLaw.from_config(c, self.gains, self.control_period)
        self._prev_dq = v.copy()
        self._next_control = -np.inf
        self._held = None
        self.recomputed = False
        self.layout = TickLayout(m=self.m, k=len(self.sphere_names), p=int(objects.positions.shape[0]),
                                 robust=self._robust is not None)
        self._reg_off = self.layout.offsets["regularised"][0]
        self._out_fresh = False
        Rd = self.ref.Rd
        for tk, law in ((self._tk, self._robust), (self._pk, None)):
            main = tk is self._tk
            qdd_buf = self._joint_est._y2 if (main and self._joint_est is not None) else None
            tk.pack(self.gains, self.trajectory, self.ref.theta_d, Rd, self.dt, law, self.layout if main else None,
                    mode=((1 if qdd_buf is not None else 0) | self._mode) if main else 2,
                    sens=self._sens if main else True, qdd_buffer=qdd_buf)
            tk._planes_src = None
            tk.views["prev_dq"][:] = v
        if self._robust is not None:
            self._bind_robust_state()
        from ncic.filters import FirObjectEstimator

        self._zero_pos = np.zeros((int(objects.positions.shape[0]), 3))
        self._oe_in_kernel = isinstance(self._obj_est, FirObjectEstimator) and self._obj_est.n_objects > 0
        if self._oe_in_kernel:
            self._tk.bind_object_estimator(self._obj_est)
        #: an object estimator outside the compiled tick (loop_step defers to step)
        self._oe_outside = self._obj_est is not None and not self._oe_in_kernel
        self._prev_dq = self._tk.views["prev_dq"]
        self.row = self._tk.row
        self._cmds = [TorqueCommand(tau) for tau, _T, _S, _f in self._tk.slots]
        #: ideal mode: per output slot, the same torque affine in θ̈ and F_ext (closed-loop simulator)
        self._affs = [AffineTorque(tau, T, S, f, 0.0) for tau, T, S, f in self._tk.slots] if self._sens else None
        self.affine = None
        self._pcmds = [AffineTorque(tau, T, S, f, 0.0) for tau, T, S, f in self._pk.slots]
        # load (or, once, compile) the kernel now, not inside the first tick of the loop
        Controller.policy(self, state.t, q, v, objects, np.zeros(3))

    def _bind_robust_state(self) -> None:
        """The robust law's filter/integrator state lives in the kernel's workspace (views)."""
        from ncic.kernel import F_CALLS
        from ncic.robust import KernelRobustState

        vw, l, law = self._tk.views, self.l, self._robust
        rx = vw["rx"]
        rx[:] = law._x
        law._x = rx
        law.state = KernelRobustState(vw["flags"], F_CALLS, rx[:l], rx[l:], vw["integral"], vw["Xv"], vw["Xvd"],
                                      vw["e"], vw["EV"], law.state.calls)

    # --- the tick -------------------------------------------------------------------------
    def _reference(self, t: float, theta_d: np.ndarray) -> Reference:
        Xd, Xdd, Xddd = self.trajectory(t)
        return Reference(Xd, Xdd, Xddd, theta_d, self.ref.Rd)

    def _objects_task(self, obj: ObjectReading, estimate: bool):
        """The reference (numpy) path's object data in task coordinates (see ncic.kernel for the tick)."""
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
        return operational_space(kin.M, kin.J, self.manipulability_min)

    def policy_reference(self, t: float, q: np.ndarray, v: np.ndarray, objects: ObjectReading,
                         f_ext3: np.ndarray, fade: float = 1.0) -> AffineTorque:
        """:meth:`policy` from the per-equation numpy functions (the oracle of the compiled tick)."""
        model = self.model
        kin = model.update(q, v, rates=False)
        opspace = self._os(kin)
        sf = self._forces(kin, self._objects_task(objects, estimate=False), model)
        f = model.to_task(f_ext3)
        res = ncic_torque(kin, opspace, self.gains, self._reference(t, self.ref.theta_d), sf, self.ee_index, f,
                          np.zeros(self.m), scale=fade, sensitivities=True)
        S3 = np.zeros((self.m, 3))
        S3[:, : self.lp] = res.S
        return AffineTorque(res.tau, res.T, S3, np.asarray(f_ext3, dtype=float).copy(), t)

    def policy(self, t: float, q: np.ndarray, v: np.ndarray, objects: ObjectReading,
               f_ext3: np.ndarray, fade: float = 1.0) -> AffineTorque:
        """Ideal mode: the law at (t, q, v) with exact object kinematics, affine in θ̈ and F_ext,
        the virtual forces scaled by ``fade``.

        Pure in its arguments (no estimator or filter state advances; its own Pinocchio data and
        buffers, so the last :meth:`step`'s results stay as they were); the simulator calls it at
        every integrator stage. The result's arrays are output slots of the kernel (no copies):
        valid for the next ``ncic.kernel.N_SLOTS − 1`` calls; copy what you keep longer.
        """
        pk = self._pk
        q = _f64(q)
        v = _f64(v)
        pos, vel, acc = objects.positions, objects.velocities, objects.accelerations
        if vel is None or acc is None:
            vel = acc = np.zeros_like(pos)
        f3 = _f64(f_ext3)
        self._model_pass(pk, t, q, v, objects)
        pk.next_slot()
        ok = _tick(t, q, v, pos, vel, acc, _valid(objects.valid), f3, fade, self.manipulability_min, pk.slot,
                   0.0, pk.iaddr)
        if not ok:
            raise np.linalg.LinAlgError("control law: M or J M^-1 J^T is not positive definite")
        res = self._pcmds[pk.slot]
        res.t = t
        return res

    def step(self, state: JointState, objects: ObjectReading, fade: float = 1.0, *,
             filter_dq: np.ndarray | None = None, filter_addr: tuple | None = None) -> TorqueCommand:
        """One control tick (measured or ideal mode): the compiled kernel (:mod:`ncic.kernel`), the
        virtual forces scaled by ``fade`` (the object data's freshness, :class:`ncic.safety.ObjectFade`);
        in ideal mode the torque affine in θ̈ and F_ext is also in :attr:`affine`.

        The record fields of the tick are written into :attr:`row` (see :attr:`layout`);
        :attr:`out` gives them as a :class:`TickOutput`. The command's arrays are output slots of
        the kernel (no copies), valid for the next ``ncic.kernel.N_SLOTS − 1`` control ticks.

        ``filter_addr`` (:attr:`ncic.safety.SafetyLayer.kernel_filter`) with ``filter_dq`` (the
        measured velocity, shape (m,)): on a control tick the kernel also runs the safety layer's
        ``filter_torque(τ, q, filter_dq)`` compiled, right after the kernel (:func:`ncic.kernel.safety_filter_addr`
        on the command's τ) and :attr:`filtered` is True: the filtered torque is in the layer's output buffer. False
        (a held tick, or the filter refused non-finite inputs): the caller filters as usual.
        """
        self.fade = fade
        self.filtered = False
        t = state.t
        q = state.q
        if type(q) is not np.ndarray or q.dtype is not _F64:  # = _f64(state.q), inlined
            q = _f64(q)
        tk = self._tk
        je = self._joint_est
        if je is not None:
            dq = je.update_buffers(q)[0]  # (θ̈: the kernel reads the estimator's buffer)
        else:
            dq = state.dq
            if dq is None:
                dq = self._zero_m
            elif type(dq) is not np.ndarray or dq.dtype is not _F64:
                dq = _f64(dq)
        # an object estimator must see every sample, even on the ticks that only hold the torque
        # (the FIR's update runs inside the kernel on the control ticks)
        oe = self._obj_est
        held = t + 1e-12 < self._next_control and self._held is not None
        if oe is not None and (held or not self._oe_in_kernel):
            pos, vel, acc = oe.update_buffers(objects.stamp, objects.positions, objects.valid)
        if held:
            if je is None:  # keep the backward difference one loop period wide
                self._prev_dq[:] = dq
            self.recomputed = False
            return self._held  # multi-rate: torque held between control ticks
        if oe is None or self._oe_in_kernel:
            pos, vel, acc = objects.positions, objects.velocities, objects.accelerations
            if vel is None or acc is None:
                vel = acc = self._zero_pos if pos.shape == self._zero_pos.shape else np.zeros_like(pos)
            if self._oe_in_kernel and (type(pos) is not np.ndarray or pos.dtype != np.float64):
                pos = np.ascontiguousarray(pos, dtype=np.float64)
        self._advance_schedule(t)
        f3 = state.f_ext
        if type(f3) is not np.ndarray or f3.dtype is not _F64:
            f3 = _f64(f3)
        self._model_pass(tk, t, q, dq, objects)
        if self.row is not tk.row:
            tk.bind_row(self.row)
        j = tk.slot + 1
        if j == N_SLOTS:
            j = 0
        tk.slot = j
        valid = objects.valid
        if type(valid) is not np.ndarray or valid.dtype is not _BOOL:
            valid = _valid(valid)
        if not _tick(t, q, dq, pos, vel, acc, valid, f3, self.fade, self.manipulability_min, j,
                     float(objects.stamp), tk.iaddr):
            raise np.linalg.LinAlgError("control law: M or J M^-1 J^T is not positive definite")
        if filter_addr is not None:  # the safety filter on the slot's τ; non-zero: it refused (the caller faults)
            self.filtered = _safety_filter_addr(self._cmds[j].tau, q, filter_dq, *filter_addr) == 0
        return self._controlled(t, j)

    def _model_pass(self, kern: TickKernel, t: float, q: np.ndarray, v: np.ndarray, objects: ObjectReading) -> None:
        """What a kernel (the tick's or the policy's) needs before its compiled call: its two
        Pinocchio calls at (q, v), the external reference at t, the planes of this reading."""
        model, data = kern.model, kern.data
        _cat(model, data, q, v)
        _jjtv(model, data, q, v)
        if kern.traj_kind == 2:
            self._external_reference(kern, t)
        if objects.planes or kern._planes_src is not None:
            self._planes_of(objects, kern)

    def _advance_schedule(self, t: float) -> None:
        """The next control tick: the absolute schedule, on average exactly one control period apart."""
        nc = self._next_control
        if nc == -np.inf:
            nc = t
        while nc <= t + 1e-12:
            nc += self.control_period
        self._next_control = nc

    def _controlled(self, t: float, j: int) -> TorqueCommand:
        """The bookkeeping of a control tick whose law wrote output slot ``j``."""
        if self._affs is not None:
            aff = self._affs[j]
            aff.t = t
            self.affine = aff
        cmd = self._cmds[j]  # one command object per output slot: no allocation per tick
        self._held = cmd
        self._out_fresh = self.recomputed = True
        return cmd

    def loop_step(self, lk, shape: tuple[int, ...]):
        """:meth:`step` with the pipeline's state check, fade and safety filter in the same compiled
        call (:func:`ncic.kernel_loop.tick_loop`, state ``lk``: a :class:`ncic.kernel_loop.LoopKernel`),
        as a function ``step(state, objects, q, dq, ddq) -> int | None`` bound to this start of the
        controller (its kernel, buffers and estimator: the pipeline binds it again after a restart).

        ``q``, ``dq``: the measured joint position and velocity (``shape`` (m,): anything else is
        None), which the check and the filter use; ``ddq``: also check the previous tick's θ̈.
        Returns the output slot (the filtered torque is ``lk.tau_slots[slot]``, the command
        ``self._cmds[slot]``), a negative ``ncic.kernel_loop.R_*`` code (R_STATE, R_DROPOUT:
        nothing advanced, the caller takes the numpy path; R_LAW: the law failed; R_FILTER: the
        filter refused the torque, bookkeeping done as by :meth:`step`), or None when this tick
        needs :meth:`step` (a held multi-rate tick, an object estimator outside the kernel, a
        :meth:`step` replaced by a test or tool, inputs of other types than the compiled call's:
        :func:`ncic.kernel_loop.compile_tick_loop`).

        A closure over what is fixed for the start (:attr:`starts`: bind again after another), because
        the tick's Python part is a third of a small arm's tick (attribute look-ups and calls of
        ~50 ns each; README "Performance")."""
        tk = self._tk
        model, data, laddr = tk.model, tk.data, lk.laddr
        m = shape[0]
        je = self._joint_est
        v_fir = je._y1 if je is not None else None  # the FIR's θ̇ (a view of its state: fixed)
        zero_pos = self._zero_pos
        # the FIR object estimator inside the kernel replaces the reading's velocities and
        # accelerations (any (p, 3) array fills the call's slots); one outside it needs step
        oe_in, oe_outside = self._oe_in_kernel, self._oe_outside
        ext_ref = tk.traj_kind == 2  # an external reference: _model_pass sets it each tick
        fade_state, fade_out = lk.fade_state, lk.FADE_OUT
        cmds, affs = self._cmds, self._affs
        period = self.control_period
        own = self.__dict__
        cls = type(self)
        step_fn = OWN_STEP  # (not Controller.step now: a test may have replaced it before the start)
        cat, jjtv, tick_loop, tick_pre = _cat, _jjtv, _tick_loop, _tick_pre
        s_law, r_filter, h_slot = _S_LAW, _R_FILTER, _H_SLOT
        pre_plain, pre_ddq = _S_PRE, _S_PRE | _S_DDQ
        all_plain, all_ddq = _S_ALL, _S_ALL | _S_DDQ
        neg_inf = -np.inf

        def step(state: JointState, objects: ObjectReading, q: np.ndarray, dq: np.ndarray, ddq: bool) -> int | None:
            t = state.t
            # (a size check is enough: the compiled calls take only 1-D contiguous float64 arrays
            # and refuse others with TypeError, which returns None below)
            if (q.size != m or dq.size != m or cls.step is not step_fn or "step" in own
                    or (t + 1e-12 < self._next_control and self._held is not None) or oe_outside):
                return None
            # (no type checks here: the compiled call has one signature and refuses others)
            pos, valid = objects.positions, objects.valid
            if oe_in:
                vel = acc = zero_pos
            else:
                vel, acc = objects.velocities, objects.accelerations
                if vel is None or acc is None:
                    vel = acc = zero_pos if pos.shape == zero_pos.shape else np.zeros_like(pos)
            if v_fir is not None:  # check + joint FIR first: Pinocchio needs the estimated θ̇
                try:
                    r = tick_pre(q, dq, valid, pre_ddq if ddq else pre_plain, laddr)
                except TypeError:
                    return None
                if r < 0:
                    return r
                v = v_fir
                stage = s_law
            else:
                v = dq
                stage = all_ddq if ddq else all_plain
            if not ext_ref and not objects.planes and tk._planes_src is None:  # = _model_pass, inlined
                cat(model, data, q, v)
                jjtv(model, data, q, v)
            else:
                self._model_pass(tk, t, q, v, objects)
            if self.row is not tk.row:
                tk.bind_row(self.row)
            try:
                r = tick_loop(t, q, dq, pos, vel, acc, valid, state.f_ext, float(objects.stamp),
                              self.manipulability_min, stage, laddr)
            except TypeError:  # (the pre-stage took the same types: only without the joint FIR)
                return None
            if r < 0:
                if r != r_filter:
                    return r
                j = int(tk.I[h_slot])
            else:
                j = r
            tk.slot = j
            # _advance_schedule and _controlled, inlined (the same values: the tick was due, so one
            # period on is next unless this is the first tick, −inf, or the loop fell behind)
            nc = self._next_control
            if nc <= t + 1e-12:
                nc += period
                if nc <= t + 1e-12:
                    if nc == neg_inf:
                        nc = t
                    while nc <= t + 1e-12:
                        nc += period
            self._next_control = nc
            self.fade = fade_state[fade_out]
            if affs is not None:
                aff = affs[j]
                aff.t = t
                self.affine = aff
            self._held = cmds[j]
            self._out_fresh = self.recomputed = True
            self.filtered = r >= 0
            return r

        return step

    def _external_reference(self, tk: TickKernel, t: float) -> None:
        Xd, Xdd, Xddd = self.trajectory(t)
        vw = tk.views
        vw["Xd"][:] = Xd
        vw["Xdd"][:] = Xdd
        vw["Xddd"][:] = Xddd

    def _planes_of(self, objects: ObjectReading, tk: TickKernel) -> None:
        pl = objects.planes
        if pl is not tk._planes_src:  # prepared once per distinct planes tuple
            tk._planes_src = pl if pl else None
            tk.set_planes(tk.prepare_planes(pl) if pl else tk._no_planes)

    @property
    def out(self) -> TickOutput | None:
        """The last control tick as 3-D world vectors: live views of :attr:`row` (copy what you keep)."""
        if not self._out_fresh:
            return None
        o = self._out
        lay, row = self.layout, self.row
        if o is None or o._row is not row:
            v = lay.views(row)
            k = lay.k
            o = TickOutput(t=0.0, X3=v["X"], Xd3=v["Xd"], Xdot3=v["Xdot"], centres3=v["centres"],
                           forces3=v["forces"], active=np.zeros(k, dtype=bool), distance=v["distance"],
                           qdd=v["qdd"], tau=v["tau"], f_ext3=np.zeros(3), regularised=False,
                           Mo_eff=self._tk.views["Moeff"][:k])
            o._row = row
            o._active = v["active"]
            self._out = o
        o.t = float(row[0])
        o.regularised = bool(row[self._reg_off])
        o.f_ext3 = self._tk.slots[self._tk.slot][3]
        np.not_equal(o._active, 0.0, out=o.active)
        return o

    @property
    def manipulability(self) -> float:
        """w = √det(J Jᵀ) at the last control tick of :meth:`step` (computed by the tick while
        :attr:`manipulability_min` > 0, else NaN; the region is regularised where w < manipulability_min)."""
        return float(self._tk.views["flags"][F_W]) if self.manipulability_min > 0.0 else float("nan")

    def step_reference(self, state: JointState, objects: ObjectReading, fade: float = 1.0) -> TorqueCommand:
        """:meth:`step` from the per-equation numpy functions (the oracle of the compiled tick).

        Same schedule, estimators (their numpy ``update``) and laws (:func:`ncic.law.ncic_torque`,
        :meth:`ncic.robust.RobustLaw.torque`); the result is in :attr:`out_reference`. Use either
        this or :meth:`step` on one controller, not both (they advance the same state).
        """
        q = np.asarray(state.q, dtype=float)
        dq, qdd = self._joint_rates(state)
        obj = self._objects_task(objects, estimate=True) if self._obj_est is not None else None
        if state.t + 1e-12 < self._next_control and self._held is not None:
            return self._held
        if obj is None:
            obj = self._objects_task(objects, estimate=True)
        self._next_control = state.t if not np.isfinite(self._next_control) else self._next_control
        while self._next_control <= state.t + 1e-12:
            self._next_control += self.control_period
        kin = self.model.update(q, dq, rates=False)
        opspace = self._os(kin)
        sf = self._forces(kin, obj)
        ref = self._reference(state.t, self.ref.theta_d)
        f = self.model.to_task(state.f_ext)
        ideal = self.run.controller.acceleration == "ideal"
        qdd_used = np.zeros(self.m) if ideal else qdd
        if self._robust is not None:
            res = self._robust.torque(kin, opspace, self.gains, ref, sf, self.ee_index, f, qdd_used, fade)
        else:
            res = ncic_torque(kin, opspace, self.gains, ref, sf, self.ee_index, f, qdd_used, scale=fade,
                              sensitivities=ideal)
        cmd = TorqueCommand(res.tau)
        if ideal and res.T is not None:
            S3 = np.zeros((self.m, 3))
            S3[:, : self.lp] = res.S
            self.affine = AffineTorque(res.tau.copy(), res.T.copy(), S3,
                                       np.asarray(state.f_ext, dtype=float).copy(), state.t)
        self._held = cmd
        model = self.model
        self.out_reference = TickOutput(
            t=state.t, X3=kin.X3.copy(), Xd3=model.to_world(ref.Xd), Xdot3=model.to_world(kin.Xdot[: self.lp]),
            centres3=kin.C3.copy(), forces3=model.to_world(res.F), active=sf.active.copy(),
            distance=sf.distance.copy(), qdd=qdd.copy(), tau=res.tau.copy(),
            f_ext3=np.asarray(state.f_ext, dtype=float).copy(), regularised=opspace.regularised,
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


#: Controller's own step, as defined here: the compiled paths (loop_step, the pipeline's fused
#: filter, the lean simulated tick) decline a controller whose step a test or tool replaced
OWN_STEP = Controller.step
