"""The whole control tick in one compiled call: state check, fade, estimators, law, safety filter.

:func:`ncic.kernel.tick` is the law after the Pinocchio calls. Around it, a tick of
:class:`ncic.tick.TickPipeline` also checks the measured state (:meth:`ncic.safety.SafetyLayer.
check_state`), computes the fade factor of the virtual forces (:class:`ncic.safety.ObjectFade`),
updates the joint estimator (:class:`ncic.filters.JointEstimator`) and filters the torque
(:meth:`ncic.safety.SafetyLayer.filter_torque`). Each of those is a few arithmetic operations on
m-vectors, but as separate Python calls they cost more than the law itself (one numba dispatch
≈ 0.3 µs + 0.1 µs per array argument, plus the Python around it). :func:`tick_loop` does them
all in one call, in the pipeline's order:

1. the state check on (θ, θ̇ measured, θ̈ of the previous tick): any violation or NaN returns
   :data:`R_STATE` before anything advances (the caller names the fault with the numpy path);
2. the joint FIR (3f3 θ̇ and the 3f3 cascade θ̈) on θ;
3. the fade: target 1 while ``t − last_valid_stamp ≤ timeout``, a ramp to 0 over ``fade_s``
   after, rate-limited back up (same arithmetic as ObjectFade);
4. the law (:func:`ncic.kernel.tick`, which also runs the FIR object estimator bound to it);
5. the safety filter on the law's τ with the *measured* θ̇; its output is copied into a ring of
   :data:`ncic.kernel.N_SLOTS` torques, so a returned torque stays valid for N_SLOTS − 1 ticks.

When the joint FIR is on, θ̇ for Pinocchio comes out of step 2, so the tick splits in two calls
around the Pinocchio calls: :func:`tick_pre` (1, 2) then ``stage`` :data:`S_LAW` (3–5). Otherwise
the Pinocchio calls come first (they only read θ, θ̇: no state advances) and ``stage``
:data:`S_ALL` does 1–5 at once.

Every state and parameter array is read by address from the int64 array ``L`` (layout below,
built by :class:`LoopKernel`), so the call takes only the tick's own inputs.
"""

from __future__ import annotations

import numpy as np
from numba import carray, njit

import ncic.kernel as _kernel
from ncic.kernel import (
    H_K,
    H_M,
    H_PADDR,
    H_ROW,
    H_ROWADDR,
    H_SIZE,
    H_SLOT,
    H_WADDR,
    N_SLOTS,
    P_THD,
    W_QDD,
    W_TAU,
    _mem,
    _pv,
    _sv,
    _v,
    _voidptr,
    address,
    fir_joint,
)
from ncic.kernel import safety_check as _safety_check
from ncic.kernel import safety_filter as _safety_filter
from ncic.kernel import tick as _tick


def depend_on_source(functions, *modules) -> None:
    """Key the numba caches of ``functions`` on the source files of ``modules`` too.

    numba's on-disk cache is keyed on the function's *own* source file only (a hash of its
    contents, numba 0.68), while a compiled caller carries the code of its callees and the
    constants it read from other modules as they were when it was cached: after an edit of
    :mod:`ncic.kernel` a cached :func:`tick_loop` would still run the old :func:`ncic.kernel.tick`
    (or read its workspace at the old offsets). A hash of each module's file joins the cache's
    own stamp, so any edit of them recompiles these functions once, and a checkout or a touch
    that changes nothing does not. (Relies on numba's ``FunctionCache._cache_file``; without it
    the functions compile as before and only this guard is lost.)"""
    import hashlib

    extra = []
    for mod in modules:
        with open(mod.__file__, "rb") as f:
            extra.append((mod.__name__, hashlib.sha256(f.read()).hexdigest()))
    for fn in functions:
        cf = getattr(getattr(fn, "_cache", None), "_cache_file", None)
        if cf is not None and hasattr(cf, "_source_stamp"):
            cf._source_stamp = (cf._source_stamp, *extra)


