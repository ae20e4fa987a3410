"""Desired end-effector trajectories X_d(t) with their first two derivatives."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Hold:
    """X_d ≡ X0 (the paper's equilibrium "chosen at its initial position")."""

    X0: np.ndarray

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        z = np.zeros_like(self.X0)
        return self.X0, z, z


@dataclass
class Quintic:
    """Fifth-order polynomial (docs/paper.md §1.5): X_d = X0 + (X1 − X0)(10s³ − 15s⁴ + 6s⁵),
    s = (t − t0)/T clipped to [0, 1]; zero velocity and acceleration at both ends."""

    X0: np.ndarray
    X1: np.ndarray
    T: float
    t0: float = 0.0

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        s = min(max((t - self.t0) / self.T, 0.0), 1.0)
        d = self.X1 - self.X0
        p = s**3 * (10 - 15 * s + 6 * s**2)
        if 0.0 < s < 1.0:
            dp = 30 * s**2 * (1 - s) ** 2 / self.T
            ddp = 60 * s * (1 - 3 * s + 2 * s**2) / self.T**2
        else:
            dp = ddp = 0.0
        return self.X0 + d * p, d * dp, d * ddp
