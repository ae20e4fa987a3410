"""Compare the object estimators (3f3 FIR vs constant-acceleration Kalman) on one noisy camera signal.

The object moves as a cosine ``x(t) = x0 + A cos(2π f t)`` (y, z constant); the camera samples
it at ``--rate`` Hz with uniform noise of ±``--noise-mm`` per axis (the paper's PSD camera:
"measurement error less than ±3 mm"; std = e/√3). Each estimator's velocity and acceleration
(x axis, after a settling time) are fitted by least squares with ``a cos ωt + b sin ωt + c``:

* lag  = phase of the fitted sinusoid behind the true derivative, divided by ω [ms];
* gain = fitted amplitude / true amplitude;
* noise RMS = RMS of the residual of that fit (what is not the delayed, scaled sinusoid);
* err RMS = RMS of estimate − undelayed truth (lag and noise together).

Predicted values come from closed forms: FIR lag D·dt and 2D·dt, gain |H(ω)|/ω (docs/paper.md
§3.2/§3.3), noise σ·‖b‖; Kalman from its steady-state LTI form (``ncic.filters.kalman_steady_state``).

    python tools/compare_estimators.py [--rate 1000 100] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from ncic.filters import (
    cascade_taps,
    frequency_response,
    kalman_steady_state,
    make_object_estimator,
    usui_amidror_taps,
)


def fit_sinusoid(t: np.ndarray, y: np.ndarray, omega: float):
    """Least squares y ≈ a cos ωt + b sin ωt + c; return (amplitude, phase φ, residual RMS)
    with the fitted sinusoid written ``amp·cos(ωt + φ)``."""
    X = np.column_stack([np.cos(omega * t), np.sin(omega * t), np.ones_like(t)])
    coef, *_ = np.linalg.lstsq(X, y, rcond=None)
    a, b = coef[0], coef[1]
    resid = y - X @ coef
    return float(np.hypot(a, b)), float(np.arctan2(-b, a)), float(np.sqrt(np.mean(resid**2)))


def lag_gain_noise(t, est, amp_true, phase_true, omega):
    amp, ph, noise = fit_sinusoid(t, est, omega)
    dphi = np.angle(np.exp(1j * (phase_true - ph)))  # wrap to (−π, π]
    return dphi / omega, amp / amp_true, noise


def make_signal(rate_hz: float, duration_s: float, amp_m: float, freq_hz: float, noise_m: float, seed: int):
    dt = 1.0 / rate_hz
    t = np.arange(int(round(duration_s * rate_hz))) * dt
    w = 2 * np.pi * freq_hz
    p0 = np.array([0.4, 0.1, 0.0])
    true = np.tile(p0, (t.size, 1))
    true[:, 0] += amp_m * np.cos(w * t)
    rng = np.random.default_rng(seed)
    meas = true + rng.uniform(-noise_m, noise_m, size=true.shape)
    vel = -amp_m * w * np.sin(w * t)
    acc = -amp_m * w * w * np.cos(w * t)
    return t, true, meas, vel, acc


def run_estimator(kind: str, t, meas, dt, **params):
    est = make_object_estimator(kind, 1, dt, **params)
    vel = np.empty(t.size)
    acc = np.empty(t.size)
    valid = np.ones(1, dtype=bool)
    for k in range(t.size):
        _, v, a = est.update(t[k], meas[k : k + 1], valid)
        vel[k] = v[0, 0]
        acc[k] = a[0, 0]
    return vel, acc


def predicted(kind: str, dt: float, omega: float, sigma: float, params: dict):
    if kind == "fir":
        n, m = params.get("n", 3), params.get("m", 3)
        f = omega / (2 * np.pi)
        D = n + (m - 1) // 2
        return dict(
            vel_lag_ms=D * dt * 1e3,
            vel_gain=abs(frequency_response(n, m, dt, f)) / omega,
            vel_noise=sigma * float(np.linalg.norm(usui_amidror_taps(n, m, dt))),
            acc_lag_ms=2 * D * dt * 1e3,
            acc_gain=abs(frequency_response(n, m, dt, f, order=2)) / omega**2,
            acc_noise=sigma * float(np.linalg.norm(cascade_taps(n, m, dt))),
        )
    K, A = kalman_steady_state(dt, params.get("meas_std", sigma), params.get("jerk_psd", 1e3))
    G = np.linalg.solve(np.eye(3) - A * np.exp(-1j * omega * dt), K)
    hv, ha = G[1] / (1j * omega), G[2] / (-(omega**2))
    # noise gain: ℓ2 norm of the impulse response of x_k = A x_{k−1} + K z_k
    x, s = K.copy(), np.zeros(3)
    for _ in range(200000):
        s += x * x
        x = A @ x
        if np.max(np.abs(x)) < 1e-12 * np.sqrt(np.max(s)):
            break
    return dict(
        vel_lag_ms=-np.angle(hv) / omega * 1e3,
        vel_gain=abs(hv),
        vel_noise=sigma * float(np.sqrt(s[1])),
        acc_lag_ms=-np.angle(ha) / omega * 1e3,
        acc_gain=abs(ha),
        acc_noise=sigma * float(np.sqrt(s[2])),
    )


def compare(rates=(1000.0, 100.0), duration_s=10.0, amp_m=0.05, freq_hz=1.0, noise_mm=3.0,
            jerk_psd=1e3, settle_s=1.0, seed=1) -> list[dict]:
    noise_m = noise_mm * 1e-3
    sigma = noise_m / np.sqrt(3.0)
    w = 2 * np.pi * freq_hz
    rows = []
    for rate in rates:
        dt = 1.0 / rate
        t, _, meas, vel, acc = make_signal(rate, duration_s, amp_m, freq_hz, noise_m, seed)
        keep = t >= settle_s
        setups = (("fir", {"n": 3, "m": 3}), ("kalman", {"meas_std": sigma, "jerk_psd": jerk_psd}))
        for kind, params in setups:
            ev, ea = run_estimator(kind, t, meas, dt, **params)
            tk = t[keep]
            vl, vg, vn = lag_gain_noise(tk, ev[keep], amp_m * w, np.pi / 2, w)  # v = Aω cos(ωt + π/2)
            al, ag, an = lag_gain_noise(tk, ea[keep], amp_m * w * w, np.pi, w)  # a = Aω² cos(ωt + π)
            name = "3f3 FIR" if kind == "fir" else f"Kalman CA (q={jerk_psd:g})"
            rows.append(dict(
                estimator=name, kind=kind, rate_hz=rate, noise=f"uniform ±{noise_mm:g} mm",
                vel_lag_ms=vl * 1e3, vel_gain=vg, vel_noise=vn,
                vel_err_rms=float(np.sqrt(np.mean((ev[keep] - vel[keep]) ** 2))),
                acc_lag_ms=al * 1e3, acc_gain=ag, acc_noise=an,
                acc_err_rms=float(np.sqrt(np.mean((ea[keep] - acc[keep]) ** 2))),
                predicted=predicted(kind, dt, w, sigma, params),
            ))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rate", type=float, nargs="+", default=[1000.0, 100.0], help="camera rates [Hz]")
    ap.add_argument("--duration", type=float, default=10.0, help="signal length [s]")
    ap.add_argument("--amp", type=float, default=0.05, help="cosine amplitude [m]")
    ap.add_argument("--freq", type=float, default=1.0, help="cosine frequency [Hz]")
    ap.add_argument("--noise-mm", type=float, default=3.0, help="uniform noise half-width [mm]")
    ap.add_argument("--jerk-psd", type=float, default=1e3, help="Kalman jerk spectral density [m²/s⁵]")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", metavar="FILE", help="also write the rows as JSON")
    a = ap.parse_args(argv)
    rows = compare(a.rate, a.duration, a.amp, a.freq, a.noise_mm, a.jerk_psd, seed=a.seed)
    print(f"object x = x0 + {a.amp} m · cos(2π·{a.freq} Hz·t); camera noise uniform ±{a.noise_mm} mm; "
          f"fit after 1 s of {a.duration} s  (pred = closed form)")
    hdr = (f"{'estimator':<22}{'rate':>6}  {'v lag ms':>9}{'(pred)':>8}  {'v noise m/s':>11}{'(pred)':>8}"
           f"  {'v err':>7}  {'a lag ms':>9}{'(pred)':>8}  {'a noise m/s²':>12}{'(pred)':>8}  {'a err':>7}")
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        p = r["predicted"]
        print(f"{r['estimator']:<22}{r['rate_hz']:>6.0f}  {r['vel_lag_ms']:>9.2f}{p['vel_lag_ms']:>8.2f}"
              f"  {r['vel_noise']:>11.4f}{p['vel_noise']:>8.4f}  {r['vel_err_rms']:>7.4f}"
              f"  {r['acc_lag_ms']:>9.2f}{p['acc_lag_ms']:>8.2f}"
              f"  {r['acc_noise']:>12.3f}{p['acc_noise']:>8.3f}"
              f"  {r['acc_err_rms']:>7.3f}")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(dict(amp_m=a.amp, freq_hz=a.freq, noise_mm=a.noise_mm, duration_s=a.duration,
                           jerk_psd=a.jerk_psd, seed=a.seed, rows=rows), fh, indent=2)
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
