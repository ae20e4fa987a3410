"""The closed-loop simulator's integrator stage, compiled (:class:`ncic.closed_loop.ClosedLoopSim`).

At every integrator stage the ideal-mode simulator filters the law's affine torque
τ(θ̈, F) = τ0 + T θ̈ + S (F − f_used) (:class:`ncic.closed_loop.StageFilter`), zeroes the rows
of T and S of the clamped joints, solves the plant's algebraic loop without a contact surface

    (M − T) θ̈ = τ0 − (nle + D θ̇) − S f_used                   (hal.sim.dynamics, eq. 1)

and advances the integrator (RK4, semi-implicit Euler or AB2, the arithmetic of
:class:`hal.sim.plant.ArmPlant`). :func:`cl_stage` does all of it in one call on packed state
(M and nle read by address from the Pinocchio data that computed them), so that a simulated
step is, per stage, the law's Pinocchio calls and kernel, the plant's ``computeAllTerms`` (or
none: when the controller's model is the plant's, the law's M and nle at the stage's state are
the plant's, bit for bit) and this call.

The stage filter is the safety layer's (:func:`ncic.kernel.safety_filter`: soft-zone damping,
the rate limit as a slew bound ``tau_rate_max · elapsed`` from the previous command,
saturation), then the actuator's own limit; it gives the same results as StageFilter's fast
path (its soft-zone damping of zero and its clip are exact no-ops and the same clip).
The solve is Gaussian elimination with partial pivoting (the LU of LAPACK's dgesv, same pivots;
rounding may differ in the last bits).
"""

from __future__ import annotations

import numpy as np
from numba import carray, njit, typeof, types

import hal.sim.motion as _motion
import ncic.kernel as _kernel
import ncic.kernel_loop as _kernel_loop
from hal.sim.motion import M_WIDTH
from hal.sim.motion import motion_eval as _motion_eval
from ncic.kernel import _mem, _voidptr, address
from ncic.kernel import safety_filter as _safety_filter
from ncic.kernel import tick as _law
from ncic.kernel_loop import L_AB, L_ATAU, L_SIZE, depend_on_source, tick_stats
from ncic.kernel_loop import tick_loop as _tick_loop

# SI (int64): sizes, flags and addresses
(SI_M, SI_INTEG, SI_NV, SI_AX, SI_AF, SI_NF, SI_AB, SI_AT, SI_RATE, SI_AMT, SI_ANT, SI_AMP, SI_ANP, SI_AMO, SI_ANO,
 SI_TTAU, SI_TT, SI_TS, SI_TF, SI_PTAU, SI_PT, SI_PS, SI_PF) = range(23)
SI_SIZE = 23
#: X parts (each (m,) unless noted), in this order
X_PARTS = ("q0", "v0", "qs", "vs", "v2", "v3", "v4", "a1", "a2", "a3", "a4", "tau_first", "clamped_first", "prev",
           "damping", "tau_limit", "rate", "tau", "clamped", "rhs", "vold", "aold", "piv", "A")  # A: (m, m)
(X_Q0, X_V0, X_QS, X_VS, X_V2, X_V3, X_V4, X_A1, X_A2, X_A3, X_A4, X_TF, X_CF, X_PREV, X_DAMP, X_TLIM, X_RATE,
 X_TAU, X_CL, X_RHS, X_VOLD, X_AOLD, X_PIV, X_A) = range(len(X_PARTS))
#: scalars at the end of X: t_k, dt
#: integrators
RK4, EULER, AB2 = 0, 1, 2
#: the stage's torque: the tick's own (filtered by the tick), or the policy kernel's slot
SRC_FIRST, SRC_POLICY = 0, 1
#: where the stage's M, nle come from: the tick's kernel data, the policy's, the plant's own
MS_TICK, MS_POLICY, MS_PLANT = 0, 1, 2
#: returns of :func:`cl_stage`
OK, E_NONFINITE, E_SINGULAR = 0, 1, 2


@njit(cache=True, inline="always")
def _x(xa, m, part):
    return carray(_voidptr(xa + 8 * part * m), (m,), dtype=np.float64)


@njit(cache=True)
def cl_begin(q, v, tau_first, clamped_first, t_k, dt, saddr):
    """Start a step at (q, v): the tick's filtered torque (actuator limit applied here) and its
    clamped joints."""
    _begin(q, v, tau_first, clamped_first, clamped_first, t_k, dt, saddr)


