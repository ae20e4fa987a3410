"""The simulated arm's true dynamics: rigid bodies (Pinocchio ABA) plus viscous joint friction.

    M(q) q̈ + C(q, q̇) q̇ + g(q) + D q̇ = τ + τ_ext                         (paper eq. 1)

Pinocchio's ``aba`` ignores ``model.damping``, so friction D q̇ is subtracted here by hand.
Integrators, with ``substeps`` equal sub-steps per call and the torque held (zero-order hold)
over the call, what a real drive does between two commands:

* ``rk4`` (default): classical Runge–Kutta, four acceleration evaluations per sub-step;
* ``euler``: semi-implicit (symplectic) Euler, one evaluation: v ← v + h q̈(t, q, v), q ← q + h v
  (first order);
* ``ab2``: two-step Adams–Bashforth on x = (q, v), one evaluation per sub-step and second order:
  x ← x + h (3/2 f(xₙ) − 1/2 f(xₙ₋₁)); the first step (and any step not following the previous
  one in time) is an explicit Euler step.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pinocchio as pin

#: optional extra joint torque as a function of (t, q, v), e.g. contact forces mapped by Jᵀ
ExternalTorque = Callable[[float, np.ndarray, np.ndarray], np.ndarray]
#: the integrators of :class:`ArmPlant` (``backend.integrator``)
INTEGRATORS = ("rk4", "euler", "ab2")


class ArmPlant:
    """State (t, q, v) of the true arm and its forward dynamics."""

    def __init__(
        self,
        model: pin.Model,
        q0: np.ndarray,
        v0: np.ndarray | None = None,
        damping: np.ndarray | None = None,
        substeps: int = 1,
        integrator: str = "rk4",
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
        if integrator not in INTEGRATORS:
            raise ValueError(f"integrator must be one of {INTEGRATORS}, got {integrator!r}")
        self.integrator = integrator
        self._ab2_prev: tuple[float, np.ndarray, np.ndarray] | None = None  # (t, v, q̈) one step back
        self.last_qdd = np.zeros(model.nv)

    def acceleration(self, q: np.ndarray, v: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """q̈ = M⁻¹(τ − C q̇ − g − D q̇), by the articulated-body algorithm."""
        return pin.aba(self.model, self.data, q, v, tau - self.damping * v)

    def step(self, tau: np.ndarray, dt: float, external: ExternalTorque | None = None) -> None:
        """Advance by ``dt`` with ``tau`` held; RK4 on (q, v) in ``substeps`` sub-steps."""
        tau = np.asarray(tau, dtype=float)
        if external is None:
            self.step_policy(lambda t, q, v: self.acceleration(q, v, tau), dt)
        else:
            self.step_policy(lambda t, q, v: self.acceleration(q, v, tau + external(t, q, v)), dt)

    def step_policy(self, policy: Callable[[float, np.ndarray, np.ndarray], np.ndarray], dt: float) -> None:
        """Advance by ``dt`` with an acceleration field q̈ = policy(t, q, v), evaluated at every
        integrator stage (the closed-loop simulator of the ``ideal`` mode solves the algebraic
        loop inside it, docs/paper.md §7.1)."""
        h = dt / self.substeps
        stepper = {"rk4": self._rk4_acc, "euler": self._euler_acc, "ab2": self._ab2_acc}[self.integrator]
        for _ in range(self.substeps):
            stepper(h, policy)

    # x = (q, v); revolute/prismatic joints only (nq == nv), which the loader checks.
    def _euler_acc(self, h: float, acc: Callable[[float, np.ndarray, np.ndarray], np.ndarray]) -> None:
        a = acc(self.t, self.q, self.v)
        self.last_qdd = a
        self.v = self.v + h * a
        self.q = self.q + h * self.v
        self.t = self.t + h

    def _ab2_acc(self, h: float, acc: Callable[[float, np.ndarray, np.ndarray], np.ndarray]) -> None:
        t, q, v = self.t, self.q, self.v
        a = acc(t, q, v)
        self.last_qdd = a
        prev = self._ab2_prev
        if prev is not None and abs(t - h - prev[0]) <= 1e-12 * max(1.0, abs(t)):
            _, v_old, a_old = prev
            self.q = q + h * (1.5 * v - 0.5 * v_old)
            self.v = v + h * (1.5 * a - 0.5 * a_old)
        else:
            self.q = q + h * v
            self.v = v + h * a
        self._ab2_prev = (t, v, a)
        self.t = t + h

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


def true_model(robot_model: pin.Model, gravity: np.ndarray | None) -> pin.Model:
    """A copy of the true arm's model with the run's world gravity [m/s²] (``None``: the model's);
    the simulated backends (sim, simulated drives, replay) all build their plant from it."""
    model = robot_model.copy()
    if gravity is not None:
        model.gravity = pin.Motion(np.asarray(gravity, dtype=float), np.zeros(3))
    return model
