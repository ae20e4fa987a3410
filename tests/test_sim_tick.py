"""The lean simulated tick (ncic.sim_tick) is the pipeline's tick: same bits, same log, same faults.

Every run here goes twice through ``ncic.runner.Session`` (``--fast``, recording on): once with
the lean tick bound (the default for a simulated ideal-mode run) and once with
``TickPipeline.lean_allowed = False`` (every tick through the pipeline's stages). The two must
agree exactly — the plant's final state, the run summary and every message of every topic in
the MCAP log — for each integrator, and on the ticks the lean tick hands back to the pipeline
(a stop request, a state-check fault, objects that are out of view, a law that fails).
"""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import yaml

from ncic.config import parse
from ncic.logs.reader import scan
from ncic.runner import Session
from ncic.tick import TickPipeline

ROOT = Path(__file__).resolve().parent.parent
FIG11 = yaml.safe_load((ROOT / "config/paper/fig11a_alpha1.yaml").read_text())


def _raw(integrator: str | None = None, **loop) -> dict:
    raw = copy.deepcopy(FIG11)
    if integrator is not None:
        raw["backend"] = {"kind": "sim", "integrator": integrator}
    raw["loop"] = {**raw["loop"], **loop}
    return raw


def _run(raw: dict, lean: bool, tmp: Path, duration: float, stop_at: float | None = None):
    """One --fast recorded run; ``stop_at``: a stop request (what the first SIGTERM sets) from the
    read-stage hook of the first tick at or after that time."""
    old_allowed, old_start = TickPipeline.lean_allowed, TickPipeline.start
    TickPipeline.lean_allowed = lean

    def start(pipe, *a, **k):
        old_start(pipe, *a, **k)
        hook, status = pipe.on_read, pipe.status

        def on_read(t):
            hook(t)
            if t >= stop_at and not status.signals:
                status.signals = 1
                status.stop_reason = "stopped by SIGTERM"
        pipe.on_read = on_read

    if stop_at is not None:
        TickPipeline.start = start
    try:
        out = tmp / f"{'lean' if lean else 'stages'}.mcap"
        s = Session(parse(copy.deepcopy(raw)), progress=False, record=True, out=str(out), fast=True,
                    duration=duration)
        r = s.run()
    finally:
        TickPipeline.lean_allowed, TickPipeline.start = old_allowed, old_start
    return s, r, out


def _messages(path: Path) -> dict[str, list]:
    """Every topic's decoded messages; /events without the wall-clock stamp its entries carry."""
    out: dict[str, list] = {}
    for topic, _ns, msg in scan(path).decoded():
        if topic == "/events" and isinstance(msg, dict):
            msg = {k: v for k, v in msg.items() if k not in ("wall_time", "wall")}
        out.setdefault(topic, []).append(msg)
    return out


def _same_run(tmp: Path, raw: dict, duration: float, stop_at: float | None = None):
    sl, rl, pl = _run(raw, True, tmp, duration, stop_at)
    sg, rg, pg = _run(raw, False, tmp, duration, stop_at)
    assert sl.pipeline._lean is not None and sg.pipeline._lean is None
    assert np.array_equal(sl.backend.plant.q, sg.backend.plant.q)
    assert np.array_equal(sl.backend.plant.v, sg.backend.plant.v)
    for f in ("ticks", "sim_time", "min_object_distance", "max_ee_deviation", "max_joint_deviation",
              "peak_virtual_force", "fault", "stop_reason", "exit_code", "recorder_dropped"):
        assert getattr(rl, f) == getattr(rg, f), f
    ml, mg = _messages(pl), _messages(pg)
    assert ml.keys() == mg.keys()
    for topic in mg:
        assert ml[topic] == mg[topic], topic
    return sl, rl


@pytest.mark.parametrize("integrator", ["rk4", "ab2", "euler"])
def test_lean_tick_equals_the_pipeline(tmp_path, integrator):
    """Fig. 11(a) for 1.8 s (the object enters the spheres at 1.65 s, their forces peak at 1.73 s):
    the lean run equals the staged one bit for bit, and the lean tick ran every tick."""
    s, r = _same_run(tmp_path, _raw(integrator), 1.8)
    assert r.exit_code == 0 and max(r.peak_virtual_force.values()) > 1.0
    assert s.pipeline._lean.count == r.ticks


def test_lean_tick_hands_over_a_state_fault(tmp_path):
    """Joint limits 0.2 rad either side of the start: the arm's evasion (Fig. 11(a) turns its
    joints by up to 1.1 rad from 1.65 s on) crosses one, the state check fails inside the lean
    tick's compiled call, nothing advanced, and the pipeline names the ``joint_limit`` fault and
    runs the safe stop — the same log either way."""
    raw = _raw("ab2")
    q0 = np.asarray(FIG11["robot"]["q0"])
    raw["safety"] = {"q_lower": (q0 - 0.2).tolist(), "q_upper": (q0 + 0.2).tolist(), "soft_zone": 0.0}
    s, r = _same_run(tmp_path, raw, 2.2)
    assert r.fault is not None and "joint_limit" in r.fault and r.exit_code == 1
    assert 0 < s.pipeline._lean.count < r.ticks


