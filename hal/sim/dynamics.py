"""The simulated arm's dynamics with its environment: rigid bodies, friction, surface contact.

One place computes the plant side of a simulation step, for the sim backend (torque held)
and for the closed-loop simulator of the ``ideal`` mode (:mod:`ncic.closed_loop`):

    M θ̈ + h(θ, θ̇) + D θ̇ = τ + Jᵀ F_ext                                   (paper eq. 1)
    F_ext = n · max(0, Fn0 − Mw nᵀ J θ̈)     per penetrated plane (eq. 16, unilateral)

With a torque that is itself affine in θ̈ and F_ext, τ = τ0 + T θ̈ + S (F_ext − f_used)
(the ideal-mode law, docs/paper.md §7.1), the acceleration solves the linear system

    (M − T + (S + Jᵀ) n Mw nᵀ J) θ̈ = τ0 − h − D θ̇ + (S + Jᵀ) n Fn0 − S f_used

(a plane whose contact would pull is dropped from it). A held torque is the case T = S = 0.
Pinocchio calls per evaluation: ``computeAllTerms`` (M, h) plus, only when a contact surface
exists, the end-effector frame terms (``forwardKinematics`` with zero acceleration for the
classical J̇θ̇); without a contact surface and without an algebraic loop, plain ``aba``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from hal.linalg import solve

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


@dataclass
class PlantTerms:
    """M, h = C θ̇ + g + D θ̇ at (θ, θ̇); the end-effector's J (3, m), X, Ẋ and J̇θ̇ (``None``
    without a contact surface)."""

    M: np.ndarray
    h: np.ndarray
    J: np.ndarray | None = None
    X: np.ndarray | None = None
    Xdot: np.ndarray | None = None
    Jdv: np.ndarray | None = None


class PlantDynamics:
    """Forward dynamics of the true arm (``model``, viscous ``damping``) touching ``planes``."""

    def __init__(self, model: pin.Model, damping: np.ndarray, ee_frame: int, planes: list) -> None:
        self.model, self.data = model, model.createData()
        self.damping = np.asarray(damping, dtype=float)
        self.ee = ee_frame
        self.planes = list(planes)
        self.contact = any(pl.contact for pl in self.planes)
        self._zero = np.zeros(model.nv)
        self._damped = bool(np.any(self.damping))

    def terms(self, q: np.ndarray, v: np.ndarray, ee: bool | None = None) -> PlantTerms:
        """One model pass; the end-effector terms when there is a contact surface (or ``ee``)."""
        m, d = self.model, self.data
        pin.computeAllTerms(m, d, q, v)
        h = d.nle + self.damping * v if self._damped else d.nle.copy()
        if not (self.contact if ee is None else ee):
            return PlantTerms(d.M.copy(), h)
        # the frame placements and the classical J̇θ̇ (zero joint acceleration)
        pin.forwardKinematics(m, d, q, v, self._zero)
        pin.updateFramePlacements(m, d)
        J = pin.getFrameJacobian(m, d, self.ee, _LWA)[:3].copy()
        X = d.oMf[self.ee].translation.copy()
        Jdv = pin.getFrameClassicalAcceleration(m, d, self.ee, _LWA).linear.copy()
        return PlantTerms(d.M.copy(), h, J, X, J @ v, Jdv)

    def normal_force0(self, pt: PlantTerms) -> np.ndarray:
        """Σ n max(Fn0, 0): the contact force at θ̈ = 0 (what the law is evaluated with)."""
        f0 = np.zeros(3)
        if pt.J is None:  # no contact surface
            return f0
        for pl in self.planes:
            terms = pl.contact_terms(pt.X, pt.Xdot, pt.Jdv)
            if terms is not None:
                f0 += pl.normal * max(terms[0], 0.0)
        return f0

    def solve(self, pt: PlantTerms, tau: np.ndarray, T: np.ndarray | None = None, S: np.ndarray | None = None,
              f_used: np.ndarray | None = None) -> np.ndarray:
        """θ̈ of the module docstring's linear system (T, S, f_used: the affine torque's terms)."""
        A = pt.M if T is None else pt.M - T
        rhs = tau - pt.h
        if S is not None:
            rhs = rhs - S @ f_used
        if pt.J is not None:
            J = pt.J
            SJ = J.T if S is None else S + J.T
            for pl in self.planes:
                terms = pl.contact_terms(pt.X, pt.Xdot, pt.Jdv)
                if terms is None:
                    continue
                Fn0, Mw = terms
                n = pl.normal
                A_c = A + Mw * np.outer(SJ @ n, n @ J)
                qdd = solve(A_c, rhs + SJ @ n * Fn0)
                if Fn0 - Mw * float(n @ (J @ qdd)) >= 0.0:  # still pushing: contact holds
                    A, rhs = A_c, rhs + SJ @ n * Fn0
        return solve(A, rhs)

    def acceleration(self, q: np.ndarray, v: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """θ̈ under a held torque: ABA + friction without a contact surface, else the contact solve."""
        if not self.contact:
            return pin.aba(self.model, self.data, q, v, tau - self.damping * v)
        return self.solve(self.terms(q, v), tau)

    def contact_force(self, q: np.ndarray, v: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        """The environment force on the end-effector at (θ, θ̇, θ̈), as a force sensor reads it."""
        f = np.zeros(3)
        if not self.contact:
            return f
        pt = self.terms(q, v)
        acc = pt.J @ qdd + pt.Jdv
        for pl in self.planes:
            terms = pl.contact_terms(pt.X, pt.Xdot, pt.Jdv)
            if terms is not None:
                f += pl.normal * max(0.0, terms[0] - pl.Mw * float(pl.normal @ (acc - pt.Jdv)))
        return f
