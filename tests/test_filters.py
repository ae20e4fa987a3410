"""Tests of ncic.filters: Usui–Amidror 3f3 differentiators (docs/paper.md §3) and the Kalman tracker.

Every expected number is a closed form or a figure from docs/paper.md §3.2/§3.3: unit slope and
curvature, the pure delay D = n + (m−1)/2, |H|/ω at 1/5/10 Hz, the white-noise gains 136/s and
3.3e4/s², the −3 dB frequencies; the Kalman tracker is checked against its own steady-state LTI
form (discrete algebraic Riccati equation) and against exact constant-acceleration motion.
Noisy-camera tests use *uniform* noise of ±3 mm per axis (the paper's PSD camera), std 3/√3 mm.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import brentq

from ncic.filters import (
    FirObjectEstimator,
    JointEstimator,
    KalmanObjectEstimator,
    KalmanTracker,
    LowPassDifferentiator,
    ObjectEstimator,
    cascade_taps,
    frequency_response,
    kalman_steady_state,
    make_object_estimator,
    usui_amidror_delay,
    usui_amidror_taps,
)

T = 1e-3  # the paper's differentiation period


def fit_sinusoid(t, y, omega):
    """y ≈ amp·cos(ωt + φ) + c by least squares; returns (amp, φ, residual RMS)."""
    X = np.column_stack([np.cos(omega * t), np.sin(omega * t), np.ones_like(t)])
    coef, *_ = np.linalg.lstsq(X, y, rcond=None)
    resid = y - X @ coef
    return np.hypot(coef[0], coef[1]), np.arctan2(-coef[1], coef[0]), np.sqrt(np.mean(resid**2))


def run(filt, x):
    return np.array([filt.update(np.atleast_1d(v)) for v in x])


# ---------------------------------------------------------------------------------- design
def test_3f3_taps_match_paper_notes():
    # docs/paper.md §3.3: b = [1,1,1,0,0,0,-1,-1,-1]/(18T); b2 = b*b (17 taps)/(324 T²)
    np.testing.assert_allclose(usui_amidror_taps(3, 3, T) * 18 * T, [1, 1, 1, 0, 0, 0, -1, -1, -1], atol=1e-15)
    b2 = [1, 2, 3, 2, 1, 0, -2, -4, -6, -4, -2, 0, 1, 2, 3, 2, 1]
    np.testing.assert_allclose(cascade_taps(3, 3, T) * 324 * T**2, b2, atol=1e-12)


@pytest.mark.parametrize(
    "n,m,c",
    # docs/paper.md §3.1 (dbWave transcription of Table I): y ∝ Σ_i C_i [x(k+i) − x(k−i)]
    [(1, 3, [1, 1]), (2, 3, [1, 1, 1]), (2, 5, [1, 1, 1, 1]), (3, 3, [0, 1, 1, 1])],
)
def test_family_patterns(n, m, c):
    b = usui_amidror_taps(n, m, T) * 2 * n * m * T
    D = usui_amidror_delay(n, m)
    w = b[::-1]  # centred weights on x(k+i), i = −D..D
    np.testing.assert_allclose(w[D + 1 :], c, atol=1e-15)
    np.testing.assert_allclose(w[:D][::-1], -np.asarray(c), atol=1e-15)
    assert w[D] == 0.0


@pytest.mark.parametrize("n,m", [(1, 3), (2, 3), (2, 5), (3, 3), (4, 7), (5, 1)])
def test_unit_slope_and_curvature(n, m):
    b = usui_amidror_taps(n, m, T)
    j = np.arange(b.size)
    assert abs(b.sum()) < 1e-9
    assert -T * np.sum(b * j) == pytest.approx(1.0, abs=1e-12)  # Σ w_i·i·T = 1 (unit slope)
    b2 = cascade_taps(n, m, T)
    j2 = np.arange(b2.size)
    assert abs(b2.sum()) < 1e-6 and abs(np.sum(b2 * j2)) < 1e-3
    assert T**2 * np.sum(b2 * j2**2) == pytest.approx(2.0, abs=1e-9)  # t² → 2
    assert b.size == 2 * usui_amidror_delay(n, m) + 1
    assert b2.size == 2 * usui_amidror_delay(n, m, 2) + 1


def test_delays():
    assert usui_amidror_delay(3, 3) == 4 and usui_amidror_delay(3, 3, 2) == 8
    d1, d2 = LowPassDifferentiator(2, order=1), LowPassDifferentiator(2, order=2)
    assert (d1.delay_samples, d2.delay_samples) == (4, 8)
    assert d1.delay_s == pytest.approx(4e-3) and d2.delay_s == pytest.approx(8e-3)
    with pytest.raises(ValueError):
        usui_amidror_taps(3, 4, T)  # m must be odd
    with pytest.raises(ValueError):
        LowPassDifferentiator(2, order=3)


def test_frequency_response_equals_dtft_of_taps():
    f = np.concatenate([[0.0, 1.0, 5.0, 10.0, 1000 / 6, 1000 / 3, 500.0, 1000.0, 1500.0],
                        np.linspace(0.1, 2000, 401)])
    for n, m in [(3, 3), (1, 3), (2, 5), (4, 7)]:
        for order, b in ((1, usui_amidror_taps(n, m, T)), (2, cascade_taps(n, m, T))):
            dtft = np.exp(-2j * np.pi * f[:, None] * np.arange(b.size) * T) @ b
            scale = np.max(np.abs(dtft))
            np.testing.assert_allclose(frequency_response(n, m, T, f, order), dtft, atol=1e-12 * scale)


def test_3f3_closed_form_figures():
    # docs/paper.md §3.2: |H|/ω = 0.9999, 0.9982, 0.9928 at 1, 5, 10 Hz; zeros 166.7, 333.3, 500 Hz;
    # −3 dB vs an ideal differentiator at 67.5 Hz; cascade −3 dB at 48.3 Hz
    f = np.array([1.0, 5.0, 10.0])
    ratio = np.abs(frequency_response(3, 3, T, f)) / (2 * np.pi * f)
    np.testing.assert_allclose(ratio, [0.9999, 0.9982, 0.9928], atol=6e-5)
    np.testing.assert_allclose(ratio, 1 - 11 / 6 * (2 * np.pi * f * T) ** 2, rtol=2e-5)  # low-f series
    assert np.all(np.abs(frequency_response(3, 3, T, [1000 / 6, 1000 / 3, 500.0])) < 1e-9)
    g = lambda ff, o: abs(frequency_response(3, 3, T, ff, o)) / (2 * np.pi * ff) ** o - 2**-0.5  # half power
    assert brentq(g, 20, 150, args=(1,)) == pytest.approx(67.5, abs=0.1)
    assert brentq(g, 20, 150, args=(2,)) == pytest.approx(48.3, abs=0.1)


# --------------------------------------------------------------------------- time domain
def test_ring_buffer_equals_direct_convolution():
    rng = np.random.default_rng(0)
    x = 5.0 + rng.standard_normal((300, 4))
    for order in (1, 2):
        f = LowPassDifferentiator(4, order=order)
        y = run(f, x)
        # warm start = history held at x[0]; with Σb = 0 that is lfilter on x − x[0] from rest
        from scipy.signal import lfilter  # here: scipy.signal is 0.6 s of every worker's collection

        ref = lfilter(f.taps, [1.0], x - x[0], axis=0)
        np.testing.assert_allclose(y, ref, rtol=1e-10, atol=1e-9 * np.max(np.abs(ref)))


def test_ramp_gives_exact_slope_after_delay_line_fills():
    k = np.arange(60)
    x = 1000.0 + 0.37 * k * T  # large offset: the x − x_ref storage keeps full precision
    y = run(LowPassDifferentiator(1), x)[:, 0]
    np.testing.assert_allclose(y[9:], 0.37, rtol=1e-9)  # from the 9th sample on (9 taps)
    y2 = run(LowPassDifferentiator(1, order=2), x)[:, 0]
    np.testing.assert_allclose(y2[17:], 0.0, atol=1e-6)


def test_polynomials_give_exact_delay():
    # antisymmetric FIR about D: t² → 2(t − D·T) exactly; symmetric cascade: t³ → 6(t − 2D·T)
    t = np.arange(100) * T
    y1 = run(LowPassDifferentiator(1), t**2)[:, 0]
    np.testing.assert_allclose(y1[20:], 2 * (t[20:] - 4 * T), rtol=1e-9)
    y2 = run(LowPassDifferentiator(1, order=2), t**3)[:, 0]
    np.testing.assert_allclose(y2[20:], 6 * (t[20:] - 8 * T), rtol=1e-7)
    y2p = run(LowPassDifferentiator(1, order=2), 3.0 + t**2)[:, 0]
    np.testing.assert_allclose(y2p[17:], 2.0, rtol=1e-7)  # unit curvature: parabola t² gives 2


@pytest.mark.parametrize("freq,ratio", [(1.0, 0.9999), (5.0, 0.9982), (10.0, 0.9928)])
def test_sinusoid_gain_and_delay(freq, ratio):
    w = 2 * np.pi * freq
    t = np.arange(3000) * T
    x = np.sin(w * t)
    for order in (1, 2):
        y = run(LowPassDifferentiator(1, order=order), x)[:, 0]
        keep = t > 0.1
        amp, ph, res = fit_sinusoid(t[keep], y[keep], w)
        H = frequency_response(3, 3, T, freq, order)
        assert amp == pytest.approx(abs(H), rel=1e-9)
        assert res < 1e-9 * amp  # a pure sinusoid (LTI): nothing but the delayed, scaled derivative
        # d/dt sin ωt = ω cos ωt, d²/dt² = ω² cos(ωt + π/2); measured delay = D·dt (order·4 ms)
        lag = np.angle(np.exp(1j * ((order - 1) * np.pi / 2 - ph))) / w
        assert lag == pytest.approx(order * 4 * T, abs=1e-4)  # within 0.1 ms (it is exact)
        assert lag == pytest.approx(order * 4 * T, abs=1e-9)
        if order == 1:
            assert amp / w == pytest.approx(ratio, abs=6e-5)


def test_joint_estimator_errors_match_paper_notes_table():
    # docs/paper.md §3.3 table: max error vs truth delayed 4 ms / 8 ms, relative to the amplitude
    table = {1.0: (7.2e-5, 1.4e-4, 0.025), 5.0: (1.8e-3, 3.6e-3, 0.125), 10.0: (7.2e-3, 1.4e-2, 0.25)}
    t = np.arange(2000) * T
    for freq, (e1, e2, e_undelayed) in table.items():
        w = 2 * np.pi * freq
        est = JointEstimator(2, dt=T)
        q = np.column_stack([np.sin(w * t), 2.0 + np.sin(w * t)])
        est.reset(q[0])
        out = [est.update(qk) for qk in q]
        dq = np.array([o[0] for o in out])[200:, 0]
        ddq = np.array([o[1] for o in out])[200:, 0]
        tt = t[200:]
        err1 = np.max(np.abs(dq - w * np.cos(w * (tt - 4 * T)))) / w
        err2 = np.max(np.abs(ddq + w * w * np.sin(w * (tt - 8 * T)))) / w**2
        assert err1 == pytest.approx(e1, rel=0.05) and err2 == pytest.approx(e2, rel=0.05)
        assert np.max(np.abs(dq - w * np.cos(w * tt))) / w == pytest.approx(e_undelayed, rel=0.02)
    assert est.velocity_delay_s == pytest.approx(4e-3) and est.acceleration_delay_s == pytest.approx(8e-3)


def test_white_noise_gain():
    # docs/paper.md §3.3: 136/s for 3f3 at 1 kHz (√6/(18T)); cascade 3.3e4/s²
    x = np.random.default_rng(1).standard_normal((100000, 2))
    for order, gain in ((1, 136.0), (2, 3.3e4)):
        y = run(LowPassDifferentiator(2, order=order), x)[100:]
        assert np.std(y) / np.std(x) == pytest.approx(gain, rel=0.02)


def test_warm_start_gives_exact_zero_from_first_sample():
    x0 = np.array([1234.5678, -0.1, 3.3e-7])
    for order in (1, 2):
        f = LowPassDifferentiator(3, order=order)
        f.reset(x0)
        for _ in range(30):
            assert np.all(f.update(x0) == 0.0)
        g = LowPassDifferentiator(3, order=order)  # no reset: the first sample warm-starts
        assert np.all(g.update(x0) == 0.0)
        out = np.full(3, np.nan)
        assert g.update(x0, out=out) is out and np.all(out == 0.0)
    je = JointEstimator(3)
    je.reset(x0)
    dq, ddq = je.update(x0)
    assert np.all(dq == 0.0) and np.all(ddq == 0.0)


# ------------------------------------------------------------------------------ Kalman
def test_kalman_exact_on_constant_acceleration_with_jittered_dt_and_dropouts():
    # noiseless CA motion is in the model: the estimate converges to the exact p, v, a, whatever
    # the (variable) frame interval, and a dropout only predicts, which is exact for CA motion
    rng = np.random.default_rng(2)
    p0, v0, a0 = np.array([0.3, -0.1, 0.05]), np.array([0.2, 0.0, -0.1]), np.array([-0.5, 0.3, 0.0])
    tr = KalmanTracker(meas_std=1e-3, jerk_psd=1e2)
    stamp = 0.0
    for k in range(600):
        stamp += rng.uniform(0.008, 0.012)
        valid = not (400 <= k < 405)  # 5 lost frames ≈ 50 ms
        pos_true = p0 + v0 * stamp + 0.5 * a0 * stamp**2
        pos, vel, acc = tr.update(stamp, pos_true if valid else np.full(3, np.nan), valid)
        if 300 <= k:
            np.testing.assert_allclose(pos, pos_true, atol=1e-6)
            np.testing.assert_allclose(vel, v0 + a0 * stamp, atol=1e-4)
            np.testing.assert_allclose(acc, a0, atol=1e-2)
    # a repeated frame (same stamp) changes nothing
    again = tr.update(stamp, pos_true + 1.0, True)
    np.testing.assert_array_equal(again[0], pos)


def test_kalman_init_coast_and_reinit():
    tr = KalmanTracker(meas_std=1e-3, jerk_psd=1e3, max_coast_s=0.1)
    pos, vel, acc = tr.update(0.0, np.zeros(3), False)
    assert not tr.initialized and np.all(np.isnan(pos))
    pos, vel, _ = tr.update(0.01, np.array([1.0, 2.0, 3.0]), True)
    np.testing.assert_array_equal(pos, [1.0, 2.0, 3.0])
    assert np.all(vel == 0.0)
    for k in range(2, 50):
        tr.update(0.01 * k, np.array([1.0, 2.0, 3.0]) + 0.1 * 0.01 * k, True)
    frozen = tr.update(0.7, np.zeros(3), False)  # 0.21 s without a reading > max_coast: frozen
    frozen2 = tr.update(0.9, np.zeros(3), False)
    np.testing.assert_array_equal(frozen[0], frozen2[0])
    pos, vel, _ = tr.update(1.0, np.array([5.0, 5.0, 5.0]), True)  # re-initialised, no blend
    np.testing.assert_array_equal(pos, [5.0, 5.0, 5.0])
    assert np.all(vel == 0.0)


def _noisy_cosine(rate, duration=10.0, amp=0.05, freq=1.0, noise=3e-3, seed=3):
    t = np.arange(int(duration * rate)) / rate
    w = 2 * np.pi * freq
    true = np.zeros((t.size, 3)) + [0.4, 0.1, 0.0]
    true[:, 0] += amp * np.cos(w * t)
    meas = true + np.random.default_rng(seed).uniform(-noise, noise, true.shape)
    return t, meas, w, amp


def _run_object(est, t, meas):
    vel, acc = np.empty(t.size), np.empty(t.size)
    for k in range(t.size):
        _, v, a = est.update(t[k], meas[k : k + 1], np.ones(1, bool))
        vel[k], acc[k] = v[0, 0], a[0, 0]
    return vel, acc


def test_kalman_vs_fir_on_noisy_camera():
    """Camera at 1 kHz, uniform noise ±3 mm (σ = 1.732 mm), object x = 0.05 cos(2π t)."""
    rate, sigma = 1000.0, 3e-3 / np.sqrt(3)
    t, meas, w, amp = _noisy_cosine(rate)
    keep = t > 1.0
    v_true = -amp * w * np.sin(w * t)
    fir = make_object_estimator("fir", 1, 1 / rate)
    kal = make_object_estimator("kalman", 1, 1 / rate, meas_std=sigma, jerk_psd=1e3)
    fv, fa = _run_object(fir, t, meas)
    kv, ka = _run_object(kal, t, meas)

    # FIR: noise is exactly σ·‖b‖ (136/s) and σ·‖b2‖ (3.3e4/s²); lag D·dt within the noise limit
    _, ph, noise_v = fit_sinusoid(t[keep], fv[keep], w)
    assert noise_v == pytest.approx(sigma * 136.08, rel=0.05)
    assert np.angle(np.exp(1j * (np.pi / 2 - ph))) / w == pytest.approx(4e-3, abs=2e-3)
    _, _, noise_a = fit_sinusoid(t[keep], fa[keep], w)
    assert noise_a == pytest.approx(sigma * 32954, rel=0.05)

    # Kalman: lag, gain and noise of its steady-state LTI form (DARE), evaluated at ω
    K, A = kalman_steady_state(1 / rate, sigma, 1e3)
    G = np.linalg.solve(np.eye(3) - A * np.exp(-1j * w / rate), K)
    x, s = K.copy(), np.zeros(3)
    for _ in range(20000):
        s, x = s + x * x, A @ x
    amp_k, ph_k, noise_k = fit_sinusoid(t[keep], kv[keep], w)
    assert amp_k / (amp * w) == pytest.approx(abs(G[1]) / w, rel=0.01)
    assert np.angle(np.exp(1j * (np.pi / 2 - ph_k))) / w == pytest.approx(-np.angle(G[1] / 1j) / w, abs=1e-3)
    assert noise_k == pytest.approx(sigma * np.sqrt(s[1]), rel=0.10)
    _, _, noise_ka = fit_sinusoid(t[keep], ka[keep], w)
    assert noise_ka == pytest.approx(sigma * np.sqrt(s[2]), rel=0.15)

    rms_k = np.sqrt(np.mean((kv[keep] - v_true[keep]) ** 2))
    rms_f = np.sqrt(np.mean((fv[keep] - v_true[keep]) ** 2))
    assert np.isfinite(rms_k) and rms_k < 0.5 * rms_f  # at 1 kHz and ±3 mm the FIR is noise-bound


# ------------------------------------------------------------------ object estimators
def test_fir_object_estimator_holds_and_rewarms_without_spike():
    dt = 1e-3
    est = FirObjectEstimator(2, dt)
    assert isinstance(est, ObjectEstimator)
    speed = 0.2
    held = None
    for k in range(200):
        stamp = k * dt
        pos = np.array([[0.1 + speed * stamp, 0.0, 0.0], [0.5, 0.5, 0.0]])
        valid = np.array([not (100 <= k < 130), k >= 20])
        if 100 <= k < 130:
            pos[0] = np.nan  # lost object: garbage position
        if k >= 130:
            pos[0, 0] += 0.1  # reappears 10 cm away (would be a 0.1/(18 ms) = 5.6 m/s spike)
        p, v, a = est.update(stamp, pos, valid)
        if k < 20:
            assert np.all(np.isnan(v[1])) and not est.has_estimate[1]
        if k == 99:
            held = (p[0].copy(), v[0].copy(), a[0].copy())
            assert v[0, 0] == pytest.approx(speed, rel=1e-9)
        if 100 <= k < 130:
            for got, want in zip((p[0], v[0], a[0]), held):
                np.testing.assert_array_equal(got, want)
        if k == 130:
            assert np.all(v[0] == 0.0) and np.all(a[0] == 0.0)
        if k > 130:
            assert 0.0 <= v[0, 0] <= speed * (1 + 1e-9)  # rises monotonically back to the speed, no spike
        if k >= 139:
            assert v[0, 0] == pytest.approx(speed, rel=1e-9)
        if k >= 20:
            assert np.all(v[1] == 0.0)  # still object, warm-started at first sight
    assert est.velocity_delay_s == pytest.approx(4e-3) and est.acceleration_delay_s == pytest.approx(8e-3)


def test_fir_object_estimator_repeated_stamp_and_gap():
    dt = 0.01
    est = make_object_estimator("fir", 1, dt)
    for k in range(20):
        est.update(k * dt, [[0.5 * k * dt, 0, 0]], [True])
    p, v, _ = est.update(19 * dt, [[9.0, 0, 0]], [True])  # same stamp: held
    assert v[0, 0] == pytest.approx(0.5) and p[0, 0] == pytest.approx(0.5 * 19 * dt)
    _, v, _ = est.update(25 * dt, [[0.5 * 25 * dt, 0, 0]], [True])  # 5 dropped frames: restart
    assert v[0, 0] == 0.0


def test_make_object_estimator():
    k = make_object_estimator("kalman", 3, 0.01, jerk_psd=10.0)
    assert isinstance(k, KalmanObjectEstimator) and isinstance(k, ObjectEstimator)
    assert len(k.trackers) == 3 and k.trackers[0].jerk_psd == 10.0
    p, v, a = k.update(0.0, np.zeros((3, 3)), np.array([True, False, True]))
    assert p.shape == v.shape == a.shape == (3, 3)
    assert list(k.has_estimate) == [True, False, True] and np.all(np.isnan(p[1]))
    assert isinstance(make_object_estimator("fir", 2, 1e-3, n=2, m=5), FirObjectEstimator)
    with pytest.raises(ValueError, match="kind"):
        make_object_estimator("ukf", 1, 0.01)
    with pytest.raises(ValueError, match="jerk_psd"):
        make_object_estimator("fir", 1, 0.01, jerk_psd=1.0)
