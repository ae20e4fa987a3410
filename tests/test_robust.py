"""Robust impedance control (ncic/robust.py): pole placement, ZOH impedance filter, law (48)–(51).

Numbers come from closed forms (characteristic polynomials, the critically damped step
response of (29)), from the NCIC law (15) it must reduce to, and from docs/paper.md §4.4.
"""

from __future__ import annotations

import numpy as np
import pytest

from ncic.config import ConfigError, RobustCfg, parse
from ncic.controller import Controller
from ncic.design import rotation
from ncic.impedance import operational_space
from ncic.law import Reference, ncic_torque
from ncic.robots import load_robot
from ncic.robust import (
    RobustDesignError,
    RobustLaw,
    closed_loop_matrix,
    gain_matrices,
    kuo_wang_gains,
    zoh_filter,
)
from ncic.virtual import virtual_forces

ME, BE, KE = 25.0, 200.0, 400.0
TC = 0.0026
Q0 = np.array([-0.56, 1.45, -1.43])


def _axis_poly(k1: float, k2: float, k3: float, me=ME, be=BE, ke=KE) -> np.ndarray:
    return np.array([1.0, (be + k3) / me, (ke + k2) / me, k1 / me])


# --- pole placement ------------------------------------------------------------------------
def test_gains_for_triple_pole_at_minus_6():
    k1, k2, k3 = kuo_wang_gains(np.array([ME]), np.array([BE]), np.array([KE]), [-6, -6, -6])
    assert (k1[0], k2[0], k3[0]) == pytest.approx((5400.0, 2300.0, 250.0), abs=1e-9)
    # normalised by Ke: (13.5, 5.75, 0.625), the paper's 0.925 is a typo (docs/paper.md I2)
    assert np.array([k1[0], k2[0], k3[0]]) / KE == pytest.approx([13.5, 5.75, 0.625])


def test_closed_loop_polynomial_equals_requested():
    I = np.eye(2)
    K1, K2, K3 = gain_matrices(ME * I, BE * I, KE * I, [-6, -6, -6])
    A = closed_loop_matrix(ME * I, BE * I, KE * I, K1, K2, K3)
    target = np.poly([-6.0, -6.0, -6.0])  # s^3 + 18 s^2 + 108 s + 216
    assert target == pytest.approx([1, 18, 108, 216])
    # two decoupled axes: the 6x6 polynomial is the square of the per-axis one
    np.testing.assert_allclose(np.poly(A), np.polymul(target, target), rtol=1e-9, atol=1e-6)
    np.testing.assert_allclose(_axis_poly(5400, 2300, 250), target, rtol=1e-12)


def test_closed_loop_polynomial_non_diagonal_commuting_impedance_and_complex_poles():
    R = rotation(0.4, 2)
    Me = R.T @ np.diag([25.0, 10.0]) @ R
    Be = R.T @ np.diag([200.0, 60.0]) @ R
    Ke = R.T @ np.diag([400.0, 90.0]) @ R
    poles = [-3.0, -5.0 + 2.0j, -5.0 - 2.0j]
    K1, K2, K3 = gain_matrices(Me, Be, Ke, poles)
    c = np.poly(poles).real
    np.testing.assert_allclose(np.poly(closed_loop_matrix(Me, Be, Ke, K1, K2, K3)), np.polymul(c, c),
                               rtol=1e-8, atol=1e-6)


def test_paper_literal_gains_do_not_place_the_poles():
    """Ke*(13.5, 5.75, 0.925) gives s^3 + 22.8 s^2 + 108 s + 216: poles -17.27, -2.76 +- 2.21j (I2)."""
    poly = _axis_poly(13.5 * KE, 5.75 * KE, 0.925 * KE)
    assert poly == pytest.approx([1.0, 22.8, 108.0, 216.0])
    r = np.sort_complex(np.roots(poly))
    assert r[0].real == pytest.approx(-17.27, abs=0.01)
    assert abs(r[1]) == pytest.approx(abs(-2.76 + 2.21j), abs=0.02)