@njit(cache=True, inline="always")
def _begin(q, v, tau_first, c0, c1, t_k, dt, saddr):
    """:func:`cl_begin` with the clamped joints given as two masks (c0 | c1: the safety layer's
    saturated and rate-limited rows)."""
    SI = carray(_voidptr(saddr), (SI_SIZE,), dtype=np.int64)
    m = SI[SI_M]
    xa = SI[SI_AX]
    X = _mem(xa, len(X_PARTS) * m + m * m + 2)
    q0, v0, qs, vs = _x(xa, m, X_Q0), _x(xa, m, X_V0), _x(xa, m, X_QS), _x(xa, m, X_VS)
    tf, cf, tl = _x(xa, m, X_TF), _x(xa, m, X_CF), _x(xa, m, X_TLIM)
    for r in range(m):
        q0[r] = q[r]
        v0[r] = v[r]
        qs[r] = q[r]
        vs[r] = v[r]
        x = tau_first[r]
        c = c0[r] or c1[r]
        if abs(x) > tl[r]:
            x = min(max(x, -tl[r]), tl[r])
            c = True
        tf[r] = x
        cf[r] = 1.0 if c else 0.0
    n = len(X_PARTS) * m + m * m
    X[n] = t_k
    X[n + 1] = dt


@njit(cache=True)
def cl_stage(k, h, ts, src, slot, msrc, use_prev, saddr):
    """Integrator stage ``k`` (0-based) of a sub-step of width ``h`` at time ``ts`` on the state
    in X[qs], X[vs]: θ̈ from the stage's torque (``src``, policy ``slot``) and M, nle (``msrc``),
    then the next stage's state in X[qs], X[vs] (after the last stage: the sub-step's end, also in
    X[q0], X[v0]). ``use_prev`` (AB2): the previous sub-step's (v, θ̈) continue the multistep
    formula. Returns OK, E_NONFINITE (the law's torque) or E_SINGULAR (the loop's matrix)."""
    SI = carray(_voidptr(saddr), (SI_SIZE,), dtype=np.int64)
    m = SI[SI_M]
    nv = SI[SI_NV]
    xa = SI[SI_AX]
    X = _mem(xa, len(X_PARTS) * m + m * m + 2)
    n = len(X_PARTS) * m + m * m
    t_k, dt = X[n], X[n + 1]
    qs, vs = _x(xa, m, X_QS), _x(xa, m, X_VS)
    tau, cl = _x(xa, m, X_TAU), _x(xa, m, X_CL)
    if src == SRC_FIRST:
        tf, cf = _x(xa, m, X_TF), _x(xa, m, X_CF)
        for r in range(m):
            tau[r] = tf[r]
            cl[r] = cf[r]
        Tm = carray(_voidptr(SI[SI_TT] + 8 * slot * m * m), (m, m), dtype=np.float64)
        Sm = carray(_voidptr(SI[SI_TS] + 8 * slot * m * 3), (m, 3), dtype=np.float64)
        fu = carray(_voidptr(SI[SI_TF] + 8 * slot * 3), (3,), dtype=np.float64)
    else:
        t0 = carray(_voidptr(SI[SI_PTAU] + 8 * slot * m), (m,), dtype=np.float64)
        Tm = carray(_voidptr(SI[SI_PT] + 8 * slot * m * m), (m, m), dtype=np.float64)
        Sm = carray(_voidptr(SI[SI_PS] + 8 * slot * m * 3), (m, 3), dtype=np.float64)
        fu = carray(_voidptr(SI[SI_PF] + 8 * slot * 3), (3,), dtype=np.float64)
        # the stage filter: slew bound from the tick's command (a stage at the tick's own time:
        # from the previous tick's, over one period), as ClosedLoopSim does
        elapsed = ts - t_k
        prev = _x(xa, m, X_TF) if elapsed > 0.0 else _x(xa, m, X_PREV)
        el = round(elapsed if elapsed > 0.0 else dt, 12)
        F = _mem(SI[SI_AF], SI[SI_NF])
        B = carray(_voidptr(SI[SI_AB]), (3, m), dtype=np.bool_)
        ticks = carray(_voidptr(SI[SI_AT]), (m,), dtype=np.int64)
        dmax, pv, out = 3 + 4 * m, 3 + 6 * m, 3 + 7 * m
        rate = _x(xa, m, X_RATE)
        for r in range(m):
            F[pv + r] = prev[r]
            if SI[SI_RATE] != 0:
                F[dmax + r] = rate[r] * el
        if _safety_filter(t0, qs, vs, F, B, ticks) != 0:
            return E_NONFINITE
        tl = _x(xa, m, X_TLIM)
        for r in range(m):
            x = F[out + r]
            c = B[0, r] or B[1, r]
            if abs(x) > tl[r]:
                x = min(max(x, -tl[r]), tl[r])
                c = True
            tau[r] = x
            cl[r] = 1.0 if c else 0.0
    if msrc == MS_TICK:
        Mp, nle = _mem(SI[SI_AMT], nv * nv), _mem(SI[SI_ANT], nv)
    elif msrc == MS_POLICY:
        Mp, nle = _mem(SI[SI_AMP], nv * nv), _mem(SI[SI_ANP], nv)
    else:
        Mp, nle = _mem(SI[SI_AMO], nv * nv), _mem(SI[SI_ANO], nv)
    # (M − T) θ̈ = (τ0 − h) − S f_used, the clamped joints' rows of T and S zeroed
    A = carray(_voidptr(xa + 8 * len(X_PARTS) * m), (m, m), dtype=np.float64)
    rhs = _x(xa, m, X_RHS)
    damp = _x(xa, m, X_DAMP)
    for r in range(m):
        free = cl[r] == 0.0
        for c in range(m):
            x = Mp[r + c * nv] if r <= c else Mp[c + r * nv]  # the upper triangle (CRBA's)
            A[r, c] = x - Tm[r, c] if free else x
        y = tau[r] - (nle[r] + damp[r] * vs[r])
        if free:
            y = y - (Sm[r, 0] * fu[0] + Sm[r, 1] * fu[1] + Sm[r, 2] * fu[2])
        rhs[r] = y
    # Gaussian elimination with partial pivoting
    for c in range(m):
        p = c
        big = abs(A[c, c])
        for r in range(c + 1, m):
            if abs(A[r, c]) > big:
                big = abs(A[r, c])
                p = r
        if big == 0.0 or big != big:
            return E_SINGULAR
        if p != c:
            for cc in range(m):
                x = A[c, cc]
                A[c, cc] = A[p, cc]
                A[p, cc] = x
            x = rhs[c]
            rhs[c] = rhs[p]
            rhs[p] = x
        d = A[c, c]
        for r in range(c + 1, m):
            f = A[r, c] / d
            if f != 0.0:
                for cc in range(c + 1, m):
                    A[r, cc] -= f * A[c, cc]
                rhs[r] -= f * rhs[c]
    integ = SI[SI_INTEG]
    a = _x(xa, m, X_A1 + (k if integ == RK4 else 0))
    for r in range(m - 1, -1, -1):
        s = rhs[r]
        for c in range(r + 1, m):
            s -= A[r, c] * a[c]
        a[r] = s / A[r, r]
    q, v = _x(xa, m, X_Q0), _x(xa, m, X_V0)
    if integ == RK4:  # the arithmetic of ArmPlant._rk4_acc
        hh = 0.5 * h
        if k < 3:  # the state of stage k + 2: q + c·v_k, v + c·a_k (c = h/2, h/2, h; v_1 = v)
            c = h if k == 2 else hh
            v_k = v if k == 0 else _x(xa, m, X_V2 + k - 1)
            v_next = _x(xa, m, X_V2 + k)  # v2, v3, v4 (consecutive parts)
            for r in range(m):
                qs[r] = q[r] + c * v_k[r]
                v_next[r] = v[r] + c * a[r]
                vs[r] = v_next[r]
        else:
            v2, v3, v4 = _x(xa, m, X_V2), _x(xa, m, X_V3), _x(xa, m, X_V4)
            a1, a2, a3 = _x(xa, m, X_A1), _x(xa, m, X_A2), _x(xa, m, X_A3)
            h6 = h / 6.0
            for r in range(m):
                qn = q[r] + h6 * (v[r] + 2 * v2[r] + 2 * v3[r] + v4[r])
                vn = v[r] + h6 * (a1[r] + 2 * a2[r] + 2 * a3[r] + a[r])
                q[r] = qn
                v[r] = vn
                qs[r] = qn
                vs[r] = vn
    elif integ == EULER:  # ArmPlant._euler_acc
        for r in range(m):
            vn = v[r] + h * a[r]
            q[r] = q[r] + h * vn
            v[r] = vn
            qs[r] = q[r]
            vs[r] = vn
    else:  # ArmPlant._ab2_acc
        vold, aold = _x(xa, m, X_VOLD), _x(xa, m, X_AOLD)
        for r in range(m):
            if use_prev:
                qn = q[r] + h * (1.5 * v[r] - 0.5 * vold[r])
                vn = v[r] + h * (1.5 * a[r] - 0.5 * aold[r])
            else:
                qn = q[r] + h * v[r]
                vn = v[r] + h * a[r]
            vold[r] = v[r]
            aold[r] = a[r]
            q[r] = qn
            v[r] = vn
            qs[r] = qn
            vs[r] = vn
    return OK


