"""Instantaneous identities of the model and the NCIC law (docs/paper.md §6.8), random q, v."""

from __future__ import annotations

import numpy as np
import pytest

from ncic.design import common_modes, design_gains, endpoint_poles, variable_impedance
from ncic.impedance import (
    ee_sphere_gain,
    manipulability,
    null_projector,
    operational_space,
    sphere_mixer,
    tau_comp,
    tau_effector,
    tau_joint,
)
from ncic.law import Gains, Reference, ncic_torque
from ncic.model import PointSpec, RobotModel
from ncic.robots import load_robot
from ncic.virtual import SphereSet, virtual_forces

L, MASS, IZZ = 0.2, 3.75, 0.8
RNG = np.random.default_rng(7)


# --- a closed-form planar 4-link model, written independently of Pinocchio -------------------
def planar_fk(q, frac=1.0, k=4):
    """Position of the point a fraction ``frac`` along link k (1-based), relative angles."""
    phi = np.cumsum(q)
    p = np.zeros(2)
    for i in range(k - 1):
        p += L * np.array([np.cos(phi[i]), np.sin(phi[i])])
    return p + frac * L * np.array([np.cos(phi[k - 1]), np.sin(phi[k - 1])])


def planar_point_jacobian(q, frac, k):
    phi = np.cumsum(q)
    J = np.zeros((2, 4))
    for j in range(k):  # joint j moves every link segment from j on
        for i in range(j, k):
            length = L if i < k - 1 else frac * L
            J[:, j] += length * np.array([-np.sin(phi[i]), np.cos(phi[i])])
    return J


def planar_mass_matrix(q):
    M = np.zeros((4, 4))
    for k in range(1, 5):
        Jc = planar_point_jacobian(q, 0.5, k)
        Jw = np.zeros((1, 4))
        Jw[0, :k] = 1.0
        M += MASS * Jc.T @ Jc + IZZ * Jw.T @ Jw
    return M


def planar_h(q, v, eps=1e-6):
    """C(q, q̇)q̇ from Christoffel symbols of the closed-form M (central differences)."""
    dM = np.zeros((4, 4, 4))  # dM[k] = ∂M/∂q_k
    for k in range(4):
        e = np.zeros(4)
        e[k] = eps
        dM[k] = (planar_mass_matrix(q + e) - planar_mass_matrix(q - e)) / (2 * eps)
    h = np.zeros(4)
    for i in range(4):
        for j in range(4):
            for k in range(4):
                h[i] += (dM[k][i, j] - 0.5 * dM[i][j, k]) * v[j] * v[k]
    return h


@pytest.fixture(scope="module")
def planar():
    robot = load_robot(name="planar4")
    points = [PointSpec("link", f"link{k}", fraction=0.5) for k in range(1, 5)]
    points += [PointSpec("frame", "j3"), PointSpec("end_effector")]
    return RobotModel(robot.model, "ee", points, "planar_xy", robot.damping)


@pytest.fixture(scope="module")
def panda():
    robot = load_robot(name="panda")
    points = [PointSpec("frame", "panda_link4"), PointSpec("link", "panda_link5", fraction=0.5),
              PointSpec("end_effector")]
    return RobotModel(robot.model, robot.end_effector, points, "translation", robot.damping), robot


def random_state(m, scale=1.0):
    return RNG.uniform(-np.pi, np.pi, m) * scale, RNG.normal(0, 1.0, m)


