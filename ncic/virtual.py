"""Virtual spheres: the noncontact impedance between the arm and nearby objects.

Paper eqs. (10)–(13), PAPER_NOTES §1.3, §7.2, §7.2b and I10. Vectorised over k spheres and
p point objects (plus planes). For sphere i and object j:

    X_r = X_o − X⁽ⁱ⁾,  ρ = |X_r|,  a = X_r/ρ                                   (10), (11)
    dX_o = X_r − r a                         (= (ρ − r) a: from the object towards the centre)
    F_o = Mo dẌ_o + Bo dẊ_o + Ko dX_o   if ρ < r, else 0                         (12)
    τ_o = J⁽ⁱ⁾ᵀ F_o                                                              (13)

with Ẋ_r = Ẋ_o − J⁽ⁱ⁾θ̇ and Ẍ_r = Ẍ_o − J⁽ⁱ⁾θ̈ − J̇⁽ⁱ⁾θ̇. By default ``a`` is held constant
inside the derivatives (dẊ_o = Ẋ_r, dẌ_o = Ẍ_r; PAPER_NOTES §7.2b, as the paper assumes in
(17)–(19)); ``exact_direction`` adds −r ȧ and −r ä (ill-posed deep inside a sphere).

Planes use the signed distance d = nᵀ(X⁽ⁱ⁾ − X_s) with fixed a = −n (PAPER_NOTES I10), so
dX_o = (r − d) n stays continuous through contact.

Because F_o depends on the arm's own acceleration θ̈, the result is returned *affine* in θ̈:
``F = F0 − G (J⁽ⁱ⁾ θ̈)`` per sphere, with F0 evaluated at θ̈ = 0 and G = Σ_j Mo⁽ⁱʲ⁾ P_j
(l×l). The controller either substitutes a measured θ̈ or hands G to the simulator, which
solves the algebraic loop exactly (PAPER_NOTES §7.1).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ncic.design import variable_impedance


@dataclass
class SphereSet:
    """Static parameters of k spheres in task space (l dims).

    ``Mo``, ``Bo``, ``Ko``: (k, l, l) full matrices (Fig. 9's R(φ) allowed). ``design``: (k,)
    bool, True where the impedance follows the rule (26)–(28) instead; its parameters in
    ``zeta``, ``omega``, ``M_max`` (k, l) per mode, and the end-effector impedance modes
    ``Me_modes``, ``Be_modes``, ``Ke_modes`` (l,) with eigenvector rows ``T`` (l, l).
    """

    radius: np.ndarray
    Mo: np.ndarray
    Bo: np.ndarray
    Ko: np.ndarray
    design: np.ndarray
    zeta: np.ndarray
    omega: np.ndarray
    M_max: np.ndarray
    Me_modes: np.ndarray
    Be_modes: np.ndarray
    Ke_modes: np.ndarray
    T: np.ndarray
    exact_direction: bool = False


@dataclass
class SphereForces:
    """Result for k spheres: ``F0`` (k, l) at θ̈ = 0, ``G`` (k, l, l) acceleration gain,
    ``active`` (k,) any object inside, ``distance`` (k,) nearest object distance to the
    sphere surface (ρ − r; negative inside, +inf with no object), ``Mo_eff`` (k, l, l) the
    inertia in force (for logging the variable inertia of eq. 28)."""

    F0: np.ndarray
    G: np.ndarray
    active: np.ndarray
    distance: np.ndarray
    Mo_eff: np.ndarray

    def force(self, Jc_qdd: np.ndarray) -> np.ndarray:
        """F_o⁽ⁱ⁾ for a given J⁽ⁱ⁾θ̈ (k, l)."""
        return self.F0 - np.einsum("kij,kj->ki", self.G, Jc_qdd)


def virtual_forces(
    s: SphereSet,
    C: np.ndarray,
    Cdot: np.ndarray,
    Jcdv: np.ndarray,
    obj_pos: np.ndarray,
    obj_vel: np.ndarray,
    obj_acc: np.ndarray,
    obj_valid: np.ndarray,
    planes: tuple[tuple[np.ndarray, np.ndarray], ...] = (),
) -> SphereForces:
    """Eqs. (10)–(12) for every sphere and object, summed over the objects inside each sphere.

    ``C``/``Cdot``/``Jcdv`` (k, l): centre position, velocity and J̇⁽ⁱ⁾θ̇. Objects (p, l) in task
    coordinates. Returns the forces affine in θ̈ (see module docstring).
    """
    k, l = C.shape
    F0 = np.zeros((k, l))
    G = np.zeros((k, l, l))
    Mo_eff = np.zeros((k, l, l))
    distance = np.full(k, np.inf)
    eye = np.eye(l)

    if obj_pos.shape[0]:
        Xr = obj_pos[None, :, :] - C[:, None, :]  # (k, p, l)
        rho = np.linalg.norm(Xr, axis=2)
        r = s.radius[:, None]
        dist = np.where(obj_valid[None, :], rho - r, np.inf)
        distance = np.minimum(distance, dist.min(axis=1))
        # (11): a = 0 at the centre, so the force vanishes there (the paper's convention)
        inside = (rho < r) & obj_valid[None, :] & (rho > 0.0)
        for i, j in zip(*np.nonzero(inside)):
            a = Xr[i, j] / rho[i, j]
            dXo = Xr[i, j] - s.radius[i] * a
            Xr_d = obj_vel[j] - Cdot[i]
            Xr_dd0 = obj_acc[j] - Jcdv[i]  # without the −J⁽ⁱ⁾θ̈ part
            P = eye
            dXo_d, dXo_dd0 = Xr_d, Xr_dd0
            if s.exact_direction:
                Pa = eye - np.outer(a, a)
                rho_i = rho[i, j]
                a_d = Pa @ Xr_d / rho_i
                rho_d = a @ Xr_d
                dXo_d = Xr_d - s.radius[i] * a_d
                P = eye - (s.radius[i] / rho_i) * Pa
                dXo_dd0 = P @ Xr_dd0 + s.radius[i] * (2.0 * rho_d * a_d / rho_i + (a_d @ a_d) * a)
            Mo, Bo, Ko = _impedance(s, i, float(np.linalg.norm(dXo)))
            F0[i] += Mo @ dXo_dd0 + Bo @ dXo_d + Ko @ dXo
            G[i] += Mo @ P
            Mo_eff[i] += Mo

    for point, normal in planes:
        d = (C - point) @ normal  # signed distance of each centre (k,)
        distance = np.minimum(distance, d - s.radius)
        for i in np.nonzero(d < s.radius)[0]:
            nn = np.outer(normal, normal)
            dXo = (s.radius[i] - d[i]) * normal  # continuous through contact (I10)
            dXo_d = -nn @ Cdot[i]
            dXo_dd0 = -nn @ Jcdv[i]
            Mo, Bo, Ko = _impedance(s, i, float(np.linalg.norm(dXo)))
            F0[i] += Mo @ dXo_dd0 + Bo @ dXo_d + Ko @ dXo
            G[i] += Mo @ nn
            Mo_eff[i] += Mo

    active = np.isfinite(distance) & (distance < 0.0)
    return SphereForces(F0=F0, G=G, active=active, distance=distance, Mo_eff=Mo_eff)


def _impedance(s: SphereSet, i: int, dXo_norm: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if not s.design[i]:
        return s.Mo[i], s.Bo[i], s.Ko[i]
    return variable_impedance(
        dXo_norm, float(s.radius[i]), s.M_max[i], s.zeta[i], s.omega[i],
        s.Me_modes, s.Be_modes, s.Ke_modes, s.T,
    )
