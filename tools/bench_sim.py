#!/usr/bin/env python
"""Closed-loop simulation benchmarks (``sim.*`` of ``tools/bench.py``), and where their time goes.

    python tools/bench_sim.py [--quick] [--only fig11,fig11_fast,panda] [--json FILE]

Each case runs a config through :class:`ncic.runner.Session` with ``fast=True`` (the same tick
pipeline as ``ncic run --fast``):

* ``rtf`` — simulated s per wall s of the run's loop (``RunSummary.loop_wall_time``: its ticks,
  the safe stop's included) with the default MCAP recorder on; ``rtf_no_record`` off. The run's
  fixed costs are reported beside it, not in it: ``setup_s`` (session built → first tick: the
  compiled kernels' load, the recorder's writer process start) and ``finish_s`` (last tick →
  closed: the writer's final flush), and ``rtf_total`` = sim s / (all of it);
* ``step_us`` — wall µs per simulated step of the loop without recording (one control tick plus
  one closed-loop integration step);
* ``floor_us`` — the bare Pinocchio calls one simulated step needs, timed call by call on the
  run's own states: per integrator stage the law's (``computeAllTerms``,
  ``forwardKinematics(q, v, 0)``, ``updateFramePlacements``, one ``getFrameJacobian`` and one
  ``getFrameClassicalAcceleration`` per distinct point frame) plus the plant's
  (``computeAllTerms``, and the end-effector frame terms only with a contact surface), times the
  integrator's stages (4 for ``rk4``, 1 for ``euler`` / ``ab2``); ``ratio`` = step / floor;
* ``profile`` — µs per step spent in each part (timers around the pipeline's calls): the
  tick's law (``Controller.loop_step``), the law inside the integrator (``ClosedLoopSim._law_at``), the
  plant side (model pass and algebraic-loop solve), and the rest (safety, bookkeeping, loop);
* ``fig11_fast`` — Fig. 11 with ``backend.integrator`` = ``ab2`` (one law evaluation per
  step, the algebraic loop solved exactly), with ``fig9_error_m``: its max deviation from the
  Fig. 9 closed form x(t) = −0.05 [1 − (1 + 10 t) e^{−10 t}] (goal ≤ 0.1 mm) and the same for
  ``euler``.
"""

from __future__ import annotations

import argparse
import copy
import gc
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parent.parent
CASES = {"fig11": ("config/paper/fig11a_alpha1.yaml", {}),
         "fig11_fast": ("config/paper/fig11a_alpha1.yaml", {"integrator": "ab2"}),
         "panda": ("config/panda_demo.yaml", {})}
STAGES = {"rk4": 4, "euler": 1, "ab2": 1}
TARGETS = {"sim.fig11.rtf_no_record": ">= 15", "sim.fig11.rtf": ">= 12", "sim.fig11.ratio": "<= 1.5",
           "sim.fig11_fast.rtf": ">= 50", "sim.fig11_fast.fig9_error_m": "<= 1e-4"}


def _raw(case: str) -> dict:
    path, backend = CASES[case]
    raw = yaml.safe_load((ROOT / path).read_text())
    raw["backend"] = {**(raw.get("backend") or {"kind": "sim"}), **backend}
    return raw


def _session(raw: dict, duration: float, record: bool = False, out: str | None = None):
    from ncic.config import parse
    from ncic.runner import Session

    return Session(parse(copy.deepcopy(raw)), progress=False, record=record, out=out, fast=True, duration=duration)


class _Timer:
    """Accumulated wall time of calls to one function (a wrapper set on an instance)."""

    def __init__(self, fn):
        self.fn, self.ns, self.calls = fn, 0, 0

    def __getattr__(self, name):  # (a compiled function's own attributes: signatures, ...)
        return getattr(self.fn, name)

    def __call__(self, *a, **k):
        t0 = time.perf_counter_ns()
        try:
            return self.fn(*a, **k)
        finally:
            self.ns += time.perf_counter_ns() - t0
            self.calls += 1


