"""The compiled control tick: one numba kernel from Pinocchio's arrays to the torque (issue 10).

Everything after the two Pinocchio calls of a tick — ``computeAllTerms`` (M, nle, g, joint
Jacobians, joint placements) and ``computeJointJacobiansTimeVariation`` (J̇) — runs here, in one
``@njit(cache=True)`` call over preallocated buffers, with no allocation per tick:

* kinematics of every point (end-effector, sphere centres) from its joint's world-frame columns
  of ``data.J`` / ``data.dJ`` (masked to the joint's support): for a point p rigidly on joint j,
  J_p = J_lin − [p]× J_ang, ṗ = J_p θ̇, J̇_p θ̇ = J̇_lin θ̇ − ṗ × (J_ang θ̇) − p × (J̇_ang θ̇); in the
  ``pose`` task space the angular rows are J_ang and J̇_ang θ̇ (docs/paper.md §0, §5);
* the desired trajectory (hold or quintic, docs/paper.md §1.5) and the task error (log₃ for pose);
* the virtual forces (10)–(13) of every sphere kind (point objects, planes, the end-effector
  sphere, the design rule (26)–(28), the exact direction derivative), affine in θ̈, with the
  opt-in boundary-layer weight w(δ) (:func:`ncic.virtual.boundary_weight`);
* the operational space Mx = (J M̂⁻¹ Jᵀ)⁻¹, J̄, Γ (8) with hand-written Cholesky solves, and the
  regularised (eigenvalue-floored) inverse where the manipulability √det(J Jᵀ) is below
  ``w_min`` = ``safety.manipulability_min`` (docs/paper.md §8; Jacobi eigen-decomposition);
* the fused NCIC law (15) with its sensitivities T = ∂τ/∂θ̈, S = ∂τ/∂F_ext, or the robust law
  (48)–(51), τ = Jᵀw + ĝ + Γ(...) with w = −Mx(u − Me⁻¹E_V) − F_ext + J̄ᵀ(ĥ − ĝ), including the
  impedance filter and the Kuo–Wang feedback E_V (29)–(47);
* the per-tick record row (:class:`ncic.record.layout.TickLayout`).

The readable per-equation numpy functions (:mod:`ncic.virtual`, :mod:`ncic.impedance`,
:mod:`ncic.law`, :mod:`ncic.robust`) are the oracle: ``tests/test_kernel.py`` holds this kernel
equal to them to 1e-12.

Pinocchio's arrays are read in place: ``data.M`` (only its upper triangle is filled by CRBA),
``data.nle``, ``data.g``, ``data.J``, ``data.dJ`` and the joint placements ``data.oMi`` (one
contiguous block of 12 doubles per joint, rotation column-major then translation) are fixed
memory for the lifetime of ``data``; their addresses go into the kernel's integer parameters,
which keeps the call to a handful of arguments (dispatch cost grows with each array argument).
:class:`TickKernel` checks the addresses against Pinocchio's own views when it is built.

Parameters live in three flat arrays: ``P`` (float parameters), ``I`` (integers: sizes, flags,
addresses, offsets) and ``W`` (workspace and outputs). Their layouts are the name lists below;
:class:`TickKernel` builds them and exposes named views.
"""

from __future__ import annotations

import math
import os
import threading

import numpy as np
from numba import carray, njit, types
from numba.core import cgutils
from numba.extending import intrinsic

# --------------------------------------------------------------------------------------------
# layouts: header slots of I, then named parts of P, I (integer arrays) and W
# --------------------------------------------------------------------------------------------
(H_M, H_L, H_LP, H_K, H_POSE, H_EE, H_FULL, H_JIMP, H_EXACT, H_ROBUST, H_REN, H_TRAJ, H_NJ,
 H_AM, H_ANLE, H_AG, H_AJ, H_ADJ, H_AOMI, H_NV, H_ANYDESIGN, H_EEPT, H_WADDR, H_PADDR,
 H_IADDR, H_MODE, H_SENS, H_QDDADDR, H_PLADDR, H_NPL, H_SLOT, H_ROWADDR, H_ROWSIZE, H_OE, H_OE_SO, H_OE_NO,
 H_OE_S1, H_OE_N1, H_OE_S2, H_OE_N2, H_TICKFN) = range(41)
ROW_FIELDS = ("t", "qdd", "tau", "X", "Xd", "Xdot", "centres", "forces", "active", "distance", "fade",
              "regularised", "Xv", "e", "EV")
H_ROW = 41  # 15 row offsets (−1: field absent)
H_POFF = H_ROW + len(ROW_FIELDS)

P_PARTS = ("Me_inv", "MeinvKe", "MeinvBe", "Mj", "Bj", "Kj", "alpha", "damping", "theta_d", "X0", "X1",
           "traj", "Rd", "radius", "Mo", "Bo", "Ko", "zeta", "omega", "Mmax", "Me_m", "Be_m", "Ke_m", "Tm",
           "pt_off", "Ree", "dt", "Phi", "Gd", "K1", "K2", "K3", "Tc", "bwidth")
(P_MEINV, P_MEINVKE, P_MEINVBE, P_MJ, P_BJ, P_KJ, P_ALPHA, P_DAMP, P_THD, P_X0, P_X1, P_TRAJ, P_RD, P_RAD,
 P_MO, P_BO, P_KO, P_ZETA, P_OMEGA, P_MMAX, P_MEM, P_BEM, P_KEM, P_TM, P_PTOFF, P_REE, P_DT, P_PHI, P_GD,
 P_K1, P_K2, P_K3, P_TC, P_BW) = range(len(P_PARTS))
H_IOFF = H_POFF + len(P_PARTS)

I_PARTS = ("pt_joint", "support", "design")
I_PTJ, I_SUP, I_DES = range(len(I_PARTS))
H_WOFF = H_IOFF + len(I_PARTS)

W_PARTS = ("Ms", "Lm", "h", "g", "Jt", "Jdv", "X3", "Xdot", "R", "C3", "Cdot", "Jc", "Jcdv", "F0", "G", "Moeff",
           "active", "distance", "F", "A", "Lam", "Ll", "Mx", "Jbar", "Gam", "AtA", "eigw", "eigV", "tau", "T",
           "S", "prev_dq", "qdd", "Xd", "Xdd", "Xddd", "dX", "dXdot", "Xdd_l", "rx", "integral", "Xv", "Xvd",
           "e", "EV", "u", "w", "tl", "tl2", "tm", "tm2", "null", "tauo", "Mo_s", "Bo_s", "Ko_s", "Gp", "Pa",
           "v3", "JtGJ", "tmm", "GJ", "Kee", "xnew", "pl3", "flags", "Rerr", "f_ext3", "Bm", "KM")
(W_MS, W_LM, W_H, W_G, W_JT, W_JDV, W_X3, W_XDOT, W_R, W_C3, W_CDOT, W_JC, W_JCDV, W_F0, W_GG, W_MOEFF, W_ACT,
 W_DIST, W_F, W_A, W_LAM, W_LL, W_MX, W_JBAR, W_GAM, W_ATA, W_EIGW, W_EIGV, W_TAU, W_T, W_S, W_PREV, W_QDD,
 W_XD, W_XDD, W_XDDD, W_DX, W_DXDOT, W_XDDL, W_RX, W_INT, W_XV, W_XVD, W_E, W_EV, W_U, W_W, W_TL, W_TL2, W_TM,
 W_TM2, W_NULL, W_TAUO, W_MOS, W_BOS, W_KOS, W_GP, W_PA, W_V3, W_JTGJ, W_TMM, W_GJ, W_KEE, W_XNEW, W_PL3,
 W_FLAGS, W_RERR, W_FEXT, W_BM, W_KM) = range(len(W_PARTS))
H_SIZE = H_WOFF + len(W_PARTS)

# W[flags] slots
#: F_W: the manipulability w of the last tick (computed when w_min > 0); F_CALLS: the robust law's
#: filter updates (RobustState.calls: counted here, not by the Python around the call)
F_REG, F_OK, F_W, F_CALLS = 0, 1, 2, 3
#: output slots (τ, T, S, F_ext) written in turn, so that the arrays of a returned command stay
#: valid for the next N_SLOTS − 1 ticks without a copy
N_SLOTS = 8


def w_shapes(m: int, l: int, lp: int, k: int) -> dict[str, tuple[int, ...]]:
    """Shapes of the workspace parts (the kernel's buffers and outputs)."""
    kk = max(k, 1)
    return {
        "Ms": (m, m), "Lm": (m + 1, m), "h": (m,), "g": (m,), "Jt": (l, m), "Jdv": (l,), "X3": (3,), "Xdot": (l,),
        "R": (3, 3), "C3": (kk, 3), "Cdot": (kk, lp), "Jc": (kk, lp, m), "Jcdv": (kk, lp), "F0": (kk, lp),
        "G": (kk, lp, lp), "Moeff": (kk, lp, lp), "active": (kk,), "distance": (kk,), "F": (kk, lp), "A": (m, l),
        "Lam": (l, l), "Ll": (l + 1, l), "Mx": (l, l), "Jbar": (m, l), "Gam": (m, m), "AtA": (l, l), "eigw": (l,),
        "eigV": (l, l),
        "tau": (N_SLOTS, m), "T": (N_SLOTS, m, m), "S": (N_SLOTS, m, 3), "prev_dq": (m,), "qdd": (m,), "Xd": (lp,),
        "Xdd": (lp,), "Xddd": (lp,), "dX": (l,), "dXdot": (l,), "Xdd_l": (l,), "rx": (2 * l,), "integral": (l,),
        "Xv": (l,), "Xvd": (l,), "e": (l,), "EV": (l,), "u": (l,), "w": (l,), "tl": (max(l, 3),),
        "tl2": (max(l, 3),), "tm": (m,), "tm2": (m,), "null": (m,), "tauo": (m,), "Mo_s": (lp, lp),
        "Bo_s": (lp, lp), "Ko_s": (lp, lp), "Gp": (lp, lp), "Pa": (lp, lp), "v3": (12,), "JtGJ": (m, m),
        "tmm": (m, m), "GJ": (lp, m), "Kee": (m, lp), "xnew": (2 * l,), "pl3": (6,), "flags": (4,),
        "Rerr": (3, 3), "f_ext3": (N_SLOTS, 3), "Bm": (l, m), "KM": (l, l),
    }


# --------------------------------------------------------------------------------------------
# raw memory access (Pinocchio's arrays by address)
# --------------------------------------------------------------------------------------------
@intrinsic
def _voidptr(typingctx, src):
    """int64 address -> void* (to read Pinocchio's fixed buffers without passing them)."""
    sig = types.voidptr(src)

    def codegen(cgctx, builder, sig, args):
        return builder.inttoptr(args[0], cgutils.voidptr_t)

    return sig, codegen


def _emit_array(context, builder, arrty, addr, dims):
    """LLVM: the C-contiguous array of type ``arrty`` and shape ``dims`` (intp values) at the int64
    address ``addr``, without a reference count (what ``carray`` builds)."""
    dtype = context.get_data_type(arrty.dtype)
    item = context.get_abi_sizeof(dtype)
    strides, stride = [], context.get_constant(types.intp, item)
    for d in reversed(dims):  # C order: item · the product of the later dimensions
        strides.insert(0, stride)
        stride = builder.mul(stride, d)
    ary = context.make_array(arrty)(context, builder)
    context.populate_array(ary, data=builder.inttoptr(addr, dtype.as_pointer()),
                           shape=cgutils.pack_array(builder, dims), strides=cgutils.pack_array(builder, strides),
                           itemsize=context.get_constant(types.intp, item), meminfo=None)
    return ary._getvalue()


