"""The simulated arm's true dynamics: rigid bodies (Pinocchio ABA) plus viscous joint friction.

    M(q) q̈ + C(q, q̇) q̇ + g(q) + D q̇ = τ + τ_ext                         (paper eq. 1)

Pinocchio's ``aba`` ignores ``model.damping``, so friction D q̇ is subtracted here by hand.
Integration is classical RK4 with ``substeps`` equal sub-steps per call, the torque held
(zero-order hold) over the call: what a real drive does between two commands.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pinocchio as pin

#: optional extra joint torque as a function of (t, q, v), e.g. contact forces mapped by Jᵀ
ExternalTorque = Callable[[float, np.ndarray, np.ndarray], np.ndarray]


class ArmPlant:
    """State (t, q, v) of the true arm and its forward dynamics."""

    def __init__(
        self,
        model: pin.Model,
        q0: np.ndarray,
        v0: np.ndarray | None = None,
        damping: np.ndarray | None = None,
        substeps: int = 1,
    ) -> None:
        self.model = model
        self.data = model.createData()
        self.q = np.array(q0, dtype=float)
        self.v = np.zeros(model.nv) if v0 is None else np.array(v0, dtype=float)
        self.t = 0.0
        self.damping = np.zeros(model.nv) if damping is None else np.asarray(damping, dtype=float)
        if substeps < 1:
            raise ValueError("substeps must be >= 1")
        self.substeps = int(substeps)
        self.last_qdd = np.zeros(model.nv)

    def acceleration(self, q: np.ndarray, v: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """q̈ = M⁻¹(τ − C q̇ − g − D q̇), by the articulated-body algorithm."""
        return pin.aba(self.model, self.data, q, v, tau - self.damping * v)

    def step(self, tau: np.ndarray, dt: float, external: ExternalTorque | None = None) -> None:
        """Advance by ``dt`` with ``tau`` held; RK4 on (q, v) in ``substeps`` sub-steps."""
        h = dt / self.substeps
        tau = np.asarray(tau, dtype=float)
        for _ in range(self.substeps):
            self._rk4(h, lambda t, q, v: tau + (external(t, q, v) if external is not None else 0.0))

    def step_policy(self, policy: Callable[[float, np.ndarray, np.ndarray], np.ndarray], dt: float) -> None:
        """Advance by ``dt`` with a *continuous* policy: q̈ = policy(t, q, v) at every RK4 stage.

        Used by the ``ideal`` acceleration mode, where the control law is evaluated inside
        the integrator and the algebraic loop is solved by the caller (docs/paper.md §7.1).
        """
        h = dt / self.substeps
        for _ in range(self.substeps):
            self._rk4_acc(h, policy)

    # RK4 on x = (q, v); revolute/prismatic joints only (nq == nv), which the loader checks.
    def _rk4(self, h: float, torque: Callable[[float, np.ndarray, np.ndarray], np.ndarray]) -> None:
        self._rk4_acc(h, lambda t, q, v: self.acceleration(q, v, torque(t, q, v)))

    def _rk4_acc(self, h: float, acc: Callable[[float, np.ndarray, np.ndarray], np.ndarray]) -> None:
        t, q, v = self.t, self.q, self.v
        a1 = acc(t, q, v)
        self.last_qdd = a1
        q2, v2 = q + 0.5 * h * v, v + 0.5 * h * a1
        a2 = acc(t + 0.5 * h, q2, v2)
        q3, v3 = q + 0.5 * h * v2, v + 0.5 * h * a2
        a3 = acc(t + 0.5 * h, q3, v3)
        q4, v4 = q + h * v3, v + h * a3
        a4 = acc(t + h, q4, v4)
        self.q = q + (h / 6.0) * (v + 2 * v2 + 2 * v3 + v4)
        self.v = v + (h / 6.0) * (a1 + 2 * a2 + 2 * a3 + a4)
        self.t = t + h