# --- the lean tick of a simulated run: law, step and record in one or two calls per tick -----
# Z (int64): addresses and constants of one run (ncic.sim_tick.LeanSimTick builds it)
(Z_I, Z_L, Z_S, Z_PI, Z_F3, Z_MS0, Z_SACC, Z_ROW, Z_OT, Z_OQ, Z_ODQ, Z_OTAU, Z_OSAT, Z_OPOS, Z_OVAL, Z_OSTAMP,
 Z_OLAT, Z_OCON, Z_P, Z_FT, Z_FQ, Z_FDQ, Z_FTAU, Z_PDQ, Z_LAT, Z_MT, Z_NOBJ, Z_WP, Z_NWP, Z_OBJ, Z_VAL,
 Z_RHDR, Z_RARR, Z_RSLOTS, Z_RWIDTH, Z_RFULL, Z_OLOOP, Z_PLANT) = range(38)
Z_SIZE = 38
#: Z[Z_OLOOP]: the row offset of /loop's period (compute, overrun follow); Z[Z_PLANT]: the plant
#: state ring (3, 4, m): per slot the step's end q, v, its first stage's θ̈ and applied torque
#: Z[Z_RHDR], Z[Z_RARR]: the recorder's row ring (ncic.record.ring.RowRing.addresses; 0: none),
#: its slots and row width; Z[Z_RFULL]: set to 1 by cl_record when the ring had no room
#: Z[Z_OBJ]: the objects' buffers (float64): the tick's pos, vel, acc (n, 3), the stage's pos,
#: vel, acc; Z[Z_VAL]: the tick's and the stage's valid (n,) bool
#: cl_law_stage: the policy's law failed (M̂ or J M̂⁻¹Jᵀ not SPD)
E_LAW = 3
#: cl_tick returns −(E_BASE + error of cl_stage) when the step failed after the law
E_BASE = 10


