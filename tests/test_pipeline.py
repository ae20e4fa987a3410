"""The tick pipeline, the closed-loop simulator of the ideal mode, replay pacing, a paced SIGTERM
(issue 10, items 4-6)."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from hal.base import TorqueCommand
from ncic.cli import main
from ncic.config import load_config
from ncic.logs.reader import scan
from ncic.runner import Session
from ncic.trace import simulate

ROOT = Path(__file__).resolve().parents[1]
FIG9 = ROOT / "config" / "paper" / "fig09_step_rotation.yaml"
DEMO = ROOT / "config" / "demo.yaml"
X0 = (1 + np.sqrt(2)) / 5


def _fig9_error(*sets: str, duration: float = 1.0) -> float:
    tr, summary, _ = simulate(FIG9, list(sets), duration=duration)
    assert summary.exit_code == 0
    exact = -0.05 * (1 - (1 + 10 * tr.t) * np.exp(-10 * tr.t))
    return float(np.max(np.abs(tr.X[:, 0] - X0 - exact)))


def test_one_evaluation_integrators_against_the_fig9_closed_form():
    """(17): x(t) = −0.05[1 − (1 + 10t)e^{−10t}]. The cheap integrators evaluate the law once per
    step (the tick's own evaluation) and still solve the algebraic loop exactly: semi-implicit
    Euler is first order (≈ 0.16 mm at 1 kHz), Adams–Bashforth 2 second order (≈ 2.5 µm, within
    the 0.1 mm goal); halving the step halves the Euler error."""
    e_ab2 = _fig9_error("backend.integrator=ab2")
    e_eul = _fig9_error("backend.integrator=euler")
    e_eul2 = _fig9_error("backend.integrator=euler", "loop.rate_hz=2000")
    assert e_ab2 < 1e-5
    assert 5e-5 < e_eul < 5e-4
    assert e_eul2 / e_eul == pytest.approx(0.5, rel=0.1)  # first order in the step


def test_the_law_is_evaluated_once_per_step_with_ab2():
    cfg, _ = load_config(FIG9, ["backend.integrator=ab2"])
    s = Session(cfg, progress=False, record=False, fast=True, duration=0.05)
    calls = []
    policy = s.controller.policy
    s.controller.policy = lambda *a, **k: calls.append(1) or policy(*a, **k)
    assert s.run().exit_code == 0
    assert calls == []  # the tick's own affine torque is the only law evaluation


def _applied_torques(sets: list[str], duration: float) -> tuple[np.ndarray, np.ndarray]:
    """Per tick: the torque the plant really got at the tick's state, τ = M(q) θ̈ + h(q, θ̇) with
    θ̈ the integrator's first-stage acceleration, and the law's unfiltered torque at θ̈ = 0."""
    cfg, _ = load_config(FIG9, sets)
    s = Session(cfg, progress=False, record=False, fast=True, duration=duration)
    be, applied, unfiltered = s.backend, [], []

    def obs(state, objects, out):
        M, h, *_ = be._ee_terms(np.asarray(state.q), np.asarray(state.dq))
        applied.append(M @ be.plant.last_qdd + h)
        unfiltered.append(s.controller.affine.tau.copy())

    s.observer = obs
    summary = s.run()
    assert summary.exit_code == 0, summary.fault
    return np.array(applied), np.array(unfiltered)


def test_saturation_applies_in_ideal_mode():
    """tau_max below what the Fig. 9 step asks for: the torque the plant receives (inside the
    integrator, where the law is affine in θ̈) never exceeds tau_max, and a clamped joint gets
    exactly ±tau_max (its θ̈ and F_ext sensitivities zeroed). Before, only the θ̈ = 0 part was
    clipped and the sensitivity terms added to it inside the integrator: a saturated joint got
    0.044 N m here, not the saturation's 0.05."""
    tau_max = 0.05
    applied, unfiltered = _applied_torques([f"safety.tau_max=[{tau_max}, {tau_max}, {tau_max}, {tau_max}]"], 0.2)
    assert np.max(np.abs(unfiltered)) > 2 * tau_max  # the law asks for more
    assert np.max(np.abs(applied)) <= tau_max * (1 + 1e-9)
    clamped = np.abs(unfiltered) > tau_max
    assert clamped.any()
    np.testing.assert_allclose(np.abs(applied[clamped]), tau_max, rtol=1e-9)


def test_rate_limit_applies_in_ideal_mode():
    """With safety.tau_rate_max the plant's torque changes by at most tau_rate_max·dt per tick on
    the joints the limiter holds; the logged torque is what the plant got there."""
    rate, dt = 5.0, 1e-3
    cfg, _ = load_config(FIG9, [f"safety.tau_rate_max=[{rate}, {rate}, {rate}, {rate}]"])
    s = Session(cfg, progress=False, record=False, fast=True, duration=0.2)
    be, rows = s.backend, []

    def on_compute(fr):
        rows.append((fr.tau.copy(), s.pipeline.safety.rate_limited.copy(), fr.q.copy(), fr.dq.copy()))

    applied = []

    def obs(state, objects, out):
        M, h, *_ = be._ee_terms(np.asarray(state.q), np.asarray(state.dq))
        applied.append(M @ be.plant.last_qdd + h)

    s.on_compute, s.observer = on_compute, obs
    assert s.run().exit_code == 0
    tau = np.array([r[0] for r in rows])
    limited = np.array([r[1] for r in rows])
    applied = np.array(applied)
    assert limited.sum() > 10  # the limiter acted
    np.testing.assert_allclose(applied[limited], tau[limited], atol=1e-9)
    assert np.max(np.abs(np.diff(tau, axis=0))) <= rate * dt * (1 + 1e-9)


def test_torque_command_is_a_torque():
    assert list(TorqueCommand.__dataclass_fields__) == ["tau"]


# --- replay pacing ----------------------------------------------------------------------------
REPLAY_BASE = ["--set", "controller.acceleration=measured", "--set",
               "controller.spheres=[{name: ee, at: end_effector, radius: 0.1, Mo: 0.5, Bo: 40, Ko: 200}]"]


@pytest.fixture(scope="module")
def small_log(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("pace") / "run.mcap"
    assert main(["run", str(DEMO), "--fast", "--quiet", "--duration", "0.3", "--out", str(out), *REPLAY_BASE]) == 0
    return out


def test_replay_is_fast_by_default_and_paced_on_request(small_log, tmp_path, capsys):
    assert main(["replay", str(small_log), "--quiet", "--out", str(tmp_path / "fast.mcap")]) == 0
    out = capsys.readouterr().out
    assert "--fast: not paced" in out and "identical" in out
    t0 = time.monotonic()
    assert main(["replay", str(small_log), "--quiet", "--paced", "--out", str(tmp_path / "paced.mcap")]) == 0
    wall = time.monotonic() - t0
    out = capsys.readouterr().out
    assert re.search(r"lateness p50 [\d.]+ us, p99 [\d.]+ us", out) and "identical" in out
    assert wall >= 0.3  # 0.3 s of controller time in wall-clock time


# --- a paced run stopped by SIGTERM -----------------------------------------------------------
def _ncic() -> list[str]:
    exe = Path(sys.executable).with_name("ncic")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "ncic"]


@pytest.mark.slow
def test_sigterm_on_the_paced_demo_exits_0_with_a_complete_log(tmp_path):
    """``ncic run config/demo.yaml --duration 30`` (paced, recording on), SIGTERM 0.5 s after its
    first status line (when is immaterial: any tick of a running loop; 4 s in the issue's check):
    a ``stop`` event naming SIGTERM, the safe stop (drives disabled), exit 0 and a log
    that ``ncic log check`` passes. The demo's law with the one-evaluation integrator at 200 Hz,
    so that the numpy law keeps its deadlines on a loaded 2-core machine."""
    log = tmp_path / "demo.mcap"
    p = subprocess.Popen(_ncic() + ["run", str(DEMO), "--duration", "30", "--out", str(log),
                                    "--set", "backend.integrator=ab2", "--set", "loop.rate_hz=200"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    err: list[str] = []
    running = threading.Event()

    def pump():
        for line in p.stderr:
            err.append(line)
            if re.match(r"t=\s*[\d.]+ s\s+rate", line):
                running.set()

    threading.Thread(target=pump, daemon=True).start()
    try:
        assert running.wait(60), "no status line: " + "".join(err)
        time.sleep(0.5)  # the loop is running (the first status line is a second of wall time in)
        p.send_signal(signal.SIGTERM)
        out, _ = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, out + "".join(err)
    assert "stopped by SIGTERM" in out and "FAULT" not in out
    assert re.search(r"compute p50 [\d.]+ us, p99 [\d.]+ us", out)
    ev = [m for _, _, m in scan(log).decoded("/events")]
    kinds = [e["kind"] for e in ev]
    assert kinds[0] == "start" and "fault" not in kinds
    stop = next(e for e in ev if e["kind"] == "stop")
    # mid-run: after the loop's start, long before its 30 s end (controller time is less than the
    # wall time since the start by the deadlines a loaded machine made the loop skip: 0.5 s in CI)
    assert stop["reason"] == "stopped by SIGTERM" and 0.0 < stop["t"] < 10.0
    assert kinds[-2:] == ["disabled", "stop"]
    assert main(["log", "check", str(log)]) == 0  # in-process: the same command without a second start-up


@pytest.mark.parametrize("rate, elapsed", [(None, 1e-3), (50.0, 1e-3), (50.0, 5e-4)])
def test_stage_filter_is_the_safety_filter_relative_to_a_previous_command(rate, elapsed):
    """The integrator-stage filter (fast path: saturation alone outside every soft band) equals
    SafetyLayer.filter_torque at period ``elapsed`` started from the same previous command, on
    random states inside and outside the soft bands, and marks exactly the rate-limited or
    saturated joints."""
    from ncic.closed_loop import StageFilter
    from ncic.safety import SafetyLayer, SafetyLimits

    m = 4
    lim = SafetyLimits(tau_max=np.full(m, 2.0), q_lower=np.full(m, -1.0), q_upper=np.full(m, 1.0),
                       dq_max=np.full(m, 10.0), tau_rate_max=None if rate is None else np.full(m, rate),
                       soft_zone=0.2, soft_damping=3.0, ddq_max=None, object_timeout_s=0.2, fade_s=0.2,
                       manipulability_min=0.0)
    sf = StageFilter(lim, 1e-3, np.full(m, np.inf))
    ref = SafetyLayer(lim, elapsed)
    rng = np.random.default_rng(1)
    seen_band = seen_clamp = 0
    for _ in range(200):
        prev = rng.uniform(-2, 2, m)
        tau, q, v = rng.uniform(-3, 3, m), rng.uniform(-0.99, 0.99, m), rng.uniform(-2, 2, m)
        got, clamped = sf(tau, q, v, prev, elapsed)
        ref.reset(prev)
        want = ref.filter_torque(tau, q, v)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(np.zeros(m, bool) if clamped is None else clamped,
                                      ref.saturated | ref.rate_limited)
        seen_band += bool(np.any(np.abs(q) > 0.8))
        seen_clamp += clamped is not None and bool(clamped.any())
    assert seen_band > 10 and seen_clamp > 10


def _filtered_run(monkeypatch, path: Path, sets: list[str], fused: bool) -> list[tuple]:
    from ncic.tick import TickPipeline

    if not fused:
        monkeypatch.setattr(TickPipeline, "_enable_fused", lambda self: None)
    cfg, _ = load_config(path, sets)
    s = Session(cfg, progress=False, record=False, fast=True, duration=0.2)
    rows = []

    def on_compute(fr):
        sf = s.pipeline.safety
        rows.append((fr.tau.copy(), sf.saturated.copy(), sf.rate_limited.copy(), sf.saturation_ticks.copy(),
                     s.controller.filtered))

    s.on_compute = on_compute
    assert s.run().exit_code == 0
    monkeypatch.undo()
    return rows


@pytest.mark.parametrize("path, sets", [
    (FIG9, ["safety.tau_rate_max=[5, 5, 5, 5]", "safety.tau_max=[0.05, 0.05, 0.05, 0.05]"]),
    (DEMO, []),
])
def test_the_filter_inside_the_kernel_call_is_filter_torque(monkeypatch, path, sets):
    """The safety filter run compiled right after the controller's kernel (Controller.step's filter_addr)
    gives bit for bit the torque, flags and counts of the separate ``filter_torque`` call."""
    fused = _filtered_run(monkeypatch, path, sets, True)
    plain = _filtered_run(monkeypatch, path, sets, False)
    assert len(fused) == len(plain) > 100
    assert sum(r[4] for r in fused) > 0.9 * len(fused) and not any(r[4] for r in plain)
    for a, b in zip(fused, plain):
        for x, y in zip(a[:4], b[:4]):
            np.testing.assert_array_equal(x, y)