def test_planar_model_matches_closed_form(planar):
    for _ in range(5):
        q, v = random_state(4)
        kin = planar.update(q, v)
        np.testing.assert_allclose(kin.M, planar_mass_matrix(q), atol=1e-10)
        np.testing.assert_allclose(kin.h, planar_h(q, v), atol=1e-6)  # horizontal plane: no gravity torque
        np.testing.assert_allclose(kin.X, planar_fk(q), atol=1e-12)
        np.testing.assert_allclose(kin.J, planar_point_jacobian(q, 1.0, 4), atol=1e-12)
        for i, k in enumerate(range(1, 5)):  # link midpoints
            np.testing.assert_allclose(kin.C[i], planar_fk(q, 0.5, k), atol=1e-12)
            np.testing.assert_allclose(kin.Jc[i], planar_point_jacobian(q, 0.5, k), atol=1e-12)
        np.testing.assert_allclose(kin.C[4], planar_fk(q, 0.0, 3), atol=1e-12)  # joint 3 centre
        np.testing.assert_allclose(kin.Jc[4][:, 2:], 0.0, atol=1e-15)  # distal joints: zero columns (13)


def test_friction_added_to_h():
    robot = load_robot(name="dd3")
    model = RobotModel(robot.model, "ee", [], "planar_xy", robot.damping)
    q, v = random_state(3)
    h_with = model.update(q, v).h.copy()
    model_nf = RobotModel(robot.model, "ee", [], "planar_xy", None)
    np.testing.assert_allclose(h_with - model_nf.update(q, v).h, [2.69 * v[0], 1.88 * v[1], 0.0634 * v[2]],
                               rtol=1e-12)


@pytest.mark.parametrize("which", ["planar", "panda"])
def test_jdot_qdot_is_classical_acceleration(which, planar, panda):
    model = planar if which == "planar" else panda[0]
    q, v = random_state(model.m, 0.5)
    kin = model.update(q, v)
    Jdv, Jcdv = kin.Jdv.copy(), kin.Jcdv.copy()
    # d/dt (J(q) v) along q + t v at constant v, central differences of the positions twice
    eps = 1e-4
    Xp = model.update(q + eps * v, v).X.copy()
    Xm = model.update(q - eps * v, v).X.copy()
    X0 = model.update(q, v).X.copy()
    np.testing.assert_allclose(Jdv, (Xp - 2 * X0 + Xm) / eps**2, atol=2e-5)
    Cp = model.update(q + eps * v, v).C.copy()
    Cm = model.update(q - eps * v, v).C.copy()
    C0 = model.update(q, v).C.copy()
    np.testing.assert_allclose(Jcdv, (Cp - 2 * C0 + Cm) / eps**2, atol=2e-5)


@pytest.mark.parametrize("which", ["planar", "panda"])
def test_operational_space_identities(which, planar, panda):
    model = planar if which == "planar" else panda[0]
    m, l = model.m, model.l
    for _ in range(5):
        q, v = random_state(m, 0.8)
        kin = model.update(q, v)
        os = operational_space(kin.M, kin.J)
        np.testing.assert_allclose(kin.J @ os.Jbar, np.eye(l), atol=1e-10)  # J J̄ = I
        G = os.Gamma
        np.testing.assert_allclose(G, G.T, atol=1e-12)
        np.testing.assert_allclose(G @ G, G, atol=1e-10)
        assert np.linalg.matrix_rank(G, tol=1e-8) == m - l
        np.testing.assert_allclose(os.Jbar.T @ G, 0.0, atol=1e-10)  # eq. (9) for any vector
        np.testing.assert_allclose(G, np.eye(m) - os.Jbar @ np.linalg.pinv(os.Jbar), atol=1e-10)  # eq. (8)
        # τ_comp cancels ĥ in task space, both forms
        Minv = np.linalg.inv(kin.M)
        for full in (False, True):
            tc = tau_comp(kin.J, os.Jbar, kin.h, full)
            np.testing.assert_allclose(kin.J @ Minv @ (tc - kin.h), 0.0, atol=1e-9)
        # τ_joint (7) never reaches the end-effector
        tj = tau_joint(G, np.eye(m) * 0.01, np.eye(m) * 0.2, np.eye(m), RNG.normal(size=m), v, q)
        np.testing.assert_allclose(os.Jbar.T @ tj, 0.0, atol=1e-10)
        np.testing.assert_allclose(kin.J @ Minv @ tj, 0.0, atol=1e-9)


