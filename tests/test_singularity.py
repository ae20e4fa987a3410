"""Singularities end to end (issue 15, item 2): the reach check, the regularised operational space
in a closed-loop run, its /events entries, and α = 1 avoidance next to the workspace boundary.

The arm is Fig. 4's planar4 (four 0.2 m links: reach 0.8 m). Its manipulability w = √det(J Jᵀ)
falls towards 0 as the end-effector nears the boundary circle (w ≈ 1.3e-2 at 1 mm inside it),
so ``safety.manipulability_min`` = 0.03 puts the last millimetres of the approach inside the
regularised region; the default 1e-4 leaves the law exact there.
"""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import yaml
from fuzz_support import assert_refused, call

from hal.base import JointState, ObjectReading
from ncic.config import load_config, parse
from ncic.controller import Controller
from ncic.impedance import manipulability
from ncic.logs.reader import scan
from ncic.reach import reach_bound
from ncic.robots import load_robot
from ncic.runner import Session, load_robot_for

ROOT = Path(__file__).resolve().parents[1]
FIG4 = ROOT / "config" / "paper" / "fig04_contact_conventional.yaml"
NEAR_BOUNDARY = "controller.trajectory.goal=[0.799,0.0]"  # 1 mm inside the 0.8 m reach
W_MIN = 0.03


