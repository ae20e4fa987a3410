"""Paper Section IV on the 4-link arm, ideal acceleration mode, closed forms of docs/paper.md §6."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ncic.trace import simulate

CFG = Path(__file__).resolve().parents[1] / "config" / "paper"
X0 = np.array([(1 + np.sqrt(2)) / 5, 0.2, 0.0])


def test_fig9_step_response_closed_form():
    """(17): 1.5ẍ + 30ẋ + 150x = −7.5 ⇒ x(t) = −0.05[1 − (1 + 10t)e^{−10t}], y ≡ 0 (§6.1)."""
    tr, summary, _ = simulate(CFG / "fig09_step_rotation.yaml", duration=1.0)
    assert summary.exit_code == 0
    np.testing.assert_allclose(tr.X[0], X0, atol=1e-12)
    x = tr.X[:, 0] - X0[0]
    exact = -0.05 * (1 - (1 + 10 * tr.t) * np.exp(-10 * tr.t))
    assert np.max(np.abs(x - exact)) < 1e-6
    assert np.max(np.abs(tr.X[:, 1] - X0[1])) < 1e-9
    i = np.searchsorted(tr.t, 0.1)
    assert x[i] == pytest.approx(-0.013212, abs=2e-6)


@pytest.mark.parametrize("phi, expected", [(45, (-0.0281, -0.0501)), (90, (0.0540, -0.0720))])
def test_fig9_rotated_impedance_equilibria(phi, expected):
    """Static equilibria of Ke dX = Ko R(φ)(X_r − r a) (§6.1 table), reached by t = 3 s."""
    tr, _, _ = simulate(CFG / "fig09_step_rotation.yaml", [f"controller.spheres[0].rotation_deg={phi}"], duration=3.0)
    np.testing.assert_allclose(tr.X[-1, :2] - X0[:2], expected, atol=1e-4)


def test_eq19_sinusoidal_object_amplitude_ratio_one_third():
    """(Mo, Bo, Ko) = ½(Me, Be, Ke) ⇒ G(s) = 1/3 at every frequency (§6.2); after the e^{−10t}
    transient x(t) = (x_o(t) − X0 − r)/3 exactly, y ≡ 0."""
    sets = ["objects[0].position=null",
            "objects[0].motion={kind: cosine, center: [0.6328427124746190, 0.2, 0], amplitude: [0.05, 0, 0],"
            " period: 0.5, phase_deg: -90}"]
    tr, _, _ = simulate(CFG / "fig09_step_rotation.yaml", sets, duration=3.0)
    late = tr.t > 2.0
    x = tr.X[late, 0] - X0[0]
    xo = tr.objects[late, 0, 0] - X0[0]
    np.testing.assert_allclose(x, (xo - 0.3) / 3.0, atol=1e-6)
    ratio = np.ptp(x) / np.ptp(xo)
    assert ratio == pytest.approx(1 / 3, abs=1e-3)
    assert np.max(np.abs(tr.X[:, 1] - X0[1])) < 1e-9


def test_object_outside_all_spheres_nothing_moves():
    """|X_r| ≥ r for all t ⇒ F_o ≡ 0 ⇒ X ≡ X_d and θ ≡ θ_d (§6.3)."""
    tr, _, _ = simulate(CFG / "fig11a_alpha1.yaml", ["objects[0].motion.start=[-0.25, 0.75, 0]"], duration=1.0)
    assert not tr.active.any()
    assert np.max(tr.ee_deviation) < 1e-9
    assert np.max(np.abs(tr.q - tr.q[0])) < 1e-9


@pytest.fixture(scope="module")
def fig11():
    """Fig. 11 (a) run once for 9 s (the posture-return test needs the longer run; its first 4 s
    are the 4 s run tick for tick: the simulation is lockstep and deterministic) and (b) for 4 s."""
    a1, _, _ = simulate(CFG / "fig11a_alpha1.yaml", duration=9.0)
    a0, _, s0 = simulate(CFG / "fig11b_alpha0.yaml")
    return a1, a0, s0


def _first(tr, t_end: float):
    """The ticks t < t_end of a trace (the 4 s of the paper's Fig. 11)."""
    import dataclasses

    n = int(np.searchsorted(tr.t, t_end - 1e-9))
    return dataclasses.replace(tr, **{f.name: getattr(tr, f.name)[:n] for f in dataclasses.fields(tr)
                                      if f.name != "sphere_names"})


@pytest.mark.slow
def test_fig11_alpha_one_keeps_end_effector_still(fig11):
    """§6.4: α = 1 ⇒ max|X − X_d| < 1e-5 (pure RK4 error: 2.9e-7 m at 1 ms) while the joints move."""
    a1 = _first(fig11[0], 4.0)
    a0 = fig11[1]
    assert a1.t.shape == a0.t.shape == (4000,)
    assert a1.active.any()
    assert np.max(a1.ee_deviation) < 1e-5
    assert np.max(np.abs(a1.q - a1.q[0])) > 0.5  # the whole arm moved away (paper: up to 1.6 rad)
    # the null-space motion with α = 1 exceeds that with α = 0
    assert np.max(np.abs(a1.q - a1.q[0])) > np.max(np.abs(a0.q - a0.q[0]))


@pytest.mark.slow
def test_fig11_alpha_zero_moves_the_end_effector_as_the_other_spheres_push_it(fig11):
    """α = 0: the spheres i < n act on the EE as well. With (15) the EE then obeys (14) plus the
    acceleration those torques add, ΔẌ = J M⁻¹ Σ_{i<n} J_iᵀ F_o⁽ⁱ⁾ (docs/paper.md §1.4, Mx⁻¹J̄ᵀ = J M⁻¹):

        Me ë + Be ė + Ke e = F_o⁽ⁿ⁾ + Me ΔẌ(t),   e(0) = ė(0) = 0.

    The test rebuilds ΔẌ(t) from the recorded postures and sphere forces with Pinocchio's M and
    Jacobians (not the law's code) and integrates this 2-D ODE itself (scipy). The recorded forces
    are evaluated with θ̈ = 0 (ideal mode applies + Mo J_i θ̈ inside the integrator's algebraic
    loop), so −Mo J_i θ̈ is added back with θ̈ from central differences of the exact θ̇. That
    difference smears the forcing over ±1 ms at each sphere's activation, where θ̈ jumps: the
    rebuilt e(t) matches the measured one to 14 µm (0.2 % of its 6.65 mm peak); bound 35 µm.
    A wrong gain or sign of the α = 0 term is off by millimetres."""
    import pinocchio as pin
    from scipy.integrate import solve_ivp

    a0, session = fig11[1], fig11[2]
    m = session.robot.model
    d = m.createData()
    Me, Be, Ke, Mo = 1.0, 20.0, 100.0, 2.0
    parent = {n: int(n[4]) if n.startswith("link") else int(n[5]) for n in a0.sphere_names[:-1]}
    qdd = np.gradient(a0.dq, 1e-3, axis=0)
    acc = np.zeros((len(a0.t), 2))
    for k, q in enumerate(a0.q):
        pin.computeJointJacobians(m, d, q)
        pin.updateFramePlacements(m, d)
        M = pin.crba(m, d, q)
        M = np.triu(M) + np.triu(M, 1).T
        tau = np.zeros(m.nv)
        for i, name in enumerate(a0.sphere_names[:-1]):
            j = parent[name]
            J6 = pin.getJointJacobian(m, d, j, pin.LOCAL_WORLD_ALIGNED)
            Jp = (J6[:3] - pin.skew(a0.C[k, i] - d.oMi[j].translation) @ J6[3:])[:2]  # point at the centre
            F = a0.F[k, i, :2] - (Mo * (Jp @ qdd[k]) if a0.active[k, i] else 0.0)
            tau += Jp.T @ F
        Jee = pin.getFrameJacobian(m, d, m.getFrameId("ee"), pin.LOCAL_WORLD_ALIGNED)[:2]
        acc[k] = Jee @ np.linalg.solve(M, tau)
    force = Me * acc + a0.F[:, -1, :2]

    def rhs(t, y):
        f = np.array([np.interp(t, a0.t, force[:, 0]), np.interp(t, a0.t, force[:, 1])])
        return np.concatenate([y[2:], (f - Be * y[2:] - Ke * y[:2]) / Me])

    sol = solve_ivp(rhs, (0.0, a0.t[-1]), np.zeros(4), t_eval=a0.t, rtol=1e-10, atol=1e-13, max_step=1e-3)
    e = (a0.X - a0.Xd)[:, :2]
    assert np.max(np.linalg.norm(e, axis=1)) == pytest.approx(6.65e-3, abs=0.01e-3)
    assert np.max(np.abs(sol.y[:2].T - e)) < 3.5e-5


@pytest.mark.slow
def test_alpha_one_posture_returns_after_object_leaves(fig11):
    """The joint impedance (7) brings the posture back once the object has left; slowly, because
    0.01/0.2/1 joint impedance is weak against 0.8 kg m² links: the posture swings back and forth
    (largest joint deviation 1.11 rad; 0.62 of it at 6 s, 0.32 at 7 s, 0.23 at 9 s, 0.12 at 10 s),
    so the run stops at 9 s, where the bound "below half" holds with a factor 2 margin."""
    tr = fig11[0]
    dev = np.max(np.abs(tr.q - tr.q[0]), axis=1)
    last_active = tr.t[np.flatnonzero(tr.active.any(axis=1))[-1]]
    assert last_active < 4.0
    assert dev.max() > 0.5
    assert dev[-1] < 0.5 * dev.max()
    assert np.max(tr.ee_deviation) < 1e-5


def _contact(sets=(), duration=4.0, cfg="fig05_contact_ncic_Ko.yaml"):
    tr, _, _ = simulate(CFG / cfg, list(sets), duration=duration)
    fy = tr.f_ext[:, 1]
    hit = np.flatnonzero(fy > 0)
    impact_speed = abs(tr.Xdot[hit[0], 1]) if hit.size else 0.0
    return tr, fy, impact_speed


@pytest.fixture(scope="module")
def conventional():
    return _contact(cfg="fig04_contact_conventional.yaml")


@pytest.mark.slow
def test_contact_conventional_matches_static_formula(conventional):
    """Steady force Ke(y_s − y_d)·Kw/(Ke + Kw) = 19.80 N (§6.5); at impact (δ = 0) the force is the
    environment damper's Bw·|ẏ| (eq. 16, physically consistent form).

    Impact speed, exactly: in free space the EE starts on X_d with no force, so the error dynamics
    (2) are homogeneous with zero initial state and X ≡ X_d (ideal mode: to integration error). The
    quintic from y = 0.2 to −0.2 in T = 2 s crosses the surface y = 0 at its midpoint t = 1 s, where
    its speed peaks at 15/8 · 0.4/T = 0.375 m/s, and t = 1 s is a control tick. So v_imp = 0.375
    to 1e-6 (measured 0.3750000), and the first contact force is Bw · 0.375 = 37.5 N; its 2.4e-5
    excess is Mw·Ẍ after the first step into the surface (bound 1e-4)."""
    tr, fy, v_imp = conventional
    assert fy[-1] == pytest.approx(100 * 0.2 * 1e4 / (100 + 1e4), rel=0.01)
    assert v_imp == pytest.approx(15 / 8 * 0.4 / 2.0, abs=1e-6)
    assert tr.t[np.flatnonzero(fy > 0)[0]] == pytest.approx(1.0, abs=1e-12)
    assert fy.max() == pytest.approx(100.0 * 0.375, rel=1e-4)


@pytest.mark.slow
def test_contact_ncic_lowers_peak_force_and_impact_speed(conventional):
    """NCIC with r = 0.1 (signed distance, I10): lower peak force and impact speed; steady force from
    Ke(y + 0.2) = Kw(−y) + Ko(r − y) within 1 % (§6.5)."""
    _, fy_c, v_c = conventional
    tr, fy, v = _contact(["controller.spheres[0].radius=0.1"])
    assert fy.max() < fy_c.max()
    assert 0 < v < v_c
    Ke, Kw, Ko, r = 100.0, 1e4, 100.0, 0.1
    y = (Ko * r - 0.2 * Ke) / (Ke + Kw + Ko)
    assert fy[-1] == pytest.approx(-Kw * y, rel=0.01)


def test_contact_ncic_no_contact_when_static_condition_fails():
    """Ke(y_s − y_d) = 20 N < Ko r = 30 N ⇒ F_ext ≡ 0 (docs/paper.md I11, the paper's r = 0.3)."""
    _, fy, _ = _contact(duration=3.5)
    assert np.all(fy == 0.0)


@pytest.mark.parametrize("M_max, peak", [(0.5, -0.039), (1.5, -0.074)])
def test_variable_inertia_peak_and_no_overshoot(M_max, peak):
    """§6.6, 1-D: x_o = 0.40 − 0.3 sin²(πt/2) for t < 2 s then at rest; ζ = 1, ω = 10 design ⇒ the EE
    returns without overshoot (a critically damped mode changes sign at most once)."""
    sets = [f"controller.spheres[0].design.M_max={M_max}",
            "objects[0].motion={kind: cosine, center: [0.7328427124746190, 0.2, 0], amplitude: [0.15, 0, 0],"
            " period: 2.0, until: 2.0}"]
    tr, _, session = simulate(CFG / "fig13_variable_inertia.yaml", sets, duration=3.5)
    x = tr.X[:, 0] - X0[0]
    assert x.min() == pytest.approx(peak, abs=2e-3)
    exit_i = np.flatnonzero(tr.active[:, 0])[-1] + 1
    # outside the sphere the EE obeys its own critically damped impedance (ω = 10):
    # x(t) = (x0 + (ẋ0 + ω x0) τ) e^{−ω τ}, τ = t − t_exit, which crosses zero only if ẋ0 > ω|x0|
    # and then by at most (c/ω) e^{−1} e^{ω x0/c}, c = ẋ0 + ω x0 (docs/paper.md §6.6)
    x0, v0, te = x[exit_i], tr.Xdot[exit_i, 0], tr.t[exit_i]
    tau = tr.t[exit_i:] - te
    np.testing.assert_allclose(x[exit_i:], (x0 + (v0 + 10 * x0) * tau) * np.exp(-10 * tau), atol=1e-8)
    c = v0 + 10 * x0
    bound = (c / 10) * np.exp(-1 + 10 * x0 / c) if c > 0 else 0.0
    assert np.max(x[exit_i:]) <= bound + 1e-8
    assert np.max(x[exit_i:]) < 1e-6