def test_eq2_residual_is_zero(planar):
    q, v = random_state(4)
    kin = planar.update(q, v)
    os = operational_space(kin.M, kin.J)
    Me, Be, Ke = np.diag([1.0, 2.0]), np.diag([20.0, 30.0]), np.diag([100.0, 150.0])
    Xd, Xdd, Xddd = kin.X + [0.01, -0.02], np.array([0.1, 0.0]), np.array([0.0, 0.3])
    F = np.array([3.0, -1.0])
    tau = tau_effector(kin.J, os.Mx, np.linalg.inv(Me), Be, Ke, kin.X - Xd, kin.Xdot - Xdd, kin.Jdv, Xddd, F)
    tau += tau_comp(kin.J, os.Jbar, kin.h)
    qdd = np.linalg.solve(kin.M, tau - kin.h + kin.J.T @ F)  # plant, eq. (1)
    Xacc = kin.J @ qdd + kin.Jdv
    residual = Me @ (Xacc - Xddd) + Be @ (kin.Xdot - Xdd) + Ke @ (kin.X - Xd) - F
    np.testing.assert_allclose(residual, 0.0, atol=1e-10)


def _sphere_set(k, l, Mo, Bo, Ko, radius):
    z = np.zeros((k, l))
    return SphereSet(radius=np.full(k, radius), Mo=np.array([Mo] * k), Bo=np.array([Bo] * k),
                     Ko=np.array([Ko] * k), design=np.zeros(k, dtype=bool), zeta=z, omega=z, M_max=z,
                     Me_modes=np.ones(l), Be_modes=np.ones(l), Ke_modes=np.ones(l), T=np.eye(l))


def _closed_loop(model, q, v, alpha, F_ext, obj, gains_kw=None, literal=False, Mo=0.5):
    """Solve the ideal algebraic loop (docs/paper.md §7.1) and return the pieces to check (14)."""
    kin = model.update(q, v)
    os = operational_space(kin.M, kin.J)
    l, m = model.l, model.m
    g = Gains(Me=np.eye(l) * 1.0, Be=np.eye(l) * 20.0, Ke=np.eye(l) * 100.0, Mj=np.eye(m) * 0.01,
              Bj=np.eye(m) * 0.2, Kj=np.eye(m), alpha=alpha, full_compensation=False, **(gains_kw or {}))
    k = model.n_points
    s = _sphere_set(k, l, np.eye(l) * Mo, np.eye(l) * 10.0, np.eye(l) * 50.0, 0.3)
    pos, vel, acc = obj
    sf = virtual_forces(s, kin.C, kin.Cdot, kin.Jcdv, pos, vel, acc, np.ones(len(pos), dtype=bool))
    ref = Reference(kin.X + 0.01, np.zeros(l), np.zeros(l), q + 0.05)
    ee = model.n_points - 1
    res = ncic_torque(kin, os, g, ref, sf, ee, F_ext, np.zeros(m), sensitivities=True)
    qdd = np.linalg.solve(kin.M - res.T, res.tau - kin.h + kin.J.T @ F_ext)
    F = sf.force(kin.Jc @ qdd)
    if literal:  # the literal reading of (15): τ_eff(F_ext) + Jᵀ F_o⁽ⁿ⁾ (docs/paper.md I5)
        tau_lit = (tau_effector(kin.J, os.Mx, g.Me_inv, g.Be, g.Ke, kin.X - ref.Xd, kin.Xdot, kin.Jdv,
                                np.zeros(l), F_ext) + tau_comp(kin.J, os.Jbar, kin.h) + kin.J.T @ F[ee])
        qdd = np.linalg.solve(kin.M, tau_lit - kin.h + kin.J.T @ F_ext)
    Xacc = kin.J @ qdd + kin.Jdv
    res14 = g.Me @ Xacc + g.Be @ kin.Xdot + g.Ke @ (kin.X - ref.Xd) - F_ext - F[ee]
    return res14, kin, os, sf, qdd, res, g


