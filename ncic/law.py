"""The NCIC control law, eq. (15), assembled from its parts and affine in θ̈ and F_ext.

    τ = τ_eff(F_ext) + τ_comp + τ_joint + Jᵀ Mx Me⁻¹ F_o⁽ⁿ⁾ + {(1−α)I + αΓ} Σ_{i<n} J⁽ⁱ⁾ᵀ F_o⁽ⁱ⁾

(F_o⁽ⁿ⁾ entering as in docs/paper.md §1.4, so that the closed loop obeys eq. (14) exactly.)

θ̈ appears through Mj dθ̈ (7) and Mo dẌ_o (12); F_ext through (4). :func:`ncic_torque`
returns ``tau0`` evaluated at a given θ̈ and F_ext, plus the exact sensitivities
``T = ∂τ/∂θ̈`` and ``S = ∂τ/∂F_ext`` when asked: the simulator's ``ideal`` mode solves
(M − T) θ̈ = τ0 − T θ̈0 − h + … exactly (docs/paper.md §7.1); on hardware θ̈ is measured.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from ncic.impedance import OperationalSpace, ee_sphere_gain
from ncic.model import Kinematics
from ncic.virtual import SphereForces


@dataclass
class Gains:
    """Impedances in task space (l×l) and joint space (m×m), and the law's options."""

    Me: np.ndarray
    Be: np.ndarray
    Ke: np.ndarray
    Mj: np.ndarray
    Bj: np.ndarray
    Kj: np.ndarray
    alpha: float
    full_compensation: bool
    joint_impedance: bool = True

    def __post_init__(self) -> None:
        self.Me_inv = np.linalg.inv(self.Me)
        self.MeinvKe = self.Me_inv @ self.Ke
        self.MeinvBe = self.Me_inv @ self.Be


@dataclass
class Reference:
    """X_d, Ẋ_d, Ẍ_d (lp,) positions and θ_d (m,) (θ̇_d = θ̈_d = 0: a fixed posture); in the
    ``pose`` task space also the desired orientation ``Rd`` (held: ω_d = ω̇_d = 0)."""

    Xd: np.ndarray
    Xd_dot: np.ndarray
    Xd_ddot: np.ndarray
    theta_d: np.ndarray
    Rd: np.ndarray | None = None


def task_error(kin: Kinematics, ref: Reference) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """dX, dẊ, Ẍ_d in task coordinates. Positions: X − X_d. ``pose``: the orientation error is
    log₃(R R_dᵀ) (world frame, the rotation vector taking R_d to R), its rate ω."""
    l, lp = kin.J.shape[0], kin.X.shape[0]
    if l == lp:
        return kin.X - ref.Xd, kin.Xdot - ref.Xd_dot, ref.Xd_ddot
    dX = np.empty(l)
    dX[:lp] = kin.X - ref.Xd
    dX[lp:] = pin.log3(kin.R @ ref.Rd.T)
    dXdot = kin.Xdot.copy()
    dXdot[:lp] -= ref.Xd_dot
    Xdd = np.zeros(l)
    Xdd[:lp] = ref.Xd_ddot
    return dX, dXdot, Xdd


@dataclass
class AffineTorque:
    """The law's torque at one state, affine in θ̈ and the end-effector force (ideal mode).

    The applied torque is ``tau + d_tau_d_qdd @ qdd + d_tau_d_fext @ (f − f_used)``:
    ``d_tau_d_qdd`` T = ∂τ/∂θ̈ (m×m), ``d_tau_d_fext`` S = ∂τ/∂F_ext (m×3, world force columns;
    zero z column in ``planar_xy``), ``f_used`` the force (3,) the law was evaluated with, ``t``
    the time. A closed-loop simulator solves (M − T) θ̈ = τ0 − h + … exactly (docs/paper.md §7.1).
    """

    tau: np.ndarray
    d_tau_d_qdd: np.ndarray
    d_tau_d_fext: np.ndarray
    f_used: np.ndarray
    t: float


@dataclass
class LawResult:
    tau: np.ndarray
    T: np.ndarray | None
    S: np.ndarray | None
    F: np.ndarray  # (k, l) sphere forces at the θ̈ used