# L: addresses and flags
(L_AF, L_NF, L_AB, L_AT, L_AC, L_FIR, L_A1, L_N1, L_A2, L_N2, L_AY1, L_AFADE, L_ATAU, L_IADDR) = range(14)
L_SIZE = 14
# fade state (float64): timeout, fade_s, value, has_value, t_prev, last fade, objects present
FD_TIMEOUT, FD_FADE_S, FD_VALUE, FD_HAS, FD_TPREV, FD_OUT, FD_ON = range(7)
#: stage bits of :func:`tick_loop`
S_CHECK, S_FIR, S_LAW, S_DDQ = 1, 2, 4, 8
S_PRE = S_CHECK | S_FIR
S_ALL = S_CHECK | S_LAW
#: negative returns of :func:`tick_loop` (else the output slot)
R_LAW, R_FILTER, R_STATE, R_DROPOUT = -1, -2, -3, -4


@njit(cache=True)
def fade_step(FS, t, lvs):
    """ObjectFade.__call__ on packed state (``lvs`` NaN: nothing valid seen yet)."""
    if lvs != lvs:
        tgt = 0.0
    else:
        age = t - lvs
        if age <= FS[FD_TIMEOUT]:
            tgt = 1.0
        elif FS[FD_FADE_S] <= 0.0:
            tgt = 0.0
        else:
            tgt = max(0.0, 1.0 - (age - FS[FD_TIMEOUT]) / FS[FD_FADE_S])
    if FS[FD_HAS] == 0.0 or tgt <= FS[FD_VALUE]:
        v = tgt
    else:
        step = (t - FS[FD_TPREV]) / FS[FD_FADE_S] if FS[FD_FADE_S] > 0.0 else 1.0
        v = min(tgt, FS[FD_VALUE] + max(step, 0.0))
    FS[FD_VALUE] = v
    FS[FD_HAS] = 1.0
    FS[FD_TPREV] = t
    return v


@njit(cache=True, inline="always")
def _any(valid):
    for i in range(valid.shape[0]):
        if valid[i]:
            return True
    return False


@njit(cache=True, inline="always")
def _before_law(q, dq, valid, stage, L, I, m, W):
    """The stages before the law, shared by :func:`tick_loop` and :func:`tick_pre`: the dropout
    rule, the state check and the joint FIR. Returns 0, :data:`R_DROPOUT` or :data:`R_STATE`."""
    if _mem(L[L_AFADE], 7)[FD_ON] != 0.0 and not _any(valid):
        return R_DROPOUT
    if stage & S_CHECK:
        C = carray(_voidptr(L[L_AC]), (4, m), dtype=np.float64)
        if _safety_check(q, dq, _v(W, I, W_QDD, m), (stage & S_DDQ) != 0, C) != 0:
            return R_STATE
    if stage & S_FIR:
        fir_joint(q, L[L_A1], L[L_N1], L[L_A2], L[L_N2])
    return 0