@njit(cache=True, inline="always")
def _objects(Z, stage):
    """The lean tick's object buffers (``stage``: the integrator stage's, else the tick's)."""
    n = Z[Z_NOBJ]
    o = Z[Z_OBJ] + (8 * 9 * n if stage else 0)
    pos = carray(_voidptr(o), (n, 3), dtype=np.float64)
    vel = carray(_voidptr(o + 24 * n), (n, 3), dtype=np.float64)
    acc = carray(_voidptr(o + 48 * n), (n, 3), dtype=np.float64)
    valid = carray(_voidptr(Z[Z_VAL] + (n if stage else 0)), (n,), dtype=np.bool_)
    return pos, vel, acc, valid


@njit(cache=True, inline="always")
def _observe(Z, t, stage):
    """The world's exact objects at ``t`` (:func:`hal.sim.motion.motion_eval`) into the buffers."""
    pos, vel, acc, valid = _objects(Z, stage)
    MT = carray(_voidptr(Z[Z_MT]), (Z[Z_NOBJ], M_WIDTH), dtype=np.float64)
    WP = carray(_voidptr(Z[Z_WP]), (Z[Z_NWP], 4), dtype=np.float64)
    _motion_eval(t, MT, WP, pos, vel, acc, valid)
    return pos, vel, acc, valid


