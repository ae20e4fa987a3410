"""Stability verdicts for a configured design, printed by ``ncic check``.

* Eq. (19): per sphere, the poles of (Me + Mo)s² + (Be + Bo)s + (Ke + Ko) at its worst-case
  virtual inertia (for the variable inertia of eq. 28: M̃o over [0, M_max]); any pole with a
  non-negative real part ⇒ unstable.
* Measured accelerations (docs/paper.md §7.1): with a delayed θ̈ the term Mo dẌ_o is fed back
  one sample (or a filter delay) late, and the loop Me ẍ_k = −Mo ẍ_{k−1} + … diverges when the
  virtual inertia reaches the end-effector inertia in some mode: ratio = λ_max(Me^{-1/2} Mo
  Me^{-1/2}) ≥ 1 ⇒ unstable. (With the low-pass 3f3 cascade the paper's notes saw stability up
  to 1.5; the guard keeps the conservative bound.) Ideal mode solves the loop exactly.
* Discrete time: the fastest impedance mode ω_max = max √eig((Me+Mo)⁻¹(Ke+Ko)) — or, when
  overdamped, the largest |pole| of eq. (19) (≈ (Be+Bo)/(Me+Mo)) — times the control period;
  ω·T ≥ 0.5 is refused as too coarse a sampling of the designed dynamics.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ncic.design import endpoint_poles, variable_impedance


@dataclass
class SphereVerdict:
    name: str
    worst_inertia_ratio: float
    poles: np.ndarray
    omega_T: float
    stable: bool
    reasons: list[str]

    def line(self) -> str:
        poles = ", ".join(f"{p.real:.2f}{p.imag:+.2f}j" if abs(p.imag) > 1e-9 else f"{p.real:.2f}"
                          for p in sorted(self.poles, key=lambda z: (z.real, z.imag)))
        verdict = "stable" if self.stable else "UNSTABLE: " + "; ".join(self.reasons)
        return (f"  sphere {self.name}: Mo/Me ratio {self.worst_inertia_ratio:.3f}, eq.(19) poles [{poles}], "
                f"omega*T {self.omega_T:.3f} -> {verdict}")


def _ratio(Me: np.ndarray, Mo: np.ndarray) -> float:
    w, V = np.linalg.eigh(Me)
    S = V @ np.diag(w**-0.5) @ V.T
    sym = S @ (0.5 * (Mo + Mo.T)) @ S
    return float(np.max(np.linalg.eigvalsh(sym)))


def sphere_verdicts(controller) -> list[SphereVerdict]:
    """Verdict per sphere of a built :class:`ncic.controller.Controller`."""
    g, s = controller.gains, controller.spheres
    lp = controller.lp  # spheres act on positions; pose: the translational block of Me, Be, Ke
    Me, Be, Ke = g.Me[:lp, :lp], g.Be[:lp, :lp], g.Ke[:lp, :lp]
    measured = controller.run.controller.acceleration == "measured"
    T = controller.control_period
    out = []
    for i, name in enumerate(controller.sphere_names):
        if s.design[i]:
            cands = [variable_impedance(f * s.radius[i], s.radius[i], s.M_max[i], s.zeta[i], s.omega[i],
                                        s.Me_modes, s.Be_modes, s.Ke_modes, s.T) for f in (0.0, 0.5, 1.0)]
        else:
            cands = [(s.Mo[i], s.Bo[i], s.Ko[i])]
        reasons: list[str] = []
        # -inf: a rotated Mo (rotation_deg > 90) has a negative ratio, and its poles must still show
        worst_ratio, worst_poles, omega_T = -np.inf, np.zeros(0, dtype=complex), 0.0
        for Mo, Bo, Ko in cands:
            poles = endpoint_poles(Me, Be, Ke, Mo, Bo, Ko)
            ratio = _ratio(Me, Mo)
            if ratio >= worst_ratio:
                worst_ratio, worst_poles = ratio, poles
            if np.max(poles.real) >= 0.0:
                reasons.append(f"eq.(19) pole at {np.max(poles.real):.3g} >= 0")
            w = np.linalg.eigvals(np.linalg.solve(Me + Mo, Ke + Ko))
            # the fastest mode: √eig(M⁻¹K), or an overdamped pole ≈ −B/M far beyond it
            fastest = max(float(np.sqrt(np.max(np.abs(w)))), float(np.max(np.abs(poles))) if poles.size else 0.0)
            omega_T = max(omega_T, fastest * T)
        if measured and worst_ratio >= 1.0:
            reasons.append(f"Mo >= Me in a mode (ratio {worst_ratio:.2f}) with measured accelerations "
                           "(docs/paper.md §7.1)")
        if omega_T >= 0.5:
            reasons.append(f"omega*T = {omega_T:.2f} >= 0.5: the control period is too long for this impedance")
        out.append(SphereVerdict(name, worst_ratio, worst_poles, omega_T, not reasons, sorted(set(reasons))))
    return out


def end_effector_verdict(controller) -> tuple[bool, str]:
    g = controller.gains
    z = np.zeros_like(g.Me)
    poles = endpoint_poles(g.Me, g.Be, g.Ke, z, z, z)
    fastest = max(float(np.sqrt(np.max(np.abs(np.linalg.eigvals(np.linalg.solve(g.Me, g.Ke)))))),
                  float(np.max(np.abs(poles))) if poles.size else 0.0)  # incl. an overdamped −B/M
    wT = fastest * controller.control_period
    ok = bool(np.max(poles.real) < 0) and wT < 0.5
    return ok, (f"  end-effector impedance (2): poles {np.round(np.sort_complex(poles), 3).tolist()}, "
                f"omega*T {wT:.3f} -> {'stable' if ok else 'UNSTABLE'}")