# --------------------------------------------------------------------------------------------
# ncic check: reach and manipulability along the path
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("command", ["check", "run"])
def test_goal_outside_reach_is_refused(command, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    argv = [command, str(FIG4), "--set", "controller.trajectory.goal=[0.85,0.0]"] + (
        ["--fast", "--no-record"] if command == "run" else [])
    rc, _out, err = call(argv)
    m = assert_refused(rc, "\n".join(ln for ln in err.splitlines() if "compiling" not in ln), command)
    assert m["where"] == "controller.trajectory.goal"
    assert "0.85 m from the base" in m["what"] and "reach 0.8 m" in m["what"]


def test_check_warns_once_when_the_path_passes_near_a_singularity():
    rc, _out, err = call(["check", str(FIG4), "--set", NEAR_BOUNDARY, "--set", f"safety.manipulability_min={W_MIN}"])
    warnings = [ln for ln in err.splitlines() if ln.startswith("ncic: warning:")]
    assert rc == 0 and len(warnings) == 1, err
    assert "controller.trajectory" in warnings[0] and f"safety.manipulability_min {W_MIN:g}" in warnings[0]
    rc, _out, err = call(["check", str(FIG4), "--set", NEAR_BOUNDARY])  # the default 1e-4: no warning
    assert rc == 0 and "warning" not in err


def test_reach_bound_is_the_stretched_arm_for_planar_arms_and_sound_for_the_panda():
    rng = np.random.default_rng(5)
    for name, task in (("planar4", "planar_xy"), ("dd3", "planar_xy"), ("panda", "translation")):
        cfg = parse({"robot": {"name": name, "task_space": task}})
        ctrl = Controller(cfg, load_robot_for(cfg))
        bound = reach_bound(ctrl.model)
        lo, hi = ctrl.model.model.lowerPositionLimit, ctrl.model.model.upperPositionLimit
        d = [np.linalg.norm(ctrl.model.update(rng.uniform(lo, hi), np.zeros(ctrl.m), rates=False).X - bound.centre)
             for _ in range(300)]
        assert max(d) <= bound.radius + 1e-12  # no posture leaves the ball (triangle inequality)
        if task == "planar_xy":  # links in the plane: the stretched posture (q = 0) attains the bound
            x0 = ctrl.model.update(np.zeros(ctrl.m), np.zeros(ctrl.m), rates=False).X
            assert np.linalg.norm(x0 - bound.centre) == pytest.approx(bound.radius, abs=1e-12)
    assert reach_bound(Controller(parse({"robot": {"name": "planar4"}}), load_robot(name="planar4")).model).radius \
        == pytest.approx(0.8, abs=1e-12)  # Fig. 4: four 0.2 m links


# --------------------------------------------------------------------------------------------
# the law: continuous on entering the region
# --------------------------------------------------------------------------------------------
def test_torque_is_continuous_across_the_border_of_the_region():
    """Along a straight joint path from a bent posture to the stretched one, the torque jumps by
    no more across w = w_min than anywhere else: |τ(s* + h) − τ(s* − h)| shrinks like h."""
    cfg, _ = load_config(FIG4, ["objects=[]", f"safety.manipulability_min={W_MIN}"])
    ctrl = Controller(cfg, load_robot_for(cfg))
    q_bent = np.asarray(cfg.robot.q0)
    none = ObjectReading(0.0, np.zeros((0, 3)), np.zeros(0, dtype=bool))
    ctrl.start(JointState(0.0, q_bent, np.zeros(4), None, np.zeros(3)), none)
    q_stretched = np.array([0.0, 0.05, 0.0, -0.05])
    v = np.array([0.3, -0.2, 0.1, 0.4])
    w_of = lambda s: manipulability(ctrl.model.update((1 - s) * q_bent + s * q_stretched, v, rates=False).J)  # noq_bent: E731
    outside, inside = 0.0, 1.0
    assert w_of(outside) > W_MIN > w_of(inside)
    for _ in range(60):  # bisection for the border s*
        mid = 0.5 * (outside + inside)
        outside, inside = (mid, inside) if w_of(mid) > W_MIN else (outside, mid)
    s_star = 0.5 * (outside + inside)

    def tau(s):
        return np.array(ctrl.policy(0.5, (1 - s) * q_bent + s * q_stretched, v, none, np.zeros(3)).tau, copy=True)

    jumps = {h: float(np.max(np.abs(tau(s_star + h) - tau(s_star - h)))) for h in (1e-3, 1e-5, 1e-7)}
    # Lipschitz: the difference scales with h (a step would stay at its height as h → 0)
    assert jumps[1e-5] < 0.05 * jumps[1e-3] and jumps[1e-7] < 0.05 * jumps[1e-5] + 1e-9, jumps


# --------------------------------------------------------------------------------------------
# closed-loop runs near the boundary
# --------------------------------------------------------------------------------------------
def _run(cfg, tmp_path: Path | None = None):
    """A --fast run with an observer: (summary, session, per-tick rows (t, |dq|max, |X − X_d|,
    regularised, |J̇θ̇|))."""
    out = None if tmp_path is None else tmp_path / "run.mcap"
    s = Session(cfg, fast=True, progress=False, out=out, record=tmp_path is not None)
    rows = []

    def observe(state, objects, o):
        kin = s.controller.model.update(np.asarray(state.q), np.asarray(state.dq), rates=False)
        rows.append((state.t, float(np.max(np.abs(state.dq))), float(np.linalg.norm(o.X3 - o.Xd3)),
                     float(o.regularised), float(np.linalg.norm(kin.Jdv))))

    s.observer = observe
    return s.run(), s, np.array(rows)


def test_motion_to_the_boundary_runs_through_the_regularised_region(tmp_path):
    """Fig. 4's motion with its goal 1 mm inside the reach: the last part of the approach is in the
    region; the run ends at its duration, the joint velocities stay below the limit, and every
    entry into / exit from the region is one /events entry with w and the threshold."""
    cfg, _ = load_config(FIG4, ["objects=[]", NEAR_BOUNDARY, f"safety.manipulability_min={W_MIN}"])
    summary, s, rows = _run(cfg, tmp_path)
    assert summary.fault is None and summary.stop_reason == "duration"
    assert rows[-1, 0] == pytest.approx(cfg.loop.duration - s.period, abs=1e-9)
    assert rows[:, 1].max() < s.limits.dq_max.min()
    reg = rows[:, 3]
    assert reg.sum() > 100  # many ticks inside: one event per tick would show
    changes = np.flatnonzero(np.diff(np.concatenate([[0.0], reg])) != 0)
    events = [m for _, _, m in scan(tmp_path / "run.mcap").decoded("/events")
              if m["kind"] in ("singularity", "singularity_left")]
    assert len(events) == len(changes) >= 1
    for event, k in zip(events, changes):
        entered = reg[k] == 1.0
        assert event["kind"] == ("singularity" if entered else "singularity_left")
        assert event["t"] == pytest.approx(rows[k, 0], abs=1e-9)
        assert event["data"]["manipulability_min"] == W_MIN
        assert (event["data"]["w"] < W_MIN) == entered


BOUNDARY_AVOIDANCE = """
name: boundary_avoidance
robot:
  name: planar4
  task_space: planar_xy
  q0: [1.5707963267948966, -0.7853981633974483, -0.7853981633974483, -0.7853981633974483]
controller:
  kind: ncic
  acceleration: ideal
  Me: [1, 1]
  Be: [20, 20]
  Ke: [100, 100]
  alpha: 1.0
  joint: {Mj: 0.01, Bj: 0.2, Kj: 1.0}
  trajectory: {kind: quintic, goal: [0.799, 0.0], duration: 2.0}
  spheres:
    - {name: link1_mid, at: {link: link1, fraction: 0.5}, radius: 0.1, Mo: 2, Bo: 40, Ko: 200}
    - {name: link2_mid, at: {link: link2, fraction: 0.5}, radius: 0.1, Mo: 2, Bo: 40, Ko: 200}
    - {name: link3_mid, at: {link: link3, fraction: 0.5}, radius: 0.1, Mo: 2, Bo: 40, Ko: 200}
    - {name: joint2, at: {frame: j2}, radius: 0.1, Mo: 2, Bo: 40, Ko: 200}
    - {name: joint3, at: {frame: j3}, radius: 0.1, Mo: 2, Bo: 40, Ko: 200}
objects:   # comes down onto link 2 once the arm holds 1 mm inside its reach, and stays
  - kind: point
    name: object
    motion: {kind: waypoints, points: [[0.3, 0.6, 0], [0.3, 0.6, 0], [0.3, 0.05, 0], [0.3, 0.05, 0]],
             times: [0, 2.5, 4.0, 6.0]}
loop: {rate_hz: 1000, duration: 6.0}
"""


@pytest.mark.parametrize("w_min", [1e-4, W_MIN])
def test_alpha1_avoidance_next_to_the_boundary_keeps_the_end_effector_error_bounded(w_min):
    """α = 1: the spheres' torques pass Γ (eq. 15), and J M⁻¹ Γ = AᵀΓ = 0 also with a regularised
    Mx, so the object pushing link 2 moves the arm in its null space only.

    * w_min = 1e-4 (the default; w ≥ 1.3e-2 throughout): the law is exact and the ideal-mode
      closed loop is solved exactly, so |X − X_d| stays at the integrator's round-off: measured
      5e-12 m, asserted ≤ 1e-9 m (the closed-loop simulator's closed forms hold to 1e-10 m).
    * w_min = 0.03 (inside the region from 1.86 s on): in the floored (radial) direction the law
      no longer cancels J̇θ̇, the centripetal acceleration of the null-space motion; the impedance
      answers it like a static load, |e| ≈ Me |J̇θ̇| / Ke. Measured: max |X − X_d| = 2.1 mm with
      max |J̇θ̇| = 0.21 m/s² inside the region (Me/Ke · 0.21 = 2.1 mm); asserted ≤ 2 Me max|J̇θ̇|/Ke
      (the floor passes part of the compensation, so a factor 2 covers the dynamic overshoot).
    Both runs end at their duration with the joint velocities below the limit.
    """
    raw = yaml.safe_load(BOUNDARY_AVOIDANCE)
    raw = copy.deepcopy(raw)
    raw["safety"] = {"manipulability_min": w_min}
    raw["record"] = {"enabled": False}
    cfg = parse(raw)
    summary, s, rows = _run(cfg)
    assert summary.fault is None and summary.stop_reason == "duration"
    assert rows[:, 1].max() < s.limits.dq_max.min()
    assert summary.peak_virtual_force["link2_mid"] > 1.0  # the object did push the arm
    err, inside = rows[:, 2], rows[:, 3] > 0
    if w_min < 1e-3:
        assert not inside.any()
        assert err.max() <= 1e-9
    else:
        assert inside.sum() > 1000
        Me, Ke = 1.0, 100.0  # noqa: N806 (the paper's symbols)
        bound = 2.0 * Me * rows[inside, 4].max() / Ke
        assert 1e-4 < err.max() <= bound, (err.max(), bound)