@pytest.mark.parametrize("which", ["planar", "panda"])
def test_eq14_residual_zero_and_literal_reading_is_not(which, planar, panda):
    model = planar if which == "planar" else panda[0]
    q, v = random_state(model.m, 0.5)
    kin = model.update(q, v)
    # objects near every centre, inside the spheres, moving
    pos = kin.C + 0.1 * RNG.normal(size=kin.C.shape) / np.sqrt(model.l)
    vel, acc = RNG.normal(size=pos.shape), RNG.normal(size=pos.shape)
    F_ext = RNG.normal(size=model.l)
    res14, kin, os, sf, qdd, res, g = _closed_loop(model, q, v, 1.0, F_ext, (pos, vel, acc))
    assert sf.active.all()
    np.testing.assert_allclose(res14, 0.0, atol=1e-9)
    res_lit, *_ = _closed_loop(model, q, v, 1.0, F_ext, (pos, vel, acc), literal=True)
    assert np.linalg.norm(res_lit) > 1e-2  # the literal reading realises Mx, not Me


def test_alpha_changes_ee_acceleration_by_exact_amount(planar):
    """ΔẌ = (1 − α) Mx⁻¹ J̄ᵀ Σ_{i<n} τ_o⁽ⁱ⁾ (docs/paper.md §1.4), objects only near arm spheres.

    Mo = 0 here so that the sphere forces do not depend on θ̈ and are the same for every α."""
    q, v = random_state(4, 0.5)
    kin = planar.update(q, v)
    pos = kin.C[:-1] + 0.05 * RNG.normal(size=(5, 2))
    pos = np.vstack([pos, kin.X + [5.0, 5.0]])  # far from the EE sphere
    obj = (pos, np.zeros_like(pos), np.zeros_like(pos))
    acc = {}
    for alpha in (0.0, 0.5, 1.0):
        _, kin, os, sf, qdd, res, g = _closed_loop(planar, q, v, alpha, np.zeros(2), obj, Mo=0.0)
        acc[alpha] = kin.J @ qdd + kin.Jdv
        F = sf.force(kin.Jc @ qdd)
        tau_o = sum(kin.Jc[i].T @ F[i] for i in range(5))
        if alpha == 0.0:
            expected_0 = np.linalg.solve(os.Mx, os.Jbar.T @ tau_o)
    # with α = 1 the arm spheres do not move the EE: its acceleration is that of (14) alone
    np.testing.assert_allclose(acc[0.0] - acc[1.0], expected_0, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(acc[0.5] - acc[1.0], 0.5 * expected_0, rtol=1e-5, atol=1e-9)


def test_virtual_force_eq10_12_and_surface_sign():
    l = 2
    s = _sphere_set(1, l, np.eye(l) * 0.5, np.eye(l) * 10.0, np.eye(l) * 50.0, 0.3)
    C = np.array([[0.0, 0.0]])
    z = np.zeros((1, l))
    # object 0.1 m along +x: dX_o = (0.1 - 0.3) x̂ ⇒ F = Ko dX_o = (-10, 0): pushes the centre away
    sf = virtual_forces(s, C, z, z, np.array([[0.1, 0.0]]), z, z, np.array([True]))
    np.testing.assert_allclose(sf.F0[0], [-10.0, 0.0], atol=1e-12)
    assert sf.active[0] and sf.distance[0] == pytest.approx(-0.2)
    # outside: no force; at the centre: a = 0 ⇒ no force (eq. 11)
    for p in ([0.31, 0.0], [0.0, 0.0]):
        sf = virtual_forces(s, C, z, z, np.array([p]), z, z, np.array([True]))
        np.testing.assert_array_equal(sf.F0, 0.0)
    # invalid object: ignored
    sf = virtual_forces(s, C, z, z, np.array([[0.1, 0.0]]), z, z, np.array([False]))
    np.testing.assert_array_equal(sf.F0, 0.0)
    # a plane 0.1 m below the centre (normal +y): F = Ko (r - d) n = 50 * 0.2 ŷ, continuous through contact
    for d in (0.1, 0.0, -0.05):
        sf = virtual_forces(s, np.array([[0.0, d]]), z, z, np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 2)),
                            np.zeros(0, dtype=bool), planes=((np.zeros(2), np.array([0.0, 1.0])),))
        np.testing.assert_allclose(sf.F0[0], [0.0, 50.0 * (0.3 - d)], atol=1e-12)


