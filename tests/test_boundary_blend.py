"""The sphere boundary layer (``controller.spheres[i].boundary.width``, docs/paper.md §1.3b).

The paper's law (12) switches F_o on at the sphere surface: an object crossing it with velocity
ẋ and acceleration ẍ (relative to the centre) makes the force step by Bo·|ẋ| + Mo·|ẍ|, and an
object resting at the surface with a noisy position makes it chatter. The boundary layer scales
each object's force by w(δ) = 3u² − 2u³, u = clip(δ/W, 0, 1), δ = r − ρ its penetration. These
tests run the compiled tick (``Controller.step``; ``tests/test_kernel.py`` holds it equal to the
numpy law) on the planar 4-link arm held still, so that Ẋ_r = Ẋ_o and Ẍ_r = Ẍ_o, and the
closed-loop simulator for eq. (17).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import brentq

from hal.base import JointState, ObjectReading
from ncic.config import ConfigError, parse
from ncic.controller import Controller
from ncic.runner import load_robot_for
from ncic.trace import simulate
from ncic.virtual import boundary_weight

CFG = Path(__file__).resolve().parents[1] / "config" / "paper"
Q0 = [1.5707963267948966, -0.7853981633974483, -0.7853981633974483, -0.7853981633974483]
R, MO, BO, KO = 0.1, 2.0, 40.0, 200.0  # the Fig. 10 spheres
DT = 1e-3  # 1 kHz control


def raw(width: float | None, estimator: str = "exact", design: bool = False) -> dict:
    sphere = {"name": "ee", "at": "end_effector", "radius": R}
    if design:  # eqs. (26)-(28): at the surface Mo = 0 and Bo = 2ζω Me − Be = 20 N s/m
        sphere["design"] = {"zeta": 1.0, "omega": 20.0, "M_max": 0.5}
    else:
        sphere.update(Mo=MO, Bo=BO, Ko=KO)
    if width is not None:
        sphere["boundary"] = {"width": width}
    return {"robot": {"name": "planar4", "task_space": "planar_xy", "q0": Q0},
            "controller": {"acceleration": "measured", "Me": [1, 1], "Be": [20, 20], "Ke": [100, 100],
                           "joint": {"Mj": 0.01, "Bj": 0.2, "Kj": 1.0}, "spheres": [sphere],
                           "estimator": {"objects": estimator}},
            "loop": {"rate_hz": 1.0 / DT}}


class StillArm:
    """A started controller with the arm held at q0 (θ̇ = θ̈ = 0): the sphere centre C is fixed."""

    def __init__(self, r: dict, object_dt: float = DT) -> None:
        cfg = parse(r)
        self.ctrl = Controller(cfg, load_robot_for(cfg))
        self.q = np.asarray(Q0)
        self.z = np.zeros(self.ctrl.m)
        self.ctrl.start(JointState(0.0, self.q, self.z, None, np.zeros(3)),
                        ObjectReading(0.0, np.zeros((1, 3)), np.zeros(1, dtype=bool)), object_dt=object_dt)
        self.C = self.ctrl.model.update(self.q, self.z).C3[0].copy()

    def force(self, t: float, pos, vel=None, acc=None, stamp: float | None = None) -> np.ndarray:
        obj = ObjectReading(t if stamp is None else stamp, np.asarray(pos, dtype=float)[None], np.ones(1, dtype=bool),
                            None if vel is None else np.asarray(vel, dtype=float)[None],
                            None if acc is None else np.asarray(acc, dtype=float)[None])
        self.ctrl.step(JointState(t, self.q, self.z, None, np.zeros(3)), obj)
        return self.ctrl.out.forces3[0].copy()


E = np.array([0.6, 0.8, 0.0])  # the radial line the object moves on
V, A = 0.35, 2.0  # m/s (the demo object's speed), m/s²


def crossing_steps(arm: StillArm, inward: bool, phases: int = 8) -> tuple[float, float]:
    """Object on the radial line E, speed V and acceleration A inward (entry) or outward (exit),
    sampled at 1 kHz; for several sampling phases of the crossing, the force at the sample inside
    next to the first (entry) or last (exit) one outside, where F = 0: returns the largest such
    step |F| and that sample's penetration δ."""
    sgn = -1.0 if inward else 1.0  # d(ρ)/dt
    worst, depth = 0.0, 0.0
    for ph in range(phases):
        t0 = 1.0 + 0.1 * ph + (ph + 0.5) / phases * DT  # the crossing, at a different sampling phase each time
        n0 = int(np.floor(t0 / DT))  # samples n0 (before) and n0 + 1 (after the crossing)
        for n in (n0, n0 + 1):
            t = n * DT
            tau = t - t0
            rho = R + sgn * (V * tau + 0.5 * A * tau ** 2)
            vel, acc = sgn * (V + A * tau) * E, sgn * A * E
            F = arm.force(t, arm.C + rho * E, vel, acc)
            if rho < R:
                if np.linalg.norm(F) > worst:
                    worst, depth = float(np.linalg.norm(F)), R - rho
            else:
                assert np.all(F == 0.0)  # outside: no force (12)
    return worst, depth


