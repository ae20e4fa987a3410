"""Section V scenarios on the simulated DD robot (config/paper/fig17_*, fig19_*, fig20_*, fig21_*).

Realistic set-up (docs/paper.md §4.4): viscous friction in the plant only, 15 % lighter model,
3f3 derivatives at 1 ms, control at 2.6 ms with the torque held, quantised encoders. The
numbers asserted come from the paper's claims made quantitative (Fig. 17(b)'s errors < 4 mm — the
paper gives no error for Fig. 21, see docs/fig21.md — the robust term
reducing them, posture return under the joint impedance, α = 1 keeping the end-effector still)
and from closed forms (steady displacement −Ko·0.1/(Ke + Ko), second-order overshoot, the
3f3 noise gains).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tools"))
import section5 as s5  # noqa: E402

from ncic.cli import main as ncic_main  # noqa: E402
from ncic.config import load_config  # noqa: E402
from ncic.filters import cascade_taps, usui_amidror_taps  # noqa: E402
from ncic.runner import Session  # noqa: E402

FIG17 = s5.CONFIG / "fig17_step_Bo.yaml"
FIG19 = s5.CONFIG / "fig19_joint2_alpha0.yaml"
FIG20 = s5.CONFIG / "fig20_joint2_alpha1.yaml"
EXACT_MODEL = ["robot.model_error.mass_scale=1", "robot.model_error.inertia_scale=1",
               "robot.model_error.friction=known"]


#: twice the stable runs' peak joint acceleration (4.8 rad/s²): s5.simulate raises if it trips
DDQ_LIMIT = ["safety.ddq_max=[10, 10, 10]"]
#: Fig. 17 runs for 3 s (the paper plots 4 s): the slowest mode (Bo = 200: 29 s² + 400 s + 800, pole
#: −2.43 /s) has decayed to e^(−2.43·2.7) = 0.14 % of the 50 mm step by the last 0.3 s that the
#: steady value averages, 0.07 mm against its 1 mm tolerance; the peaks come before 1 s
FIG17_S = 3.0


@pytest.fixture(scope="module")
def fig17():
    """The six Fig. 17 runs, shared by every test that needs a Fig. 17 step response; with the
    acceleration limit of the instability test in force (it must never trip in a stable run)."""
    out = {}
    for Bo in s5.BO_VALUES:
        for ev in (True, False):
            tr = s5.simulate(FIG17, [f"controller.spheres[0].Bo={Bo}", f"controller.robust.enabled={str(ev).lower()}",
                                     *DDQ_LIMIT, f"loop.duration={FIG17_S}"])
            out[(Bo, ev)] = (tr, s5.fig17_metrics(tr))
    return out


# --- the realistic DD robot and the multi-rate loop (issue items 3, 4) -------------------------
def test_realistic_robot_setup():
    cfg, _ = load_config(FIG17)
    s = Session(cfg, progress=False, record=False, fast=True, duration=0.05)
    ctrl, be = s.controller, s.backend
    np.testing.assert_allclose(be.plant.damping, [2.69, 1.88, 0.0634])  # Table I friction in the plant
    assert np.all(ctrl.model.damping == 0.0)  # ... unmodelled in the controller
    q = np.array([-0.3, 1.2, -1.0])
    kin = ctrl.model.update(q, np.zeros(3))
    M_true, *_ = be._ee_terms(q, np.zeros(3))
    # masses and rotational inertias x 0.85 (lever unchanged) => M(q) x 0.85 exactly
    np.testing.assert_allclose(kin.M, 0.85 * M_true, rtol=1e-12)
    assert ctrl.control_period == pytest.approx(0.0026)
    assert ctrl.dt == pytest.approx(0.001)
    np.testing.assert_allclose(be.tau_limit, [200, 100, 30])
    be.configure()
    st = be.activate()
    step = 2 * np.pi / cfg.backend.encoder_cpr
    np.testing.assert_allclose(st.q / step, np.round(st.q / step), atol=1e-9)  # quantised encoders
    assert st.dq is None  # velocities come from the 3f3 filter


def test_multirate_control_and_held_torque(fig17):
    tr, _ = fig17[(20.0, True)]
    dt = np.diff(tr.t)
    # 2.6 ms control on a 1 ms loop: ticks 2 or 3 ms apart, exactly 2.6 ms on average
    assert set(np.round(dt * 1e3).astype(int)) == {2, 3}
    assert (tr.t[-1] - tr.t[0]) / (len(tr.t) - 1) == pytest.approx(0.0026, abs=1e-5)
    assert len(tr.t) == int(np.ceil(FIG17_S / 0.0026))
    # the torque written every 1 ms changes only at control ticks
    changed = np.any(np.diff(tr.tau_loop, axis=0) != 0.0, axis=1)
    t_change = tr.t_loop[1:][changed]
    ctrl_ticks = set(np.round(tr.t * 1e3).astype(int))
    assert set(np.round(t_change * 1e3).astype(int)) <= ctrl_ticks
    assert changed.sum() > 0.9 * len(tr.t)


# --- Fig. 17 ------------------------------------------------------------------------------------
@pytest.mark.parametrize("Bo", s5.BO_VALUES)
def test_fig17_error_with_and_without_robust_term(fig17, Bo):
    with_ev, without = fig17[(Bo, True)][1], fig17[(Bo, False)][1]
    assert with_ev["max_err_mm"] <= 4.0  # the paper: "less than 0.004 m"
    assert without["max_err_mm"] >= 2.0 * with_ev["max_err_mm"]
    for m in (with_ev, without):
        assert m["steady_m"] == pytest.approx(-0.05, abs=1e-3)  # -0.1 Ko/(Ke + Ko)


def test_fig17_overshoot_decreases_with_Bo(fig17):
    os_ = {Bo: fig17[(Bo, True)][1]["overshoot_mm"] for Bo in s5.BO_VALUES}
    # 29 y'' + (200 + Bo) y' + 800 y = -40: zeta = 0.72 / 0.98 / 1.31 (docs/paper.md §6.7);
    # second-order overshoot 0.05 exp(-pi zeta / sqrt(1 - zeta^2)) = 1.88 mm for Bo = 20, ~0 otherwise
    zeta = 220.0 / (2.0 * np.sqrt(29.0 * 800.0))
    assert os_[20.0] == pytest.approx(50.0 * np.exp(-np.pi * zeta / np.sqrt(1 - zeta**2)), abs=0.6)
    assert os_[20.0] > os_[100.0] + 1.0
    assert os_[100.0] < 0.1 and os_[200.0] < 0.1


# --- camera noise -------------------------------------------------------------------------------
def test_camera_noise_sphere_force_bound():
    """±e uniform camera noise at 100 Hz, 3f3 object estimator at the camera rate, Bo = 100.

    F_o = Mo ẍ̂_o + Bo ẋ̂_o + Ko x_o + (arm terms): the noise reaches it through the combined FIR
    h = Ko δ₀ + Bo b₁ + Mo b₂ (b₁ 3f3, b₂ its cascade, newest first). Worst case per axis:
    e·‖h‖₁ = e (Ko + Bo/(3T) + Mo/(9T²)) = 24.5 N for e = 3 mm, T = 10 ms; standard deviation
    σ‖h‖₂ = 4.50 N with σ = e/√3. The arm's reaction to the noise (through Ko ΔX and Mo J Δθ̈)
    is a low-pass of the same noise; it lowers the force noise here, so the open-loop numbers bound it.
    """
    e, T, Ko, Bo, Mo = 0.003, 0.01, 400.0, 100.0, 4.0
    b1, b2 = usui_amidror_taps(3, 3, T), cascade_taps(3, 3, T)
    h = Mo * b2
    h[: b1.size] += Bo * b1
    h[0] += Ko
    bound = e * np.abs(h).sum()
    assert bound == pytest.approx(e * (Ko + Bo / (3 * T) + Mo / (9 * T * T)))
    sigma_pred = e / np.sqrt(3.0) * np.linalg.norm(h)
    base = ["backend.camera.rate_hz=100", "controller.estimator.rate_hz=100", "backend.camera.latency_s=0.005",
            "controller.spheres[0].Bo=100", "loop.duration=2.5"]
    clean = s5.simulate(FIG17, base)
    noisy = s5.simulate(FIG17, [*base, "backend.camera.noise=0.003"])
    dF = noisy.F[:, 0] - clean.F[:, 0]
    assert np.max(np.abs(dF)) <= bound
    assert np.max(np.linalg.norm(noisy.F[:, 0], axis=1)) <= np.max(np.linalg.norm(clean.F[:, 0], axis=1)) \
        + np.sqrt(2.0) * bound
    std = dF[noisy.t > 0.2].std(axis=0)
    assert np.all(std > 0.7 * sigma_pred) and np.all(std < 1.1 * sigma_pred)
    # the step response survives the noise
    assert s5.fig17_metrics(noisy)["max_err_mm"] <= 4.0
    assert np.mean(noisy.X[noisy.t > 2.2, 1] - noisy.Xd[0, 1]) == pytest.approx(-0.05, abs=1e-3)


@pytest.mark.parametrize("rate_hz", [1000, 100])
def test_camera_frames_stay_uniform_over_long_runs(rate_hz):
    """Every camera period one frame, stamps exactly one period apart, for 8 s (8000 loop ticks).
    The frame schedule and the plant's clock are both sums of float steps; with an absolute
    1e-12 s tolerance they drifted apart at t = 6.062 s (1 kHz): one frame repeated, the next came
    2 ms late, and the FIR object estimator restarted — a 146 N virtual-force spike in Fig. 21
    with the object at half speed (docs/fig21.md)."""
    from hal.base import TorqueCommand

    cfg, _ = load_config(s5.CONFIG / "fig21_moving_object.yaml", [f"backend.camera.rate_hz={rate_hz}"])
    be = Session(cfg, progress=False, record=False, fast=True).backend
    be.configure()
    be.activate()
    stamps = []
    for _ in range(8000):
        be.read()
        stamps.append(be.read_objects().stamp)
        be.write(TorqueCommand(np.zeros(3)))
    be.close()
    frames = np.unique(stamps)[1:]  # the first frame's stamp t − latency is clamped at 0
    assert len(frames) >= 8000 * rate_hz // 1000 - 2  # 1 kHz: the frames of t = 0 and 1 ms both stamp 0
    np.testing.assert_allclose(np.diff(frames), 1.0 / rate_hz, atol=1e-9)


# --- stability guard ------------------------------------------------------------------------------
def test_guard_refuses_Mo_at_least_Me_with_measured_acceleration(capsys):
    bad = ["--set", "controller.spheres[0].Mo=30"]  # Mo = 30 > Me = 25
    assert ncic_main(["check", str(FIG17)]) == 0
    assert ncic_main(["check", str(FIG17), *bad]) == 2
    assert ncic_main(["run", str(FIG17), "--fast", "--no-record", "--quiet", *bad]) == 2
    assert "allow_unstable" in capsys.readouterr().err
    assert ncic_main(["check", str(FIG17), *bad, "--set", "controller.allow_unstable=true"]) == 0


def test_guarded_instability_is_real_and_ddq_max_stops_it(fig17):
    """Mo = 2 Me fed back through the delayed 3f3 acceleration: the virtual force blows up
    (docs/paper.md §7.1); Mo = 4 keeps the static 40 N (= Ko (r − 0.2)).

    Why ``safety.ddq_max`` exists: this divergence is a fast oscillation that never reaches
    dq_max (6/8/10 rad/s) in 1.5 s, while its joint acceleration grows from the start (the stable
    run peaks at 4.8 rad/s², the unstable one at 168 rad/s² by 1.5 s, 1.9 kN of virtual force).
    An acceleration bound of twice the stable peak ends it with a fault (safe stop) within 0.3 s,
    and never trips in the six stable Fig. 17 runs (the fixture runs them with it)."""
    limit = DDQ_LIMIT
    ok = fig17[(20.0, True)][0]  # FIG17 as shipped (Bo = 20), run with the limit
    unstable = ["controller.spheres[0].Mo=50", "controller.allow_unstable=true", "loop.duration=1.5"]
    bad = s5.simulate(FIG17, unstable)
    assert np.max(np.linalg.norm(ok.F[:, 0], axis=1)) == pytest.approx(40.0, abs=0.5)
    assert np.max(np.linalg.norm(bad.F[:, 0], axis=1)) > 400.0
    assert bad.summary.fault is None  # no other check catches it
    cfg, _ = load_config(FIG17, [*unstable, *limit])
    s = Session(cfg, progress=False, record=False, fast=True)
    F = []
    s.observer = lambda _st, _ob, out: F.append(np.linalg.norm(out.forces3[0]))
    summary = s.run()
    assert summary.exit_code == 1 and summary.fault.startswith("velocity_limit: joint j")
    assert "acceleration" in summary.fault and "beyond limit 10.0" in summary.fault
    assert len(F) * 1e-3 < 0.3 and max(F) < 400.0  # stopped before the force ran away


# --- Figs. 19/20 ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def fig1920():
    """α = 0 and α = 1 for the configs' 8 s (the posture returns within 6 s after the object is
    removed at 2 s: 0.047 rad of 0.27 still left at 6 s); without the joint impedance 4 s suffice
    (nothing brings the posture back, friction stops the self-motion by 3 s: 0.559 rad at 4 s as
    at 8 s)."""
    return {"alpha0": s5.simulate(FIG19), "alpha1": s5.simulate(FIG20),
            "alpha1_nojoint": s5.simulate(FIG20, ["controller.joint.enabled=false", "loop.duration=4.0"])}


@pytest.mark.slow
def test_fig19_20_posture_returns_with_joint_impedance(fig1920):
    for name in ("alpha0", "alpha1"):
        m = s5.posture_metrics(fig1920[name])
        assert m["joint_disp_at_removal_rad"] > 0.2  # the joint-2 circle moved the arm
        assert m["final_joint_err_rad"] < 0.1 * m["joint_disp_at_removal_rad"]  # 6 s after removal
        assert m["final_ee_err_mm"] < 0.1
    m = s5.posture_metrics(fig1920["alpha1_nojoint"])  # 4 s: friction has stopped the self-motion by then
    assert m["joint_disp_at_removal_rad"] > 0.2
    # no null-space restoring torque: the self-motion stays where friction stopped it
    assert m["final_joint_err_rad"] > 0.9 * m["max_joint_disp_rad"]
    assert m["final_joint_err_rad"] > m["joint_disp_at_removal_rad"]


@pytest.mark.slow
def test_fig19_20_alpha1_moves_ee_less(fig1920):
    d0 = s5.posture_metrics(fig1920["alpha0"])["max_ee_disp_mm"]
    d1 = s5.posture_metrics(fig1920["alpha1"])["max_ee_disp_mm"]
    assert d1 < d0
    # with an exact model Γ is the true null-space projector: α = 1 keeps the EE (almost) still
    # the push lasts until the object is removed at 2 s: the EE's largest motion is inside it
    ex0 = s5.simulate(FIG19, [*EXACT_MODEL, "loop.duration=2.0"])
    ex1 = s5.simulate(FIG20, [*EXACT_MODEL, "loop.duration=2.0"])
    e0 = s5.posture_metrics(ex0)["max_ee_disp_mm"]
    e1 = s5.posture_metrics(ex1)["max_ee_disp_mm"]
    assert e0 > 0.2
    assert e1 < 0.05 * e0
    assert s5.posture_metrics(ex1)["max_joint_disp_rad"] > 0.2  # ... while the posture changes


# --- Fig. 21 -------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def fig21():
    return s5.run_fig21()


def test_fig21_moving_object_is_avoided(fig21):
    """The paper claims for Fig. 21 only that "the posture of the robot changes according to the
    motion of the object" (docs/fig21.md). Made quantitative on the path of the config: the EE
    backs away from the 0.12 m pass (closest centre distance > 0.12 m), the push is the dynamic
    response to the passing object (71.1 mm, against the 40 mm quasi-static estimate
    Ko (r − 0.12)/(Ke + Ko)), the posture changes by > 0.3 rad, and the force never spikes beyond
    twice the quasi-static push (41.5 N measured). Deterministic run: the values are pinned to
    1 %, far below what a change of the law, the gains or the plant moves them by."""
    m, _ = fig21
    assert m["min_object_ee_distance_m"] > 0.12
    assert m["max_ee_disp_mm"] == pytest.approx(71.06, abs=0.7)
    assert m["max_ee_disp_mm"] / 1e3 > 400 * (0.2 - 0.12) / (400 + 400)  # beyond the quasi-static push
    assert m["max_joint_disp_rad"] > 0.3
    assert m["peak_force_N"] == pytest.approx(41.54, abs=0.4)
    assert m["peak_force_N"] < 2.0 * 400 * (0.2 - 0.12)


def test_fig21_tracking_error_is_the_unmodelled_friction(fig21):
    """max |X − X_v| = 5.63 mm (docs/fig21.md). The paper's "< 4 mm" is said of Fig. 17(b)'s step
    responses (tested there), not of Fig. 21, for which it gives no number. The source, by
    tools/fig21_sources.py: the friction the controller's model lacks (Table I's 2.69/1.88/0.063
    N m s/rad) as the posture sweeps, left over by the robust loop's −6 poles — with the friction
    known (the 15 % mass error kept) it is 0.53 mm; camera latency, 2.6 ms control, the 3f3
    estimators and the object's acceleration term change it by < 0.15 mm. Pinned to ±0.05 mm
    (1 %): the run is deterministic, and what the error depends on moves it by far more (robust
    poles at −12 instead of −6: 1.20 mm; the object at half speed: 2.01 mm)."""
    m, _ = fig21
    assert m["max_err_mm"] == pytest.approx(5.63, abs=0.05)
    known = s5.simulate(s5.CONFIG / "fig21_moving_object.yaml", ["robot.model_error.friction=known"])
    err_known = 1e3 * float(np.max(np.linalg.norm(known.e, axis=1)))
    assert err_known == pytest.approx(0.53, abs=0.02)
    assert err_known < 0.1 * m["max_err_mm"]  # the friction is ≥ 90 % of the error