def profile_run(raw: dict, duration: float) -> tuple[dict, list[tuple[np.ndarray, np.ndarray]]]:
    """µs per simulated step in each part of a no-record run of the lean tick (ncic.sim_tick), and
    a sample of its states.

    Timers wrap the parts where the lean tick calls them: its Pinocchio calls
    (``computeAllTerms``, ``computeJointJacobiansTimeVariation``), the compiled tick
    (``cl_tick``: objects, law, filter, first stage, record), RK4's other stages (``cl_law_stage``)
    and the record stage after them (``cl_record``); the rest is the Python around them and the
    loop. The states come from a second run with an observer (which takes the pipeline's stages:
    the same states, bit for bit, tests/test_sim_tick.py)."""
    import ncic.sim_kernel as sk
    import ncic.sim_tick as st

    timers = {"pinocchio": [_Timer(st._cat), _Timer(st._jjtv)], "compiled_tick": [_Timer(sk.cl_tick)],
              "compiled_stages": [_Timer(sk.cl_law_stage)], "compiled_record": [_Timer(sk.cl_record)]}
    saved = (st._cat, st._jjtv, sk.cl_tick, sk.cl_law_stage, sk.cl_record)
    st._cat, st._jjtv = timers["pinocchio"]
    sk.cl_tick, sk.cl_law_stage, sk.cl_record = (timers[k][0] for k in ("compiled_tick", "compiled_stages",
                                                                         "compiled_record"))
    gc.collect()
    try:
        s = _session(raw, duration)
        r = s.run()
    finally:
        st._cat, st._jjtv, sk.cl_tick, sk.cl_law_stage, sk.cl_record = saved
    n = max(r.ticks, 1)
    prof = {name: sum(tm.ns for tm in tms) / 1e3 / n for name, tms in timers.items()}
    prof["calls_per_step"] = {name: sum(tm.calls for tm in tms) / n for name, tms in timers.items()}
    step_us = 1e6 * r.loop_wall_time / n
    prof["step_us_timed"] = step_us
    prof["rest_us"] = step_us - sum(v for k, v in prof.items() if k in timers)
    prof["lean_ticks"] = _lean_ticks(s)
    states: list[tuple[np.ndarray, np.ndarray]] = []
    s = _session(raw, duration)
    s.observer = lambda st_, _o, _out: states.append((np.array(st_.q), np.array(st_.dq)))
    s.run()
    return prof, states[:: max(1, len(states) // 300)]


def floor_us(session, states: list[tuple[np.ndarray, np.ndarray]], stages: int, reps: int = 3) -> dict:
    """The bare Pinocchio calls of one simulated step on ``states`` (median per step, µs)."""
    import pinocchio as pin

    lwa = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
    rm = session.controller.model
    lm, ld = rm.model, rm.model.createData()
    frames = list(dict.fromkeys([rm.ee_frame, *rm.point_frames]))
    dyn = session.backend.dynamics
    pm, pd = dyn.model, dyn.model.createData()
    zero = np.zeros(lm.nv)
    contact = dyn.contact

    def law(q, v):
        pin.computeAllTerms(lm, ld, q, v)
        pin.forwardKinematics(lm, ld, q, v, zero)
        pin.updateFramePlacements(lm, ld)
        for f in frames:
            pin.getFrameJacobian(lm, ld, f, lwa)
            pin.getFrameClassicalAcceleration(lm, ld, f, lwa)

    def plant(q, v):
        pin.computeAllTerms(pm, pd, q, v)
        if contact:
            pin.forwardKinematics(pm, pd, q, v, zero)
            pin.updateFramePlacements(pm, pd)
            pin.getFrameJacobian(pm, pd, dyn.ee, lwa)
            pin.getFrameClassicalAcceleration(pm, pd, dyn.ee, lwa)

    pc = time.perf_counter_ns
    L, P = [], []
    for _ in range(reps):
        for q, v in states:
            a = pc()
            law(q, v)
            b = pc()
            plant(q, v)
            c = pc()
            L.append(b - a)
            P.append(c - b)
    law_us, plant_us = float(np.median(L)) / 1e3, float(np.median(P)) / 1e3
    return {"floor_us": stages * (law_us + plant_us), "law_floor_us": law_us, "plant_floor_us": plant_us,
            "stages": stages}


def fig9_error(integrator: str) -> float:
    """Max |x − x_closed_form| of Fig. 9 (φ = 0, 1 s) with ``backend.integrator``."""
    from ncic.trace import simulate

    tr, _, _ = simulate(ROOT / "config/paper/fig09_step_rotation.yaml", [f"backend.integrator={integrator}"],
                        duration=1.0)
    x = tr.X[:, 0] - tr.X[0, 0]
    exact = -0.05 * (1 - (1 + 10 * tr.t) * np.exp(-10 * tr.t))
    return float(np.max(np.abs(x - exact)))


def _lean_ticks(session) -> int:
    """Ticks the lean simulated tick ran (ncic.sim_tick; 0: every tick took the pipeline's stages)."""
    lean = getattr(session.pipeline, "_lean", None)
    return 0 if lean is None else int(lean.count)


def bench_sim(name: str, quick: bool) -> dict:
    raw = _raw(name)
    duration = 0.5 if quick else float(raw.get("loop", {}).get("duration", 3.0))
    integ = raw["backend"].get("integrator", "rk4")
    out: dict = {"config": CASES[name][0], "integrator": integ, "sim_s": duration}
    with tempfile.TemporaryDirectory() as d:
        path = str(Path(d) / f"{name}.mcap")
        gc.collect()
        s = _session(raw, duration, record=True, out=path)
        r = s.run()
        out.update(rtf=r.sim_time / r.loop_wall_time, rtf_total=r.sim_time / r.wall_time, wall_s=r.wall_time,
                   loop_s=r.loop_wall_time, setup_finish_s=r.wall_time - r.loop_wall_time,
                   mcap_mb=os.path.getsize(path) / 1e6, recorder=s.run_settings.record.mode,
                   dropped=r.recorder_dropped, fault=r.fault, lean_ticks=_lean_ticks(s))
    gc.collect()
    s = _session(raw, duration)
    r = s.run()
    out.update(rtf_no_record=r.sim_time / r.loop_wall_time, rtf_total_no_record=r.sim_time / r.wall_time,
               wall_s_no_record=r.wall_time, ticks=r.ticks, lean_ticks_no_record=_lean_ticks(s))
    prof, states = profile_run(raw, min(duration, 1.0))
    fl = floor_us(_session(raw, 0.001), states, STAGES[integ])
    step = 1e6 / out["rtf_no_record"] / float(raw.get("loop", {}).get("rate_hz", 1000.0))
    out.update(step_us=step, **fl, ratio=step / fl["floor_us"], profile=prof)
    if integ != "rk4":
        out["fig9_error_m"] = fig9_error(integ)
        out["fig9_error_euler_m"] = fig9_error("euler") if integ != "euler" else out["fig9_error_m"]
    return out


def target_rows(sims: dict) -> list[dict]:
    rows = []
    for key, goal in TARGETS.items():
        _, case, field = key.split(".")
        v = sims.get(case, {}).get(field)
        if v is not None:
            rows.append({"name": key, "value": float(v), "target": goal})
    return rows


def lines(sims: dict) -> list[str]:
    L = []
    for case, r in sims.items():
        if "error" in r:
            L.append(f"sim.{case:<10} ERROR {r['error']}")
            continue
        L.append(f"sim.{case:<10} rtf {r['rtf']:7.1f} x (record, {r['recorder']}), {r['rtf_no_record']:7.1f} x "
                 f"(no record) in the loop; with set-up and finish {r['rtf_total']:.1f} x / "
                 f"{r['rtf_total_no_record']:.1f} x ({r['setup_finish_s']:.2f} s fixed, recording); lean ticks "
                 f"{r['lean_ticks_no_record']}/{r['ticks']}; dropped {r['dropped']}")
        L.append(f"{'':15}step {r['step_us']:.1f} µs vs Pinocchio floor {r['floor_us']:.1f} µs "
                 f"({r['stages']} x ({r['law_floor_us']:.1f} law + {r['plant_floor_us']:.1f} plant)): ratio "
                 f"{r['ratio']:.1f}  [{r['sim_s']:g} s sim, {r['config']}, {r['integrator']}]")
        p = r["profile"]
        L.append(f"{'':15}per step (lean tick, timers on): Pinocchio {p['pinocchio']:.1f} µs "
                 f"({p['calls_per_step']['pinocchio']:.0f} calls), compiled tick {p['compiled_tick']:.1f} µs, "
                 f"RK4 stages {p['compiled_stages']:.1f} µs ({p['calls_per_step']['compiled_stages']:.0f} calls), "
                 f"record {p['compiled_record']:.1f} µs, rest {p['rest_us']:.1f} µs (Python around them, the loop)")
        if "fig9_error_m" in r:
            L.append(f"{'':15}Fig. 9 max |x - closed form|: {r['fig9_error_m']:.2e} m ({r['integrator']}), "
                     f"{r['fig9_error_euler_m']:.2e} m (euler)")
    return L


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--only", default=",".join(CASES), help="comma-separated cases: " + ", ".join(CASES))
    ap.add_argument("--json", metavar="FILE")
    a = ap.parse_args(argv)
    sims = {}
    for case in [c.strip() for c in a.only.split(",") if c.strip()]:
        print(f"bench_sim: {case} ...", file=sys.stderr, flush=True)
        sims[case] = bench_sim(case, a.quick)
    print("\n".join(lines(sims)))
    for row in target_rows(sims):
        print(f"{row['name']:<36} {row['value']:>10.3g} {row['target']:>8}")
    if a.json:
        Path(a.json).write_text(json.dumps(sims, indent=2, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