@pytest.mark.parametrize("inward", [True, False], ids=["entry", "exit"])
def test_step_at_entry_and_exit_below_one_percent(inward):
    """Unblended: the step is Bo|ẋ| + Mo|ẍ| (+ Ko δ ≤ Ko V dt for the sample's penetration δ);
    with a 20 mm layer it is w(δ) times that, w(V dt) = 3(0.35/20)² ≈ 9e-4: < 1 % of it."""
    step_paper = BO * V + MO * A  # 18 N
    plain, d0 = crossing_steps(StillArm(raw(None)), inward)
    # the closed form of the paper's step (a, ẋ, ẍ all radial; ẋ changes by at most A dt at the sample)
    assert 0 < d0 <= V * DT * 1.01
    assert abs(plain - (step_paper + KO * d0)) <= BO * A * DT + 1e-9
    blend, d1 = crossing_steps(StillArm(raw(0.02)), inward)
    assert blend < 0.01 * step_paper, (blend, step_paper)
    assert blend <= float(boundary_weight(d1, 0.02)) * (step_paper + KO * d1 + BO * A * DT) + 1e-12
    assert blend > 0.0  # it is the same law, scaled: not switched off


def test_step_of_a_design_sphere_below_one_percent():
    """The variable-inertia design (26)–(28) has Mo = 0 at the surface, still Bo(0) = 2ζωMe − Be
    = 2·1·20·1 − 20 = 20 N s/m: a step of Bo(0)·V = 7 N unblended; < 1 % of it blended."""
    plain, _ = crossing_steps(StillArm(raw(None, design=True)), True)
    # + what the first sample's penetration δ ≤ V dt and speed ≤ V + A dt add: Mo(δ) = 0.5 δ/r,
    # Bo(δ) = 40 (1 + Mo(δ)) − 20, Ko(δ) = 400 (1 + Mo(δ)) − 100
    mo = 0.5 * V * DT / R
    assert 20.0 * V <= plain <= (20.0 + 40.0 * mo) * (V + A * DT) + mo * A + (300.0 + 400.0 * mo) * V * DT
    blend, _ = crossing_steps(StillArm(raw(0.02, design=True)), True)
    assert blend < 0.01 * 20.0 * V


def test_force_is_the_paper_law_beyond_the_layer_and_continuous_in_it():
    """δ ≥ W: the same force as without a layer (bit for bit); in the layer w(δ) times it, with
    w(0) = 0, w'(0) = 0 (C¹: F/δ → 0 at the surface) and w = 1, w' = 0 at δ = W."""
    W = 0.02
    a, b = StillArm(raw(None)), StillArm(raw(W))
    vel, acc = -V * E, -A * E
    for i, delta in enumerate([0.02, 0.03, 0.07]):  # at and beyond the layer's inner edge
        t = (i + 1) * DT
        np.testing.assert_array_equal(b.force(t, b.C + (R - delta) * E, vel, acc),
                                      a.force(t, a.C + (R - delta) * E, vel, acc))
    for i, delta in enumerate([1e-6, 1e-4, 0.005, 0.01, 0.015, 0.0199]):
        t = (i + 10) * DT
        Fa = a.force(t, a.C + (R - delta) * E, vel, acc)
        Fb = b.force(t, b.C + (R - delta) * E, vel, acc)
        u = delta / W
        np.testing.assert_allclose(Fb, (3 * u ** 2 - 2 * u ** 3) * Fa, rtol=1e-12, atol=1e-15)
    # the slope of |F| in δ at the surface: unblended the step itself (18 N at δ → 0), blended → 0
    Fs = b.force(0.1, b.C + (R - 1e-6) * E, vel, acc)
    assert np.linalg.norm(Fs) / 1e-6 < 1e-3 * (BO * V + MO * A) / W