@intrinsic
def _mem(typingctx, addr, n):
    """int64 address, length n -> the float64 (n,) array there (``carray(_voidptr(addr), (n,))``
    emitted as LLVM directly: nothing to inline and type at each use)."""
    arrty = types.Array(types.float64, 1, "C")

    def codegen(context, builder, sig, args):
        return _emit_array(context, builder, arrty, context.cast(builder, args[0], sig.args[0], types.int64),
                           [context.cast(builder, args[1], sig.args[1], types.intp)])

    return arrty(addr, n), codegen


def address(a: np.ndarray) -> int:
    return int(a.__array_interface__["data"][0])


# --------------------------------------------------------------------------------------------
# small dense linear algebra (no LAPACK: its small calls allocate)
# --------------------------------------------------------------------------------------------
@njit(cache=True)
def chol(A, L, n):
    """Lower Cholesky factor L (rows 0..n−1) of the SPD n×n A (only A's lower triangle read), and
    the reciprocals of its diagonal in row n (L is (n+1)×n: solves multiply instead of divide);
    False if A is not SPD."""
    for j in range(n):
        s = A[j, j]
        for p in range(j):
            s -= L[j, p] * L[j, p]
        if not s > 0.0:
            return False
        d = math.sqrt(s)
        di = 1.0 / d
        L[j, j] = d
        L[n, j] = di
        for i in range(j + 1, n):
            s = A[i, j]
            for p in range(j):
                s -= L[i, p] * L[j, p]
            L[i, j] = s * di
        for i in range(j):
            L[i, j] = 0.0
    return True


@njit(cache=True)
def chol_solve(L, b, n):
    """In place b ← A⁻¹ b for A = L Lᵀ (:func:`chol`'s factor: forward then backward substitution)."""
    for i in range(n):
        s = b[i]
        for p in range(i):
            s -= L[i, p] * b[p]
        b[i] = s * L[n, i]
    for i in range(n - 1, -1, -1):
        s = b[i]
        for p in range(i + 1, n):
            s -= L[p, i] * b[p]
        b[i] = s * L[n, i]


@njit(cache=True)
def jacobi_eig(A, n, w, V, S):
    """Eigen-decomposition of the symmetric n×n A (cyclic Jacobi): w ascending, V columns; S scratch."""
    for i in range(n):
        for j in range(n):
            S[i, j] = A[i, j]
            V[i, j] = 1.0 if i == j else 0.0
    for _sweep in range(100):
        off = 0.0
        for i in range(n):
            for j in range(i + 1, n):
                off += S[i, j] * S[i, j]
        if off == 0.0:
            break
        for p in range(n):
            for q in range(p + 1, n):
                apq = S[p, q]
                if apq == 0.0:
                    continue
                theta = (S[q, q] - S[p, p]) / (2.0 * apq)
                t = (1.0 if theta >= 0.0 else -1.0) / (abs(theta) + math.sqrt(theta * theta + 1.0))
                c = 1.0 / math.sqrt(t * t + 1.0)
                s = t * c
                for r in range(n):
                    srp, srq = S[r, p], S[r, q]
                    S[r, p] = c * srp - s * srq
                    S[r, q] = s * srp + c * srq
                for r in range(n):
                    spr, sqr = S[p, r], S[q, r]
                    S[p, r] = c * spr - s * sqr
                    S[q, r] = s * spr + c * sqr
                S[p, q] = 0.0
                S[q, p] = 0.0
                for r in range(n):
                    vrp, vrq = V[r, p], V[r, q]
                    V[r, p] = c * vrp - s * vrq
                    V[r, q] = s * vrp + c * vrq
    for i in range(n):
        w[i] = S[i, i]
    for i in range(1, n):  # insertion sort, ascending
        j = i
        while j > 0 and w[j - 1] > w[j]:
            w[j - 1], w[j] = w[j], w[j - 1]
            for r in range(n):
                V[r, j - 1], V[r, j] = V[r, j], V[r, j - 1]
            j -= 1


