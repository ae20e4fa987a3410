"""The ``ideal`` acceleration mode as its own component: a closed-loop simulator that owns the
policy and drives the simulated plant (docs/paper.md §7.1).

In ideal mode the law is a function of the *current* joint acceleration and contact force,
affine in both (eq. 15 with θ̈ and F_ext left symbolic)::

    τ(θ̈, F) = τ0 + T θ̈ + S (F − f_used)                      (AffineTorque: tau, d_tau_d_qdd,
                                                                 d_tau_d_fext, f_used, t)

Integrating the plant with that torque means solving, at every integrator stage, the
algebraic loop of :mod:`hal.sim.dynamics`

    (M − T + (S + Jᵀ) n Mw nᵀ J) θ̈ = τ0 − h − D θ̇ + (S + Jᵀ) n Fn0 − S f_used

exactly. Neither the HAL nor the controller's per-tick buffers take part: the sim backend only
steps a plant from torques, and :class:`ClosedLoopSim` steps that same plant
(:class:`hal.sim.backend.SimWorld`) with the policy evaluated at every stage.

The safety filter applies here too: the tick's own torque is filtered by the loop's
:class:`ncic.safety.SafetyLayer` (soft-zone damping, rate limit, saturation), and every later
stage's by a stateless copy of it (:class:`StageFilter`), its rate limit a slew bound from the
tick's command (tau_rate_max times the time since the tick). A joint whose torque
was clamped (rate limit, ``tau_max``, the actuator's ``torque_limit``) has a constant torque, so
its rows of T and S are zeroed and the loop stays exact; the soft-zone damping is a function of
(θ, θ̇) and adds to τ0.

Integrators (``backend.integrator``): ``rk4`` (default; four law evaluations per step, the
closed forms of the paper hold to 1e-10 m) or ``euler`` (semi-implicit Euler: one law
evaluation per step, the loop still solved exactly; Fig. 9 within 0.1 mm at 1 kHz).

Compiled stages: with the controller's own policy and no contact surface, each stage after the
law's kernel is one call of :func:`ncic.sim_kernel.cl_stage` (the stage filter, the solve and the
integrator update above, on packed state), and when the controller's model gives the plant's M
and nle bit for bit (no model error) the plant's own ``computeAllTerms`` is skipped: the law's
Pinocchio data at the stage's state holds them. Otherwise the numpy stages below run.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pinocchio as pin

from hal.base import HalError, ObjectReading
from ncic.law import AffineTorque
from ncic.safety import FaultError, SafetyLayer, SafetyLimits

_cat = pin.computeAllTerms
# ncic.sim_kernel's constants (its compiled functions are imported when first used: numba)
_SRC_FIRST, _SRC_POLICY = 0, 1
_MS_TICK, _MS_POLICY, _MS_PLANT = 0, 1, 2
_E_NONFINITE = 1
_AB2 = 2
_C = (0.0, 0.5, 0.5, 1.0)  # RK4's stage times
N_SLOTS = 8  # = ncic.kernel.N_SLOTS (checked when the compiled stages are bound)
_begin = _stage = _tick = None

#: policy(t, q, v, exact objects, contact force at θ̈ = 0 (3,), fade) -> AffineTorque
Policy = Callable[[float, np.ndarray, np.ndarray, ObjectReading, np.ndarray, float], AffineTorque]


class StageFilter:
    """The safety layer's torque filter at an integrator stage, stateless between stages.

    A stage at time t_s is filtered relative to a previous command τ_p issued ``elapsed`` =
    t_s − t_p earlier: soft-zone damping at (θ, θ̇), the slew bound |τ − τ_p| ≤
    tau_rate_max·elapsed (the rate limit as a continuous-time bound), saturation. Fast path:
    without a rate limit and outside every soft band the filter is the saturation alone (one
    comparison); otherwise a private :class:`ncic.safety.SafetyLayer` per elapsed time does it.
    """

    def __init__(self, limits: SafetyLimits, dt: float, tau_limit: np.ndarray) -> None:
        self.limits = limits
        self._layers: dict[float, SafetyLayer] = {}
        self.tau_limit = np.asarray(tau_limit, dtype=float)
        self._lim = np.minimum(limits.tau_max, self.tau_limit)
        self._rate = limits.tau_rate_max is not None
        damp = (limits.soft_zone > 0) & (limits.soft_damping > 0)
        self._damp = bool(damp.any())
        self._lo = np.where(damp, limits.q_lower + limits.soft_zone, -np.inf)
        self._hi = np.where(damp, limits.q_upper - limits.soft_zone, np.inf)

    def __call__(self, tau: np.ndarray, q: np.ndarray, v: np.ndarray, prev: np.ndarray,
                 elapsed: float) -> tuple[np.ndarray, np.ndarray]:
        """(filtered τ0, clamped mask or None when no joint is clamped);
        :class:`ncic.safety.FaultError` if τ0 is not finite."""
        if not self._rate and not (self._damp and ((q > self._hi).any() or (q < self._lo).any())):
            if (np.abs(tau) <= self._lim).all():  # NaN compares False: not here
                return tau, None
            if np.isfinite(tau).all():
                return np.clip(tau, -self._lim, self._lim), np.abs(tau) > self._lim
        key = round(float(elapsed), 12)
        layer = self._layers.get(key)
        if layer is None:
            layer = self._layers[key] = SafetyLayer(self.limits, key)
        layer.reset(prev)
        out = layer.filter_torque(tau, q, v)
        return clamp_actuator(out, layer.saturated | layer.rate_limited, self.tau_limit)


def clamp_actuator(tau: np.ndarray, clamped: np.ndarray, tau_limit: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The actuator's own saturation after the safety filter: (τ clipped, clamped | clipped)."""
    over = np.abs(tau) > tau_limit
    if over.any():
        return np.clip(tau, -tau_limit, tau_limit), clamped | over
    return tau.copy(), clamped.copy()