def test_noise_at_the_boundary_chatter_drops_tenfold():
    """An object resting on the sphere surface, seen by a 100 Hz camera with ±3 mm (uniform, per
    axis) noise, velocity and acceleration from the FIR 3f3 estimator: the unblended force flicks
    on and off with Bo|ẋ̂| + Mo|ẍ̂| of the estimated (noise) derivatives; a 20 mm layer (≈ 7× the
    noise) keeps every weight below w(3 mm·√2) ≈ 0.12 and the RMS of dF/dt drops by ≥ 10×."""
    rng = np.random.default_rng(2026)
    n_frames, per = 400, 10  # 4 s, a frame every 10 ticks
    noise = rng.uniform(-3e-3, 3e-3, (n_frames, 3))
    noise[:, 2] = 0.0  # the planar arm's plane
    rms = {}
    for width in (None, 0.02):
        arm = StillArm(raw(width, estimator="fir"), object_dt=per * DT)
        rest = arm.C + R * E  # on the surface
        F = np.array([arm.force((k + 1) * DT, rest + noise[k // per], stamp=(k // per) * per * DT)
                      for k in range(n_frames * per)])
        dF = np.diff(F[10 * per:], axis=0) / DT  # after the estimator's start
        rms[width] = float(np.sqrt(np.mean(np.sum(dF ** 2, axis=1))))
    ratio = rms[None] / rms[0.02]
    print(f"RMS dF/dt: unblended {rms[None]:.1f} N/s, blended {rms[0.02]:.1f} N/s, ratio {ratio:.1f}")
    assert ratio >= 10.0


def test_eq17_closed_form_holds_beyond_the_layer():
    """Fig. 9 (φ = 0): the object starts 0.15 m deep and ends 0.10 m deep; a layer of W = 0.10 m
    is never entered, so x(t) = −0.05[1 − (1 + 10t)e^{−10t}] (§6.1) holds unchanged."""
    X0 = np.array([(1 + np.sqrt(2)) / 5, 0.2, 0.0])
    tr, summary, _ = simulate(CFG / "fig09_step_rotation.yaml", ["controller.spheres[0].boundary={width: 0.1}"],
                              duration=1.0)
    assert summary.exit_code == 0
    x = tr.X[:, 0] - X0[0]
    exact = -0.05 * (1 - (1 + 10 * tr.t) * np.exp(-10 * tr.t))
    assert np.max(np.abs(x - exact)) < 1e-6


def test_eq17_equilibrium_inside_the_layer():
    """A layer as wide as the sphere (W = r = 0.3 m) in Fig. 9: the static part of (17) becomes
    Ke x + w(δ) Ko δ = 0 with δ = 0.15 + x (the object's penetration): x = −0.0240 m (w = 0.38)
    instead of the paper's −0.05 m (w = 1)."""
    X0 = np.array([(1 + np.sqrt(2)) / 5, 0.2, 0.0])
    tr, _, _ = simulate(CFG / "fig09_step_rotation.yaml", ["controller.spheres[0].boundary={width: 0.3}"],
                        duration=3.0)
    x_eq = brentq(lambda x: 100 * x + float(boundary_weight(0.15 + x, 0.3)) * 50 * (0.15 + x), -0.15, 0.0)
    assert x_eq == pytest.approx(-0.0240, abs=1e-4)
    np.testing.assert_allclose(tr.X[-1, 0] - X0[0], x_eq, atol=1e-5)
    assert np.max(np.abs(tr.X[:, 1] - X0[1])) < 1e-9  # radial: y stays


@pytest.mark.parametrize("width, expect", [(0.0, "controller.spheres[0].boundary.width: must be > 0"),
                                           (0.15, "controller.spheres[0].boundary.width: must be <= the "
                                                  "sphere's radius (0.1 m)")])
def test_bad_width_names_the_key(width, expect):
    with pytest.raises(ConfigError) as e:
        parse(raw(width))
    assert str(e.value).startswith(expect)
