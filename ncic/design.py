"""Choosing the virtual impedance from a damping ratio and natural frequency (eqs. 20–28).

docs/paper.md §1.7. The end-effector impedance shares eigenvectors T (rows; I13):
Me = Tᵀ M̃e T, Be = Tᵀ B̃e T, Ke = Tᵀ K̃e T (20)–(22), and the virtual impedance is built in
the same basis (23)–(25) with per-mode values

    B̃o_j = 2 ζ_j ω_j (M̃e_j + M̃o_j) − B̃e_j                   (26)
    K̃o_j = ω_j² (M̃e_j + M̃o_j) − K̃e_j                         (27)
    M̃o_j = (|dX_o| / r) · M_max,j                               (28)

so every mode of (17) becomes (M̃e_j + M̃o_j)(s² + 2ζ_jω_j s + ω_j²): poles fixed by (ζ, ω)
whatever the (position-dependent) virtual inertia.
"""

from __future__ import annotations

import numpy as np


class DesignError(ValueError):
    pass


def common_modes(Me: np.ndarray, Be: np.ndarray, Ke: np.ndarray, tol: float = 1e-9
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Eqs. (20)–(22): (M̃e, B̃e, K̃e, T) with T orthogonal, eigenvectors as rows.

    Exists only when Me, Be, Ke commute (docs/paper.md §1.7); raises DesignError otherwise.
    """
    for name, X in (("Be", Be), ("Ke", Ke)):
        if np.linalg.norm(Me @ X - X @ Me) > tol * max(1.0, np.linalg.norm(Me) * np.linalg.norm(X)):
            raise DesignError(f"Me and {name} do not commute: no common modes for eqs. (20)-(28)")
    # Eigenvectors of a generic combination separate degenerate eigenvalues of Me alone.
    _, V = np.linalg.eigh(Me + np.pi * Be + np.e * Ke)
    T = V.T
    modes = [np.diag(T @ X @ T.T).copy() for X in (Me, Be, Ke)]
    return modes[0], modes[1], modes[2], T


def design_gains(Mo_modes: np.ndarray, zeta: np.ndarray, omega: np.ndarray, Me_modes: np.ndarray,
                 Be_modes: np.ndarray, Ke_modes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eqs. (26)–(27): per-mode B̃o, K̃o (may be negative; stability is set by the sums)."""
    total = Me_modes + Mo_modes
    return 2.0 * zeta * omega * total - Be_modes, omega**2 * total - Ke_modes


def variable_impedance(dXo_norm: float, r: float, M_max: np.ndarray, zeta: np.ndarray, omega: np.ndarray,
                       Me_modes: np.ndarray, Be_modes: np.ndarray, Ke_modes: np.ndarray, T: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eqs. (23)–(28): (Mo, Bo, Ko) full matrices for the current |dX_o|.

    M̃o = clip(|dX_o|/r, 0, 1)·M_max: zero at the sphere surface, M_max at its centre.
    """
    Mo_m = np.clip(dXo_norm / r, 0.0, 1.0) * M_max
    Bo_m, Ko_m = design_gains(Mo_m, zeta, omega, Me_modes, Be_modes, Ke_modes)
    return (T.T * Mo_m) @ T, (T.T * Bo_m) @ T, (T.T * Ko_m) @ T


def rotation(phi: float, l: int) -> np.ndarray:
    """R(φ) of Fig. 9 (counter-clockwise in the x–y plane; about z in 3-D)."""
    c, s = np.cos(phi), np.sin(phi)
    R = np.eye(l)
    R[:2, :2] = [[c, -s], [s, c]]
    return R


def endpoint_poles(Me: np.ndarray, Be: np.ndarray, Ke: np.ndarray, Mo: np.ndarray, Bo: np.ndarray,
                   Ko: np.ndarray) -> np.ndarray:
    """Eq. (19): roots of det((Me+Mo)s² + (Be+Bo)s + (Ke+Ko)) = 0 (companion form)."""
    M, B, K = Me + Mo, Be + Bo, Ke + Ko
    l = M.shape[0]
    Minv = np.linalg.inv(M)
    A = np.block([[np.zeros((l, l)), np.eye(l)], [-Minv @ K, -Minv @ B]])
    return np.linalg.eigvals(A)