@njit(cache=True)
def log3(R, out):
    """Rotation vector of R (Pinocchio's log3, the same branches)."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr >= 3.0:
        theta = 0.0
    elif tr <= -1.0:
        theta = math.pi
    else:
        theta = math.acos((tr - 1.0) / 2.0)
    if theta >= math.pi - 1e-2:
        # near π (Pinocchio's branch): |ω_i| from the diagonal; the sign of the largest component
        # from the antisymmetric part, the others relative to it from the symmetric off-diagonals
        # (R_ij + R_ji = 2(1 − cos θ) ω_i ω_j/θ²), so that exp₃ of the result is R even at π
        cphi = math.cos(theta - math.pi)
        beta = theta * theta / (1.0 + cphi)
        for a in range(3):
            x = (R[a, a] + cphi) * beta
            out[a] = math.sqrt(x) if x > 0.0 else 0.0
        i = 0
        if out[1] > out[i]:
            i = 1
        if out[2] > out[i]:
            i = 2
        j, k = (i + 1) % 3, (i + 2) % 3
        if R[k, j] - R[j, k] < 0.0:
            out[i] = -out[i]
        if (R[i, j] + R[j, i]) * out[i] < 0.0:
            out[j] = -out[j]
        if (R[i, k] + R[k, i]) * out[i] < 0.0:
            out[k] = -out[k]
    else:
        t = (theta / math.sin(theta) if theta > _TAYLOR3 else 1.0) / 2.0
        out[0] = t * (R[2, 1] - R[1, 2])
        out[1] = t * (R[0, 2] - R[2, 0])
        out[2] = t * (R[1, 0] - R[0, 1])


_TAYLOR3 = float(np.finfo(np.float64).eps ** (1.0 / 4.0))


# --------------------------------------------------------------------------------------------
# views of the flat arrays
# --------------------------------------------------------------------------------------------
def _view_codegen(addr_slot: int, off_slot: int, dtype, ndim: int, slotted: bool, first: int):
    """LLVM of a view (see :func:`_view_intrinsic`): args ([X,] I, part, *shape), I at ``first``."""
    arrty = types.Array(dtype, ndim, "C")

    def codegen(context, builder, sig, args):
        i64 = types.int64
        sig_args, args = sig.args[first:], args[first:]
        Iary = context.make_array(sig_args[0])(context, builder, args[0])

        def load(idx):
            return builder.load(cgutils.gep(builder, Iary.data, idx))

        part = context.cast(builder, args[1], sig_args[1], i64)
        dims = [context.cast(builder, a, t, types.intp) for a, t in zip(args[2:], sig_args[2:])]
        off = load(builder.add(part, context.get_constant(i64, off_slot)))
        if slotted:
            off = builder.add(off, builder.mul(dims[0], load(context.get_constant(i64, H_SLOT))))
        item = context.get_constant(i64, context.get_abi_sizeof(context.get_data_type(dtype)))
        addr = builder.add(load(context.get_constant(i64, addr_slot)), builder.mul(off, item))
        return _emit_array(context, builder, arrty, addr, dims)

    return arrty, codegen


def _view_intrinsic(addr_slot: int, off_slot: int, dtype, ndim: int, slotted: bool = False, flat_arg: bool = True):
    """An intrinsic ``f(X, I, part, *shape)``: the C-contiguous array of ``dtype`` and that shape
    at address ``I[addr_slot] + itemsize · (I[off_slot + part] (+ n · I[H_SLOT] when slotted))``
    (``X``, the flat array, is not read: its address is in I; ``flat_arg`` False: no X).

    It is what ``carray(_voidptr(...), shape)`` gives, emitted as LLVM directly: no numba IR to
    inline and type again at each of its ~160 uses (the front end of a cold compile)."""
    arrty, codegen = _view_codegen(addr_slot, off_slot, dtype, ndim, slotted, 1 if flat_arg else 0)
    if not flat_arg:
        def typer(typingctx, I, part, n):
            return arrty(I, part, n), codegen
    elif ndim == 1:
        def typer(typingctx, X, I, part, n):
            return arrty(X, I, part, n), codegen
    elif ndim == 2:
        def typer(typingctx, X, I, part, r, c):
            return arrty(X, I, part, r, c), codegen
    else:
        def typer(typingctx, X, I, part, a, r, c):
            return arrty(X, I, part, a, r, c), codegen
    return intrinsic(typer)


#: the views of the flat arrays: workspace W (and its current output slot), parameters P, integers I
_v = _view_intrinsic(H_WADDR, H_WOFF, types.float64, 1)
_m = _view_intrinsic(H_WADDR, H_WOFF, types.float64, 2)
_t3 = _view_intrinsic(H_WADDR, H_WOFF, types.float64, 3)
_sv = _view_intrinsic(H_WADDR, H_WOFF, types.float64, 1, slotted=True)
_pv = _view_intrinsic(H_PADDR, H_POFF, types.float64, 1)
_pm = _view_intrinsic(H_PADDR, H_POFF, types.float64, 2)
_iv = _view_intrinsic(H_IADDR, H_IOFF, types.int64, 1, flat_arg=False)


# --------------------------------------------------------------------------------------------
# pieces of the tick
# --------------------------------------------------------------------------------------------
@njit(cache=True)
def _point(oMi, jnt, off, p3):
    """World position of the point with local offset ``off`` on joint ``jnt``."""
    b = 12 * jnt
    for r in range(3):
        p3[r] = oMi[b + 9 + r] + oMi[b + r] * off[0] + oMi[b + 3 + r] * off[1] + oMi[b + 6 + r] * off[2]


@njit(cache=True)
def _point_rates(Jw, dJw, v, p3, sup, m, lp, Jp, pdot, Jpdv, wv, dwv):
    """Point Jacobian rows (lp×m), velocity ṗ and J̇_p θ̇ from the world-frame joint Jacobians.

    ``Jw``/``dJw``: data.J / data.dJ as flat column-major 6×nv; ``sup`` the support mask of the
    point's joint; ``wv``/``dwv`` (3,) scratch for ω = J_ang θ̇ and J̇_ang θ̇.
    """
    for r in range(3):
        wv[r] = 0.0
        dwv[r] = 0.0
    vl0 = 0.0
    vl1 = 0.0
    vl2 = 0.0
    al0 = 0.0
    al1 = 0.0
    al2 = 0.0
    for c in range(m):
        b = 6 * c
        if sup[c]:
            j0, j1, j2, j3, j4, j5 = Jw[b], Jw[b + 1], Jw[b + 2], Jw[b + 3], Jw[b + 4], Jw[b + 5]
            # J_p column = J_lin − p × J_ang
            c0 = j0 - (p3[1] * j5 - p3[2] * j4)
            c1 = j1 - (p3[2] * j3 - p3[0] * j5)
            c2 = j2 - (p3[0] * j4 - p3[1] * j3)
            vc = v[c]
            wv[0] += j3 * vc
            wv[1] += j4 * vc
            wv[2] += j5 * vc
            d0, d1, d2 = dJw[b], dJw[b + 1], dJw[b + 2]
            dwv[0] += dJw[b + 3] * vc
            dwv[1] += dJw[b + 4] * vc
            dwv[2] += dJw[b + 5] * vc
            al0 += d0 * vc
            al1 += d1 * vc
            al2 += d2 * vc
        else:
            c0 = c1 = c2 = 0.0
        Jp[0, c] = c0
        Jp[1, c] = c1
        if lp == 3:
            Jp[2, c] = c2
        vl0 += c0 * v[c]
        vl1 += c1 * v[c]
        vl2 += c2 * v[c]
    # J̇_p θ̇ = J̇_lin θ̇ − ṗ × ω − p × (J̇_ang θ̇)
    a0 = al0 - (vl1 * wv[2] - vl2 * wv[1]) - (p3[1] * dwv[2] - p3[2] * dwv[1])
    a1 = al1 - (vl2 * wv[0] - vl0 * wv[2]) - (p3[2] * dwv[0] - p3[0] * dwv[2])
    a2 = al2 - (vl0 * wv[1] - vl1 * wv[0]) - (p3[0] * dwv[1] - p3[1] * dwv[0])
    pdot[0] = vl0
    pdot[1] = vl1
    Jpdv[0] = a0
    Jpdv[1] = a1
    if lp == 3:
        pdot[2] = vl2
        Jpdv[2] = a2


@njit(cache=True)
def _impedance(P, I, i, depth, lp, Mo, Bo, Ko):
    """(Mo, Bo, Ko) of sphere i at ``depth`` = ρ − r (< 0 inside): constant, or eqs. (23)–(28)."""
    des = _iv(I, I_DES, I[H_K])
    k = I[H_K]
    if des[i]:
        r = _pv(P, I, P_RAD, k)[i]
        Tm = _pm(P, I, P_TM, lp, lp)
        zeta = _pm(P, I, P_ZETA, k, lp)
        omega = _pm(P, I, P_OMEGA, k, lp)
        Mmax = _pm(P, I, P_MMAX, k, lp)
        Me_m = _pv(P, I, P_MEM, lp)
        Be_m = _pv(P, I, P_BEM, lp)
        Ke_m = _pv(P, I, P_KEM, lp)
        s = -depth / r
        s = min(max(s, 0.0), 1.0)
        for a in range(lp):
            for b in range(lp):
                Mo[a, b] = 0.0
                Bo[a, b] = 0.0
                Ko[a, b] = 0.0
        for j in range(lp):
            mo = s * Mmax[i, j]
            tot = Me_m[j] + mo
            bo = 2.0 * zeta[i, j] * omega[i, j] * tot - Be_m[j]
            ko = omega[i, j] ** 2 * tot - Ke_m[j]
            for a in range(lp):
                ta = Tm[j, a]
                for b in range(lp):
                    tt = ta * Tm[j, b]
                    Mo[a, b] += tt * mo
                    Bo[a, b] += tt * bo
                    Ko[a, b] += tt * ko
    else:
        o = I[H_POFF + P_MO] + i * lp * lp
        ob = I[H_POFF + P_BO] + i * lp * lp
        ok = I[H_POFF + P_KO] + i * lp * lp
        for a in range(lp):
            for b in range(lp):
                Mo[a, b] = P[o + a * lp + b]
                Bo[a, b] = P[ob + a * lp + b]
                Ko[a, b] = P[ok + a * lp + b]


@njit(cache=True, inline="always")
def _object_rho(pos, vel, acc, valid, C3, i, j, lp):
    """ρ = |X_o − X⁽ⁱ⁾| (eq. 10) of object j from centre i, or −1 when the object is not usable
    (invalid, or a non-finite position/velocity/acceleration): the distance and force passes agree."""
    if not valid[j]:
        return -1.0
    for a in range(lp):
        if not (math.isfinite(pos[j, a]) and math.isfinite(vel[j, a]) and math.isfinite(acc[j, a])):
            return -1.0
    s = 0.0
    for a in range(lp):
        x = pos[j, a] - C3[i, a]
        s += x * x
    return math.sqrt(s)


@njit(cache=True, inline="always")
def _blend(depth, width):
    """Boundary-layer weight w(δ) = 3u² − 2u³, u = clip(δ/W, 0, 1), of a pair at penetration
    ``depth`` δ = r − ρ; 1 without a layer (W = 0). As :func:`ncic.virtual.boundary_weight`."""
    if not width > 0.0:
        return 1.0
    u = min(max(depth / width, 0.0), 1.0)
    return u * u * (3.0 - 2.0 * u)


@njit(cache=True)
def _sphere_rates(i, P, I, W, v, Jw, dJw, m, lp, k):
    jnt = _iv(I, I_PTJ, k + 1)[i]
    sup = _iv(I, I_SUP, (k + 1) * m)[i * m:(i + 1) * m]
    p3 = _m(W, I, W_C3, max(k, 1), 3)[i]
    Jc = _t3(W, I, W_JC, max(k, 1), lp, m)[i]
    Cdot = _m(W, I, W_CDOT, max(k, 1), lp)[i]
    Jcdv = _m(W, I, W_JCDV, max(k, 1), lp)[i]
    v3 = _v(W, I, W_V3, 12)
    _point_rates(Jw, dJw, v, p3, sup, m, lp, Jc, Cdot, Jcdv, v3[0:3], v3[3:6])
    return jnt


@njit(cache=True)
def _forces(P, I, W, v, Jw, dJw, pos, vel, acc, valid, planes, m, lp, k):
    """Eqs. (10)–(12) for every sphere, affine in θ̈ (F = F0 − G J⁽ⁱ⁾θ̈); rates of active spheres.

    A sphere with a boundary layer (P ``bwidth`` > 0) scales each pair's force — its θ̈-free part
    (into F0), its θ̈ coefficient (into G, hence T = ∂τ/∂θ̈) and its inertia (Moeff) — by the
    pair's weight w(δ) (:func:`_blend`): the weight depends on positions only."""
    C3 = _m(W, I, W_C3, max(k, 1), 3)
    Cdot = _m(W, I, W_CDOT, max(k, 1), lp)
    Jcdv = _m(W, I, W_JCDV, max(k, 1), lp)
    F0 = _m(W, I, W_F0, max(k, 1), lp)
    G = _t3(W, I, W_GG, max(k, 1), lp, lp)
    Moe = _t3(W, I, W_MOEFF, max(k, 1), lp, lp)
    act = _v(W, I, W_ACT, max(k, 1))
    dist = _v(W, I, W_DIST, max(k, 1))
    rad = _pv(P, I, P_RAD, k)
    bw = _pv(P, I, P_BW, max(k, 1))
    Mo = _m(W, I, W_MOS, lp, lp)
    Bo = _m(W, I, W_BOS, lp, lp)
    Ko = _m(W, I, W_KOS, lp, lp)
    Gp = _m(W, I, W_GP, lp, lp)
    Pa = _m(W, I, W_PA, lp, lp)
    t = _v(W, I, W_TL, 3)
    t2 = _v(W, I, W_TL2, 3)
    v3 = _v(W, I, W_V3, 12)
    exact = I[H_EXACT] != 0
    p = pos.shape[0]
    npl = planes.shape[0]
    for i in range(k):
        # distances first: the rates only for the spheres with something inside
        d = np.inf
        for j in range(p):
            rho = _object_rho(pos, vel, acc, valid, C3, i, j, lp)
            if rho >= 0.0 and rho - rad[i] < d:
                d = rho - rad[i]
        for n in range(npl):
            dd = 0.0
            for a in range(lp):
                dd += (C3[i, a] - planes[n, a]) * planes[n, 3 + a]
            dd -= rad[i]
            if dd < d:
                d = dd
        dist[i] = d
        act[i] = 1.0 if d < 0.0 else 0.0
        for a in range(lp):
            F0[i, a] = 0.0
            for b in range(lp):
                G[i, a, b] = 0.0
                Moe[i, a, b] = 0.0
        if not d < 0.0:
            continue
        _sphere_rates(i, P, I, W, v, Jw, dJw, m, lp, k)
        r = rad[i]
        for j in range(p):
            rho = _object_rho(pos, vel, acc, valid, C3, i, j, lp)
            if not (rho - r < 0.0 and rho > 0.0):
                continue
            _impedance(P, I, i, rho - r, lp, Mo, Bo, Ko)
            # a = X_r/ρ, dX_o = X_r − r a, Ẋ_r, Ẍ_r (at θ̈ = 0) into v3 slots
            for a in range(lp):
                xr = pos[j, a] - C3[i, a]
                ua = xr / rho
                v3[a] = ua  # a
                v3[3 + a] = xr - r * ua  # dX_o
                v3[6 + a] = vel[j, a] - Cdot[i, a]  # Ẋ_r
                v3[9 + a] = acc[j, a] - Jcdv[i, a]  # Ẍ_r0
            if exact:
                # ȧ = P Ẋ_r/ρ, P = I − aaᵀ; dẊ_o = Ẋ_r − r ȧ;
                # dẌ_o0 = (I − (r/ρ)P) Ẍ_r0 + r(2(ρ̇/ρ) ȧ + |ȧ|² a)
                rho_d = 0.0
                for a in range(lp):
                    rho_d += v3[a] * v3[6 + a]
                for a in range(lp):
                    s = 0.0
                    for b in range(lp):
                        pab = (1.0 if a == b else 0.0) - v3[a] * v3[b]
                        Pa[a, b] = pab
                        s += pab * v3[6 + b]
                    t[a] = s / rho  # ȧ
                ad2 = 0.0
                for a in range(lp):
                    ad2 += t[a] * t[a]
                for a in range(lp):
                    s = 0.0
                    for b in range(lp):
                        s += ((1.0 if a == b else 0.0) - (r / rho) * Pa[a, b]) * v3[9 + b]
                    t2[a] = s + r * (2.0 * (rho_d / rho) * t[a] + ad2 * v3[a])
                for a in range(lp):
                    v3[6 + a] = v3[6 + a] - r * t[a]
                    v3[9 + a] = t2[a]
                # Gp = Mo (I − (r/ρ)P)
                for a in range(lp):
                    for b in range(lp):
                        s = 0.0
                        for c in range(lp):
                            s += Mo[a, c] * ((1.0 if c == b else 0.0) - (r / rho) * Pa[c, b])
                        Gp[a, b] = s
            else:
                for a in range(lp):
                    for b in range(lp):
                        Gp[a, b] = Mo[a, b]
            wgt = _blend(r - rho, bw[i])
            for a in range(lp):
                s = 0.0
                for b in range(lp):
                    s += Mo[a, b] * v3[9 + b] + Bo[a, b] * v3[6 + b] + Ko[a, b] * v3[3 + b]
                F0[i, a] += wgt * s
                for b in range(lp):
                    G[i, a, b] += wgt * Gp[a, b]
                    Moe[i, a, b] += wgt * Mo[a, b]
        for n in range(npl):
            dd = 0.0
            for a in range(lp):
                dd += (C3[i, a] - planes[n, a]) * planes[n, 3 + a]
            if not dd < r:
                continue
            _impedance(P, I, i, dd - r, lp, Mo, Bo, Ko)
            ncd = 0.0
            ncj = 0.0
            for a in range(lp):
                ncd += planes[n, 3 + a] * Cdot[i, a]
                ncj += planes[n, 3 + a] * Jcdv[i, a]
            for a in range(lp):
                na = planes[n, 3 + a]
                v3[3 + a] = (r - dd) * na  # dX_o, continuous through contact (I10)
                v3[6 + a] = -na * ncd  # −n nᵀ Ċ
                v3[9 + a] = -na * ncj  # −n nᵀ J̇θ̇
            wgt = _blend(r - dd, bw[i])
            for a in range(lp):
                s = 0.0
                for b in range(lp):
                    s += Mo[a, b] * v3[9 + b] + Bo[a, b] * v3[6 + b] + Ko[a, b] * v3[3 + b]
                F0[i, a] += wgt * s
                for b in range(lp):
                    mn = 0.0
                    for c in range(lp):
                        mn += Mo[a, c] * planes[n, 3 + c]
                    G[i, a, b] += wgt * (mn * planes[n, 3 + b])
                    Moe[i, a, b] += wgt * Mo[a, b]


