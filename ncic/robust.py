"""Robust impedance control: impedance filter + Kuo–Wang robust position control (Sec. V).

Paper eqs. (29)–(51) as restated in docs/paper.md §1.8 and §4. The controller is split in two
(the paper's Fig. 16):

1. **Impedance filter** (29)–(30). With ξ = X_v − X_d the ideal end-effector trajectory obeys

       Me ξ̈ + Be ξ̇ + Ke ξ = F_ext + F_o⁽ⁿ⁾,      ξ(0) = ξ̇(0) = 0,

   which needs no derivative of X_d. It is integrated by the exact zero-order-hold
   discretisation (docs/paper.md §4.3): with x = [ξ; ξ̇], A = [[0, I], [−Me⁻¹Ke, −Me⁻¹Be]],
   B = [0; Me⁻¹],  x_{k+1} = Φ x_k + Γ_d u_k,  Φ = e^{A Tc},  Γ_d = ∫₀^{Tc} e^{Aσ} dσ B, both
   read off the block exponential expm([[A, B], [0, 0]] Tc). Unconditionally stable, poles
   mapped exactly (z = e^{sTc}), exact DC gain.

2. **Robust position control** (31)–(47). The model error E_m (35) is taken piecewise constant
   (36) with p = 1, b₁ = 0, so the error e = X − X_v obeys, per mode of (Me, Be, Ke),

       me ë + be ė + ke e = E_V + E_m,       Ė_m = 0,

   i.e. Ż = (L − M K) Z for Z = [e; ė; ë] under S = Ė_V = −K Z (37)–(44). Integrated once,
   (45) becomes (47):  E_V = −K1 ∫e − K2 e − K3 ė  (rectangular integral over the control
   period; no ë needed). Per mode, the characteristic polynomial of L − MK is

       s³ + ((be + k3)/me) s² + ((ke + k2)/me) s + k1/me,

   so poles −p1, −p2, −p3 need  k1 = me p1p2p3,  k2 = me(p1p2 + p1p3 + p2p3) − ke,
   k3 = me(p1 + p2 + p3) − be  (:func:`kuo_wang_gains`). For Me = 25, Be = 200, Ke = 400 and
   a triple pole at −6 rad/s: K = (5400, 2300, 250) per axis, i.e. Ke·(13.5, 5.75, 0.625).
   **The paper prints K_i = diag[13.5, 5.75, 0.925]: 0.925 is a typo for 0.625** (docs/paper.md
   I2; the literal 0.925·Ke = 370 puts the poles at −17.27 and −2.76 ± 2.21j, and 0.925 would
   only be right for Be = 80).

3. **The law** (48)–(51), V = V_d + E_V (46):

       a* = Me⁻¹(V − Be Ẋ − Ke X) = Ẍ_d + Me⁻¹(F_ext + F_o⁽ⁿ⁾ − Be dẊ − Ke dX + E_V)   (33)
       τ  = Jᵀ(M̂x a* − F_ext) + Jᵀ μ̂x + ĝ + τ_joint + {(1−α)I + αΓ} Σ_{i<n} J⁽ⁱ⁾ᵀ F_o⁽ⁱ⁾
       μ̂x = J̄ᵀ ĥ_nograv − M̂x J̇θ̇          (31), (49)–(51)

   ĥ from the model already contains ĝ; μ̂x is built from ĥ − ĝ so that (50)'s explicit ĝ
   does not compensate gravity twice (docs/paper.md I14). With E_V ≡ 0 and an exact model this
   equals the NCIC law (15) (docs/paper.md §1.8), which the tests assert.

Per control call (docs/paper.md §4.2): ξ_k → X_v, Ẋ_v; e, ė; I_k = I_{k−1} + Tc e_k; E_V; τ;
then ξ_{k+1} = Φ ξ_k + Γ_d (F_ext + F_o⁽ⁿ⁾)_k. The controller calls :meth:`RobustLaw.torque`
once per control tick (``controller.rate_hz``) and holds the torque in between.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from ncic.design import DesignError, common_modes
from ncic.impedance import OperationalSpace, sphere_mixer, tau_joint
from ncic.law import Gains, LawResult, Reference
from ncic.model import Kinematics
from ncic.virtual import SphereForces


class RobustDesignError(ValueError):
    """The robust design cannot be built (poles, non-commuting impedance, …)."""


# --- pure design functions ---------------------------------------------------------------------
def _poly_from_poles(poles) -> np.ndarray:
    """Monic real coefficients [1, c1, c2, c3] of ∏(s − s_i) (complex poles in conjugate pairs)."""
    p = np.asarray(poles, dtype=complex)
    if p.shape != (3,):
        raise RobustDesignError(f"poles: expected 3 poles per axis, got {p.size}")
    if np.any(p.real >= 0.0):
        raise RobustDesignError("poles: every pole must have a negative real part")
    c = np.poly(p)
    if np.max(np.abs(c.imag)) > 1e-9 * max(1.0, np.max(np.abs(c.real))):
        raise RobustDesignError("poles: complex poles must come in conjugate pairs")
    return c.real


def kuo_wang_gains(Me_modes: np.ndarray, Be_modes: np.ndarray, Ke_modes: np.ndarray, poles
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eq. (44) gains (k1, k2, k3) per mode by pole placement of L − MK (docs/paper.md §1.8).

    ``poles``: the three desired closed-loop poles s_i (< 0), the same for every mode.
    me(s³ + c1 s² + c2 s + c3) = me s³ + (be + k3)s² + (ke + k2)s + k1 gives
    k1 = me c3, k2 = me c2 − ke, k3 = me c1 − be; for s_i = −p_i: k1 = me p1p2p3,
    k2 = me(p1p2 + p1p3 + p2p3) − ke, k3 = me(p1 + p2 + p3) − be.
    (5400, 2300, 250) for 25/200/400 and a triple pole at −6 — not the paper's 0.925·Ke (I2).
    """
    c = _poly_from_poles(poles)
    me, be, ke = (np.asarray(x, dtype=float) for x in (Me_modes, Be_modes, Ke_modes))
    return me * c[3], me * c[2] - ke, me * c[1] - be


