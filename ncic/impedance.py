"""End-effector impedance without a Jacobian inverse and the Γ-filtered joint impedance.

Paper eqs. (2)–(9) and the NCIC law (14)–(15), as corrected in docs/paper.md §1.1–§1.4.
Pure functions over numpy arrays; m joints, l task dimensions.

* ``operational_space``: Mx = (J M̂⁻¹ Jᵀ)⁻¹, J̄ = M̂⁻¹ Jᵀ Mx, A = M̂⁻¹ Jᵀ; regularised where the
  manipulability ``manipulability`` (w = √det(J Jᵀ)) is below a threshold (``eigenvalue_floor``).
* ``null_projector``: Γ = I_m − J̄ J̄⁺ = I_m − A (AᵀA)⁻¹ Aᵀ (eq. 8; cheap form, docs/paper.md §1.2).
* ``tau_effector``: eq. (4).  ``tau_comp``: eq. (5) or full compensation ĥ.
* ``tau_joint``: eq. (7).  ``sphere_mixer``: the {(1−α)I + αΓ} of eq. (15).

These are the reference forms, one per equation. The control tick (``ncic.law.ncic_torque``)
evaluates the same sum in a fused form with fewer operations; a test holds the two equal term
by term.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hal.linalg import spd_inv, spd_solve


@dataclass
class OperationalSpace:
    """Operational-space quantities of one configuration (docs/paper.md §0).

    ``regularised`` is True inside the near-singular region (manipulability below the
    threshold, see :func:`operational_space`); ``manipulability`` is w = √det(J Jᵀ) (NaN when
    no threshold was given).
    """

    A: np.ndarray
    Mx: np.ndarray
    Jbar: np.ndarray
    Gamma: np.ndarray
    regularised: bool = False
    manipulability: float = float("nan")


def manipulability(J: np.ndarray) -> float:
    """Yoshikawa's manipulability ``w = sqrt(det(J Jᵀ))`` (0 at a singularity).

    w is the product of J's singular values. Planar 2-link with link lengths l1, l2:
    ``w = l1·l2·|sin θ2|``.
    """
    d = float(np.linalg.det(J @ J.T))
    return float(np.sqrt(d)) if d > 0.0 else 0.0


def eigenvalue_floor(w: float, w_min: float, Lam_inv: np.ndarray) -> float:
    """The floor ε(w) = (1 − w/w_min)² · tr(Λ⁻¹)/l on the eigenvalues of Λ⁻¹ = J M̂⁻¹ Jᵀ inside
    the near-singular region w < w_min (docs/paper.md §8).

    ε is 0 at the border (no step on entry, and zero slope: the (1 − w/w_min)² of Nakamura and
    Hanafusa's variable damping) and grows to the mean eigenvalue tr(Λ⁻¹)/l at the singularity,
    where the floored Λ⁻¹ has a condition number of at most l (λ_max/ε ≤ l λ_max/tr(Λ⁻¹) ≤ l):
    the task inertia in the singular direction is at most l / tr(Λ⁻¹) ≤ l/λ_max, l times that of
    the lightest direction. The mean sets the scale in Λ⁻¹'s own units [1/kg], so the threshold
    needs no inertia of its own.
    """
    return (1.0 - w / w_min) ** 2 * float(np.trace(Lam_inv)) / Lam_inv.shape[0]


def operational_space(M: np.ndarray, J: np.ndarray, w_min: float = 0.0) -> OperationalSpace:
    """Mx = (J M̂⁻¹ Jᵀ)⁻¹ and J̄ = M̂⁻¹ Jᵀ Mx (the inertia-weighted generalized inverse, J J̄ = I).

    ``w_min`` > 0 (``safety.manipulability_min``) regularises near a kinematic singularity: where
    the manipulability w = √det(J Jᵀ) is below ``w_min``, the eigenvalues λ of the SPD matrix
    Λ⁻¹ = J M̂⁻¹ Jᵀ are floored at ε(w) (:func:`eigenvalue_floor`) before inversion,
    Mx = V diag(1/max(λ, ε)) Vᵀ, so Mx stays bounded (‖Mx‖ ≤ 1/max(λ_min, ε)) and is continuous
    across the border (ε = 0 there); J J̄ = I then holds only in the directions not floored, and
    Γ is the pseudo-inverse form I − A A⁺. For w ≥ w_min the result is the plain inverse.
    """
    A = spd_solve(M, J.T)  # M̂⁻¹ Jᵀ (M̂ is SPD: one Cholesky solve for all l columns)
    Lam_inv = J @ A
    w = manipulability(J) if w_min > 0.0 else float("nan")
    regularised = w < w_min  # (False for NaN: no threshold)
    if regularised:
        lam, V = np.linalg.eigh(0.5 * (Lam_inv + Lam_inv.T))
        Mx = (V / np.maximum(lam, eigenvalue_floor(w, w_min, Lam_inv))) @ V.T
    else:
        Mx = spd_inv(Lam_inv)
    Jbar = A @ Mx
    return OperationalSpace(A=A, Mx=Mx, Jbar=Jbar, Gamma=null_projector(A, robust=regularised),
                            regularised=regularised, manipulability=w)


def null_projector(A: np.ndarray, robust: bool = False) -> np.ndarray:
    """Eq. (8): Γ = I_m − J̄ J̄⁺, computed as I − A (AᵀA)⁻¹ Aᵀ with A = M̂⁻¹Jᵀ.

    range(J̄) = range(A) because Mx is invertible, so both forms are the orthogonal projector
    onto null(J̄ᵀ): symmetric, idempotent, rank m − l, and J̄ᵀ Γ = 0 (eq. 9). ``robust`` (at a
    singularity, where AᵀA is singular) uses the SVD pseudo-inverse: Γ = I − A A⁺.
    """
    m = A.shape[0]
    if robust:
        return np.eye(m) - A @ np.linalg.pinv(A, rcond=1e-10)
    return np.eye(m) - A @ spd_solve(A.T @ A, A.T)


def tau_effector(
    J: np.ndarray,
    Mx: np.ndarray,
    Me_inv: np.ndarray,
    Be: np.ndarray,
    Ke: np.ndarray,
    dX: np.ndarray,
    dXdot: np.ndarray,
    Jdv: np.ndarray,
    Xdd_d: np.ndarray,
    F: np.ndarray,
) -> np.ndarray:
    """Eq. (4): τ_eff = −Jᵀ[ Mx{Me⁻¹(Ke dX + Be dẊ) + J̇θ̇ − Ẍ_d} + (I_l − Mx Me⁻¹) F ].

    With τ = τ_eff + τ_comp the closed loop obeys eq. (2) Me dẌ + Be dẊ + Ke dX = F exactly
    (F = F_ext; docs/paper.md §1.1).
    """
    inner = Mx @ (Me_inv @ (Ke @ dX + Be @ dXdot) + Jdv - Xdd_d)
    return -J.T @ (inner + F - Mx @ (Me_inv @ F))


def tau_comp(J: np.ndarray, Jbar: np.ndarray, h: np.ndarray, full: bool = False) -> np.ndarray:
    """Eq. (5): τ_comp = (J̄ J)ᵀ ĥ = Jᵀ J̄ᵀ ĥ; or ĥ itself (``full``).

    Both cancel ĥ in task space (J M̂⁻¹(τ_comp − ĥ) = 0); full compensation also removes the
    part (I − Jᵀ J̄ᵀ) ĥ that otherwise drives the self-motion (gravity sag on 3-D arms).
    """
    if full:
        return h.copy()
    return J.T @ (Jbar.T @ h)


def tau_joint(
    Gamma: np.ndarray,
    Mj: np.ndarray,
    Bj: np.ndarray,
    Kj: np.ndarray,
    ddtheta: np.ndarray,
    dtheta_dot: np.ndarray,
    dtheta: np.ndarray,
) -> np.ndarray:
    """Eq. (7): τ_joint = −Γ(Mj dθ̈ + Bj dθ̇ + Kj dθ), dθ = θ − θ_d. J̄ᵀ τ_joint = 0 (eq. 9)."""
    return -Gamma @ (Mj @ ddtheta + Bj @ dtheta_dot + Kj @ dtheta)


def sphere_mixer(Gamma: np.ndarray, alpha: float) -> np.ndarray:
    """Eq. (15): the filter {(1 − α) I_m + α Γ} applied to the arm spheres' torques Σ τ_o⁽ⁱ⁾.

    α = 1 passes only the part with no effect on the end-effector; α = 0 passes all of it.
    """
    return (1.0 - alpha) * np.eye(Gamma.shape[0]) + alpha * Gamma


def ee_sphere_gain(J: np.ndarray, Mx: np.ndarray, Me_inv: np.ndarray) -> np.ndarray:
    """How F_o⁽ⁿ⁾ enters the torque so that eq. (14) holds exactly (docs/paper.md §1.4, I5).

    τ_eff[F_ext → F_ext + F_o⁽ⁿ⁾] + Jᵀ F_o⁽ⁿ⁾ = τ_eff[F_ext] + Jᵀ Mx Me⁻¹ F_o⁽ⁿ⁾; returns the
    m×l matrix Jᵀ Mx Me⁻¹.
    """
    return J.T @ (Mx @ Me_inv)