def test_lean_tick_hands_over_objects_out_of_view(tmp_path):
    """The object appears at 1.2 s and leaves at 1.7 s, while the spheres push on it: while no
    point is valid the compiled call returns the dropout code and the pipeline holds the last
    valid frame (the forces fade out); the two runs agree, and the lean tick ran exactly the
    ticks with the object in view."""
    raw = _raw("rk4")
    raw["objects"][0]["appear"] = 1.2
    raw["objects"][0]["disappear"] = 1.7
    s, r = _same_run(tmp_path, raw, 1.8)
    assert s.pipeline._lean.count == 500 and r.ticks == 1800
    assert max(r.peak_virtual_force.values()) > 1.0


def test_lean_tick_hands_over_a_stop_request(tmp_path):
    """A stop request (what the first SIGTERM sets) at t = 0.5 s: the pipeline runs the safe stop
    from that tick on; the same log either way."""
    s, r = _same_run(tmp_path, _raw("ab2"), 1.0, stop_at=0.5)
    assert r.stop_reason == "stopped by SIGTERM" and r.exit_code == 0
    assert s.pipeline._lean.count == 500


@pytest.mark.parametrize("config", ["config/paper/fig11a_alpha1.yaml", "config/panda_demo.yaml"])
def test_a_trace_from_the_lean_tick_equals_the_pipelines(config):
    """ncic.trace.simulate takes its rows from the lean tick (the observer's ``lean`` hook, no
    frame): every array of the trace equals the staged run's, bit for bit."""
    from ncic.trace import simulate

    old = TickPipeline.lean_allowed
    try:
        TickPipeline.lean_allowed = False
        staged, rs, _ = simulate(ROOT / config, duration=1.8)
        TickPipeline.lean_allowed = True
        lean, rl, s = simulate(ROOT / config, duration=1.8)
    finally:
        TickPipeline.lean_allowed = old
    assert s.pipeline._lean is not None and s.pipeline._lean.count == rl.ticks == rs.ticks
    for name in ("t", "q", "dq", "tau", "X", "Xd", "Xdot", "C", "F", "active", "f_ext", "objects", "Mo"):
        assert np.array_equal(getattr(lean, name), getattr(staged, name)), name
    assert np.abs(lean.F).max() > 1.0  # the spheres pushed in this window


def test_lean_tick_with_decimated_rows(tmp_path):
    """``record.decimate: 2``: the lean run's log equals the staged one's, and /scene (derived by
    the writer from every lcm(2, 33)/2-th row) comes at the ticks k with k % 2 == 0 and
    k % 33 == 0 — every 66 ms, as the pipeline's own scene stage has them — with /tf at the same
    ticks and one /joint_state per second tick."""
    raw = _raw("ab2")
    raw["record"] = {"decimate": 2}
    s, r = _same_run(tmp_path, raw, 1.0)
    msgs = _messages(tmp_path / "lean.mcap")
    want = [k for k in range(r.ticks) if k % 2 == 0 and k % 33 == 0]
    assert want[:3] == [0, 66, 132]
    scene_t = [round(1000 * (m["entities"][0]["timestamp"]["sec"] + m["entities"][0]["timestamp"]["nsec"] * 1e-9))
               for m in msgs["/scene"]]
    tf_t = [round(1000 * (m["transforms"][0]["timestamp"]["sec"] + m["transforms"][0]["timestamp"]["nsec"] * 1e-9))
            for m in msgs["/tf"]]
    assert scene_t == want and tf_t == want
    assert len(msgs["/joint_state"]) == len(range(0, r.ticks, 2))


def test_a_step_replaced_before_the_start_takes_every_tick_off_the_lean_path(tmp_path, monkeypatch):
    """A test or tool that wraps ``Controller.step`` before the run starts sees every control
    tick: the lean tick (and the pipeline's compiled call) decline a replaced step, judged against
    Controller's own step as defined (``ncic.controller.OWN_STEP``), not the one at the start."""
    from ncic.controller import Controller

    real, calls = Controller.step, []

    def step(self, *a, **k):
        calls.append(a[0].t)
        return real(self, *a, **k)

    monkeypatch.setattr(Controller, "step", step)
    s = Session(parse(_raw("rk4")), progress=False, record=False, fast=True, duration=0.1)
    r = s.run()
    assert r.exit_code == 0 and r.ticks == 100
    assert s.pipeline._lean is not None and s.pipeline._lean.count == 0
    assert len(calls) == r.ticks