@njit(cache=True)
def cl_record(t, q, v, push, fi, ps, period, compute, overrun, zaddr):
    """The record stage of a lean tick (``TickPipeline.record`` and ``_push_row`` for a tick whose
    law wrote the tick kernel's current slot): the run statistics (:func:`tick_stats`), the
    flight recorder's row ``fi`` (t, θ, θ̇, the filtered τ), the tick's θ̇ for the safe stop's
    first θ̈, the step's first torque as the next step's previous command, the step's end state
    (q, v, θ̈ of its first stage, the applied torque) into slot ``ps`` of the plant-state ring, and
    with ``push`` the record row's fields the law does not write (t, θ, θ̇, τ, saturated, objects,
    contact, the loop's ``period``, ``compute``, ``overrun`` of its last tick) and the row's copy
    into the recorder's ring when Z holds one."""
    Z = carray(_voidptr(zaddr), (Z_SIZE,), dtype=np.int64)
    iaddr = Z[Z_I]
    tick_stats(q, iaddr, Z[Z_SACC])
    I = carray(_voidptr(iaddr), (_kernel.H_SIZE,), dtype=np.int64)
    L = carray(_voidptr(Z[Z_L]), (L_SIZE,), dtype=np.int64)
    SI = carray(_voidptr(Z[Z_S]), (SI_SIZE,), dtype=np.int64)
    m = SI[SI_M]
    j = I[_kernel.H_SLOT]
    tau = carray(_voidptr(L[L_ATAU] + 8 * j * m), (m,), dtype=np.float64)
    ft = _mem(Z[Z_FT] + 8 * fi, 1)
    ft[0] = t
    fq, fdq, ftau = _mem(Z[Z_FQ] + 8 * fi * m, m), _mem(Z[Z_FDQ] + 8 * fi * m, m), _mem(Z[Z_FTAU] + 8 * fi * m, m)
    pdq = _mem(Z[Z_PDQ], m)
    xa = SI[SI_AX]
    prev, tf = _x(xa, m, X_PREV), _x(xa, m, X_TF)
    pst = _mem(Z[Z_PLANT] + 8 * 4 * m * ps, 4 * m)
    q0, v0, a1 = _x(xa, m, X_Q0), _x(xa, m, X_V0), _x(xa, m, X_A1)
    for r in range(m):
        fq[r] = q[r]
        fdq[r] = v[r]
        ftau[r] = tau[r]
        pdq[r] = v[r]
        prev[r] = tf[r]
        pst[r] = q0[r]
        pst[m + r] = v0[r]
        pst[2 * m + r] = a1[r]
        pst[3 * m + r] = tf[r]
    if not push:
        return
    row = _mem(Z[Z_ROW], 1)
    B = carray(_voidptr(L[L_AB]), (3, m), dtype=np.bool_)
    row[Z[Z_OT]] = t
    oq, odq, otau, osat = Z[Z_OQ], Z[Z_ODQ], Z[Z_OTAU], Z[Z_OSAT]
    for r in range(m):
        row[oq + r] = q[r]
        row[odq + r] = v[r]
        row[otau + r] = tau[r]
        row[osat + r] = 1.0 if B[0, r] else 0.0
    pos, _, _, valid = _objects(Z, False)
    p = Z[Z_P]
    if p == pos.shape[0]:
        op, ov = Z[Z_OPOS], Z[Z_OVAL]
        for i in range(p):
            for a in range(3):
                row[op + 3 * i + a] = pos[i, a]
            row[ov + i] = 1.0 if valid[i] else 0.0
    row[Z[Z_OSTAMP]] = t  # (the exact objects' stamp)
    ol = Z[Z_OLOOP]
    row[ol] = period
    row[ol + 1] = compute
    row[ol + 2] = overrun
    row[Z[Z_OLAT]] = _mem(Z[Z_LAT], 1)[0]
    f3 = _mem(Z[Z_F3], 3)
    oc = Z[Z_OCON]
    for a in range(3):
        row[oc + a] = f3[a]
    if Z[Z_RARR] != 0:  # into the recorder's row ring (Recorder.push_tick; the caller publishes it)
        H = carray(_voidptr(Z[Z_RHDR]), (2,), dtype=np.int64)
        w, slots, width = H[0], Z[Z_RSLOTS], Z[Z_RWIDTH]
        if w - H[1] >= slots:
            Z[Z_RFULL] = 1
        else:
            Z[Z_RFULL] = 0
            dst = _mem(Z[Z_RARR] + 8 * (w % slots) * width, width)
            for c in range(width):
                dst[c] = row[c]