@njit(cache=True)
def chol_solve_cols(L, B, n, nc):
    """In place B ← A⁻¹ B for A = L Lᵀ (:func:`chol`), all nc columns of the n×nc B at once (the
    inner loop runs over independent columns)."""
    for i in range(n):
        for p in range(i):
            lip = L[i, p]
            for c in range(nc):
                B[i, c] -= lip * B[p, c]
        d = L[n, i]
        for c in range(nc):
            B[i, c] *= d
    for i in range(n - 1, -1, -1):
        for p in range(i + 1, n):
            lpi = L[p, i]
            for c in range(nc):
                B[i, c] -= lpi * B[p, c]
        d = L[n, i]
        for c in range(nc):
            B[i, c] *= d


@njit(cache=True)
def _opspace(W, I, m, l, w_min):
    """Mx = (J M̂⁻¹ Jᵀ)⁻¹, J̄ = A Mx, Γ = I − A(AᵀA)⁻¹Aᵀ (A = M̂⁻¹Jᵀ); regularised where the
    manipulability w = √det(J Jᵀ) is below ``w_min`` (> 0).

    Outside the region (w ≥ w_min, or w_min = 0) the arithmetic is that of the plain inverse
    (Cholesky of Λ⁻¹ = J M̂⁻¹ Jᵀ). Inside it (docs/paper.md §8) the eigenvalues λ of Λ⁻¹ are
    floored at ε(w) = (1 − w/w_min)² tr(Λ⁻¹)/l before inversion, Mx = V diag(1/max(λ, ε)) Vᵀ
    (:func:`jacobi_eig`), and Γ = I − A A⁺; ε = 0 at the border, so Mx (and the torque) is
    continuous on entry. w is the product of the diagonal of the Cholesky factor of J Jᵀ
    (0 when J Jᵀ is not positive definite), written to the flags' slot ``F_W``.
    """
    Ms = _m(W, I, W_MS, m, m)
    Lm = _m(W, I, W_LM, m + 1, m)
    J = _m(W, I, W_JT, l, m)
    A = _m(W, I, W_A, m, l)
    Lam = _m(W, I, W_LAM, l, l)
    Ll = _m(W, I, W_LL, l + 1, l)
    Mx = _m(W, I, W_MX, l, l)
    Jbar = _m(W, I, W_JBAR, m, l)
    Gam = _m(W, I, W_GAM, m, m)
    AtA = _m(W, I, W_ATA, l, l)
    Bm = _m(W, I, W_BM, l, m)
    ew = _v(W, I, W_EIGW, l)
    eV = _m(W, I, W_EIGV, l, l)
    flags = _v(W, I, W_FLAGS, 4)
    if not chol(Ms, Lm, m):
        flags[F_OK] = 0.0
        return
    reg = False
    if w_min > 0.0:
        # Yoshikawa's w = √det(J Jᵀ) = Π diag(chol(J Jᵀ)) (AtA and Ll are scratch until below)
        for a in range(l):
            for b in range(a + 1):
                x = 0.0
                for r in range(m):
                    x += J[a, r] * J[b, r]
                AtA[a, b] = x
        manip = 0.0
        if chol(AtA, Ll, l):
            manip = 1.0
            for a in range(l):
                manip *= Ll[a, a]
        flags[F_W] = manip
        reg = manip < w_min
    for r in range(m):
        for c in range(l):
            A[r, c] = J[c, r]
    chol_solve_cols(Lm, A, m, l)  # A = M̂⁻¹ Jᵀ
    for a in range(l):
        for b in range(l):
            Lam[a, b] = 0.0
        for r in range(m):
            jar = J[a, r]
            for b in range(l):
                Lam[a, b] += jar * A[r, b]
    for a in range(l):  # exact symmetry (the eigen-decomposition and the Cholesky read one half)
        for b in range(a + 1, l):
            x = 0.5 * (Lam[a, b] + Lam[b, a])
            Lam[a, b] = x
            Lam[b, a] = x
    if reg:
        trace = 0.0
        for a in range(l):
            trace += Lam[a, a]
        floor = (1.0 - flags[F_W] / w_min) ** 2 * trace / l
        jacobi_eig(Lam, l, ew, eV, Ll)
        for a in range(l):
            for b in range(l):
                s = 0.0
                for c in range(l):
                    s += eV[a, c] * eV[b, c] / max(ew[c], floor)
                Mx[a, b] = s
    else:
        if not chol(Lam, Ll, l):
            flags[F_OK] = 0.0
            return
        for a in range(l):
            for b in range(l):
                Mx[a, b] = 1.0 if a == b else 0.0
        chol_solve_cols(Ll, Mx, l, l)
    flags[F_REG] = 1.0 if reg else 0.0
    for r in range(m):
        for c in range(l):
            Jbar[r, c] = 0.0
        for b in range(l):
            arb = A[r, b]
            for c in range(l):
                Jbar[r, c] += arb * Mx[b, c]
    # Γ = I − A (AᵀA)⁻¹ Aᵀ; at a singularity (regularised) I − A A⁺ from the eigenpairs of AᵀA
    for a in range(l):
        for b in range(l):
            AtA[a, b] = 0.0
    for r in range(m):
        for a in range(l):
            ara = A[r, a]
            for b in range(l):
                AtA[a, b] += ara * A[r, b]
    if reg:
        jacobi_eig(AtA, l, ew, eV, Ll)
        cut = (1e-10 * math.sqrt(max(ew[l - 1], 0.0))) ** 2
        # B = A V diag(1/s²) (only s² > cut), Γ = I − B (A V)ᵀ
        for r in range(m):
            for c in range(m):
                s = 0.0
                for e in range(l):
                    if ew[e] > cut:
                        av_r = 0.0
                        av_c = 0.0
                        for b in range(l):
                            av_r += A[r, b] * eV[b, e]
                            av_c += A[c, b] * eV[b, e]
                        s += av_r * av_c / ew[e]
                Gam[r, c] = (1.0 if r == c else 0.0) - s
    else:
        if not chol(AtA, Ll, l):
            flags[F_OK] = 0.0
            return
        for b in range(l):
            for c in range(m):
                Bm[b, c] = A[c, b]
        chol_solve_cols(Ll, Bm, l, m)  # (AᵀA)⁻¹ Aᵀ
        for r in range(m):
            for c in range(m):
                Gam[r, c] = 1.0 if r == c else 0.0
            for b in range(l):
                arb = A[r, b]
                for c in range(m):
                    Gam[r, c] -= arb * Bm[b, c]


def _tick_c(t, qa, va, pa, vla, aa, vda, p, f3a, fade, w_min, slot, stamp, iaddr):
    """One control tick (see module docstring), compiled as a C function (:func:`tick_fn_address`;
    :func:`tick` is its caller with arrays): ``qa``, ``va``, ``f3a`` the addresses of θ (m,), θ̇ (m,)
    and F_ext (3,); ``pa``, ``vla``, ``aa``, ``vda`` of the p object points' positions, velocities,
    accelerations (p, 3) and valid flags (p,). Returns :data:`TICK_OK`, or :data:`TICK_NOT_SPD`
    if M̂ or J M̂⁻¹Jᵀ is not SPD.

    ``iaddr``: address of the kernel's integer parameters I (:class:`TickKernel`), which hold the
    addresses of P, W, the record row, Pinocchio's buffers and the planes; ``slot`` the output
    slot (τ, T, S, F_ext) to write. ``I[H_MODE]`` bit 0: θ̈ is the
    estimator's (its buffer at ``I[H_QDDADDR]``), else the backward difference of ``v`` against
    the previous call's; bit 1: ideal mode, the law uses θ̈ = 0 (the θ̈ estimate is only logged).
    ``I[H_SENS]``: also write T = ∂τ/∂θ̈ (m×m) and S = ∂τ/∂F_ext (m×3) (NCIC law only).
    ``I[H_OE]`` = p > 0: the FIR object estimator (:func:`fir_objects`, its packed states by
    address in I) runs first on the reading (``pos``, ``valid``, ``stamp``) and its estimates
    (NaN rows: never seen, then ignored) replace ``pos``, ``vel``, ``acc``. ``w_min``: the
    manipulability below which the operational space is regularised (:func:`_opspace`; 0: never).
    """
    I = carray(_voidptr(iaddr), (H_SIZE,), dtype=np.int64)
    m = I[H_M]
    q, v, f3 = _mem(qa, m), _mem(va, m), _mem(f3a, 3)
    pos = carray(_voidptr(pa), (p, 3), dtype=np.float64)
    vel = carray(_voidptr(vla), (p, 3), dtype=np.float64)
    acc = carray(_voidptr(aa), (p, 3), dtype=np.float64)
    valid = carray(_voidptr(vda), (p,), dtype=np.bool_)
    I[H_SLOT] = slot
    po = I[H_OE]
    if po > 0:
        So = _mem(I[H_OE_SO], I[H_OE_NO])
        fir_objects(stamp, pos, valid, So, _mem(I[H_OE_S1], I[H_OE_N1]), _mem(I[H_OE_S2], I[H_OE_N2]))
        pos = carray(_voidptr(I[H_OE_SO] + 8 * (3 + 3 * po)), (po, 3), dtype=np.float64)
        vel = carray(_voidptr(I[H_OE_SO] + 8 * (3 + 6 * po)), (po, 3), dtype=np.float64)
        acc = carray(_voidptr(I[H_OE_SO] + 8 * (3 + 9 * po)), (po, 3), dtype=np.float64)
    row = _mem(I[H_ROWADDR], I[H_ROWSIZE])
    P = _mem(I[H_PADDR], 1)
    W = _mem(I[H_WADDR], 1)
    qdd_given = I[H_MODE]
    sens = I[H_SENS] != 0
    planes = carray(_voidptr(I[H_PLADDR]), (I[H_NPL], 6), dtype=np.float64)
    m, l, lp, k = I[H_M], I[H_L], I[H_LP], I[H_K]
    kk = max(k, 1)
    pose = I[H_POSE] != 0
    nv = I[H_NV]
    flags = _v(W, I, W_FLAGS, 4)
    flags[F_OK] = 1.0
    flags[F_REG] = 0.0
    Mp = _mem(I[H_AM], nv * nv)
    nle = _mem(I[H_ANLE], nv)
    gp = _mem(I[H_AG], nv)
    Jw = _mem(I[H_AJ], 6 * nv)
    dJw = _mem(I[H_ADJ], 6 * nv)
    oMi = _mem(I[H_AOMI], 12 * I[H_NJ])
    # --- θ̈ used by the law and the one logged
    qdd = _v(W, I, W_QDD, m)
    prev = _v(W, I, W_PREV, m)
    dt = _pv(P, I, P_DT, 1)[0]
    if qdd_given & 1:
        qdd_in = _mem(I[H_QDDADDR], m)
        for r in range(m):
            qdd[r] = qdd_in[r]
    else:
        for r in range(m):
            qdd[r] = (v[r] - prev[r]) / dt
            prev[r] = v[r]
    ideal = (qdd_given & 2) != 0
    # --- model terms: M symmetrised from its upper triangle, ĥ = nle + D θ̇, ĝ
    Ms = _m(W, I, W_MS, m, m)
    h = _v(W, I, W_H, m)
    g = _v(W, I, W_G, m)
    damp = _pv(P, I, P_DAMP, m)
    for c in range(m):
        for r in range(c + 1):
            x = Mp[r + c * nv]
            Ms[r, c] = x
            Ms[c, r] = x
        h[c] = damp[c] * v[c] + nle[c]
        g[c] = gp[c]
    # --- end-effector: position, task Jacobian, velocity, J̇θ̇ (and rotation for pose)
    pt_joint = _iv(I, I_PTJ, k + 1)
    sup = _iv(I, I_SUP, (k + 1) * m)
    ptoff = _pm(P, I, P_PTOFF, k + 1, 3)
    X3 = _v(W, I, W_X3, 3)
    J = _m(W, I, W_JT, l, m)
    Xdot = _v(W, I, W_XDOT, l)
    Jdv = _v(W, I, W_JDV, l)
    v3 = _v(W, I, W_V3, 12)
    je = pt_joint[k]
    _point(oMi, je, ptoff[k], X3)
    _point_rates(Jw, dJw, v, X3, sup[k * m:(k + 1) * m], m, lp, J, Xdot, Jdv, v3[0:3], v3[3:6])
    R = _m(W, I, W_R, 3, 3)
    if pose:
        # angular rows: J_ang (masked), ω, J̇_ang θ̇; R = R_j R_f
        b0 = 12 * je
        Ree = _pm(P, I, P_REE, 3, 3)
        for a in range(3):
            for b in range(3):
                s = 0.0
                for c in range(3):
                    s += oMi[b0 + 3 * c + a] * Ree[c, b]
                R[a, b] = s
        se = sup[k * m:(k + 1) * m]
        for a in range(3):
            wa = 0.0
            da = 0.0
            for c in range(m):
                x = Jw[6 * c + 3 + a] if se[c] else 0.0
                J[3 + a, c] = x
                wa += x * v[c]
                if se[c]:
                    da += dJw[6 * c + 3 + a] * v[c]
            Xdot[3 + a] = wa
            Jdv[3 + a] = da
    # --- sphere centres (rates only where active, in _forces)
    C3 = _m(W, I, W_C3, kk, 3)
    for i in range(k):
        _point(oMi, pt_joint[i], ptoff[i], C3[i])
    # --- desired trajectory (docs/paper.md §1.5)
    Xd = _v(W, I, W_XD, lp)
    Xdd = _v(W, I, W_XDD, lp)
    Xddd = _v(W, I, W_XDDD, lp)
    tk = I[H_TRAJ]
    if tk <= 1:
        X0 = _pv(P, I, P_X0, lp)
        X1 = _pv(P, I, P_X1, lp)
        tr = _pv(P, I, P_TRAJ, 2)
        if tk == 0:
            for a in range(lp):
                Xd[a] = X0[a]
                Xdd[a] = 0.0
                Xddd[a] = 0.0
        else:
            T = tr[0]
            s = min(max((t - tr[1]) / T, 0.0), 1.0)
            pp = s ** 3 * (10 - 15 * s + 6 * s ** 2)
            if 0.0 < s < 1.0:
                dp = 30 * s ** 2 * (1 - s) ** 2 / T
                ddp = 60 * s * (1 - 3 * s + 2 * s ** 2) / T ** 2
            else:
                dp = 0.0
                ddp = 0.0
            for a in range(lp):
                dd = X1[a] - X0[a]
                Xd[a] = X0[a] + dd * pp
                Xdd[a] = dd * dp
                Xddd[a] = dd * ddp
    # (tk == 2: Xd, Xdd, Xddd written by the caller)
    # --- virtual forces (10)–(12)
    _forces(P, I, W, v, Jw, dJw, pos, vel, acc, valid, planes, m, lp, k)
    # --- operational space
    _opspace(W, I, m, l, w_min)
    if flags[F_OK] == 0.0:
        return TICK_NOT_SPD
    _law(t, q, v, qdd, ideal, f3, fade, sens, P, I, W, m, l, lp, k)
    fo = _sv(W, I, W_FEXT, 3)
    for a in range(3):
        fo[a] = f3[a]
    # --- the record row
    _row(t, fade, P, I, W, row, m, l, lp, k)
    return TICK_OK