def test_design_rule_26_28():
    Me, Be, Ke = np.eye(2), 20 * np.eye(2), 100 * np.eye(2)
    Me_m, Be_m, Ke_m, T = common_modes(Me, Be, Ke)
    r, M_max = 0.3, np.array([1.5, 1.5])
    for frac in (0.0, 0.2, 0.5, 1.0):
        Mo, Bo, Ko = variable_impedance(frac * r, r, M_max, np.ones(2), np.full(2, 10.0), Me_m, Be_m, Ke_m, T)
        Mo_val = frac * 1.5
        np.testing.assert_allclose(np.diag(Mo), Mo_val, atol=1e-12)  # (28)
        np.testing.assert_allclose(np.diag(Bo), 20 * Mo_val, atol=1e-10)  # B̃o = 20 M̃o
        np.testing.assert_allclose(np.diag(Ko), 100 * Mo_val, atol=1e-9)  # K̃o = 100 M̃o
        poles = endpoint_poles(Me, Be, Ke, Mo, Bo, Ko)
        np.testing.assert_allclose(poles.real, -10.0, atol=1e-6)  # frozen-time double pole at −10
    # a rotated basis: the design works mode by mode through T (rows = eigenvectors)
    R = np.array([[np.cos(0.3), -np.sin(0.3)], [np.sin(0.3), np.cos(0.3)]])
    Me2, Be2, Ke2 = R.T @ np.diag([1.0, 2.0]) @ R, R.T @ np.diag([20.0, 10.0]) @ R, R.T @ np.diag([100.0, 80.0]) @ R
    Me_m, Be_m, Ke_m, T = common_modes(Me2, Be2, Ke2)
    np.testing.assert_allclose(T.T @ np.diag(Me_m) @ T, Me2, atol=1e-12)
    Bo_m, Ko_m = design_gains(np.array([0.5, 0.5]), np.ones(2), np.array([5.0, 5.0]), Me_m, Be_m, Ke_m)
    np.testing.assert_allclose(Bo_m, 2 * 5.0 * (Me_m + 0.5) - Be_m)
    np.testing.assert_allclose(Ko_m, 25.0 * (Me_m + 0.5) - Ke_m)


def test_null_projector_cheap_form_equals_qr_form():
    A = RNG.normal(size=(7, 3))
    Q, _ = np.linalg.qr(A)
    np.testing.assert_allclose(null_projector(A), np.eye(7) - Q @ Q.T, atol=1e-12)