@njit(cache=True)
def cl_tick(t, q, v, w_min, stage, use_prev, push, fi, ps, period, compute, overrun, zaddr):
    """A lean tick's read → compute → write (→ record) in one call: the world's exact objects at
    ``t``, :func:`ncic.kernel_loop.tick_loop` (state check, fade, law, safety filter) at the
    plant's exact state (θ, θ̇) = (``q``, ``v``), then :func:`cl_begin` and the first integrator
    stage with the tick's own affine torque (:func:`cl_stage`, stage 0), and for a one-stage
    integrator :func:`cl_record`. Returns the output slot (≥ 0), a negative
    ``ncic.kernel_loop.R_*`` code of the law (nothing integrated), or −(E_BASE + the stage's
    error)."""
    Z = carray(_voidptr(zaddr), (Z_SIZE,), dtype=np.int64)
    pos, vel, acc, valid = _observe(Z, t, False)
    j = _tick_loop(t, q, v, pos, vel, acc, valid, _mem(Z[Z_F3], 3), t, w_min, stage, Z[Z_L])
    if j < 0:
        return j
    L = carray(_voidptr(Z[Z_L]), (L_SIZE,), dtype=np.int64)
    saddr = Z[Z_S]
    SI = carray(_voidptr(saddr), (SI_SIZE,), dtype=np.int64)
    m = SI[SI_M]
    X = _mem(SI[SI_AX], len(X_PARTS) * m + m * m + 2)
    dt = X[len(X_PARTS) * m + m * m + 1]
    B = carray(_voidptr(L[L_AB]), (3, m), dtype=np.bool_)
    _begin(q, v, carray(_voidptr(L[L_ATAU] + 8 * j * m), (m,), dtype=np.float64), B[0], B[1], t, dt, saddr)
    r = cl_stage(0, dt, t, SRC_FIRST, j, Z[Z_MS0], use_prev, saddr)
    if r != OK:
        return -(E_BASE + r)
    if SI[SI_INTEG] != RK4:
        cl_record(t, q, v, push, fi, ps, period, compute, overrun, zaddr)
    return j


@njit(cache=True)
def cl_law_stage(k, ts, fade, w_min, j, msrc, zaddr):
    """RK4 stage ``k`` (1–3) of a lean tick: the world's exact objects at ``ts``, the policy's law
    (:func:`ncic.kernel.tick` into its output slot ``j``, no contact force) at the stage's state
    X[qs], X[vs] — whose Pinocchio pass the caller ran — then :func:`cl_stage` with that torque.
    Returns OK, E_LAW or cl_stage's error."""
    Z = carray(_voidptr(zaddr), (Z_SIZE,), dtype=np.int64)
    saddr = Z[Z_S]
    SI = carray(_voidptr(saddr), (SI_SIZE,), dtype=np.int64)
    m = SI[SI_M]
    xa = SI[SI_AX]
    h = _mem(xa, len(X_PARTS) * m + m * m + 2)[len(X_PARTS) * m + m * m + 1]
    pos, vel, acc, valid = _observe(Z, ts, True)
    if not _law(ts, _x(xa, m, X_QS), _x(xa, m, X_VS), pos, vel, acc, valid, _mem(Z[Z_F3], 3), fade, w_min, j, 0.0,
                Z[Z_PI]):
        return E_LAW
    return cl_stage(k, h, ts, SRC_POLICY, j, msrc, False, saddr)


depend_on_source((cl_begin, cl_stage, cl_record, cl_tick, cl_law_stage), _kernel, _kernel_loop, _motion)
# (cl_stage compiles ncic.kernel.safety_filter in; cl_tick ncic.kernel_loop.tick_loop, cl_record its tick_stats)