#: returns of :func:`_tick_c` (0: it raised; numba's C wrapper then prints the exception and
#: returns 0)
TICK_OK, TICK_NOT_SPD = 1, 2
#: the C signature of :func:`_tick_c`: t, the addresses of q, v, positions, velocities,
#: accelerations, valid, the points p, the address of f3, fade, w_min, slot, stamp, iaddr
_TICK_SIG = types.int64(types.float64, *(types.int64,) * 8, types.float64, types.float64, types.int64,
                        types.float64, types.int64)


@intrinsic
def _call_tick(typingctx, fn, t, qa, va, pa, vla, aa, vda, p, f3a, fade, w_min, slot, stamp, iaddr):
    """Call the C function at address ``fn`` with :data:`_TICK_SIG` (the compiled :func:`_tick_c`)."""
    sig = types.int64(fn, t, qa, va, pa, vla, aa, vda, p, f3a, fade, w_min, slot, stamp, iaddr)

    def codegen(context, builder, sig, args):
        from llvmlite import ir

        fnty = ir.FunctionType(context.get_value_type(_TICK_SIG.return_type),
                               [context.get_value_type(a) for a in _TICK_SIG.args])
        ptr = builder.inttoptr(context.cast(builder, args[0], sig.args[0], types.int64), fnty.as_pointer())
        vals = [context.cast(builder, a, at, ct) for a, at, ct in zip(args[1:], sig.args[1:], _TICK_SIG.args)]
        return builder.call(ptr, vals)

    return sig, codegen


_tick_cfunc = None
_tick_cfunc_lock = threading.Lock()


def tick_fn_address() -> int:
    """The address of :func:`_tick_c` compiled as a C function (numba ``cfunc``, cached on disk
    like the rest; compiled, or loaded, at the first call, and then the process waits for a
    second one compiling the other kernels, if :func:`prepare_kernels` started one)."""
    global _tick_cfunc
    if _tick_cfunc is None:
        with _tick_cfunc_lock:  # one C function per process: every kernel's I holds its address
            if _tick_cfunc is None:
                from numba import cfunc

                from ncic import precompile

                fn = cfunc(_TICK_SIG, cache=True)(_tick_c)
                precompile.wait()  # a cold cache: what the second process compiled meanwhile is loaded
                _tick_cfunc = fn
    return _tick_cfunc.address


@njit(cache=True)
def tick(t, q, v, pos, vel, acc, valid, f3, fade, w_min, slot, stamp, iaddr):
    """One control tick (see :func:`_tick_c`, module docstring). Returns False if M̂ or J M̂⁻¹Jᵀ is
    not SPD (or the tick raised: numba printed it).

    The tick itself is compiled once, as a C function whose address is in ``I[H_TICKFN]``: every
    compiled caller (this, :func:`ncic.kernel_loop.tick_loop`, the lean simulated tick's stages)
    calls it there instead of linking it in, which would have numba optimise and generate the
    whole law again for each (≈ 2–3 s of a cold compile apiece)."""
    I = carray(_voidptr(iaddr), (H_SIZE,), dtype=np.int64)
    return _call_tick(I[H_TICKFN], t, q.ctypes.data, v.ctypes.data, pos.ctypes.data, vel.ctypes.data,
                      acc.ctypes.data, valid.ctypes.data, pos.shape[0], f3.ctypes.data, fade, w_min, slot, stamp,
                      iaddr) == TICK_OK


@njit(cache=True)
def _law(t, q, v, qdd_meas, ideal, f3, fade, sens, P, I, W, m, l, lp, k):
    """Eq. (15) fused (or the robust law (48)–(51)); writes τ, F and, with ``sens``, T and S."""
    kk = max(k, 1)
    ee = I[H_EE]
    robust = I[H_ROBUST] != 0
    J = _m(W, I, W_JT, l, m)
    X3 = _v(W, I, W_X3, 3)
    Xdot = _v(W, I, W_XDOT, l)
    Jdv = _v(W, I, W_JDV, l)
    Mx = _m(W, I, W_MX, l, l)
    Jbar = _m(W, I, W_JBAR, m, l)
    Gam = _m(W, I, W_GAM, m, m)
    h = _v(W, I, W_H, m)
    g = _v(W, I, W_G, m)
    Jc = _t3(W, I, W_JC, kk, lp, m)
    F0 = _m(W, I, W_F0, kk, lp)
    G = _t3(W, I, W_GG, kk, lp, lp)
    act = _v(W, I, W_ACT, kk)
    F = _m(W, I, W_F, kk, lp)
    Xd = _v(W, I, W_XD, lp)
    Xdd = _v(W, I, W_XDD, lp)
    Xddd = _v(W, I, W_XDDD, lp)
    dX = _v(W, I, W_DX, l)
    dXdot = _v(W, I, W_DXDOT, l)
    Xdl = _v(W, I, W_XDDL, l)
    u = _v(W, I, W_U, l)
    w = _v(W, I, W_W, l)
    tl = _v(W, I, W_TL, l)
    null = _v(W, I, W_NULL, m)
    tauo = _v(W, I, W_TAUO, m)
    tau = _sv(W, I, W_TAU, m)
    Me_inv = _pm(P, I, P_MEINV, l, l)
    MeKe = _pm(P, I, P_MEINVKE, l, l)
    MeBe = _pm(P, I, P_MEINVBE, l, l)
    alpha = _pv(P, I, P_ALPHA, 1)[0]
    thd = _pv(P, I, P_THD, m)
    # θ̈ in the law: 0 in ideal mode (the simulator adds T θ̈)
    # task error: positions X − X_d; pose: log₃(R R_dᵀ)
    for a in range(lp):
        dX[a] = X3[a] - Xd[a]
        dXdot[a] = Xdot[a] - Xdd[a]
        Xdl[a] = Xddd[a]
    if l > lp:
        R = _m(W, I, W_R, 3, 3)
        Rd = _pm(P, I, P_RD, 3, 3)
        Re = _m(W, I, W_RERR, 3, 3)
        for a in range(3):
            for b in range(3):
                s = 0.0
                for c in range(3):
                    s += R[a, c] * Rd[b, c]
                Re[a, b] = s
        log3(Re, dX[3:6])
        for a in range(3, 6):
            dXdot[a] = Xdot[a]
            Xdl[a] = 0.0
    # sphere forces at the θ̈ used (12), faded: F = fade (F0 − G J⁽ⁱ⁾θ̈)
    jqv = _v(W, I, W_TL2, 3)
    for i in range(k):
        if act[i] == 0.0:
            for a in range(lp):
                F[i, a] = 0.0
            continue
        if not ideal:
            Ji = Jc[i]
            for b in range(lp):
                jq = 0.0
                for c in range(m):
                    jq += Ji[b, c] * qdd_meas[c]
                jqv[b] = jq
        for a in range(lp):
            s = 0.0
            if not ideal:
                for b in range(lp):
                    s += G[i, a, b] * jqv[b]
            F[i, a] = fade * (F0[i, a] - s)
    ee_active = ee >= 0 and act[ee] != 0.0
    # u = Me⁻¹(Ke dX + Be dẊ) − Me⁻¹(F_ext + F_o⁽ⁿ⁾) + J̇θ̇ − Ẍ_d   (robust: − Me⁻¹ E_V as well)
    for a in range(l):
        ft = 0.0
        if a < lp:
            ft = f3[a]
            if ee_active:
                ft += F[ee, a]
        tl[a] = ft
    if robust:
        rx = _v(W, I, W_RX, 2 * l)
        integ = _v(W, I, W_INT, l)
        Xv = _v(W, I, W_XV, l)
        Xvd = _v(W, I, W_XVD, l)
        e = _v(W, I, W_E, l)
        EV = _v(W, I, W_EV, l)
        Tc = _pv(P, I, P_TC, 1)[0]
        K1 = _pm(P, I, P_K1, l, l)
        K2 = _pm(P, I, P_K2, l, l)
        K3 = _pm(P, I, P_K3, l, l)
        for a in range(l):
            Xv[a] = Xd[a] + rx[a]
            Xvd[a] = Xdd[a] + rx[l + a]
            e[a] = X3[a] - Xv[a]
        for a in range(l):
            Xvd_e = Xdot[a] - Xvd[a]
            dXdot[a] = Xvd_e  # borrow: ė (restored below)
        if I[H_REN] != 0:
            for a in range(l):
                integ[a] += Tc * e[a]
            for a in range(l):
                s = 0.0
                for b in range(l):
                    s += K1[a, b] * integ[b] + K2[a, b] * e[b] + K3[a, b] * dXdot[b]
                EV[a] = -s
        else:
            for a in range(l):
                EV[a] = 0.0
        for a in range(l):
            dXdot[a] = Xdot[a] - Xdd[a]
    for a in range(l):
        s = 0.0
        for b in range(l):
            s += MeKe[a, b] * dX[b] + MeBe[a, b] * dXdot[b] - Me_inv[a, b] * tl[b]
            if robust:
                s -= Me_inv[a, b] * _v(W, I, W_EV, l)[b]
        u[a] = s + Jdv[a] - Xdl[a]
    for a in range(l):
        s = 0.0
        for b in range(l):
            s += Mx[a, b] * u[b]
        w[a] = -s
        if a < lp:
            w[a] -= f3[a]
    full = I[H_FULL] != 0 and not robust
    if not full:  # + J̄ᵀ ĥ (robust: J̄ᵀ(ĥ − ĝ))
        for a in range(l):
            s = 0.0
            for r in range(m):
                s += Jbar[r, a] * (h[r] - g[r] if robust else h[r])
            w[a] += s
    for r in range(m):
        s = 0.0
        for a in range(l):
            s += J[a, r] * w[a]
        if full:
            s += h[r]
        elif robust:
            s += g[r]
        tau[r] = s
    # eq. (7) and the arm spheres' {(1−α)I + αΓ} Σ J⁽ⁱ⁾ᵀ F_o⁽ⁱ⁾, one Γ product
    Mj = _pm(P, I, P_MJ, m, m)
    Bj = _pm(P, I, P_BJ, m, m)
    Kj = _pm(P, I, P_KJ, m, m)
    jimp = I[H_JIMP] != 0
    for r in range(m):
        s = 0.0
        if jimp:
            for c in range(m):
                s += Bj[r, c] * v[c] + Kj[r, c] * (q[c] - thd[c])
                if not ideal:
                    s += Mj[r, c] * qdd_meas[c]
        null[r] = -s
        tauo[r] = 0.0
    n_arm = 0
    for i in range(k):
        if act[i] == 0.0 or i == ee:
            continue
        n_arm += 1
        for r in range(m):
            s = 0.0
            for a in range(lp):
                s += Jc[i, a, r] * F[i, a]
            tauo[r] += s
    if n_arm:
        for r in range(m):
            null[r] += alpha * tauo[r]
            tau[r] += (1.0 - alpha) * tauo[r]
    for r in range(m):
        s = 0.0
        for c in range(m):
            s += Gam[r, c] * null[c]
        tau[r] += s
    if robust:  # the filter update with the input held over the period (ZOH)
        _v(W, I, W_FLAGS, 4)[F_CALLS] += 1.0
        rx = _v(W, I, W_RX, 2 * l)
        xn = _v(W, I, W_XNEW, 2 * l)
        Phi = _pm(P, I, P_PHI, 2 * l, 2 * l)
        Gd = _pm(P, I, P_GD, 2 * l, l)
        for a in range(2 * l):
            s = 0.0
            for b in range(2 * l):
                s += Phi[a, b] * rx[b]
            for b in range(l):
                s += Gd[a, b] * tl[b]
            xn[a] = s
        for a in range(2 * l):
            rx[a] = xn[a]
    if sens and not robust:
        _sensitivities(fade, P, I, W, m, l, lp, k, ee_active, n_arm > 0, alpha, jimp)


