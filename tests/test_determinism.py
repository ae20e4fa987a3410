"""Simulations are deterministic for a given config (and seed): same inputs, same torques."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ncic.trace import simulate

CFG = Path(__file__).resolve().parents[1] / "config" / "paper"
NOISY = ["backend.camera.noise=0.003", "backend.camera.rate_hz=100"]


def test_same_config_same_run_and_seed_changes_noise():
    a, _, _ = simulate(CFG / "fig17_step_Bo.yaml", NOISY, duration=0.6)
    b, _, _ = simulate(CFG / "fig17_step_Bo.yaml", NOISY, duration=0.6)
    c, _, _ = simulate(CFG / "fig17_step_Bo.yaml", NOISY + ["seed=1"], duration=0.6)
    np.testing.assert_array_equal(a.tau, b.tau)
    np.testing.assert_array_equal(a.objects, b.objects)
    assert np.max(np.abs(a.objects - c.objects)) > 1e-4  # another seed, another camera noise
    # the noise is what the camera config says: uniform within ±3 mm of the true position
    truth = np.array([0.47638037, 0.19720439])  # objects[0].position in fig17_step_Bo.yaml
    err = np.abs(a.objects[:, 0, :2] - truth)
    assert np.max(err) <= 0.003 + 1e-12 and np.max(err) > 0.002