class ClosedLoopKernel:
    """Packed state of :func:`cl_stage` for one closed-loop simulator and one controller.

    ``plant_data``: the plant's own Pinocchio data (``PlantDynamics.data``); ``tk``, ``pk``: the
    controller's tick and policy kernels (:class:`ncic.kernel.TickKernel`), whose output slots
    hold the stages' affine torques; ``shared``: the law's M and nle are the plant's (then the
    plant's ``computeAllTerms`` is skipped); ``integrator``: ``rk4``, ``euler`` or ``ab2``."""

    def __init__(self, m: int, limits, dt: float, tau_limit: np.ndarray, damping: np.ndarray, plant_data, tk, pk,
                 integrator: str) -> None:
        from ncic.safety import SafetyLayer

        self.m = m
        self.layer = SafetyLayer(limits, dt)  # its F (parameters), B, ticks: scratch for the stages
        self.layer.reset(np.zeros(m))
        nx = len(X_PARTS) * m + m * m + 2
        self.X = np.zeros(nx)
        X = self.X
        self.views = {name: X[i * m:(i + 1) * m] for i, name in enumerate(X_PARTS[:-1])}
        vw = self.views
        vw["damping"][:] = damping
        vw["tau_limit"][:] = tau_limit
        if limits.tau_rate_max is not None:
            vw["rate"][:] = limits.tau_rate_max
        SI = np.zeros(SI_SIZE, dtype=np.int64)
        SI[SI_M], SI[SI_NV] = m, m
        SI[SI_INTEG] = {"rk4": RK4, "euler": EULER, "ab2": AB2}[integrator]
        SI[SI_AX] = address(X)
        SI[SI_AF], SI[SI_NF], SI[SI_AB], SI[SI_AT] = self.layer.kernel_filter
        SI[SI_RATE] = int(limits.tau_rate_max is not None)
        SI[SI_AMT], SI[SI_ANT] = tk.addr[0], tk.addr[1]
        SI[SI_AMP], SI[SI_ANP] = pk.addr[0], pk.addr[1]
        self._plant_M, self._plant_nle = plant_data.M, plant_data.nle  # (fixed buffers of the plant's data)
        SI[SI_AMO], SI[SI_ANO] = address(self._plant_M), address(self._plant_nle)
        for base, kern in ((SI_TTAU, tk), (SI_PTAU, pk)):
            tau, T, S, f = kern.slots[0]
            SI[base], SI[base + 1], SI[base + 2], SI[base + 3] = address(tau), address(T), address(S), address(f)
        self.SI = SI
        self.saddr = address(SI)
        self.q_stage, self.v_stage = vw["qs"], vw["vs"]
        self._keep = (tk, pk, plant_data)


def compile_stages() -> None:
    """Load (or, once, compile) :func:`cl_begin` and :func:`cl_stage` for the one signature
    :class:`ncic.closed_loop.ClosedLoopSim` calls them with (contiguous float64 state, a bool
    clamp mask, Python floats and ints), before the loop starts. Then compiling is off for both:
    the lean tick's calls of cl_stage with constants (stage 0, ``SRC_FIRST``, ``False``) use
    this one machine code instead of numba compiling cl_stage again for their literal types
    (two more specialisations, ≈ 5 s of a cold compile)."""
    a1, b1 = typeof(np.zeros(1)), typeof(np.zeros(1, dtype=bool))
    f, i = types.float64, types.int64
    if not cl_begin.signatures:
        cl_begin.compile((a1, a1, a1, b1, f, f, i))
    if not cl_stage.signatures:
        cl_stage.compile((i, f, f, i, i, i, types.boolean, i))
    cl_begin.disable_compile()
    cl_stage.disable_compile()


def compile_lean() -> None:
    """Load (or, once, compile) the lean tick's calls (:func:`cl_tick`, :func:`cl_law_stage`,
    :func:`cl_record`) for their one signature, before the loop starts; other types are refused
    (TypeError) rather than compiled inside the loop."""
    compile_stages()  # first: the calls below link its one cl_stage
    a1 = typeof(np.zeros(1))
    f, i, b = types.float64, types.int64, types.boolean
    for fn, sig in ((cl_record, (f, a1, a1, b, i, i, f, f, f, i)), (cl_tick, (f, a1, a1, f, i, b, b, i, i, f, f, f, i)),
                    (cl_law_stage, (i, f, f, f, i, i, i))):
        if not fn.signatures:
            fn.compile(sig)
        fn.disable_compile()