@njit(cache=True)
def _sensitivities(fade, P, I, W, m, l, lp, k, ee_active, n_arm, alpha, jimp):
    """T = −ΓMj − fade(Jᵀ Mx Me⁻¹)G⁽ⁿ⁾J − fade{(1−α)ΣJ⁽ⁱ⁾ᵀG⁽ⁱ⁾J⁽ⁱ⁾ + αΓΣ…}; S = JᵀMxMe⁻¹ − Jᵀ (force columns)."""
    kk = max(k, 1)
    ee = I[H_EE]
    J = _m(W, I, W_JT, l, m)
    Mx = _m(W, I, W_MX, l, l)
    Gam = _m(W, I, W_GAM, m, m)
    Jc = _t3(W, I, W_JC, kk, lp, m)
    G = _t3(W, I, W_GG, kk, lp, lp)
    act = _v(W, I, W_ACT, kk)
    T = _sv(W, I, W_T, m * m).reshape((m, m))
    S = _sv(W, I, W_S, m * 3).reshape((m, 3))
    Kee = _m(W, I, W_KEE, m, lp)
    GJ = _m(W, I, W_GJ, lp, m)
    JtGJ = _m(W, I, W_JTGJ, m, m)
    Me_inv = _pm(P, I, P_MEINV, l, l)
    Mj = _pm(P, I, P_MJ, m, m)
    # Kee = Jᵀ (Mx Me⁻¹)[:, :lp]; S = Kee − Jᵀ[:, :lp]
    KM = _m(W, I, W_KM, l, l)
    for a in range(l):
        for c in range(lp):
            KM[a, c] = 0.0
        for b in range(l):
            mab = Mx[a, b]
            for c in range(lp):
                KM[a, c] += mab * Me_inv[b, c]
    for r in range(m):
        for c in range(lp):
            Kee[r, c] = 0.0
        for a in range(l):
            jar = J[a, r]
            for c in range(lp):
                Kee[r, c] += jar * KM[a, c]
        for c in range(lp):
            S[r, c] = Kee[r, c] - J[c, r]
        for c in range(lp, 3):
            S[r, c] = 0.0
    # Σ J⁽ⁱ⁾ᵀ G⁽ⁱ⁾ J⁽ⁱ⁾ over the active arm spheres
    M2 = _m(W, I, W_TMM, m, m)
    if n_arm:
        for r in range(m):
            for c in range(m):
                JtGJ[r, c] = 0.0
        for i in range(k):
            if act[i] == 0.0 or i == ee:
                continue
            Gi = G[i]
            Ji = Jc[i]
            for a in range(lp):
                for c in range(m):
                    GJ[a, c] = 0.0
                for b in range(lp):
                    gab = Gi[a, b]
                    for c in range(m):
                        GJ[a, c] += gab * Ji[b, c]
            for r in range(m):
                for a in range(lp):
                    jar = Ji[a, r]
                    for c in range(m):
                        JtGJ[r, c] += jar * GJ[a, c]
    # T = −Γ(Mj + fade α ΣJᵀGJ) − fade(1−α) ΣJᵀGJ − fade Kee G⁽ⁿ⁾ J: one Γ product
    fa = fade * alpha
    fb = fade * (1.0 - alpha)
    for r in range(m):
        for c in range(m):
            x = Mj[r, c] if jimp else 0.0
            if n_arm:
                x += fa * JtGJ[r, c]
            M2[r, c] = x
    for r in range(m):
        for c in range(m):
            T[r, c] = -fb * JtGJ[r, c] if n_arm else 0.0
        for b in range(m):
            grb = Gam[r, b]
            for c in range(m):
                T[r, c] -= grb * M2[b, c]
    if ee_active:
        for a in range(lp):
            for c in range(m):
                GJ[a, c] = 0.0
            for b in range(lp):
                gab = G[ee, a, b]
                for c in range(m):
                    GJ[a, c] += gab * J[b, c]
        for r in range(m):
            for a in range(lp):
                ka = fade * Kee[r, a]
                for c in range(m):
                    T[r, c] -= ka * GJ[a, c]


@njit(cache=True)
def _row(t, fade, P, I, W, row, m, l, lp, k):
    """The per-tick record fields this tick owns (3-D world vectors; z = 0 in planar_xy)."""
    kk = max(k, 1)
    o = I[H_ROW + 0]
    if o < 0:  # no record row (the policy's kernel)
        return
    row[o] = t
    qdd = _v(W, I, W_QDD, m)
    tau = _sv(W, I, W_TAU, m)
    o1 = I[H_ROW + 1]
    o2 = I[H_ROW + 2]
    for r in range(m):
        row[o1 + r] = qdd[r]
        row[o2 + r] = tau[r]
    X3 = _v(W, I, W_X3, 3)
    Xd = _v(W, I, W_XD, lp)
    Xdot = _v(W, I, W_XDOT, l)
    oX, oXd, oXdot = I[H_ROW + 3], I[H_ROW + 4], I[H_ROW + 5]
    for a in range(3):
        row[oX + a] = X3[a]
        row[oXd + a] = Xd[a] if a < lp else 0.0
        row[oXdot + a] = Xdot[a] if a < lp else 0.0
    C3 = _m(W, I, W_C3, kk, 3)
    F = _m(W, I, W_F, kk, lp)
    act = _v(W, I, W_ACT, kk)
    dist = _v(W, I, W_DIST, kk)
    oc, of, oa, od = I[H_ROW + 6], I[H_ROW + 7], I[H_ROW + 8], I[H_ROW + 9]
    for i in range(k):
        for a in range(3):
            row[oc + 3 * i + a] = C3[i, a]
            row[of + 3 * i + a] = F[i, a] if a < lp else 0.0
        row[oa + i] = act[i]
        row[od + i] = dist[i]
    row[I[H_ROW + 10]] = fade
    row[I[H_ROW + 11]] = _v(W, I, W_FLAGS, 4)[F_REG]
    if I[H_ROBUST] != 0 and I[H_ROW + 12] >= 0:
        Xv = _v(W, I, W_XV, l)
        e = _v(W, I, W_E, l)
        EV = _v(W, I, W_EV, l)
        ov, oe, oev = I[H_ROW + 12], I[H_ROW + 13], I[H_ROW + 14]
        for a in range(3):
            row[ov + a] = Xv[a] if a < l else 0.0
            row[oe + a] = e[a] if a < l else 0.0
            row[oev + a] = EV[a] if a < l else 0.0


# --------------------------------------------------------------------------------------------
# compile-cache note
# --------------------------------------------------------------------------------------------
def cache_is_warm() -> bool:
    """Whether numba's on-disk cache holds the tick (its C function and its Python caller) and
    the safety kernels *for the current source* (else the first call compiles them: seconds once,
    then a fraction of a second per process). numba's own index is asked, which is empty when
    the source changed since it was written (an edit, an upgrade over an old cache)."""
    try:
        from numba.core.caching import FunctionCache

        caches = [FunctionCache(_tick_c)._cache_file] + [fn._cache._cache_file for fn in
                                                         (tick, safety_filter_addr, safety_check_addr)]
        return all(cf._load_index() for cf in caches)
    except (ImportError, AttributeError, OSError):  # another numba: assume warm (no notice, no second process)
        return True


_announced = False


