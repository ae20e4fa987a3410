"""Virtual spheres: the noncontact impedance between the arm and nearby objects.

Paper eqs. (10)–(13), docs/paper.md §1.3, §7.2, §7.2b and I10. Vectorised over k spheres and
p point objects (plus planes). For sphere i and object j:

    X_r = X_o − X⁽ⁱ⁾,  ρ = |X_r|,  a = X_r/ρ                                   (10), (11)
    dX_o = X_r − r a                         (= (ρ − r) a: from the object towards the centre)
    F_o = Mo dẌ_o + Bo dẊ_o + Ko dX_o   if ρ < r, else 0                         (12)
    τ_o = J⁽ⁱ⁾ᵀ F_o                                                              (13)

with Ẋ_r = Ẋ_o − J⁽ⁱ⁾θ̇ and Ẍ_r = Ẍ_o − J⁽ⁱ⁾θ̈ − J̇⁽ⁱ⁾θ̇. By default ``a`` is held constant
inside the derivatives (dẊ_o = Ẋ_r, dẌ_o = Ẍ_r; docs/paper.md §7.2b, as the paper assumes in
(17)–(19)); ``exact_direction`` adds −r ȧ and −r ä (ill-posed deep inside a sphere).

Planes use the signed distance d = nᵀ(X⁽ⁱ⁾ − X_s) with fixed a = −n (docs/paper.md I10), so
dX_o = (r − d) n stays continuous through contact.

**Boundary layer (opt-in, docs/paper.md §1.3b).** A sphere with a boundary width W > 0 scales
each object's force by a C¹ weight of its penetration δ = r − ρ (planes: δ = r − d):

    w(δ) = s(u),  u = clip(δ/W, 0, 1),  s(u) = 3u² − 2u³

so w = 0 at the surface, w = 1 deeper than W, and w' = 0 at both ends: F_o is continuous in
the object's position (the paper's law (12) steps by Bo dẊ_o + Mo dẌ_o at the surface). The
weight depends on positions only, so the force stays affine in θ̈: F0, G (and Mo_eff) are scaled
by the same w. W = 0 (the default) is the paper's law.

Because F_o depends on the arm's own acceleration θ̈, the result is returned *affine* in θ̈:
``F = F0 − G (J⁽ⁱ⁾ θ̈)`` per sphere, with F0 evaluated at θ̈ = 0 and G = Σ_j Mo⁽ⁱʲ⁾ P_j
(l×l). The controller either substitutes a measured θ̈ or hands G to the simulator, which
solves the algebraic loop exactly (docs/paper.md §7.1).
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
    ``boundary`` (k,): the width W of each sphere's boundary layer (weight w(δ) above), 0 for
    none (the default).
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
    boundary: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.any_design = bool(np.any(self.design))
        if self.boundary is None:
            self.boundary = np.zeros(len(self.radius))
        self.boundary = np.asarray(self.boundary, dtype=float)
        self.any_boundary = bool(np.any(self.boundary > 0.0))


@dataclass
class SphereForces:
    """Result for k spheres: ``F0`` (k, l) at θ̈ = 0, ``G`` (k, l, l) acceleration gain,
    ``active`` (k,) any object inside, ``distance`` (k,) nearest object distance to the
    sphere surface (ρ − r; negative inside, +inf with no object), ``Mo_eff`` (k, l, l) the
    inertia in force (for logging the variable inertia of eq. 28; times the boundary weight
    w(δ) where a sphere has a boundary layer)."""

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
    rates=None,
) -> SphereForces:
    """Eqs. (10)–(12) for every sphere and object, summed over the objects inside each sphere.

    ``C``/``Cdot``/``Jcdv`` (k, l): centre position, velocity and J̇⁽ⁱ⁾θ̇. Objects (p, l) in task
    coordinates. Returns the forces affine in θ̈ (see module docstring). ``rates(idx)``, when
    given, is called with the spheres that have an object inside before their ``Cdot``/``Jcdv``
    rows are read (see :meth:`ncic.model.RobotModel.point_rates`).
    """
    k, l = C.shape
    F0 = np.zeros((k, l))
    G = np.zeros((k, l, l))
    Mo_eff = np.zeros((k, l, l))
    distance = np.full(k, np.inf)

    p = obj_pos.shape[0]
    if p:
        Xr = obj_pos[None, :, :] - C[:, None, :]  # (k, p, l)
        rho = np.sqrt(np.einsum("kpl,kpl->kp", Xr, Xr))
        dist = rho - s.radius[:, None]
        if not obj_valid.all():
            dist[:, ~obj_valid] = np.inf
        distance = dist.min(axis=1)
        # (11): a = 0 at the centre, so the force vanishes there (the paper's convention)
        inside = dist < 0.0
        if inside.any():
            inside &= rho > 0.0
            I, Jo = np.nonzero(inside)
            if rates is not None:
                rates(I if p == 1 else np.unique(I))
            rI = s.radius[I]
            rho_p = rho[I, Jo]
            a = Xr[I, Jo] / rho_p[:, None]
            dXo = Xr[I, Jo] - rI[:, None] * a
            Xr_d = obj_vel[Jo] - Cdot[I]
            Xr_dd0 = obj_acc[Jo] - Jcdv[I]  # without the −J⁽ⁱ⁾θ̈ part
            Mo, Bo, Ko = _impedances(s, I, rho_p - rI)
            if s.exact_direction:
                # ȧ = P Ẋ_r/ρ, ä = (P Ẍ_r − 2ρ̇ȧ)/ρ − |ȧ|²a, P = I − aaᵀ (docs/paper.md §1.3)
                Pa = np.eye(l)[None] - a[:, :, None] * a[:, None, :]
                a_d = np.einsum("pij,pj->pi", Pa, Xr_d) / rho_p[:, None]
                rho_d = np.einsum("pi,pi->p", a, Xr_d)
                dXo_d = Xr_d - rI[:, None] * a_d
                P = np.eye(l)[None] - (rI / rho_p)[:, None, None] * Pa
                dXo_dd0 = np.einsum("pij,pj->pi", P, Xr_dd0) + rI[:, None] * (
                    2.0 * (rho_d / rho_p)[:, None] * a_d + np.einsum("pi,pi->p", a_d, a_d)[:, None] * a)
                Gp = Mo @ P
            else:
                dXo_d, dXo_dd0, Gp = Xr_d, Xr_dd0, Mo
            f = (Mo @ dXo_dd0[:, :, None] + Bo @ dXo_d[:, :, None] + Ko @ dXo[:, :, None])[:, :, 0]
            if s.any_boundary:  # w(δ): the whole pair force, its θ̈ part G included
                wgt = boundary_weight(rI - rho_p, s.boundary[I])
                f, Gp, Mo = wgt[:, None] * f, wgt[:, None, None] * Gp, wgt[:, None, None] * Mo
            if p == 1 or np.all(I[1:] != I[:-1]):  # one object per sphere (I is sorted)
                F0[I], G[I], Mo_eff[I] = f, Gp, Mo
            else:
                np.add.at(F0, I, f)
                np.add.at(G, I, Gp)
                np.add.at(Mo_eff, I, Mo)

    for point, normal in planes:
        d = (C - point) @ normal  # signed distance of each centre (k,)
        distance = np.minimum(distance, d - s.radius)
        near = np.nonzero(d < s.radius)[0]
        if rates is not None and near.size:
            rates(near)
        for i in near:
            nn = np.outer(normal, normal)
            dXo = (s.radius[i] - d[i]) * normal  # continuous through contact (I10)
            dXo_d = -nn @ Cdot[i]
            dXo_dd0 = -nn @ Jcdv[i]
            Mo, Bo, Ko = (x[0] for x in _impedances(s, np.array([i]), np.array([d[i] - s.radius[i]])))
            wgt = float(boundary_weight(s.radius[i] - d[i], s.boundary[i])) if s.any_boundary else 1.0
            F0[i] += wgt * (Mo @ dXo_dd0 + Bo @ dXo_d + Ko @ dXo)
            G[i] += wgt * (Mo @ nn)
            Mo_eff[i] += wgt * Mo

    active = distance < 0.0  # (+inf where no object: never active)
    return SphereForces(F0=F0, G=G, active=active, distance=distance, Mo_eff=Mo_eff)


def boundary_weight(depth: np.ndarray | float, width: np.ndarray | float) -> np.ndarray:
    """The boundary-layer weight w(δ) (docs/paper.md §1.3b): s(u) = 3u² − 2u³ with
    u = clip(δ/W, 0, 1), for the penetration ``depth`` δ = r − ρ and the layer ``width`` W;
    1 where W = 0 (no layer: the paper's law). Elementwise; C¹ in δ (s'(0) = s'(1) = 0)."""
    depth, width = np.asarray(depth, dtype=float), np.asarray(width, dtype=float)
    has = width > 0.0
    u = np.clip(np.divide(depth, width, out=np.ones_like(depth * width), where=has), 0.0, 1.0)
    return np.where(has, u * u * (3.0 - 2.0 * u), 1.0)


def _impedances(s: SphereSet, I: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(Mo, Bo, Ko) (n, l, l) for n sphere-object pairs; ``depth`` = ρ − r < 0 inside, so
    |dX_o| = −depth. Design spheres follow (26)–(28) per pair (ncic.design)."""
    Mo, Bo, Ko = s.Mo[I], s.Bo[I], s.Ko[I]
    if s.any_design and (d := s.design[I]).any():
        for n in np.flatnonzero(d):
            i = I[n]
            Mo[n], Bo[n], Ko[n] = variable_impedance(
                float(-depth[n]), float(s.radius[i]), s.M_max[i], s.zeta[i], s.omega[i],
                s.Me_modes, s.Be_modes, s.Ke_modes, s.T,
            )
    return Mo, Bo, Ko
