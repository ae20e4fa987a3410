"""Stability verdicts (ncic/stability.py) on every branch: an unstable eq. (19) pole, ω·T ≥ 0.5,
the end-effector verdict, each with its closed form, and each refused by ``ncic check``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ncic.cli import main
from ncic.config import load_config
from ncic.runner import Session
from ncic.stability import end_effector_verdict, sphere_verdicts

CFG = Path(__file__).resolve().parents[1] / "config" / "paper"
FIG09 = CFG / "fig09_step_rotation.yaml"  # Me 1, Be 20, Ke 100, ideal mode, 1 ms
FIG17 = CFG / "fig17_step_Bo.yaml"  # Me 25, Be 200, Ke 400, Mo 4, measured, control period 2.6 ms


def _session(path: Path, *sets: str) -> Session:
    cfg, _ = load_config(path, list(sets))
    return Session(cfg, progress=False, record=False, fast=True)


def test_circulatory_virtual_stiffness_has_an_unstable_eq19_pole(capsys):
    """Ko = 400 R(90°) (Mo = Bo = 0): the stiffness Ke I + Ko R has eigenvalues 100 ± 400i, and
    s² + 20 s + (100 + 400i) = 0 gives s = −10 ± √(−400i) = −10 ± 10√2 (1 − i): the pole
    10(√2 − 1) = 4.142 is in the right half plane although every matrix is "positive"."""
    sphere = "controller.spheres[0]={name: ee, at: end_effector, radius: 0.3, Mo: 0, Bo: 0, Ko: 400, rotation_deg: 90}"
    (v,) = sphere_verdicts(_session(FIG09, sphere).controller)
    assert not v.stable and v.reasons == [f"eq.(19) pole at {10 * (np.sqrt(2) - 1):.3g} >= 0"]
    exact = np.array([-10 + 10 * np.sqrt(2) * (1 - 1j), -10 - 10 * np.sqrt(2) * (1 - 1j)])
    exact = np.concatenate([exact, exact.conj()])
    np.testing.assert_allclose(np.sort_complex(v.poles), np.sort_complex(exact), atol=1e-9)
    assert main(["check", str(FIG09), "--set", sphere]) == 2
    err = capsys.readouterr().err
    assert "controller.spheres[0]: design of sphere 'ee' is unstable: eq.(19) pole at 4.14 >= 0" in err
    # a weaker rotated stiffness, Ko < 2 (Be/2)² = 200, is stable: Re s = −10 + √(Ko/2) < 0
    (w,) = sphere_verdicts(_session(FIG09, sphere.replace("Ko: 400", "Ko: 190")).controller)
    assert w.stable and np.max(w.poles.real) == pytest.approx(-10 + np.sqrt(95.0), abs=1e-9)


def test_rotated_sphere_beyond_90_degrees_still_reports_its_poles():
    """rotation_deg = 135 makes Mo's symmetric part negative (ratio < 0): the verdict line must
    still carry the four eq. (19) poles (it printed "[]")."""
    (v,) = sphere_verdicts(_session(FIG09, "controller.spheres[0].rotation_deg=135").controller)
    assert v.poles.shape == (4,) and v.worst_inertia_ratio < 0


@pytest.mark.parametrize("factor, stable", [(0.99, True), (1.01, False)])
def test_omega_T_bound(capsys, factor, stable):
    """ω·T = √((Ke + Ko)/(Me + Mo))·T with T = 2.6 ms: ω·T = 0.5 at Ko = 29 (0.5/T)² − 400
    = 1.0717e6 N/m; 1 % below it passes, 1 % above it is refused with the reason."""
    T, M = 0.0026, 25.0 + 4.0
    ko = factor * (M * (0.5 / T) ** 2 - 400.0)
    (v,) = sphere_verdicts(_session(FIG17, f"controller.spheres[0].Ko={ko}").controller)
    assert v.omega_T == pytest.approx(np.sqrt((400.0 + ko) / M) * T, rel=1e-12)
    assert v.stable is stable
    assert main(["check", str(FIG17), "--set", f"controller.spheres[0].Ko={ko}"]) == (0 if stable else 2)
    if not stable:
        assert v.reasons == [f"omega*T = {v.omega_T:.2f} >= 0.5: the control period is too long for this impedance"]
        assert "controller.spheres[0]: design of sphere 'ee' is unstable: omega*T" in capsys.readouterr().err


@pytest.mark.parametrize("sets, why", [
    (["controller.Ke=1000000"], "omega*T"),  # √(1e6/25)·2.6 ms = 0.52
    (["controller.Be=0"], "pole"),  # undamped: poles ±4i on the imaginary axis (nominal: −4 double)
])
def test_end_effector_verdict(capsys, sets, why):
    s = _session(FIG17, *sets)
    ok, line = end_effector_verdict(s.controller)
    assert not ok and line.endswith("UNSTABLE")
    if why == "omega*T":
        assert "omega*T 0.520" in line
    else:
        assert "poles [-4j, -4j, 4j, 4j]" in line  # 25 s² + 400 = 0: s = ±4i, Re s = 0 is not stable
    args = ["check", str(FIG17)] + [a for x in sets for a in ("--set", x)]
    assert main(args) == 2
    assert "controller: end-effector impedance (Me, Be, Ke) is unstable" in capsys.readouterr().err
    ok0, line0 = end_effector_verdict(_session(FIG17).controller)
    assert ok0 and "poles [(-4+0j), (-4+0j), (-4+0j), (-4+0j)], omega*T 0.010 -> stable" in line0