def prepare_kernels() -> None:
    """Once per process, before the first controller's kernels: on a cold cache, one line on
    stderr that the kernels compile, the second process that compiles the kernels around the tick
    meanwhile (:mod:`ncic.precompile`), and the tick's C function compiled first; on a warm cache
    nothing (the kernels load when first used)."""
    global _announced
    if _announced:
        return
    _announced = True
    if cache_is_warm():
        return
    from ncic import precompile

    precompile.start_background()
    if not os.environ.get("NCIC_QUIET_COMPILE"):
        from ncic.report import reporter

        reporter.err("ncic: compiling the control kernels (numba, once; cached for later runs)", flush=True)
    tick_fn_address()  # the tick first (the longer part), before anything the second process compiles


# --------------------------------------------------------------------------------------------
# the Python side: parameters, buffers, named views
# --------------------------------------------------------------------------------------------
class _Flat:
    """Named parts of one flat array (offsets in order of addition)."""

    def __init__(self, dtype=np.float64) -> None:
        self.parts: list[np.ndarray] = []
        self.off: dict[str, int] = {}
        self.n = 0
        self.dtype = dtype

    def add(self, name: str, a) -> None:
        a = np.ascontiguousarray(a, dtype=self.dtype).ravel()
        self.off[name] = self.n
        self.parts.append(a)
        self.n += a.size

    def array(self) -> np.ndarray:
        return np.concatenate(self.parts) if self.parts else np.zeros(0, self.dtype)


class TickKernel:
    """The compiled tick of one controller: packed parameters, workspace, own Pinocchio data.

    ``model`` is a :class:`ncic.model.RobotModel` (its Pinocchio model and point frames; with
    ``own_data`` the kernel gets a Data of its own, else it uses the model's, so that
    :meth:`RobotModel.link_frames` shows the tick's posture). :meth:`pack` (at start) takes the
    law's parameters; :meth:`pinocchio` makes the two Pinocchio calls; :func:`tick` is one tick.
    """

    def __init__(self, model, spheres, ee_index: int | None, robust: bool = False, own_data: bool = True) -> None:
        import pinocchio as pin

        self.pin = pin
        self.rm = model
        self.model = model.model
        # the step's kernel shares the RobotModel's Data (its link frames are the tick's posture);
        # the policy's has its own, so that the simulator's stages leave the tick's results alone
        self.data = self.model.createData() if own_data else model.data
        self.m, self.l, self.lp, self.k = model.m, model.l, model.lp, model.n_points
        self.pose = model.pose
        self.spheres = spheres
        self.ee_index = -1 if ee_index is None else int(ee_index)
        self.robust = bool(robust)
        m, l, lp, k = self.m, self.l, self.lp, self.k
        shapes = w_shapes(m, l, lp, k)
        wf = _Flat()
        for name in W_PARTS:
            wf.add(name, np.zeros(shapes[name]))
        self.W = wf.array()
        self.woff = wf.off
        self.views = {name: self.W[wf.off[name]:wf.off[name] + int(np.prod(shapes[name]))].reshape(shapes[name])
                      for name in W_PARTS}
        vw = self.views
        self.slots = [(vw["tau"][j], vw["T"][j], vw["S"][j], vw["f_ext3"][j]) for j in range(N_SLOTS)]
        self.slot = 0
        self._zero_obj = np.zeros((0, 3))
        self._no_valid = np.zeros(0, dtype=bool)
        self._no_planes = np.zeros((0, 6))
        self._no_planes_buf = np.zeros(6)  # a valid address for an empty plane list
        self._f3 = np.zeros(3)
        self.P = np.zeros(0)
        self.I = np.zeros(0, dtype=np.int64)
        self._pin_views()

    # -- Pinocchio memory --------------------------------------------------------------------
    def _pin_views(self) -> None:
        """Grab Pinocchio's result arrays once and check they are the fixed buffers we read."""
        pin, model, d = self.pin, self.model, self.data
        nv, nj = model.nv, model.njoints
        q = pin.neutral(model)
        v = np.zeros(nv)
        pin.computeAllTerms(model, d, q, v)
        pin.computeJointJacobiansTimeVariation(model, d, q, v)
        self._M, self._nle, self._g, self._J, self._dJ = d.M, d.nle, d.g, d.J, d.dJ
        for name, a, shape in (("M", self._M, (nv, nv)), ("J", self._J, (6, nv)), ("dJ", self._dJ, (6, nv))):
            if a.shape != shape or not a.flags.f_contiguous:
                raise RuntimeError(f"kernel: data.{name} is not a column-major {shape} buffer")
        base = address(d.oMi[0].rotation)
        for j in range(nj):
            R, t = d.oMi[j].rotation, d.oMi[j].translation
            if address(R) != base + 96 * j or address(t) != base + 96 * j + 72 or not R.flags.f_contiguous:
                raise RuntimeError("kernel: data.oMi is not one contiguous block of 12 doubles per joint")
        self._oMi0 = d.oMi[0].rotation  # keeps a reference into the block
        self.addr = (address(self._M), address(self._nle), address(self._g), address(self._J), address(self._dJ),
                     base)

    # -- parameters --------------------------------------------------------------------------
    def pack(self, gains, trajectory, theta_d: np.ndarray, Rd: np.ndarray | None, dt: float, robust_law=None,
             layout=None, mode: int = 2, sens: bool = True, qdd_buffer: np.ndarray | None = None) -> None:
        """Pack the law's parameters (call at start, after the gains' compensation is decided).

        ``mode``: how θ̈ is obtained (see :func:`tick`); ``qdd_buffer`` the estimator's θ̈ (mode 1),
        a fixed buffer read by address; ``sens``: write T and S.
        """
        from ncic.trajectory import Hold, Quintic

        m, l, lp, k = self.m, self.l, self.lp, self.k
        s = self.spheres
        P = _Flat()
        P.add("Me_inv", gains.Me_inv)
        P.add("MeinvKe", gains.MeinvKe)
        P.add("MeinvBe", gains.MeinvBe)
        P.add("Mj", gains.Mj)
        P.add("Bj", gains.Bj)
        P.add("Kj", gains.Kj)
        P.add("alpha", [gains.alpha])
        P.add("damping", self.rm.damping)
        P.add("theta_d", theta_d)
        if type(trajectory) is Quintic:
            traj, X0, X1, tr = 1, trajectory.X0, trajectory.X1, [trajectory.T, trajectory.t0]
        elif type(trajectory) is Hold:
            traj, X0, X1, tr = 0, trajectory.X0, trajectory.X0, [1.0, 0.0]
        else:  # any other trajectory: evaluated in Python by the caller (see Controller.step)
            traj, X0, X1, tr = 2, np.zeros(lp), np.zeros(lp), [1.0, 0.0]
        self.traj_kind = traj
        P.add("X0", np.asarray(X0, dtype=float)[:lp])
        P.add("X1", np.asarray(X1, dtype=float)[:lp])
        P.add("traj", tr)
        P.add("Rd", np.eye(3) if Rd is None else Rd)
        P.add("radius", s.radius if k else np.zeros(1))
        for name in ("Mo", "Bo", "Ko", "zeta", "omega"):
            P.add(name, getattr(s, name) if k else np.zeros(1))
        P.add("Mmax", s.M_max if k else np.zeros(1))
        P.add("Me_m", s.Me_modes)
        P.add("Be_m", s.Be_modes)
        P.add("Ke_m", s.Ke_modes)
        P.add("Tm", s.T)
        model = self.model
        frames = list(self.rm.point_frames) + [self.rm.ee_frame]
        offs = np.array([model.frames[f].placement.translation for f in frames], dtype=float)
        P.add("pt_off", offs)
        P.add("Ree", model.frames[self.rm.ee_frame].placement.rotation)
        P.add("dt", [dt])
        if robust_law is not None:
            P.add("Phi", robust_law.Phi)
            P.add("Gd", robust_law.Gam_d)
            P.add("K1", robust_law.K1)
            P.add("K2", robust_law.K2)
            P.add("K3", robust_law.K3)
            P.add("Tc", [robust_law.Tc])
        else:
            for name in ("Phi", "Gd", "K1", "K2", "K3", "Tc"):
                P.add(name, [0.0])
        P.add("bwidth", s.boundary if k else np.zeros(1))
        Iv = _Flat(np.int64)
        joints = [model.frames[f].parentJoint for f in frames]
        Iv.add("pt_joint", joints)
        sup = np.zeros((k + 1, m), dtype=np.int64)
        for i, j in enumerate(joints):
            for jj in model.supports[j]:
                if jj > 0:
                    jm = model.joints[jj]
                    sup[i, jm.idx_v:jm.idx_v + jm.nv] = 1
        Iv.add("support", sup)
        Iv.add("design", s.design.astype(np.int64) if k else np.zeros(1, dtype=np.int64))
        Pa = P.array()
        Ia = Iv.array()
        head = np.zeros(H_SIZE, dtype=np.int64)
        head[H_M], head[H_L], head[H_LP], head[H_K] = m, l, lp, k
        head[H_POSE] = int(self.pose)
        head[H_EE] = self.ee_index
        head[H_FULL] = int(bool(gains.full_compensation))
        head[H_JIMP] = int(bool(gains.joint_impedance))
        head[H_EXACT] = int(bool(s.exact_direction))
        head[H_ROBUST] = int(robust_law is not None)
        head[H_REN] = int(bool(robust_law.enabled)) if robust_law is not None else 0
        head[H_TRAJ] = traj
        head[H_NJ] = model.njoints
        head[H_AM:H_AOMI + 1] = self.addr
        head[H_NV] = model.nv
        head[H_ANYDESIGN] = int(bool(k and s.design.any()))
        head[H_EEPT] = k
        for i, name in enumerate(ROW_FIELDS):
            head[H_ROW + i] = layout.offsets[name][0] if (layout is not None and name in layout.offsets) else -1
        for i, name in enumerate(P_PARTS):
            head[H_POFF + i] = P.off[name]
        for i, name in enumerate(I_PARTS):
            head[H_IOFF + i] = H_SIZE + Iv.off[name]
        for i, name in enumerate(W_PARTS):
            head[H_WOFF + i] = self.woff[name]
        self.P = Pa
        self.I = np.concatenate([head, Ia])
        # the kernel reads its three arrays by address (they live as long as this object)
        self.I[H_WADDR], self.I[H_PADDR], self.I[H_IADDR] = address(self.W), address(self.P), address(self.I)
        self.I[H_TICKFN] = tick_fn_address()
        self.iaddr = address(self.I)
        self.I[H_MODE] = mode
        self.I[H_SENS] = int(bool(sens))
        self._qdd_buffer = qdd_buffer if qdd_buffer is not None else np.zeros(m)
        self.I[H_QDDADDR] = address(self._qdd_buffer)
        self.set_planes(self._no_planes)
        self.bind_row(layout.new_row() if layout is not None else np.zeros(1))  # (t offset −1: no row)
        self.W[self.woff["rx"]:self.woff["rx"] + 2 * l] = 0.0

    def bind_object_estimator(self, est) -> None:
        """Run a FirObjectEstimator's compiled update inside :func:`tick` (its states by address)."""
        ao, no, a1, n1, a2, n2 = est._addr
        self._oe = est
        self.I[H_OE] = est.n_objects
        self.I[H_OE_SO], self.I[H_OE_NO], self.I[H_OE_S1], self.I[H_OE_N1] = ao, no, a1, n1
        self.I[H_OE_S2], self.I[H_OE_N2] = a2, n2

    def set_planes(self, planes: np.ndarray) -> None:
        """Make the prepared (n, 6) planes the kernel's (read by address until the next call)."""
        self._planes_arr = np.ascontiguousarray(planes, dtype=np.float64)
        self.I[H_PLADDR] = address(self._planes_arr) if self._planes_arr.size else address(self._no_planes_buf)
        self.I[H_NPL] = self._planes_arr.shape[0]

    def prepare_planes(self, planes) -> np.ndarray:
        """(n, 6) [point, unit normal] of the object reading's planes (degenerate normals dropped)."""
        rows = []
        for point, normal in planes:
            n = np.asarray(normal, dtype=float)[: self.lp]
            norm = np.linalg.norm(n)
            if norm > 1e-12:
                r = np.zeros(6)
                r[: self.lp] = np.asarray(point, dtype=float)[: self.lp]
                r[3:3 + self.lp] = n / norm
                rows.append(r)
        return np.array(rows).reshape(-1, 6) if rows else self._no_planes

    def bind_row(self, row: np.ndarray) -> None:
        """The record row the kernel writes (read by address: keep it alive, rebind when replaced)."""
        if row.dtype != np.float64 or not row.flags.c_contiguous:
            raise ValueError("kernel: the record row must be a contiguous float64 array")
        self.row = row
        self.I[H_ROWADDR] = address(row)
        self.I[H_ROWSIZE] = row.size

    def next_slot(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Advance to the next output slot (:attr:`slot`); returns its (τ, T, S, F_ext) views."""
        j = self.slot + 1
        if j == N_SLOTS:
            j = 0
        self.slot = j
        return self.slots[j]

    def pinocchio(self, q: np.ndarray, v: np.ndarray) -> None:
        """The tick's two Pinocchio calls (the bench's floor)."""
        pin, model, d = self.pin, self.model, self.data
        pin.computeAllTerms(model, d, q, v)
        pin.computeJointJacobiansTimeVariation(model, d, q, v)


# --------------------------------------------------------------------------------------------
# estimators: the Usui–Amidror FIR (ncic.filters) per tick
# --------------------------------------------------------------------------------------------
def fir_state(n_channels: int, taps_newest_first: np.ndarray) -> np.ndarray:
    """Packed state of a causal FIR over c channels for :func:`fir_push`:
    [pos, L, c, started, ref (c), y (c), taps oldest first (L), doubled ring (2L × c)]."""
    L, c = taps_newest_first.size, int(n_channels)
    S = np.zeros(4 + 2 * c + L + 2 * L * c)
    S[0], S[1], S[2] = L - 1, L, c
    S[4 + 2 * c:4 + 2 * c + L] = taps_newest_first[::-1]
    return S


def fir_views(S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(ref, y) views of a packed FIR state."""
    c = int(S[2])
    return S[4:4 + c], S[4 + c:4 + 2 * c]