def test_bad_poles_are_refused():
    with pytest.raises(RobustDesignError):
        kuo_wang_gains(np.array([ME]), np.array([BE]), np.array([KE]), [-6, -6, 1.0])
    with pytest.raises(RobustDesignError):
        kuo_wang_gains(np.array([ME]), np.array([BE]), np.array([KE]), [-6, -6 + 1j, -6 + 1j])
    with pytest.raises(RobustDesignError):
        gain_matrices(np.diag([25.0, 10.0]), rotation(0.3, 2) @ np.diag([200.0, 50.0]) @ rotation(0.3, 2).T,
                      400 * np.eye(2), [-6, -6, -6])


def test_discrete_closed_loop_at_2p6_ms_matches_notes():
    """ZOH error plant + rectangular integral at Tc = 2.6 ms: z = 0.983 +- 0.0026j, 0.987 (docs/paper.md §4.4)."""
    Phi, G = zoh_filter(np.eye(1) * ME, np.eye(1) * BE, np.eye(1) * KE, TC)
    k1, k2, k3 = 5400.0, 2300.0, 250.0
    # state [e, ė, I_{k-1}]; I_k = I_{k-1} + Tc e_k; E_V = -k1 I_k - k2 e_k - k3 ė_k
    K = np.array([[-(k1 * TC + k2), -k3, -k1]])
    A = np.zeros((3, 3))
    A[:2, :2] = Phi + G @ K[:, :2]
    A[:2, 2:] = G @ K[:, 2:]
    A[2] = [TC, 0.0, 1.0]
    z = np.sort_complex(np.linalg.eigvals(A))
    assert z[0].real == pytest.approx(0.98296, abs=2e-5) and abs(z[0].imag) == pytest.approx(0.00257, abs=2e-5)
    assert z[2].real == pytest.approx(0.98735, abs=2e-5)
    assert np.all(np.abs(z) < 1.0)