@njit(cache=True)
def tick_loop(t, q, dq, pos, vel, acc, valid, f3, stamp, w_min, stage, laddr):
    """One tick of the pipeline (module docstring); returns the output slot (≥ 0) or
    :data:`R_STATE` (state check failed, nothing advanced), :data:`R_LAW` (M̂ or J M̂⁻¹Jᵀ not
    SPD), :data:`R_FILTER` (the filter refused a non-finite τ, its state untouched),
    :data:`R_DROPOUT` (object points exist but none is valid: the caller holds the last valid
    frame, ``TickPipeline.estimate``; nothing advanced).

    ``stage``: bits :data:`S_CHECK` (state check; with :data:`S_DDQ` also |θ̈| of the previous
    tick), :data:`S_FIR` (joint FIR on ``q``), :data:`S_LAW` (fade, law, filter; θ̇ of the law
    is the FIR's when ``L[L_FIR]``, else ``dq``). A reading with a valid point is the last valid
    one: the fade's age is ``t − stamp``."""
    L = carray(_voidptr(laddr), (L_SIZE,), dtype=np.int64)
    iaddr = L[L_IADDR]
    I = carray(_voidptr(iaddr), (H_SIZE,), dtype=np.int64)
    m = I[H_M]
    W = _mem(I[H_WADDR], 1)
    FS = _mem(L[L_AFADE], 7)
    r = _before_law(q, dq, valid, stage, L, I, m, W)
    if r != 0 or not stage & S_LAW:
        return r
    fade = fade_step(FS, t, stamp) if FS[FD_ON] != 0.0 else 1.0
    FS[FD_OUT] = fade
    j = I[H_SLOT] + 1
    if j == N_SLOTS:
        j = 0
    v = _mem(L[L_AY1], m) if L[L_FIR] != 0 else dq
    if not _tick(t, q, v, pos, vel, acc, valid, f3, fade, w_min, j, stamp, iaddr):
        return R_LAW
    tau = _sv(W, I, W_TAU, m)  # the slot's τ (tick set I[H_SLOT] = j)
    F = _mem(L[L_AF], L[L_NF])
    B = carray(_voidptr(L[L_AB]), (3, m), dtype=np.bool_)
    ticks = carray(_voidptr(L[L_AT]), (m,), dtype=np.int64)
    if _safety_filter(tau, q, dq, F, B, ticks) != 0:
        return R_FILTER
    out = carray(_voidptr(L[L_ATAU] + 8 * j * m), (m,), dtype=np.float64)
    o = 3 + 7 * m
    for r in range(m):
        out[r] = F[o + r]
    return j


@njit(cache=True)
def tick_pre(q, dq, valid, stage, laddr):
    """The first half of :func:`tick_loop` with the joint FIR (the dropout rule, stage bits
    :data:`S_CHECK`, :data:`S_DDQ`, :data:`S_FIR`) in a call with only the arrays it reads
    (dispatch cost grows per argument). Returns 0, :data:`R_DROPOUT` or :data:`R_STATE`
    (nothing advanced)."""
    L = carray(_voidptr(laddr), (L_SIZE,), dtype=np.int64)
    I = carray(_voidptr(L[L_IADDR]), (H_SIZE,), dtype=np.int64)
    m = I[H_M]
    return _before_law(q, dq, valid, stage, L, I, m, _mem(I[H_WADDR], 1))


class LoopKernel:
    """The packed state of :func:`tick_loop` for one controller's kernel and one safety layer.

    ``fade``: the pipeline's :class:`ncic.safety.ObjectFade` (its parameters; its state is kept
    here while the compiled path runs: :meth:`fade_to_python` / :meth:`fade_from_python` hand it
    over when a tick takes the numpy path); ``joint_est``: the controller's JointEstimator or
    None; ``n_objects``: object points of the run (0: the fade is 1)."""

    def __init__(self, m: int, safety, fade, joint_est, n_objects: int, iaddr: int) -> None:
        aF, nF, aB, aT = safety.kernel_filter
        self.fade_state = np.zeros(7)
        fs = self.fade_state
        fs[FD_TIMEOUT], fs[FD_FADE_S], fs[FD_ON] = fade.timeout_s, fade.fade_s, float(n_objects > 0)
        self._fade = fade
        self.fade_from_python()
        self.tau_ring = np.zeros((N_SLOTS, m))
        self.tau_slots = list(self.tau_ring)
        Lv = np.zeros(L_SIZE, dtype=np.int64)
        Lv[L_AF], Lv[L_NF], Lv[L_AB], Lv[L_AT] = aF, nF, aB, aT
        Lv[L_AC] = safety._caddr
        if joint_est is not None:
            Lv[L_FIR] = 1
            Lv[L_A1], Lv[L_N1], Lv[L_A2], Lv[L_N2] = joint_est._addr
            Lv[L_AY1] = address(joint_est._y1)
        Lv[L_AFADE] = address(self.fade_state)
        Lv[L_ATAU] = address(self.tau_ring)
        Lv[L_IADDR] = iaddr  # the controller's tick kernel (its I): fewer arguments per call
        self.L = Lv
        self.laddr = address(Lv)
        self.safety, self.joint_est = safety, joint_est  # (their arrays are read by address)
        compile_tick_loop()

    def fade_from_python(self) -> None:
        """Take over the ObjectFade's state (value, previous time)."""
        fs, f = self.fade_state, self._fade
        fs[FD_HAS] = 0.0 if f.value is None else 1.0
        fs[FD_VALUE] = 0.0 if f.value is None else f.value
        fs[FD_TPREV] = f._t_prev

    def fade_to_python(self) -> None:
        """Hand the state back to the ObjectFade (before a tick on the numpy path)."""
        fs, f = self.fade_state, self._fade
        f.value = float(fs[FD_VALUE]) if fs[FD_HAS] != 0.0 else None
        f._t_prev = float(fs[FD_TPREV])

    #: index of the last fade in :attr:`fade_state`
    FADE_OUT = FD_OUT