def ncic_torque(
    kin: Kinematics,
    opspace: OperationalSpace,
    g: Gains,
    ref: Reference,
    sf: SphereForces,
    ee_index: int | None,
    f_ext: np.ndarray,
    qdd: np.ndarray,
    scale: float = 1.0,
    sensitivities: bool = False,
) -> LawResult:
    """Eq. (15) at joint acceleration ``qdd`` and measured force ``f_ext`` (lp,) on the EE.

    ``scale`` ∈ [0, 1] multiplies every virtual force (the safety layer's fade on stale
    object data). Spheres other than ``ee_index`` are mixed by {(1−α)I + αΓ}.
    """
    J, Mx, Gam = kin.J, opspace.Mx, opspace.Gamma
    l, lp = J.shape[0], kin.X.shape[0]
    dX, dXdot, Xdd = task_error(kin, ref)

    # Only spheres with an object inside carry force; the others add nothing (eq. 12).
    act = sf.active.nonzero()[0]
    F = np.zeros_like(sf.F0)
    if act.size:
        F[act] = scale * (sf.F0[act] - np.einsum("kij,kj->ki", sf.G[act], kin.Jc[act] @ qdd))
    ee_active = ee_index is not None and sf.active[ee_index]
    arm = act[act != ee_index] if ee_index is not None else act

    # Eqs. (4), (5), (14) fused into one task-space force w, so that τ_eff + τ_comp + Jᵀ Mx Me⁻¹ F_o⁽ⁿ⁾
    # = Jᵀ w (+ the part of ĥ outside the task space with full compensation):
    #   w = −Mx{Me⁻¹(Ke dX + Be dẊ − F_ext − F_o⁽ⁿ⁾) + J̇θ̇ − Ẍ_d} − F_ext + [J̄ᵀ ĥ]
    u = g.MeinvKe @ dX + g.MeinvBe @ dXdot
    if f_ext.any() or ee_active:
        Ft = np.zeros(l)
        Ft[:lp] = f_ext
        if ee_active:
            Ft[:lp] += F[ee_index]
        u -= g.Me_inv @ Ft
        u += kin.Jdv - Xdd
        w = -(Mx @ u)
        w[:lp] -= f_ext
    else:
        u += kin.Jdv - Xdd
        w = -(Mx @ u)
    if g.full_compensation:
        tau = J.T @ w + kin.h
    else:
        w += opspace.Jbar.T @ kin.h
        tau = J.T @ w
    # Eq. (7) and the arm spheres' {(1−α)I + αΓ} Σ J⁽ⁱ⁾ᵀ F_o⁽ⁱ⁾ of eq. (15), sharing one Γ product
    null = np.zeros(kin.q.shape[0])
    if g.joint_impedance:
        null -= g.Mj @ qdd + g.Bj @ kin.v + g.Kj @ (kin.q - ref.theta_d)
    if arm.size:
        tau_o = np.einsum("kli,kl->i", kin.Jc[arm], F[arm])  # Σ J⁽ⁱ⁾ᵀ F_o⁽ⁱ⁾ (13)
        null += g.alpha * tau_o
        tau += (1.0 - g.alpha) * tau_o
    tau += Gam @ null
    Kee = ee_sphere_gain(J, Mx, g.Me_inv)[:, :lp] if (sensitivities and ee_active) else None

    T = S = None
    if sensitivities:
        T = -Gam @ g.Mj if g.joint_impedance else np.zeros((kin.q.shape[0],) * 2)
        if ee_active:
            T = T - scale * Kee @ sf.G[ee_index] @ J[:lp]
        if arm.size:
            Jc = kin.Jc[arm]
            JtGJ = (Jc.transpose(0, 2, 1) @ (sf.G[arm] @ Jc)).sum(axis=0)  # Σ J⁽ⁱ⁾ᵀ G⁽ⁱ⁾ J⁽ⁱ⁾
            T = T - scale * ((1.0 - g.alpha) * JtGJ + g.alpha * (Gam @ JtGJ))
        S = (J.T @ (Mx @ g.Me_inv[:, :lp]))  # ∂τ/∂F_ext = −Jᵀ(I − Mx Me⁻¹), force columns
        S[:, :] -= J.T[:, :lp]
    return LawResult(tau=tau, T=T, S=S, F=F)