@njit(cache=True)
def fir_reset(S, x0, ch):
    """Warm start (as if x0 had been held forever) of the channels with ch[j] True."""
    L, c = int(S[1]), int(S[2])
    ob = 4 + 2 * c + L
    for j in range(c):
        if ch[j]:
            S[4 + j] = x0[j]
            S[4 + c + j] = 0.0
            for r in range(2 * L):
                S[ob + r * c + j] = 0.0


@njit(cache=True)
def fir_push(x, S):
    """Push sample x (c,) and write y = Σ_j b[j] (x(k−j) − ref) (the LowPassDifferentiator update)."""
    L, c = int(S[1]), int(S[2])
    ot = 4 + 2 * c
    ob = ot + L
    if S[3] == 0.0:  # the first sample without a reset warm-starts every channel with it
        for j in range(c):
            S[4 + j] = x[j]
            S[4 + c + j] = 0.0
        for r in range(2 * L * c):
            S[ob + r] = 0.0
        S[3] = 1.0
    p = int(S[0]) + 1
    if p == L:
        p = 0
    S[0] = p
    for j in range(c):
        d = x[j] - S[4 + j]
        S[ob + p * c + j] = d
        S[ob + (p + L) * c + j] = d
    for j in range(c):
        s = 0.0
        for r in range(L):
            s += S[ot + r] * S[ob + (p + 1 + r) * c + j]
        S[4 + c + j] = s


@njit(cache=True)
def fir_joint(q, a1, n1, a2, n2):
    """JointEstimator per tick: θ̇ (3f3) and θ̈ (3f3 cascade) from q; the two packed FIR states
    by address and size (fewer array arguments: cheaper calls)."""
    fir_push(q, _mem(a1, n1))
    fir_push(q, _mem(a2, n2))


def fir_objects_state(p: int, dt: float) -> np.ndarray:
    """[last_stamp, has_last, dt, x (3p), pos (3p), vel (3p), acc (3p), seen (p), tracking (p), warm (3p)]."""
    S = np.zeros(3 + 17 * p)
    S[2] = dt
    S[3 + 3 * p:3 + 12 * p] = np.nan
    return S


@njit(cache=True)
def fir_objects_addr(stamp, positions, valid, ao, no, a1, n1, a2, n2):
    """:func:`fir_objects` with the three packed states by address and size."""
    fir_objects(stamp, positions, valid, _mem(ao, no), _mem(a1, n1), _mem(a2, n2))


@njit(cache=True)
def fir_objects(stamp, positions, valid, So, S1, S2):
    """FirObjectEstimator.update on packed state (same rules: repeated stamp holds, a gap > 1.5 dt
    restarts every track, a reappearing object is warm-started, invalid rows hold)."""
    p = valid.shape[0]
    ox, opos, ovel, oacc = 3, 3 + 3 * p, 3 + 6 * p, 3 + 9 * p
    oseen, otr, owarm = 3 + 12 * p, 3 + 13 * p, 3 + 14 * p
    if So[1] != 0.0:
        if stamp <= So[0]:
            return
        if stamp - So[0] > 1.5 * So[2]:
            for j in range(p):
                So[otr + j] = 0.0
    So[0] = stamp
    So[1] = 1.0
    if p == 0:
        return
    anywarm = False
    for j in range(p):
        ok = valid[j]
        for a in range(3):
            if not math.isfinite(positions[j, a]):
                ok = False
        vj = 1.0 if ok else 0.0
        if ok:
            for a in range(3):
                So[ox + 3 * j + a] = positions[j, a]
        w = ok and So[otr + j] == 0.0
        for a in range(3):
            So[owarm + 3 * j + a] = 1.0 if w else 0.0
        anywarm = anywarm or w
        So[otr + j] = vj  # tracking for the next sample (valid now); read above first
    x = So[ox:ox + 3 * p]
    if anywarm:
        ch = So[owarm:owarm + 3 * p] != 0.0
        fir_reset(S1, x, ch)
        fir_reset(S2, x, ch)
    fir_push(x, S1)
    fir_push(x, S2)
    c = 3 * p
    for j in range(p):
        if So[otr + j] == 0.0:
            continue
        for a in range(3):
            So[opos + 3 * j + a] = positions[j, a]
            So[ovel + 3 * j + a] = S1[4 + c + 3 * j + a]
            So[oacc + 3 * j + a] = S2[4 + c + 3 * j + a]
        So[oseen + j] = 1.0


# --------------------------------------------------------------------------------------------
# the safety layer per tick (ncic.safety.SafetyLayer)
# --------------------------------------------------------------------------------------------
# F (float state of filter_torque): [m, damp_on, rate_on, hi_soft, lo_soft, inv_zone, soft_damping,
#  dtau_max, tau_max, prev, out] (each (m,) after the three scalars)
def safety_state(m: int) -> np.ndarray:
    F = np.zeros(3 + 8 * m)
    F[0] = m
    return F


@njit(cache=True)
def safety_filter_addr(tau, q, dq, aF, nF, aB, aT):
    """:func:`safety_filter` with its state arrays by address (F float (nF,), B bool (3, m),
    ticks int64 (m,))."""
    F = _mem(aF, nF)
    m = int(F[0])
    B = carray(_voidptr(aB), (3, m), dtype=np.bool_)
    ticks = carray(_voidptr(aT), (m,), dtype=np.int64)
    return safety_filter(tau, q, dq, F, B, ticks)


@njit(cache=True)
def safety_filter(tau, q, dq, F, B, ticks):
    """SafetyLayer.filter_torque: soft-zone damping, rate limit, saturation (same order, same
    arithmetic). Returns 1 if tau, q or dq is not finite (nothing else done), else 0.
    ``B`` (3, m) bool: saturated, rate_limited, soft_damping_active; ``ticks`` saturation counts."""
    m = int(F[0])
    for j in range(m):
        if not (math.isfinite(tau[j]) and math.isfinite(q[j]) and math.isfinite(dq[j])):
            return 1
    hi, lo, iz, sd = 3, 3 + m, 3 + 2 * m, 3 + 3 * m
    dmax, tmax, prev, out = 3 + 4 * m, 3 + 5 * m, 3 + 6 * m, 3 + 7 * m
    for j in range(m):
        F[out + j] = tau[j]
    if F[1] != 0.0:
        inside = False
        for j in range(m):
            if max(q[j] - F[hi + j], F[lo + j] - q[j]) > 0.0:
                inside = True
        if inside:
            for j in range(m):
                w = min(max((q[j] - F[hi + j]) * F[iz + j], 0.0), 1.0)
                w *= 1.0 if dq[j] > 0.0 else 0.0
                w2 = min(max((F[lo + j] - q[j]) * F[iz + j], 0.0), 1.0)
                w2 *= 1.0 if dq[j] < 0.0 else 0.0
                w += w2
                B[2, j] = w > 0.0
                w *= F[sd + j]
                w *= dq[j]
                F[out + j] -= w
        else:
            for j in range(m):
                B[2, j] = False
    if F[2] != 0.0:
        for j in range(m):
            w = F[out + j] - F[prev + j]
            w2 = w
            w = min(w, F[dmax + j])
            w = max(w, -F[dmax + j])
            B[1, j] = w != w2
            F[out + j] = F[prev + j] + w
    for j in range(m):
        pre = F[out + j]
        x = min(pre, F[tmax + j])
        x = max(x, -F[tmax + j])
        F[out + j] = x
        s = x != pre
        B[0, j] = s
        if s:
            ticks[j] += 1
        F[prev + j] = x
    return 0


@njit(cache=True)
def safety_check_addr(q, dq, ddq, has_ddq, aC, m):
    """:func:`safety_check` with C (4, m) by address."""
    return safety_check(q, dq, ddq, has_ddq, carray(_voidptr(aC), (4, m), dtype=np.float64))


@njit(cache=True)
def safety_check(q, dq, ddq, has_ddq, C):
    """SafetyLayer.check_state's fast path: 0 if every margin is ≤ 0 (q within [q_lower, q_upper],
    |dq| ≤ dq_max, |ddq| ≤ ddq_max); 1 otherwise or on NaN/inf (then the caller diagnoses).
    ``C`` (4, m): q_upper, q_lower, dq_max, ddq bound."""
    m = C.shape[1]
    for j in range(m):
        if not (q[j] - C[0, j] <= 0.0 and C[1, j] - q[j] <= 0.0 and abs(dq[j]) - C[2, j] <= 0.0):
            return 1
        if has_ddq and not (abs(ddq[j]) - C[3, j] <= 0.0):
            return 1
    return 0


def compile_tick() -> None:
    """Load (or, once, compile) :func:`tick` as ``Controller.policy`` calls it (ideal mode, at every
    integrator stage), before the loop starts: not inside the first paced tick."""
    from numba import typeof

    if tick.signatures:
        return
    a1, a2 = typeof(np.zeros(1)), typeof(np.zeros((1, 3)))
    f, i = types.float64, types.int64
    tick.compile((f, a1, a1, a2, a2, a2, typeof(np.zeros(1, dtype=bool)), a1, f, f, i, f, i))
