"""Safety layer between the control law and the HAL: pure numpy, preallocated, no I/O.

Per tick (the safety stage of :class:`ncic.tick.TickPipeline`)::

    fault = layer.check_state(q, dq, ddq_est, t=t)      # None, or a Fault value
    if fault: -> safe stop
    fo = layer.object_fade(t, last_valid_stamp)         # multiply the virtual forces by it
    try:
        tau_cmd = layer.filter_torque(tau, q, dq, t=t)  # soft-limit damping, rate limit, saturation
    except FaultError as e: -> safe stop with e.fault   # NaN/inf: never a torque from NaN
    layer.saturated                                     # (m,) bool, this tick

Faults are values (:class:`Fault`), never a stack trace for the user; the only exception
raised on the hot path is :class:`FaultError` from :meth:`SafetyLayer.filter_torque`, so a
torque computed from NaN can never reach the drives by forgetting a check.

Near a singularity the operational-space inverse ``Mx = (J M⁻¹ Jᵀ)⁻¹`` (docs/paper.md §0, §5)
blows up; :func:`regularised_inverse` bounds it (damped least squares on the small SPD matrix).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ncic.impedance import manipulability
from ncic.kernel import address as _address
from ncic.kernel import safety_check_addr as _safety_check
from ncic.kernel import safety_filter_addr as _safety_filter
from ncic.kernel import safety_state

__all__ = [
    "Fault",
    "FaultError",
    "FlightRecorder",
    "ObjectFade",
    "SafeStop",
    "SafetyLayer",
    "SafetyLimits",
    "manipulability",
    "regularised_inverse",
]

FAULT_KINDS = ("nan", "joint_limit", "velocity_limit", "overrun", "stall", "sensor", "hal")


@dataclass(frozen=True)
class Fault:
    """A fault the loop answers with a safe stop. ``kind`` one of :data:`FAULT_KINDS`;
    ``reason`` one line for the user and the ``/events`` record; ``t`` controller time [s];
    ``joint`` the joint index (0-based) when one joint is at fault."""

    kind: str
    reason: str
    t: float = 0.0
    joint: int | None = None


class FaultError(RuntimeError):
    """Raised where returning a value would risk commanding a bad torque; carries the Fault."""

    def __init__(self, fault: Fault):
        super().__init__(fault.reason)
        self.fault = fault


def _vec(name: str, x, m: int | None) -> np.ndarray:
    a = np.array(x, dtype=np.float64).reshape(-1) if np.ndim(x) else np.array([float(x)])
    if m is not None:
        if a.size == 1 and m > 1:
            a = np.full(m, a[0])
        if a.shape != (m,):
            raise ValueError(f"{name}: expected {m} values, got {a.size}")
    return a


@dataclass(kw_only=True)
class SafetyLimits:
    """Joint-space limits, all SI. Scalars broadcast to every joint; arrays are (m,).

    ``tau_max`` [N m] saturation; ``tau_rate_max`` [N m/s] slew limit (``None`` = off);
    ``q_lower``/``q_upper`` [rad] hard limits (beyond ⇒ Fault); ``soft_zone`` [rad] width of
    the damping band inside each hard limit (0 = off); ``soft_damping`` [N m s/rad];
    ``dq_max`` [rad/s] (beyond ⇒ Fault); ``ddq_max`` [rad/s²] (``None`` = only a NaN check);
    ``object_timeout_s`` / ``fade_s`` object data freshness (see :class:`ObjectFade`);
    ``manipulability_min`` threshold on ``sqrt(det(J Jᵀ))`` below which the controller
    regularises the operational space (:func:`ncic.impedance.operational_space`; the controller
    takes ``safety.manipulability_min`` from the config, ``ncic check`` lists it here);
    ``task_inertia_max`` [kg] largest task-space inertia the operational-space inverse may
    produce (``None`` = no regularisation), see :meth:`SafetyLayer.task_inertia`.

    Every limit with a ``safety.*`` key is required: :func:`ncic.resolve.safety_limits` builds
    them from the run config, whose schema holds the one default of each.
    """

    tau_max: np.ndarray
    q_lower: np.ndarray
    q_upper: np.ndarray
    dq_max: np.ndarray
    tau_rate_max: np.ndarray | None
    soft_zone: np.ndarray | float
    soft_damping: np.ndarray | float
    ddq_max: np.ndarray | None
    object_timeout_s: float
    fade_s: float
    manipulability_min: float
    task_inertia_max: float | None = None

    def __post_init__(self) -> None:
        self.tau_max = _vec("tau_max", self.tau_max, None)
        m = self.tau_max.size
        self.q_lower = _vec("q_lower", self.q_lower, m)
        self.q_upper = _vec("q_upper", self.q_upper, m)
        self.dq_max = _vec("dq_max", self.dq_max, m)
        self.soft_zone = _vec("soft_zone", self.soft_zone, m)
        self.soft_damping = _vec("soft_damping", self.soft_damping, m)
        if self.tau_rate_max is not None:
            self.tau_rate_max = _vec("tau_rate_max", self.tau_rate_max, m)
            if not np.all(self.tau_rate_max > 0):
                raise ValueError("tau_rate_max: must be > 0")
        if self.ddq_max is not None:
            self.ddq_max = _vec("ddq_max", self.ddq_max, m)
            if not np.all(self.ddq_max > 0):
                raise ValueError("ddq_max: must be > 0")
        if not np.all(self.tau_max > 0):
            raise ValueError("tau_max: must be > 0")
        if not np.all(self.dq_max > 0):
            raise ValueError("dq_max: must be > 0")
        if not np.all(self.q_lower < self.q_upper):
            raise ValueError("q_lower/q_upper: need q_lower < q_upper for every joint")
        if not np.all(self.soft_zone >= 0) or np.any(2 * self.soft_zone > self.q_upper - self.q_lower):
            raise ValueError("soft_zone: must be >= 0 and at most half the joint range")
        if not np.all(self.soft_damping >= 0):
            raise ValueError("soft_damping: must be >= 0")
        if not self.object_timeout_s >= 0 or not self.fade_s >= 0:
            raise ValueError("object_timeout_s/fade_s: must be >= 0")
        if self.task_inertia_max is not None and not self.task_inertia_max > 0:
            raise ValueError("task_inertia_max: must be > 0")

    @property
    def m(self) -> int:
        return self.tau_max.size


# --------------------------------------------------------------------------------------------
# singularity helpers
# --------------------------------------------------------------------------------------------
def regularised_inverse(A: np.ndarray, sigma_min: float) -> tuple[np.ndarray, bool]:
    """Inverse of a small SPD matrix, bounded near singularity (damped least squares).

    ``A`` is typically ``J M⁻¹ Jᵀ`` (l×l, the inverse task-space inertia, docs/paper.md §0);
    ``A⁻¹ = Mx``. With the eigen-decomposition ``A = U diag(s) Uᵀ``::

        g(s) = 1/s                        if s >= sigma_min     (exact)
        g(s) = s / (s² + λ²),  λ² = sigma_min² − s²  = s / sigma_min²   if s < sigma_min
        A_inv = U diag(g(s)) Uᵀ

    i.e. damped least squares per direction with a damping that grows from 0 at the
    threshold to ``sigma_min`` at the singularity (the Nakamura/Chiaverini variable damping with
    λ_max = sigma_min). ``g`` is continuous at the threshold and ``g(s) <= 1/sigma_min``, so
    ``||A_inv||₂ <= 1/sigma_min``; directions with ``s >= sigma_min`` are inverted exactly.
    For ``A = J M⁻¹ Jᵀ``, ``1/sigma_min`` is the largest task-space inertia [kg] the law may
    use. ``sigma_min <= 0`` gives the plain inverse (which fails on a singular A).

    Returns ``(A_inv, regularised)``; ``regularised`` is True when some ``s < sigma_min``.
    """
    A = np.asarray(A, dtype=np.float64)
    if sigma_min <= 0.0:
        return np.linalg.inv(A), False
    As = 0.5 * (A + A.T)  # eigh wants exact symmetry; A is SPD up to round-off
    s, U = np.linalg.eigh(As)
    if s[0] >= sigma_min:
        return (U / s) @ U.T, False
    s = np.maximum(s, 0.0)  # round-off can make a singular SPD matrix slightly indefinite
    g = np.where(s >= sigma_min, 1.0 / np.maximum(s, sigma_min), s / (sigma_min * sigma_min))
    return (U * g) @ U.T, True


# --------------------------------------------------------------------------------------------
# object data freshness
# --------------------------------------------------------------------------------------------
class ObjectFade:
    """Scale factor for the virtual forces of one object source: 1 while fresh, ramps to 0.

    With ``age = t − last_valid_stamp``: the target is 1 for ``age <= timeout_s`` and
    ``max(0, 1 − (age − timeout_s)/fade_s)`` after (a step to 0 if ``fade_s == 0``; 0 when
    nothing valid was ever seen, ``last_valid_stamp`` None or NaN). When the data comes back
    the factor ramps *up* at the same rate ``1/fade_s`` instead of jumping, so the force never
    jumps in either direction: ``|Δfade| <= Δt / fade_s`` per call. The first call takes the
    target as is (nothing to be continuous with).
    """

    def __init__(self, timeout_s: float, fade_s: float):
        self.timeout_s = float(timeout_s)
        self.fade_s = float(fade_s)
        self.value: float | None = None
        self._t_prev = 0.0

    def target(self, t: float, last_valid_stamp: float | None) -> float:
        if last_valid_stamp is None or last_valid_stamp != last_valid_stamp:  # None or NaN
            return 0.0
        age = t - last_valid_stamp
        if age <= self.timeout_s:
            return 1.0
        if self.fade_s <= 0.0:
            return 0.0
        return max(0.0, 1.0 - (age - self.timeout_s) / self.fade_s)

    def __call__(self, t: float, last_valid_stamp: float | None) -> float:
        # = self.target(t, last_valid_stamp), inlined for the fresh case (once per tick)
        if last_valid_stamp is not None and t - last_valid_stamp <= self.timeout_s:
            tgt = 1.0
        else:
            tgt = self.target(t, last_valid_stamp)
        v = self.value
        if v is None or tgt <= v:
            v = tgt  # fading out follows the (continuous) target ramp
        else:  # fading back in: rate-limited
            step = (t - self._t_prev) / self.fade_s if self.fade_s > 0.0 else 1.0
            v = min(tgt, v + max(step, 0.0))
        self.value = v
        self._t_prev = t
        return v

    def reset(self) -> None:
        self.value = None


# --------------------------------------------------------------------------------------------
# the layer
# --------------------------------------------------------------------------------------------
class SafetyLayer:
    """State checks and torque filtering for ``m`` joints at period ``dt`` [s].

    ``joint_names`` label faults (default ``j1 … jm``, 1-based as the paper's θ_1…θ_m).
    After each :meth:`filter_torque`: ``saturated`` (m,) bool — the rate-limited torque exceeded
    ``tau_max`` on that joint; ``rate_limited`` (m,) bool; ``saturation_ticks`` (m,) int
    running count (saturation time = ticks·dt); ``soft_damping_active`` (m,) bool.
    """

    def __init__(self, limits: SafetyLimits, dt: float,
                 joint_names: list[str] | tuple[str, ...] | None = None):
        if not dt > 0:
            raise ValueError(f"dt must be > 0, got {dt}")
        self.limits = limits
        self.dt = float(dt)
        m = limits.m
        self.m = m
        if joint_names is None:
            joint_names = [f"j{i + 1}" for i in range(m)]
        self.joint_names = tuple(joint_names)
        if len(self.joint_names) != m:
            raise ValueError(f"joint_names: expected {m} names, got {len(self.joint_names)}")
        self._lo_soft = limits.q_lower + limits.soft_zone
        self._hi_soft = limits.q_upper - limits.soft_zone
        with np.errstate(divide="ignore"):
            self._inv_zone = np.where(limits.soft_zone > 0, 1.0 / limits.soft_zone, 0.0)
        self._dtau_max = None if limits.tau_rate_max is None else limits.tau_rate_max * self.dt
        # compiled per-tick path (ncic.kernel.safety_filter / safety_check): parameters and state
        # in one float array F (its prev/out parts are _prev/_out), flags in one bool array B
        F = safety_state(m)
        self._F = F
        F[1] = float(bool(np.any((limits.soft_zone > 0) & (limits.soft_damping > 0))))
        F[2] = float(limits.tau_rate_max is not None)
        F[3:3 + m] = self._hi_soft
        F[3 + m:3 + 2 * m] = self._lo_soft
        F[3 + 2 * m:3 + 3 * m] = self._inv_zone
        F[3 + 3 * m:3 + 4 * m] = limits.soft_damping
        F[3 + 4 * m:3 + 5 * m] = 0.0 if self._dtau_max is None else self._dtau_max
        F[3 + 5 * m:3 + 6 * m] = limits.tau_max
        self._prev = F[3 + 6 * m:3 + 7 * m]
        self._out = F[3 + 7 * m:3 + 8 * m]
        self._w = np.zeros(m)
        self._w2 = np.zeros(m)
        self._B = np.zeros((3, m), dtype=bool)
        self.saturated = self._B[0]
        self.rate_limited = self._B[1]
        self.soft_damping_active = self._B[2]
        self.saturation_ticks = np.zeros(m, dtype=np.int64)
        self._shape = (m,)
        self.regularised = False
        self._fade = ObjectFade(limits.object_timeout_s, limits.fade_s)
        # fast-path buffers: each check writes a margin (> 0 = violated) into a view of one
        # stacked array, and a single max() decides; NaN/inf anywhere makes the max NaN/inf
        self._chk = np.zeros(4 * m)
        self._chk_v = tuple(self._chk[i * m:(i + 1) * m] for i in range(4))
        self._pre = np.zeros(m)
        self._chk3 = self._chk[:3 * m]
        self._neg_tau_max = -limits.tau_max
        self._neg_dtau_max = None if self._dtau_max is None else -self._dtau_max
        self._w3 = np.zeros(m)
        self._b1 = np.zeros(m, dtype=bool)
        self._ddq_lim = limits.ddq_max if limits.ddq_max is not None else np.full(m, np.finfo(np.float64).max)
        self._damp_on = bool(np.any((limits.soft_zone > 0) & (limits.soft_damping > 0)))
        self._C = np.ascontiguousarray(np.stack([limits.q_upper, limits.q_lower, limits.dq_max, self._ddq_lim]))
        # the compiled calls get the state arrays by address (fewer array arguments: cheaper calls)
        self._addr = (_address(self._F), self._F.size, _address(self._B), _address(self.saturation_ticks))
        self._caddr = _address(self._C)
        #: :meth:`filter_torque`'s compiled state by address, for a kernel that runs the filter
        #: right after the control tick's kernel (``Controller.step``) or inside it (``tick_loop``)
        self.kernel_filter = self._addr
        # load (or, once, compile) the compiled paths now, not in the loop: on scratch state
        z = np.zeros(m)
        _safety_check(z, z, z, False, self._caddr, m)
        F2, B2, T2 = self._F.copy(), np.zeros((3, m), dtype=bool), np.zeros(m, dtype=np.int64)
        _safety_filter(z, z, z, _address(F2), F2.size, _address(B2), _address(T2))

    # ---- state -------------------------------------------------------------------------
    def check_state(self, q: np.ndarray, dq: np.ndarray, ddq_est: np.ndarray | None = None,
                    t: float = 0.0) -> Fault | None:
        """NaN/inf in q, dq or ddq_est ⇒ Fault("nan"); q outside [q_lower, q_upper] ⇒
        Fault("joint_limit") naming the joint; |dq| > dq_max (or |ddq| > ddq_max) ⇒
        Fault("velocity_limit"). Returns the first fault found (in that order) or None.

        Fast path compiled (:func:`ncic.kernel.safety_check`): every margin ``<= 0``; only when one
        is not (a violation, NaN or inf) are the checks redone one by one for the message.
        """
        sh = self._shape
        try:
            if q.shape == sh and dq.shape == sh:
                if ddq_est is None:
                    if _safety_check(q, dq, q, False, self._caddr, self.m) == 0:
                        return None
                elif ddq_est.shape == sh and _safety_check(q, dq, ddq_est, True, self._caddr, self.m) == 0:
                    return None
        except AttributeError:  # not arrays: the numpy path
            pass
        return self.check_state_reference(q, dq, ddq_est, t)

    def check_state_reference(self, q: np.ndarray, dq: np.ndarray, ddq_est: np.ndarray | None = None,
                              t: float = 0.0) -> Fault | None:
        """:meth:`check_state` in numpy (the oracle of the compiled fast path)."""
        lim = self.limits
        shape = self._chk_v[0].shape
        if q.shape != shape or dq.shape != shape or (ddq_est is not None and ddq_est.shape != shape):
            # a (1,) array would broadcast through the fast path below: name it instead
            return self._diagnose_state(q, dq, ddq_est, t)
        try:
            v0, v1, v2, v3 = self._chk_v
            np.subtract(q, lim.q_upper, out=v0)
            np.subtract(lim.q_lower, q, out=v1)
            np.abs(dq, out=v2)
            v2 -= lim.dq_max
            if ddq_est is None:
                v3.fill(0.0)
            else:  # without ddq_max the bound is the largest float: only NaN/inf exceed it
                np.abs(ddq_est, out=v3)
                v3 -= self._ddq_lim
            if self._chk.max() <= 0.0:
                return None
        except ValueError:  # e.g. a non-numeric reading: the slow path names it
            pass
        return self._diagnose_state(q, dq, ddq_est, t)

    def _diagnose_state(self, q: np.ndarray, dq: np.ndarray, ddq_est: np.ndarray | None,
                        t: float) -> Fault | None:
        lim = self.limits
        for name, x in (("q", q), ("dq", dq), ("ddq", ddq_est)):
            if x is None:
                continue
            if x.shape != (self.m,):
                return Fault("sensor", f"{name} has shape {x.shape}, expected ({self.m},)", t)
            if not np.isfinite(x).all():
                j = int(np.flatnonzero(~np.isfinite(x))[0])
                return Fault("nan", f"joint {self.joint_names[j]} {name} is {x[j]} (not finite)", t, j)
        over = q > lim.q_upper
        under = q < lim.q_lower
        if over.any() or under.any():
            j = int(np.flatnonzero(over | under)[0])
            bound = lim.q_upper[j] if over[j] else lim.q_lower[j]
            return Fault("joint_limit", f"joint {self.joint_names[j]} position {q[j]:.4f} rad beyond hard "
                                        f"limit {bound:.4f}", t, j)
        fast = np.abs(dq) > lim.dq_max
        if fast.any():
            j = int(np.flatnonzero(fast)[0])
            return Fault("velocity_limit", f"joint {self.joint_names[j]} velocity {dq[j]:.2f} rad/s beyond "
                                           f"limit {lim.dq_max[j]:.2f}", t, j)
        if ddq_est is not None and lim.ddq_max is not None:
            hard = np.abs(ddq_est) > lim.ddq_max
            if hard.any():
                j = int(np.flatnonzero(hard)[0])
                return Fault("velocity_limit", f"joint {self.joint_names[j]} acceleration {ddq_est[j]:.1f} "
                                               f"rad/s^2 beyond limit {lim.ddq_max[j]:.1f}", t, j)
        return None

    # ---- torque ------------------------------------------------------------------------
    def filter_torque(self, tau: np.ndarray, q: np.ndarray, dq: np.ndarray, t: float = 0.0) -> np.ndarray:
        """Make the law's torque safe to send. Raises :class:`FaultError` (kind "nan") if tau, q
        or dq is not finite — so a torque computed from NaN is never returned.

        1. soft-limit damping: inside the band of width ``soft_zone`` next to a hard limit and
           moving towards it, ``τ += −b·q̇·ρ`` with ``ρ`` rising linearly from 0 at the band's
           inner edge to 1 at the limit (no torque jump entering the band, no damping moving away);
        2. rate limit: ``|τ − τ_prev| <= tau_rate_max·dt`` (τ_prev = previous returned command,
           zero after construction / :meth:`reset`);
        3. saturation to ``±tau_max``; ``self.saturated`` records where it clipped.

        Returns an internal buffer, valid until the next call (copy it to keep it). Compiled
        (:func:`ncic.kernel.safety_filter`); :meth:`filter_torque_reference` is the numpy oracle.
        """
        sh = self._shape
        try:
            if tau.shape == sh and q.shape == sh and dq.shape == sh and _safety_filter(tau, q, dq, *self._addr) == 0:
                return self._out
        except AttributeError:  # not arrays: the numpy path names the problem
            pass
        return self.filter_torque_reference(tau, q, dq, t)

    def filter_torque_reference(self, tau: np.ndarray, q: np.ndarray, dq: np.ndarray, t: float = 0.0) -> np.ndarray:
        """:meth:`filter_torque` in numpy (the oracle of the compiled path; also its slow path:
        shape errors and non-finite inputs raise :class:`FaultError` here)."""
        m = self.m
        if tau.shape != (m,) or q.shape != (m,) or dq.shape != (m,):
            bad = next(n for n, x in (("tau", tau), ("q", q), ("dq", dq)) if x.shape != (m,))
            raise FaultError(Fault("sensor", f"{bad} has shape {dict(tau=tau, q=q, dq=dq)[bad].shape}, "
                                             f"expected ({m},)", t))
        v0, v1, v2, _ = self._chk_v
        np.abs(tau, out=v0)
        np.abs(q, out=v1)
        np.abs(dq, out=v2)
        if not math.isfinite(float(self._chk3.max())):  # max propagates NaN; no overflow possible
            for name, x in (("tau", tau), ("q", q), ("dq", dq)):
                if not np.isfinite(x).all():
                    j = int(np.flatnonzero(~np.isfinite(x))[0])
                    raise FaultError(Fault("nan", f"joint {self.joint_names[j]} {name} is {x[j]} (not finite); "
                                                  "torque refused", t, j))
        lim = self.limits
        out, w, w2 = self._out, self._w, self._w2
        np.copyto(out, tau)
        # 1. soft zone: depth into either band (> 0 inside); skip the rest when no joint is in one
        if self._damp_on:
            np.subtract(q, self._hi_soft, out=w)
            np.subtract(self._lo_soft, q, out=w2)
            np.maximum(w, w2, out=w2)
            if w2.max() > 0.0:
                self._soft_damping(q, dq)
            else:
                self.soft_damping_active.fill(False)
        # 2. rate limit relative to the previous command
        if self._dtau_max is not None:
            np.subtract(out, self._prev, out=w)
            np.copyto(w2, w)
            np.minimum(w, self._dtau_max, out=w)
            np.maximum(w, self._neg_dtau_max, out=w)
            np.not_equal(w, w2, out=self.rate_limited)
            np.add(self._prev, w, out=out)
        # 3. saturation
        pre = self._pre
        np.copyto(pre, out)
        np.minimum(out, lim.tau_max, out=out)
        np.maximum(out, self._neg_tau_max, out=out)
        np.not_equal(out, pre, out=self.saturated)
        self.saturation_ticks += self.saturated
        np.copyto(self._prev, out)
        return out

    def _soft_damping(self, q: np.ndarray, dq: np.ndarray) -> None:
        """``out −= b·q̇·ρ`` with ρ ∈ [0, 1] the normalised depth into the band, towards the limit only."""
        lim, out, w, w2, b1 = self.limits, self._out, self._w, self._w3, self._b1
        np.subtract(q, self._hi_soft, out=w)          # > 0 inside the upper band
        w *= self._inv_zone
        np.minimum(w, 1.0, out=w)
        np.maximum(w, 0.0, out=w)
        np.greater(dq, 0.0, out=b1)
        w *= b1
        np.subtract(self._lo_soft, q, out=w2)         # > 0 inside the lower band
        w2 *= self._inv_zone
        np.minimum(w2, 1.0, out=w2)
        np.maximum(w2, 0.0, out=w2)
        np.less(dq, 0.0, out=b1)
        w2 *= b1
        w += w2                                       # bands are disjoint (soft_zone <= range/2)
        np.greater(w, 0.0, out=self.soft_damping_active)
        w *= lim.soft_damping
        w *= dq
        out -= w

    def reset(self, tau_prev: np.ndarray | None = None) -> None:
        """Set the rate limiter's previous command (e.g. the drives' torque at activation)."""
        if tau_prev is None:
            self._prev[:] = 0.0
        else:
            np.clip(tau_prev, -self.limits.tau_max, self.limits.tau_max, out=self._prev)

    # ---- objects and task inertia ------------------------------------------------------
    def object_fade(self, t: float, last_valid_stamp: float | None) -> float:
        """Scale for the virtual forces (see :class:`ObjectFade`): 1 fresh, then → 0 over fade_s."""
        return self._fade(t, last_valid_stamp)

    def task_inertia(self, A: np.ndarray) -> np.ndarray:
        """``Mx = A⁻¹`` for ``A = J M⁻¹ Jᵀ``, eigenvalues capped at ``task_inertia_max`` via
        :func:`regularised_inverse`; sets ``self.regularised``."""
        tim = self.limits.task_inertia_max
        Mx, self.regularised = regularised_inverse(A, 0.0 if tim is None else 1.0 / tim)
        return Mx


# --------------------------------------------------------------------------------------------
# safe stop
# --------------------------------------------------------------------------------------------
class SafeStop:
    """The defined safe stop: for ``duration_s`` after :meth:`trigger` the command is zero task
    torque plus joint damping ``τ = −b·q̇`` saturated to ``±tau_max``; when :meth:`done` the
    caller disables the drives.

    For a joint of inertia ``I`` the velocity then decays as ``q̇(t) = q̇₀·exp(−b t / I)``
    (while unsaturated); pick ``duration_s`` a few time constants ``I/b``.
    """

    def __init__(self, damping: np.ndarray | float, tau_max: np.ndarray | float, duration_s: float,
                 m: int | None = None):
        tm = np.atleast_1d(np.asarray(tau_max, dtype=np.float64))
        n = m if m is not None else max(tm.size, np.atleast_1d(damping).size)
        self.b = _vec("damping", damping, n)
        self.tau_max = _vec("tau_max", tau_max, n)
        if not np.all(self.b >= 0) or not np.all(self.tau_max > 0) or not duration_s >= 0:
            raise ValueError("SafeStop: need damping >= 0, tau_max > 0, duration_s >= 0")
        self.duration_s = float(duration_s)
        self.t_trigger: float | None = None
        self.reason: str = ""
        self._out = np.zeros(n)

    @property
    def triggered(self) -> bool:
        return self.t_trigger is not None

    def trigger(self, t: float, reason: str = "") -> None:
        """Start the stop at time ``t``; a second trigger keeps the first time and reason."""
        if self.t_trigger is None:
            self.t_trigger = float(t)
            self.reason = reason

    def torque(self, dq: np.ndarray) -> np.ndarray:
        """``clip(−b·q̇, ±tau_max)``; a non-finite q̇ component gives 0 on that joint (never NaN).
        Returns an internal buffer."""
        out = self._out
        np.multiply(self.b, dq, out=out)
        np.negative(out, out=out)
        out[~np.isfinite(out)] = 0.0
        np.clip(out, -self.tau_max, self.tau_max, out=out)
        return out

    def done(self, t: float) -> bool:
        return self.t_trigger is not None and t - self.t_trigger >= self.duration_s


# --------------------------------------------------------------------------------------------
# flight recorder
# --------------------------------------------------------------------------------------------
@dataclass
class FlightRecorder:
    """Ring buffer of the last ``n_ticks`` ticks: ``t`` plus named fields of fixed width.

    ``FlightRecorder(2000, {"q": 7, "dq": 7, "tau": 7})``; ``push(t, q=..., dq=..., tau=...)``
    copies into preallocated rows (a field not given is stored as NaN, so no stale row is
    ever dumped as current); ``dump()`` returns plain lists, oldest first, for the ``/events``
    fault record.
    """

    n_ticks: int
    fields: dict[str, int]
    _t: np.ndarray = field(init=False, repr=False)
    _data: dict[str, np.ndarray] = field(init=False, repr=False)
    _count: int = field(init=False, default=0)

    def __post_init__(self) -> None:
        if self.n_ticks < 1:
            raise ValueError("n_ticks must be >= 1")
        if "t" in self.fields:
            raise ValueError("'t' is the time column; pick another field name")
        self._t = np.full(self.n_ticks, np.nan)
        self._data = {k: np.full((self.n_ticks, int(w)), np.nan) for k, w in self.fields.items()}

    def __len__(self) -> int:
        return min(self._count, self.n_ticks)

    def push(self, t: float, **arrays: np.ndarray) -> None:
        if not arrays.keys() <= self._data.keys():
            raise KeyError(f"FlightRecorder: unknown field(s) {sorted(set(arrays) - set(self._data))}")
        i = self._count % self.n_ticks
        self._t[i] = t
        for k, buf in self._data.items():
            x = arrays.get(k)
            if x is None:
                buf[i] = np.nan
            else:
                buf[i] = x
        self._count += 1

    def dump(self) -> dict[str, list]:
        n = len(self)
        start = self._count % self.n_ticks if self._count > self.n_ticks else 0
        idx = (np.arange(n) + start) % self.n_ticks
        out: dict[str, list] = {"t": self._t[idx].tolist()}
        for k, buf in self._data.items():
            out[k] = buf[idx].tolist()
        return out