# run statistics (float64): min object distance, max end-effector deviation, max joint
# deviation, then per sphere the peak |F_o|² (k) and the radius (k)
ST_DMIN, ST_EE, ST_JOINT, ST_F2 = 0, 1, 2, 3


def stats_state(radii: np.ndarray) -> np.ndarray:
    """The run statistics' accumulator for spheres of ``radii`` (layout above; :func:`tick_stats`)."""
    k = radii.size
    A = np.zeros(3 + 2 * k)
    A[ST_DMIN] = np.inf
    A[3 + k:] = radii
    return A


@njit(cache=True)
def tick_stats(q, iaddr, saddr):
    """The run statistics of ``TickPipeline.record`` from the kernel's record row (its last control
    tick: forces, distances, X, X_d) and the measured θ against θ_d: peak |F_o|² per sphere,
    min over spheres of (distance + radius), max |X − X_d|, max over joints of |θ − θ_d|."""
    I = carray(_voidptr(iaddr), (H_SIZE,), dtype=np.int64)
    m, k = I[H_M], I[H_K]
    A = _mem(saddr, 3 + 2 * k)
    row = _mem(I[H_ROWADDR], 1)
    of, od = I[H_ROW + 7], I[H_ROW + 9]
    if k:
        dmin = np.inf
        for i in range(k):
            f2 = 0.0
            for a in range(3):
                x = row[of + 3 * i + a]
                f2 += x * x
            if f2 > A[ST_F2 + i]:
                A[ST_F2 + i] = f2
            d = row[od + i] + A[ST_F2 + k + i]
            if d < dmin:
                dmin = d
        if dmin < A[ST_DMIN]:
            A[ST_DMIN] = dmin
    oX, oXd = I[H_ROW + 3], I[H_ROW + 4]
    s = 0.0
    for a in range(3):
        d = row[oX + a] - row[oXd + a]
        s += d * d
    s = np.sqrt(s)
    if s > A[ST_EE]:
        A[ST_EE] = s
    thd = _pv(_mem(I[H_PADDR], 1), I, P_THD, m)
    j = 0.0
    for r in range(m):
        x = abs(q[r] - thd[r])
        if x > j:
            j = x
    if j > A[ST_JOINT]:
        A[ST_JOINT] = j


# (the module whose source the functions above depend on: their callees, their constants)
depend_on_source((fade_step, tick_loop, tick_pre, tick_stats), _kernel)


def compile_tick_loop() -> None:
    """Load (or, once, compile) :func:`tick_loop` for its one signature (contiguous float64
    arrays, a bool ``valid``) and refuse any other: an input of another type raises TypeError
    (the caller takes the numpy path) instead of compiling inside the loop."""
    from numba import typeof, types

    a1, a2 = typeof(np.zeros(1)), typeof(np.zeros((1, 3)))
    f, i = types.float64, types.int64
    if not tick_stats.signatures:  # the record stage's statistics: loaded here, not in the first tick
        tick_stats.compile((a1, i, i))
    if tick_loop.signatures and tick_pre.signatures:
        return
    tick_loop.compile((f, a1, a1, a2, a2, a2, typeof(np.zeros(1, dtype=bool)), a1, f, f, i, i))
    tick_loop.disable_compile()
    tick_pre.compile((a1, a1, typeof(np.zeros(1, dtype=bool)), i, i))
    tick_pre.disable_compile()