def test_regularised_operational_space_bounded_at_singularity():
    """Inside w < w_min the eigenvalues of Λ⁻¹ = J M⁻¹Jᵀ are floored at ε = (1 − w/w_min)² tr(Λ⁻¹)/l:
    at the stretched posture (w = 0) ‖Mx‖ ≤ l/tr(Λ⁻¹); above the threshold the plain inverse, bit for bit."""
    robot = load_robot(name="planar4")
    model = RobotModel(robot.model, "ee", [], "planar_xy")
    kin = model.update(np.zeros(4), np.zeros(4))  # stretched: J loses rank in x
    lam_inv = kin.J @ np.linalg.solve(kin.M, kin.J.T)
    os = operational_space(kin.M, kin.J, w_min=1e-3)
    assert os.regularised and os.manipulability < 1e-7  # √det of a rank-1 J J^T: round-off only
    bound = 2 / np.trace(lam_inv)  # l / tr(Λ⁻¹), the floor at w = 0 (rounding of w: relative 1e-4)
    assert np.max(np.linalg.eigvalsh(os.Mx)) <= bound * (1 + 1e-3)
    assert np.all(np.isfinite(os.Gamma))
    np.testing.assert_allclose(os.Jbar.T @ os.Gamma, 0.0, atol=1e-9)  # eq. (9) still holds
    kin = model.update(np.array([0.3, 0.5, -0.4, 0.6]), np.zeros(4))
    exact = operational_space(kin.M, kin.J)
    w = manipulability(kin.J)
    reg = operational_space(kin.M, kin.J, w_min=w)  # on the border: outside (w ≥ w_min)
    assert not reg.regularised and reg.manipulability == w
    np.testing.assert_array_equal(reg.Mx, exact.Mx)
    np.testing.assert_array_equal(reg.Gamma, exact.Gamma)
    inside = operational_space(kin.M, kin.J, w_min=w * (1 + 1e-9))  # just inside: ε ≈ 1e-18 tr(Λ⁻¹)
    assert inside.regularised
    np.testing.assert_allclose(inside.Mx, exact.Mx, rtol=1e-9)  # continuous on entry
    np.testing.assert_allclose(inside.Gamma, exact.Gamma, atol=1e-9)


@pytest.mark.parametrize("full", [False, True])
def test_fused_law_equals_the_equations_term_by_term(planar, full):
    """ncic_torque fuses (4), (5), (7), (13)–(15) into one task-space force; it must equal the sum
    of the reference implementations of each equation, at a measured θ̈ and with F_ext ≠ 0."""
    q, v = random_state(4, 0.5)
    kin = planar.update(q, v)
    os = operational_space(kin.M, kin.J)
    l, m = 2, 4
    g = Gains(Me=np.diag([1.0, 2.0]), Be=np.diag([20.0, 25.0]), Ke=np.diag([100.0, 80.0]), Mj=np.eye(m) * 0.01,
              Bj=np.eye(m) * 0.2, Kj=np.eye(m), alpha=0.3, full_compensation=full)
    s = _sphere_set(planar.n_points, l, np.eye(l) * 0.5, np.eye(l) * 10.0, np.eye(l) * 50.0, 0.3)
    pos = kin.C + 0.1 * RNG.normal(size=kin.C.shape) / np.sqrt(l)
    vel, acc = RNG.normal(size=pos.shape), RNG.normal(size=pos.shape)
    sf = virtual_forces(s, kin.C, kin.Cdot, kin.Jcdv, pos, vel, acc, np.ones(len(pos), dtype=bool))
    ref = Reference(kin.X + [0.01, -0.02], np.array([0.1, 0.0]), np.array([0.0, 0.3]), q + 0.05)
    qdd, F_ext, ee = RNG.normal(size=m), np.array([2.0, -1.0]), planar.n_points - 1
    res = ncic_torque(kin, os, g, ref, sf, ee, F_ext, qdd, scale=0.8)
    F = 0.8 * sf.force(kin.Jc @ qdd)
    expected = (tau_effector(kin.J, os.Mx, g.Me_inv, g.Be, g.Ke, kin.X - ref.Xd, kin.Xdot - ref.Xd_dot, kin.Jdv,
                             ref.Xd_ddot, F_ext)
                + tau_comp(kin.J, os.Jbar, kin.h, full)
                + tau_joint(os.Gamma, g.Mj, g.Bj, g.Kj, qdd, kin.v, kin.q - ref.theta_d)
                + ee_sphere_gain(kin.J, os.Mx, g.Me_inv) @ F[ee]
                + sphere_mixer(os.Gamma, g.alpha) @ sum(kin.Jc[i].T @ F[i] for i in range(ee)))
    assert sf.active.all()
    np.testing.assert_allclose(res.tau, expected, rtol=1e-12, atol=1e-10)
    np.testing.assert_allclose(res.F, F, atol=1e-12)