class ClosedLoopSim:
    """Steps a :class:`hal.sim.backend.SimWorld` by one loop period with the policy inside.

    ``step(first, tau_first, clamped_first, fade, dt)``: ``first`` is the tick's own affine
    torque, computed at the measured state; when that state is the plant's exactly (lockstep,
    no encoder quantisation, measured velocities) it is the first stage's torque, filtered by
    the tick (``tau_first``, ``clamped_first``), and the law is not evaluated again.
    """

    def __init__(self, world, policy: Policy, limits: SafetyLimits, dt: float) -> None:
        self.world = world
        self.policy = policy
        self.dt = dt
        self.filter = StageFilter(limits, dt, world.tau_limit)
        #: the actuators saturate somewhere below infinity (else the actuator clamp is skipped)
        self._actuator_limit = bool(np.isfinite(world.tau_limit).any())
        self.evaluations = 0  # law evaluations inside the integrator (the tick's own excluded)
        self._prev = np.zeros(limits.m)  # the last tick's filtered command
        self._obj_t: float | None = None
        self._obj: ObjectReading | None = None
        #: the compiled stages (ncic.sim_kernel), bound at the first step when they apply
        self._ck = None
        self._ck_tried = False
        #: the plant's AB2 history whose (v, θ̈) the compiled stages' X holds (ab2_continues)
        self._ab2_in_x = None

    def _objects(self, t: float) -> ObjectReading:
        """The exact objects at t (RK4's two midpoint stages share one time: one reading)."""
        if t != self._obj_t:
            self._obj, self._obj_t = self.world.objects_at(t), t
        return self._obj

    def reset(self, tau_prev: np.ndarray) -> None:
        """The command before the first tick (the safety layer's rate-limiter start). Binds and
        loads (on a cold cache: compiles) the compiled stages here, before the loop starts: a
        compile inside the first paced tick would stall it past the watchdog."""
        np.copyto(self._prev, tau_prev)
        if not self._ck_tried:
            self._bind_compiled()
        from ncic.kernel import compile_tick

        compile_tick()  # the policy's kernel, at every integrator stage
        if self._ck is not None:
            from ncic.sim_kernel import compile_stages

            compile_stages()

    def _bind_compiled(self) -> None:
        """The compiled stages (:mod:`ncic.sim_kernel`) for a policy that is a controller's own
        :meth:`ncic.controller.Controller.policy` and a plant without contact surfaces; the law's M
        and nle are used for the plant's when the two models give the same ones, bit for bit."""
        self._ck_tried = True
        from ncic.controller import Controller

        ctrl = getattr(self.policy, "__self__", None)
        w = self.world
        dyn, plant = w.dynamics, w.plant
        if (type(ctrl) is not Controller or getattr(self.policy, "__func__", None) is not Controller.policy
                or dyn.contact or ctrl._pk.I.size == 0 or plant.model.nq != plant.model.nv
                or ctrl.m != plant.model.nv):
            return
        import pinocchio as pin

        from ncic.sim_kernel import ClosedLoopKernel

        lm, pm = ctrl._pk.model, dyn.model
        ld, pd = lm.createData(), pm.createData()
        rng = np.random.default_rng(0)
        shared = True
        for _ in range(2):  # the same M and nle at a random state: the same model
            q, v = rng.uniform(-1, 1, pm.nv), rng.uniform(-1, 1, pm.nv)
            pin.computeAllTerms(lm, ld, q, v)
            pin.computeAllTerms(pm, pd, q, v)
            shared = shared and np.array_equal(ld.M, pd.M) and np.array_equal(ld.nle, pd.nle)
        self._shared = shared
        self._shared_tick = shared and ctrl._joint_est is None  # the tick's Pinocchio ran at the plant's state
        self._ctrl = ctrl
        self._ck = ClosedLoopKernel(ctrl.m, self.filter.limits, self.dt, w.tau_limit, dyn.damping, dyn.data, ctrl._tk,
                                    ctrl._pk, plant.integrator)
        self._f0 = np.zeros(3)
        from ncic.sim_kernel import RK4

        self._integ = int(self._ck.SI[1])
        self._stages = range(4 if self._integ == RK4 else 1)
        from ncic import kernel, sim_kernel

        assert kernel.N_SLOTS == N_SLOTS and sim_kernel.MS_PLANT == _MS_PLANT and sim_kernel.AB2 == _AB2
        global _begin, _stage, _tick
        from ncic.kernel import tick as _tick
        from ncic.sim_kernel import cl_begin as _begin
        from ncic.sim_kernel import cl_stage as _stage

    def _law_at(self, ctrl, pk, t: float, q: np.ndarray, v: np.ndarray, objects: ObjectReading, fade: float) -> int:
        """= ``ctrl.policy(t, q, v, objects, 0, fade)`` (no contact surface: F_ext = 0) without
        building its result: the law's affine torque stays in the policy kernel's slot, returned."""
        pos, vel, acc = objects.positions, objects.velocities, objects.accelerations
        if vel is None or acc is None:
            vel = acc = np.zeros_like(pos)
        ctrl._model_pass(pk, t, q, v, objects)
        j = pk.slot + 1
        if j == N_SLOTS:
            j = 0
        pk.slot = j
        valid = objects.valid
        if type(valid) is not np.ndarray or valid.dtype != np.bool_:
            valid = np.asarray(valid, dtype=bool)
        if not _tick(t, q, v, pos, vel, acc, valid, self._f0, fade, ctrl.manipulability_min, j, 0.0, pk.iaddr):
            raise np.linalg.LinAlgError("control law: M or J M^-1 J^T is not positive definite")
        ctrl._pcmds[j].t = t
        return j

    def ab2_continues(self, t: float, h: float) -> bool:
        """Whether the AB2 step at ``t`` (width ``h``) continues the plant's previous one
        (``plant._ab2_prev`` = (t − h, v, θ̈)); its (v, θ̈) are then the compiled stage's X[vold],
        X[aold] — copied there unless the previous step was a compiled one, which left them."""
        prev = self.world.plant._ab2_prev
        if prev is None or abs(t - h - prev[0]) > 1e-12 * max(1.0, abs(t)):
            return False
        if prev is not self._ab2_in_x:
            vw = self._ck.views
            vw["vold"][:] = prev[1]
            vw["aold"][:] = prev[2]
        return True

    def _step_compiled(self, ck, first: AffineTorque | None, tau_first: np.ndarray, clamped_first: np.ndarray,
                       fade: float, dt: float) -> None:
        """:meth:`step` with the compiled stages (same stages, same order, same arithmetic)."""
        w = self.world
        plant = w.plant
        t_k = plant.t
        ctrl = self._ctrl
        tk_slot = ctrl._tk.slot
        reuse = first is not None and w.exact_state and first.t == t_k and first is ctrl._affs[tk_slot]
        saddr = ck.saddr
        vw = ck.views
        vw["prev"][:] = self._prev
        _begin(plant.q, plant.v, tau_first, clamped_first, t_k, self.dt, saddr)
        substeps = plant.substeps
        h = dt / substeps
        integ = self._integ
        qs, vs = ck.q_stage, ck.v_stage
        pd, pmodel = w.dynamics.data, w.dynamics.model
        ms_stage = _MS_POLICY if self._shared else _MS_PLANT
        pk = ctrl._pk
        law_at, objects_at = self._law_at, self._objects
        t = t_k
        first_stage = reuse
        a1 = None
        for sub in range(substeps):
            use_prev = False
            if integ == _AB2:
                use_prev = self.ab2_continues(t, h)
                v_before = plant.v if sub == 0 else vw["v0"].copy()
            for k in self._stages:
                ts = t + _C[k] * h if k else t
                if first_stage:
                    first_stage = False
                    src, slot = _SRC_FIRST, tk_slot
                    msrc = _MS_TICK if self._shared_tick else _MS_PLANT
                else:
                    self.evaluations += 1
                    src, slot = _SRC_POLICY, law_at(ctrl, pk, ts, qs, vs, objects_at(ts), fade)
                    msrc = ms_stage
                if msrc == _MS_PLANT:
                    _cat(pmodel, pd, qs, vs)
                r = _stage(k, h, ts, src, slot, msrc, use_prev, saddr)
                if r != 0:
                    if r == _E_NONFINITE:
                        raise HalError("sim: the law returned a non-finite torque inside the integrator")
                    raise np.linalg.LinAlgError("singular matrix (closed-loop solve)")
                if k == 0 and sub == substeps - 1 or integ == _AB2:
                    a1 = vw["a1"].copy()
            if integ == _AB2:
                plant._ab2_prev = self._ab2_in_x = (t, np.array(v_before, dtype=float), a1)
            t = t + h
        plant.last_qdd = a1
        plant.q = vw["q0"].copy()
        plant.v = vw["v0"].copy()
        plant.t = t
        tf = vw["tau_first"].copy()
        np.copyto(self._prev, tf)
        w.stepped(tf)

    def step(self, first: AffineTorque | None, tau_first: np.ndarray, clamped_first: np.ndarray,
             fade: float, dt: float) -> None:
        if not self._ck_tried:
            self._bind_compiled()
        ck = self._ck
        if ck is not None:
            return self._step_compiled(ck, first, tau_first, clamped_first, fade, dt)
        w = self.world
        plant, dyn = w.plant, w.dynamics
        ee = dyn.contact
        t_k = plant.t
        reuse = first is not None and w.exact_state and first.t == t_k
        stage1 = [reuse]
        tau_lim = w.tau_limit
        if self._actuator_limit:
            tau_first, clamped_first = clamp_actuator(tau_first, clamped_first, tau_lim)

        def acc(t: float, q: np.ndarray, v: np.ndarray) -> np.ndarray:
            pt = dyn.terms(q, v, ee=ee)
            if stage1[0]:
                stage1[0] = False
                a, tau, clamped = first, tau_first, clamped_first
            else:
                self.evaluations += 1
                a = self.policy(t, q, v, self._objects(t), dyn.normal_force0(pt), fade)
                # the slew bound from the tick's command, or (a stage at the tick's own time) from
                # the previous tick's, as the tick's filter does
                elapsed = t - t_k
                prev = tau_first if elapsed > 0.0 else self._prev
                try:
                    tau, clamped = self.filter(np.asarray(a.tau, dtype=float), q, v, prev,
                                               elapsed if elapsed > 0.0 else self.dt)
                except FaultError:
                    raise HalError("sim: the law returned a non-finite torque inside the integrator") from None
            T, S = a.d_tau_d_qdd, a.d_tau_d_fext
            if clamped is not None and clamped.any():  # a clamped joint's torque is constant: no θ̈ or F in its row
                T = T.copy()
                S = S.copy()
                T[clamped] = 0.0
                S[clamped] = 0.0
            return dyn.solve(pt, tau, T, S, a.f_used)

        plant.step_policy(acc, dt)
        np.copyto(self._prev, tau_first)
        w.stepped(tau_first)