def zoh_filter(Me: np.ndarray, Be: np.ndarray, Ke: np.ndarray, Tc: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH discretisation of the impedance filter (29): (Φ (2l×2l), Γ_d (2l×l)).

    State x = [ξ; ξ̇]; Φ = e^{A Tc}, Γ_d = ∫₀^{Tc} e^{Aσ}dσ B = A⁻¹(Φ − I)B, from the block
    exponential expm([[A, B], [0, 0]]·Tc) (docs/paper.md §4.3). Works for any SPD Me.
    """
    l = Me.shape[0]
    Mi = np.linalg.inv(Me)
    A = np.block([[np.zeros((l, l)), np.eye(l)], [-Mi @ Ke, -Mi @ Be]])
    B = np.vstack([np.zeros((l, l)), Mi])
    blk = np.zeros((3 * l, 3 * l))
    blk[: 2 * l, : 2 * l] = A
    blk[: 2 * l, 2 * l:] = B
    E = expm(blk * Tc)
    return E[: 2 * l, : 2 * l].copy(), E[: 2 * l, 2 * l:].copy()


def closed_loop_matrix(Me: np.ndarray, Be: np.ndarray, Ke: np.ndarray, K1: np.ndarray, K2: np.ndarray,
                       K3: np.ndarray) -> np.ndarray:
    """L − MK of eqs. (37)–(44) (3l×3l) for Z = [e; ė; ë].

    L = [[0, I, 0], [0, 0, I], [0, −Me⁻¹Ke, −Me⁻¹Be]] (41), M = [0; 0; Me⁻¹] (42),
    K = [K1 K2 K3] (44).
    """
    l = Me.shape[0]
    Mi = np.linalg.inv(Me)
    Z, I = np.zeros((l, l)), np.eye(l)
    L = np.block([[Z, I, Z], [Z, Z, I], [Z, -Mi @ Ke, -Mi @ Be]])
    Mm = np.vstack([Z, Z, Mi])
    K = np.hstack([K1, K2, K3])
    return L - Mm @ K


def gain_matrices(Me: np.ndarray, Be: np.ndarray, Ke: np.ndarray, poles
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """K1, K2, K3 (l×l) = Tᵀ diag(k_i) T in the common modes of (Me, Be, Ke) (eqs. 20–22).

    Diagonal impedances give diagonal gains, as the paper's K_i = diag(…). Raises
    RobustDesignError if Me, Be, Ke do not commute (the error dynamics would not decouple).
    """
    try:
        me, be, ke, T = common_modes(Me, Be, Ke)
    except DesignError as e:
        raise RobustDesignError(f"Me, Be, Ke: {e}") from None
    k1, k2, k3 = kuo_wang_gains(me, be, ke, poles)
    return tuple((T.T * k) @ T for k in (k1, k2, k3))  # type: ignore[return-value]


# --- the stateful law --------------------------------------------------------------------------
@dataclass
class RobustState:
    """Filter and integrator state, and what the last call computed (for logs and tests)."""

    xi: np.ndarray  # ξ = X_v − X_d (l,) for the next call (after the filter update)
    xi_dot: np.ndarray  # ξ̇ (l,) for the next call
    integral: np.ndarray  # ∫e dt (l,)
    Xv: np.ndarray  # X_v used at the last call (l,)
    Xv_dot: np.ndarray
    e: np.ndarray  # X − X_v at the last call
    E_V: np.ndarray  # eq. (47) at the last call
    calls: int = 0


class KernelRobustState(RobustState):
    """A :class:`RobustState` whose arrays are views of the compiled tick's workspace and whose
    ``calls`` is the kernel's own count of filter updates (``counter[index]``): counted in the
    compiled call, not by the Python around it on every tick."""

    def __init__(self, counter: np.ndarray, index: int, *fields) -> None:
        self._counter, self._index = counter, index
        super().__init__(*fields)

    @property
    def calls(self) -> int:
        return int(self._counter[self._index])

    @calls.setter
    def calls(self, n: int) -> None:
        self._counter[self._index] = float(n)


class RobustLaw:
    """Eqs. (29)–(51): impedance filter, Kuo–Wang feedback E_V and the torque (48)–(51).

    ``enabled = False`` ⇒ E_V ≡ 0 (the filter still runs, so X − X_v can be compared).
    Call :meth:`torque` once per control period ``Tc``; each call advances the filter and the
    integral by one period.
    """

    def __init__(self, Me: np.ndarray, Be: np.ndarray, Ke: np.ndarray, Tc: float,
                 poles=(-6.0, -6.0, -6.0), enabled: bool = True) -> None:
        if not Tc > 0:
            raise RobustDesignError("controller.rate_hz: the control period must be > 0")
        self.Tc = float(Tc)
        self.enabled = bool(enabled)
        self.poles = np.asarray(poles, dtype=complex)
        self.K1, self.K2, self.K3 = gain_matrices(Me, Be, Ke, poles)
        self.Phi, self.Gam_d = zoh_filter(Me, Be, Ke, self.Tc)
        self.l = Me.shape[0]
        self.reset()

    @classmethod
    def from_config(cls, ctrl_cfg, gains: Gains, control_period: float) -> RobustLaw:
        """From ``controller`` (ControllerCfg: ``robust.poles``, ``robust.enabled``) and the gains."""
        r = ctrl_cfg.robust
        try:
            return cls(gains.Me, gains.Be, gains.Ke, control_period, r.poles, r.enabled)
        except RobustDesignError as e:
            from ncic.config import ConfigError

            raise ConfigError(f"controller.robust: {e}") from None

    def reset(self) -> None:
        z = np.zeros(self.l)
        self.state = RobustState(z.copy(), z.copy(), z.copy(), z.copy(), z.copy(), z.copy(), z.copy())
        self._x = np.zeros(2 * self.l)

    def torque(self, kin: Kinematics, opspace: OperationalSpace, gains: Gains, ref: Reference, sf: SphereForces,
               ee_index: int | None, f_ext: np.ndarray, qdd: np.ndarray, fade: float = 1.0) -> LawResult:
        """One control period of eqs. (46)–(51) at measured θ̈ ``qdd``; advances the filter."""
        st, l = self.state, self.l
        J, Mx = kin.J, opspace.Mx
        # 3: the ideal trajectory at this step
        xi, xi_dot = self._x[:l], self._x[l:]
        Xv = ref.Xd + xi
        Xv_dot = ref.Xd_dot + xi_dot
        # 4–5: error, rectangular integral, eq. (47)
        e = kin.X - Xv
        e_dot = kin.Xdot - Xv_dot
        if self.enabled:
            st.integral += self.Tc * e
            E_V = -(self.K1 @ st.integral + self.K2 @ e + self.K3 @ e_dot)
        else:
            E_V = np.zeros(l)
        # sphere forces at the measured acceleration (12), faded on stale object data
        F = fade * sf.force(kin.Jc @ qdd)
        F_ee = F[ee_index] if ee_index is not None else np.zeros(l)
        # 6–7: eq. (33) with V = V_d + E_V (30), (46)
        dX = kin.X - ref.Xd
        dXdot = kin.Xdot - ref.Xd_dot
        a_star = ref.Xd_ddot + gains.Me_inv @ (f_ext + F_ee - gains.Be @ dXdot - gains.Ke @ dX + E_V)
        # 8–9: eqs. (48)–(51); μ̂x from ĥ without gravity (I14), ĝ added once
        mu_x = opspace.Jbar.T @ (kin.h - kin.g) - Mx @ kin.Jdv
        tau = J.T @ (Mx @ a_star + mu_x - f_ext) + kin.g
        if gains.joint_impedance:
            tau += tau_joint(opspace.Gamma, gains.Mj, gains.Bj, gains.Kj, qdd, kin.v, kin.q - ref.theta_d)
        arm = [i for i in range(F.shape[0]) if i != ee_index]
        if arm:
            tau += sphere_mixer(opspace.Gamma, gains.alpha) @ np.einsum("kli,kl->i", kin.Jc[arm], F[arm])
        # 10: filter update with the input held over the period (ZOH)
        self._x = self.Phi @ self._x + self.Gam_d @ (f_ext + F_ee)
        st.xi, st.xi_dot = self._x[:l].copy(), self._x[l:].copy()
        st.Xv, st.Xv_dot, st.e, st.E_V = Xv.copy(), Xv_dot.copy(), e.copy(), E_V.copy()
        st.calls += 1
        return LawResult(tau=tau, T=None, S=None, F=F)