# --- impedance filter ----------------------------------------------------------------------
def test_zoh_matrices_closed_form_critically_damped():
    """25/200/400: ω = 4 rad/s, ζ = 1: Φ = e^{−ωT}[[1+ωT, T], [−ω²T, 1−ωT]] (docs/paper.md §4.3)."""
    Phi, G = zoh_filter(ME * np.eye(2), BE * np.eye(2), KE * np.eye(2), TC)
    w, T = 4.0, TC
    P1 = np.exp(-w * T) * np.array([[1 + w * T, T], [-w * w * T, 1 - w * T]])
    np.testing.assert_allclose(Phi[np.ix_([0, 2], [0, 2])], P1, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(Phi[np.ix_([0, 2], [1, 3])], 0.0, atol=1e-15)
    # Γ_d = A⁻¹(Φ − I)B; its DC gain: (I − Φ)⁻¹ Γ_d = [Ke⁻¹; 0]
    dc = np.linalg.solve(np.eye(4) - Phi, G)
    np.testing.assert_allclose(dc, np.vstack([np.eye(2) / KE, np.zeros((2, 2))]), rtol=1e-10, atol=1e-14)


def _dd3_controller(extra: dict | None = None, gravity=None) -> Controller:
    raw = {"robot": {"name": "dd3", "q0": Q0.tolist()},
           "controller": {"kind": "robust", "acceleration": "measured", "rate_hz": 1 / TC,
                          "Me": [ME, ME], "Be": [BE, BE], "Ke": [KE, KE], "alpha": 0.3,
                          "joint": {"Mj": 0.02, "Bj": 0.9, "Kj": 2.0},
                          "spheres": [{"name": "j2", "at": {"frame": "j2"}, "radius": 0.3, "Mo": 4, "Bo": 80,
                                       "Ko": 400},
                                      {"name": "ee", "at": "end_effector", "radius": 0.3, "Mo": 4, "Bo": 80,
                                       "Ko": 400}]}}
    if gravity is not None:
        raw["robot"]["gravity"] = gravity
    if extra:
        raw["controller"].update(extra)
    cfg = parse(raw)
    ctrl = Controller(cfg, load_robot(name="dd3"))
    ctrl.gains.full_compensation = False
    return ctrl


def test_filter_step_response_matches_closed_form():
    """X_v − X_d for a step F_ext = (0, 10) N: ξ_y = (F/ke)[1 − (1 + ωt)e^{−ωt}], ω = 4 rad/s."""
    ctrl = _dd3_controller()
    kin = ctrl.model.update(Q0, np.zeros(3))
    os_ = operational_space(kin.M, kin.J)
    ref = Reference(kin.X.copy(), np.zeros(2), np.zeros(2), Q0.copy())
    sf = virtual_forces(ctrl.spheres, kin.C, kin.Cdot, kin.Jcdv, np.zeros((0, 2)), np.zeros((0, 2)),
                        np.zeros((0, 2)), np.zeros(0, dtype=bool))
    law = RobustLaw(ctrl.gains.Me, ctrl.gains.Be, ctrl.gains.Ke, TC)
    F = np.array([0.0, 10.0])
    err = 0.0
    for k in range(800):  # 2.08 s
        law.torque(kin, os_, ctrl.gains, ref, sf, ctrl.ee_index, F, np.zeros(3))
        t = k * TC  # X_v used at call k is the filter state at t = k Tc
        xi = (10.0 / KE) * (1.0 - (1.0 + 4.0 * t) * np.exp(-4.0 * t))
        err = max(err, abs(law.state.Xv[1] - ref.Xd[1] - xi), abs(law.state.Xv[0] - ref.Xd[0]))
    assert err < 1e-12
    assert law.state.Xv[1] - ref.Xd[1] == pytest.approx(0.025 * (1 - (1 + 4 * 799 * TC) * np.exp(-4 * 799 * TC)))


def test_rectangular_integral_and_feedback_47():
    """Constant error δ (no force: ξ ≡ 0): after k calls E_V = −(K1 k Tc + K2) δ (ė = 0)."""
    ctrl = _dd3_controller()
    kin = ctrl.model.update(Q0, np.zeros(3))
    os_ = operational_space(kin.M, kin.J)
    delta = np.array([0.002, -0.001])
    ref = Reference(kin.X - delta, np.zeros(2), np.zeros(2), Q0.copy())
    sf = virtual_forces(ctrl.spheres, kin.C, kin.Cdot, kin.Jcdv, np.zeros((0, 2)), np.zeros((0, 2)),
                        np.zeros((0, 2)), np.zeros(0, dtype=bool))
    law = RobustLaw(ctrl.gains.Me, ctrl.gains.Be, ctrl.gains.Ke, TC)
    for _ in range(10):
        law.torque(kin, os_, ctrl.gains, ref, sf, ctrl.ee_index, np.zeros(2), np.zeros(3))
    np.testing.assert_allclose(law.state.e, delta, atol=1e-15)
    np.testing.assert_allclose(law.state.E_V, -(5400.0 * 10 * TC + 2300.0) * delta, rtol=1e-12)
    off = RobustLaw(ctrl.gains.Me, ctrl.gains.Be, ctrl.gains.Ke, TC, enabled=False)
    off.torque(kin, os_, ctrl.gains, ref, sf, ctrl.ee_index, np.zeros(2), np.zeros(3))
    assert np.all(off.state.E_V == 0.0)


# --- the law reduces to (15) -----------------------------------------------------------------
def _random_case(ctrl, rng):
    q = Q0 + rng.uniform(-0.4, 0.4, 3)
    v = rng.uniform(-1.0, 1.0, 3)
    kin = ctrl.model.update(q, v)
    # one object inside each sphere (0.05–0.25 m from its centre), moving
    d = rng.uniform(0.05, 0.25, 2)[:, None] * np.array([[np.cos(a), np.sin(a)] for a in rng.uniform(0, 6.28, 2)])
    pos = kin.C + d
    vel, acc = rng.normal(0, 0.3, (2, 2)), rng.normal(0, 2.0, (2, 2))
    sf = virtual_forces(ctrl.spheres, kin.C, kin.Cdot, kin.Jcdv, pos, vel, acc, np.ones(2, dtype=bool))
    ref = Reference(kin.X + rng.normal(0, 0.02, 2), rng.normal(0, 0.1, 2), rng.normal(0, 0.5, 2),
                    Q0 + rng.normal(0, 0.1, 3))
    return kin, sf, ref, rng.normal(0, 2.0, 3), rng.normal(0, 5.0, 2)


def test_robust_law_without_EV_equals_ncic_law_15():
    ctrl = _dd3_controller()
    rng = np.random.default_rng(3)
    law = RobustLaw(ctrl.gains.Me, ctrl.gains.Be, ctrl.gains.Ke, TC, enabled=False)
    for _ in range(20):
        kin, sf, ref, qdd, f = _random_case(ctrl, rng)
        assert sf.active.all()
        os_ = operational_space(kin.M, kin.J)
        fade = rng.uniform(0.5, 1.0)
        a = ncic_torque(kin, os_, ctrl.gains, ref, sf, ctrl.ee_index, f, qdd, scale=fade)
        b = law.torque(kin, os_, ctrl.gains, ref, sf, ctrl.ee_index, f, qdd, fade)
        np.testing.assert_allclose(b.tau, a.tau, rtol=0, atol=1e-9 * max(1.0, np.max(np.abs(a.tau))))
        np.testing.assert_allclose(b.F, a.F, atol=1e-12)


def test_gravity_counted_once():
    """In-plane gravity: τ_robust − τ_(15, task compensation) = (I − JᵀJ̄ᵀ) ĝ, invisible at the EE.

    (50) adds ĝ and μ̂x is built from ĥ − ĝ (I14); counting ĝ twice would add J M̂⁻¹ ĝ ≠ 0 to Ẍ.
    """
    ctrl = _dd3_controller(gravity=[0.0, -9.81, 0.0])
    rng = np.random.default_rng(5)
    law = RobustLaw(ctrl.gains.Me, ctrl.gains.Be, ctrl.gains.Ke, TC, enabled=False)
    for _ in range(5):
        kin, sf, ref, qdd, f = _random_case(ctrl, rng)
        assert np.max(np.abs(kin.g)) > 1.0
        os_ = operational_space(kin.M, kin.J)
        a = ncic_torque(kin, os_, ctrl.gains, ref, sf, ctrl.ee_index, f, qdd)
        b = law.torque(kin, os_, ctrl.gains, ref, sf, ctrl.ee_index, f, qdd)
        diff = b.tau - a.tau
        np.testing.assert_allclose(diff, kin.g - kin.J.T @ (os_.Jbar.T @ kin.g), atol=1e-9)
        np.testing.assert_allclose(kin.J @ np.linalg.solve(kin.M, diff), 0.0, atol=1e-9)


def test_from_config():
    ctrl = _dd3_controller({"robust": {"poles": [-4, -5, -6], "enabled": False}})
    law = RobustLaw.from_config(ctrl.cfg.controller, ctrl.gains, ctrl.control_period)
    assert law.Tc == pytest.approx(TC) and not law.enabled
    assert np.diag(law.K1) == pytest.approx([ME * 120] * 2)  # me p1 p2 p3
    assert np.diag(law.K3) == pytest.approx([ME * 15 - BE] * 2)
    bad = ctrl.cfg.controller.model_copy(update={"robust": RobustCfg(poles=[-4, -5, 6])})
    with pytest.raises(ConfigError, match="controller.robust"):
        RobustLaw.from_config(bad, ctrl.gains, ctrl.control_period)
    with pytest.raises(ConfigError, match="^controller.robust.poles: "):  # resolve refuses it before any build
        _dd3_controller({"robust": {"poles": [-4, -5, 6]}})
