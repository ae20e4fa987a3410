"""An independent check of the simulated arm (hal/sim/plant.py): physics the test computes itself.

Every "direct plant" oracle elsewhere is the same :class:`ArmPlant` the backends integrate; here
the arm is the planar chain of hal/can/testarm.py (links of length L = 0.25 m, mass m = 1 kg at
mid-link, thin-rod inertia I = m L²/12, gravity 9.81 m/s² along −y) and the test writes its
mass matrix, energy and linearisation by hand (textbook 2-link formulas), never through
Pinocchio:

* energy of the unforced, frictionless arm is conserved up to the integrator's error, and the
  drift falls as h⁴ (classical RK4) — a wrong mass matrix or gravity term would not conserve the
  hand-written energy at any step size;
* with viscous friction D and a held torque τ, E(T) − E(0) = ∫ (τ − D q̇)ᵀ q̇ dt (the friction
  model's dissipated power, the drives' work);
* a single pendulum released from 2 rad swings with the exact period 4 K(sin²(θ₀/2))/ω₀
  (complete elliptic integral, ω₀² = 3g/(2L)); the hanging 2-link oscillates in its two
  linearised modes ω² = eig(M₀⁻¹ K) exactly as cos(ω t).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import simpson
from scipy.special import ellipk

from hal.can.testarm import planar_chain
from hal.sim.plant import ArmPlant

L, MASS, G = 0.25, 1.0, 9.81
LC, IZ = L / 2, MASS * L**2 / 12


def mass_matrix(q: np.ndarray) -> np.ndarray:
    """Planar 2-link M(q) (e.g. Spong, Robot Modeling and Control, §7.4.1)."""
    c2 = np.cos(q[1])
    m11 = 2 * IZ + MASS * LC**2 + MASS * (L**2 + LC**2 + 2 * L * LC * c2)
    m12 = IZ + MASS * (LC**2 + L * LC * c2)
    m22 = IZ + MASS * LC**2
    return np.array([[m11, m12], [m12, m22]])


def energy(q: np.ndarray, v: np.ndarray) -> float:
    """½ q̇ᵀ M q̇ + g Σ mᵢ y_cᵢ, link 1 from the origin along angle q1, link 2 along q1 + q2."""
    y1 = LC * np.sin(q[0])
    y2 = L * np.sin(q[0]) + LC * np.sin(q[0] + q[1])
    return 0.5 * v @ mass_matrix(q) @ v + G * MASS * (y1 + y2)


def _drift(h: float, T: float = 2.0) -> float:
    p = ArmPlant(planar_chain(2, gravity=True), np.array([0.3, 1.0]))
    e0, worst = energy(p.q, p.v), 0.0
    for _ in range(round(T / h)):
        p.step(np.zeros(2), h)
        worst = max(worst, abs(energy(p.q, p.v) - e0))
    return worst


def test_unforced_frictionless_energy_is_conserved_to_fourth_order():
    """Released from (0.3, 1.0) rad the arm swings through ±3 rad/s for 2 s. RK4's global error
    is O(h⁴): halving h divides the energy drift by 2⁴ = 16 (measured 15.2 and 15.6); at the
    1 ms loop period the drift is 1.8e-7 J of 2.27 J (8e-8 relative)."""
    d2, d1, d05 = _drift(2e-3), _drift(1e-3), _drift(5e-4)
    assert 12.0 < d2 / d1 < 20.0 and 12.0 < d1 / d05 < 20.0
    assert d1 < 5e-7


def test_dissipated_power_is_the_friction_model_and_the_torque_does_work():
    """D = diag(0.05, 0.02) N m s/rad, τ = (0.3, −0.1) N m held: the energy change over 2 s equals
    ∫ (τ − D q̇)ᵀ q̇ dt by Simpson's rule on the 1 ms samples (its error and RK4's are both O(h⁴):
    measured 1.7e-8 J); friction removes 4.66 J and the torque does −0.60 J, so a wrong sign or
    factor in D or τ is off by joules."""
    D, tau, h = np.array([0.05, 0.02]), np.array([0.3, -0.1]), 1e-3
    p = ArmPlant(planar_chain(2, gravity=True), np.array([0.3, 1.0]), damping=D)
    E, Pd, Pw = [energy(p.q, p.v)], [p.v @ (D * p.v)], [tau @ p.v]
    for _ in range(2000):
        p.step(tau, h)
        E.append(energy(p.q, p.v))
        Pd.append(p.v @ (D * p.v))
        Pw.append(tau @ p.v)
    dissipated, work = simpson(Pd, dx=h), simpson(Pw, dx=h)
    assert dissipated > 1.0  # a real test of the friction term
    assert E[-1] - E[0] == pytest.approx(work - dissipated, abs=1e-7)


def test_single_pendulum_large_swing_has_the_elliptic_period():
    """One rod pivoted at its end: I_pivot = m L²/3, ω₀² = m g (L/2) / I_pivot = 3g/(2L). From rest
    at θ₀ = 2 rad above the hanging position it reaches the bottom after a quarter period
    K(m)/ω₀, m = sin²(θ₀/2) (the small-angle value would be 23 % short). The crossing time is
    interpolated from the last step with θ̇ (θ̈ = 0 at the bottom, so the error is O(h³));
    measured 6e-11 relative."""
    w0 = np.sqrt(3 * G / (2 * L))
    theta0 = 2.0
    p = ArmPlant(planar_chain(1, gravity=True), np.array([-np.pi / 2 + theta0]))
    h = 1e-3
    while True:
        q_prev, v_prev, t_prev = p.q[0] + np.pi / 2, p.v[0], p.t
        p.step(np.zeros(1), h)
        if p.q[0] + np.pi / 2 <= 0.0:
            break
    t_bottom = t_prev - q_prev / v_prev
    quarter = ellipk(np.sin(theta0 / 2) ** 2) / w0
    assert t_bottom == pytest.approx(quarter, rel=1e-8)
    assert abs(quarter / (np.pi / (2 * w0)) - 1) > 0.2  # the large-swing period, not the linear one
    # and the speed at the bottom is the energy's: ½ I θ̇² = m g (L/2)(1 − cos θ₀)
    v_bottom = v_prev + (p.v[0] - v_prev) * (t_bottom - t_prev) / h
    assert abs(v_bottom) == pytest.approx(w0 * np.sqrt(2 * (1 - np.cos(theta0))), rel=1e-5)


def test_hanging_two_link_oscillates_in_its_linearised_modes():
    """About the hanging equilibrium q* = (−π/2, 0): M₀ = M(q*), K = ∂²V/∂q² =
    g [[(m lc + m L) + m lc, m lc], [m lc, m lc]]. Started at q* + a·vᵢ (a = 1e-4 rad along the
    mode shape vᵢ of M₀⁻¹K), the arm follows q* + a vᵢ cos(ωᵢ t) for 10 periods of the slow
    mode (ω = 5.36 and 14.38 rad/s); the difference is the nonlinearity O(a²) relative and RK4's
    O(h⁴): measured 5e-8 and 7e-7 of the amplitude, bound 1e-5. A frequency 1 % off (M or K 2 %
    off) gives 0.6 and 1.5 of the amplitude."""
    qs = np.array([-np.pi / 2, 0.0])
    M0 = mass_matrix(qs)
    K = G * MASS * np.array([[2 * LC + L, LC], [LC, LC]])
    w2, V = np.linalg.eig(np.linalg.solve(M0, K))
    assert np.all(w2 > 0)
    a, h = 1e-4, 1e-3
    T_end = 10 * 2 * np.pi / np.sqrt(w2.min())
    for i in range(2):
        w, v = np.sqrt(w2[i]), V[:, i] / np.max(np.abs(V[:, i]))
        p = ArmPlant(planar_chain(2, gravity=True), qs + a * v)
        err = 0.0
        for _ in range(round(T_end / h)):
            p.step(np.zeros(2), h)
            err = max(err, float(np.max(np.abs(p.q - (qs + a * v * np.cos(w * p.t))))))
        assert err < 1e-5 * a, (i, w, err)
