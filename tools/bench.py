#!/usr/bin/env python
"""One-command benchmark: where ncic stands against its performance targets (issue 7).

    python tools/bench.py [--quick] [--only PATTERN[,PATTERN...]] [--json FILE] [--profile CASE]

Measured side by side in one process (medians and p99 over per-call samples, µs):

* ``tick.<case>``: ``tick_us`` — one full control tick without I/O, the runner's own
  :meth:`ncic.tick.TickPipeline.compute`: state check → fade → estimators → the two Pinocchio
  calls → law → ``safety.filter_torque``, all after the Pinocchio calls in one compiled call
  (:func:`ncic.kernel_loop.tick_loop`; with the joint FIR, its check-and-FIR half before them,
  :func:`ncic.kernel_loop.tick_pre`); ``floor_us`` — **the bare Pinocchio calls the tick makes**:
  ``computeAllTerms`` + ``computeJointJacobiansTimeVariation`` on the same (q, v), on a Data of
  their own, timed call-by-call interleaved with the tick; ``ratio`` = median tick / median
  floor; ``p99_over_median`` = tick p99 / tick median. ``floor_frames_us`` — the previous
  (per-frame) floor, kept for comparison: ``computeAllTerms`` + ``forwardKinematics(q, v, 0)`` +
  ``updateFramePlacements`` + one ``getFrameJacobian`` and one ``getFrameClassicalAcceleration``
  per distinct point frame (what a tick that asks Pinocchio for every point would pay);
  ``ratio_frames`` = median tick / that. ``policy_us``: the ideal-mode law with sensitivities
  (:meth:`Controller.policy`, what the simulator calls per RK4 stage).
* ``tick.scaling``: Panda, translation task, 1, 8, 32 and 64 spheres along the arm, half of them
  with the object inside: ``tick.scaling.<k>.tick_us`` (median), the floor, and the fitted cost
  per active sphere (least squares of the tick against the number of active spheres), next to
  the fitted per-frame cost Pinocchio itself would add (``floor_frames_us`` slope).
  States come from a short real run of the case with its object inside a sphere; every timed
  call advances ``state.t`` by the control period so :meth:`Controller.step` really recomputes
  (checked: ``recomputed`` must be 1.0), and the object stamp by the estimator period so the
  object filters see uniform samples.
* ``sim.<case>``: closed-loop simulation through :class:`ncic.runner.Session` with
  ``fast=True``, see ``tools/bench_sim.py`` (``rtf`` with recording, ``rtf_no_record``,
  ``step_us`` / ``floor_us`` / ``ratio``, a profile per step; ``sim.fig11`` also runs
  ``sim.fig11_fast``, the cheaper integrator, with its Fig. 9 error).
* ``startup``: ``ncic run config/demo.yaml`` in a subprocess: process spawn → first control
  tick (``startup_s``), the import time, and the total wall time of a 1 ms run.
* ``soak``: resident memory (VmRSS) of a ``--fast`` recorded run of ``config/demo.yaml`` at
  1 and 10 simulated minutes (``--quick``: 10 s and 30 s), in a subprocess.
* ``loop``, ``record``, ``can``: ``tools/bench_loop.py``, ``tools/bench_record.py``,
  ``tools/bench_can.py`` run as subprocesses, their JSON collected.
* ``machine`` (before the tick cases): the periodic stall a busy loop sees (:func:`machine_stalls`,
  this VM's timer tick: ≈ 8 µs every ≈ 0.9 ms), which sets the p99 of any tick longer than
  ≈ 9 µs.

Targets (printed with pass/miss): every ``tick.*.ratio`` ≤ 3 and ``tick.*.p99_over_median`` ≤ 2;
``tick.scaling.us_per_active_sphere`` ≤ 0.5; ``sim.fig11.rtf`` ≥ 50 with recording on;
``startup_s`` ≤ 1.5; soak growth ≤ 1 MB between the two samples.
"""

from __future__ import annotations

import argparse
import copy
import cProfile
import fnmatch
import gc
import io
import json
import os
import platform
import pstats
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable
sys.path.insert(0, str(Path(__file__).resolve().parent))  # tools/bench_sim.py

TICK_CASES = ("planar4_1sphere", "planar4_8spheres", "dd3_robust_2spheres", "panda_translation_8spheres",
              "panda_pose_8spheres")
SIM_CASES = {"fig11": "config/paper/fig11a_alpha1.yaml", "panda": "config/panda_demo.yaml"}
# name -> (description, comparison, threshold); value looked up by _target_values
TARGETS = {"tick_ratio": "<= 3", "tick_p99": "<= 2", "tick_per_sphere": "<= 0.5",
           "startup_s": "<= 1.5", "cold_start_s": "<= 20", "soak.growth_mb": "<= 1",
           "can.master_cpu_us": "<= 60"}  # sim.*: tools/bench_sim.py
#: sphere counts of the scaling table (Panda translation, half of them active)
SCALING_K = (1, 8, 32, 64)

# the three extra Panda spheres that make the demo's five into eight (upper arm, lower arm, wrist)
PANDA_EXTRA_SPHERES = [
    {"name": "upperarm", "at": {"link": "panda_link3", "fraction": 0.5}, "radius": 0.12, "Mo": 1.0, "Bo": 20,
     "Ko": 300},
    {"name": "link5_mid", "at": {"link": "panda_link5", "fraction": 0.5}, "radius": 0.12, "Mo": 1.0, "Bo": 20,
     "Ko": 300},
    {"name": "joint6", "at": {"frame": "panda_joint6"}, "radius": 0.12, "Mo": 1.0, "Bo": 20, "Ko": 300},
]


# ------------------------------------------------------------------------------------------
# statistics
# ------------------------------------------------------------------------------------------
def _stats(us: np.ndarray) -> dict[str, float]:
    """Median, p99, mean and min of per-call samples [µs]."""
    p50, p99 = np.percentile(us, [50, 99])
    return {"median": float(p50), "p99": float(p99), "mean": float(us.mean()), "min": float(us.min())}


def _load_raw(path: str) -> dict:
    with open(ROOT / path) as f:
        return yaml.safe_load(f)


# ------------------------------------------------------------------------------------------
# tick cases
# ------------------------------------------------------------------------------------------
@dataclass
class TickCase:
    """A config (raw dict); ``moving_object``: its object's path is moved through the spheres."""

    raw: dict
    moving_object: bool = False
    ideal: bool = True


def tick_case(name: str) -> TickCase | str:
    """The config of a tick case, or the reason it is skipped."""
    if name == "planar4_1sphere":
        return TickCase(_load_raw("config/paper/fig09_step_rotation.yaml"))  # object inside from t = 0
    if name == "planar4_8spheres":
        return TickCase(_load_raw("config/paper/fig11a_alpha1.yaml"), moving_object=True)
    if name == "dd3_robust_2spheres":
        return TickCase(_load_raw("config/paper/fig20_joint2_alpha1.yaml"), ideal=False)  # inside joint2
    if name.startswith("panda_"):
        raw = _load_raw("config/panda_demo.yaml")
        raw["controller"]["spheres"] = list(raw["controller"]["spheres"]) + copy.deepcopy(PANDA_EXTRA_SPHERES)
        if name == "panda_pose_8spheres":
            from ncic.model import TASK_ROWS

            if "pose" not in TASK_ROWS:
                return "task_space pose not implemented"
            raw["robot"]["task_space"] = "pose"
        return TickCase(raw, moving_object=True)
    raise KeyError(name)


def _session(raw: dict, duration: float, observer=None, record: bool = False, out: str | None = None):
    from ncic.config import parse
    from ncic.runner import Session

    return Session(parse(raw), progress=False, record=record, out=out, fast=True, duration=duration,
                   observer=observer)


def _place_object_in(raw: dict, capture_s: float) -> dict:
    """Move the (first, linearly moving) object so that, halfway through the capture run, it is
    at the point inside the most spheres (candidates: the centres at t = 0 and the midpoints of
    every pair): the costliest branch of the law, several active spheres."""
    raw = copy.deepcopy(raw)
    first = {}

    def grab(state, objects, out):
        if not first:
            first["C"] = out.centres3.copy()

    _session(raw, 0.002, grab).run()
    C = first["C"]
    r = np.array([float(s["radius"]) for s in raw["controller"]["spheres"]])
    cands = [C[i] for i in range(len(C))] + [(C[i] + C[j]) / 2 for i in range(len(C)) for j in range(i)]
    inside = [int(np.sum(np.linalg.norm(C - p, axis=1) < 0.9 * r)) for p in cands]
    best = cands[int(np.argmax(inside))]
    obj = raw["objects"][0]
    v = np.asarray(obj["motion"]["velocity"], dtype=float)
    obj["motion"]["start"] = [float(x) for x in best - 0.5 * capture_s * v]
    return raw


@dataclass
class Sample:
    q: np.ndarray
    dq: np.ndarray | None
    tau: np.ndarray | None
    f_ext: np.ndarray
    objects: object
    active: int


def capture(raw: dict, duration: float) -> tuple[object, list[Sample]]:
    """Run the case for ``duration`` and keep every tick's measured state and objects."""
    samples: list[Sample] = []

    def obs(state, objects, out):
        from hal.base import ObjectReading

        o = ObjectReading(objects.stamp, objects.positions.copy(), objects.valid.copy(),
                          None if objects.velocities is None else objects.velocities.copy(),
                          None if objects.accelerations is None else objects.accelerations.copy(), objects.planes)
        samples.append(Sample(np.array(state.q, dtype=float), None if state.dq is None else np.array(state.dq),
                              None if state.tau is None else np.array(state.tau), np.array(state.f_ext), o,
                              int(out.active.sum())))

    s = _session(raw, duration, obs)
    summary = s.run()
    if summary.fault:
        raise RuntimeError(f"capture run faulted: {summary.fault}")
    return s, samples


class TickBench:
    """The tick, the Pinocchio floor and the ideal-mode policy of one started controller."""

    def __init__(self, session, samples: list[Sample]) -> None:
        import pinocchio as pin

        from hal.base import JointState, ObjectReading
        from ncic.safety import SafeStop, SafetyLayer
        from ncic.tick import TickFrame, TickPipeline

        self.pin = pin
        self.session = session
        self.ctrl = ctrl = session.controller
        self.safety = SafetyLayer(session.limits, session.period, session.robot.joint_names)
        # the runner's own tick, without a backend: only its I/O-free stages are called
        self.pipe = TickPipeline(ctrl, self.safety, SafeStop(0.0, session.limits.tau_max, 0.0, m=ctrl.m),
                                 period=session.period)
        self.TickFrame = TickFrame
        # the samples with the most active spheres (the costlier branch of the law)
        amax = max(s.active for s in samples)
        self.samples = [s for s in samples if s.active == amax] or samples
        self.active = amax
        self.m = ctrl.m
        rm = ctrl.model
        self.model = rm.model
        self.data = rm.model.createData()  # the floor's own data: the controller's stays untouched
        self.frames = list(dict.fromkeys([rm.ee_frame, *rm.point_frames]))
        self.zero = np.zeros(self.m)
        self.lwa = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        self.Tc = ctrl.control_period
        run = session.run_settings
        est = run.estimator
        cam = getattr(getattr(session.backend, "cfg", None), "camera", None)  # None: the camera's frame rate
        cam_period = 1.0 / cam.rate_hz if getattr(cam, "rate_hz", None) else None
        obj_period = est.object_period or cam_period or run.loop.period
        self.dt_obj = obj_period if est.objects in ("fir", "kalman") else session.period
        last = samples[-1]
        self.t = 0.0 if ctrl.out is None else ctrl.out.t
        self.stamp = last.objects.stamp
        self.JointState, self.ObjectReading = JointState, ObjectReading
        self.ideal = run.controller.acceleration == "ideal"
        self.safety.reset(last.tau)
        self._i = 0

    def next_inputs(self):
        """The next (state, objects, q, dq): a captured sample with t advanced by one control period."""
        s = self.samples[self._i % len(self.samples)]
        self._i += 1
        self.t += self.Tc
        self.stamp += self.dt_obj
        o = s.objects
        obj = self.ObjectReading(self.stamp, o.positions, o.valid, o.velocities, o.accelerations, o.planes)
        dq = self.zero if s.dq is None else s.dq
        return self.JointState(self.t, s.q, s.dq, s.tau, s.f_ext), obj, s.q, dq

    def frame(self, state, obj, q, dq):
        """The read stage's frame of one tick (built before the timer: what is timed is the
        pipeline's compute stage on it)."""
        return self.TickFrame(0, state.t, state, obj, q, dq)

    def tick(self, fr):
        """One control tick of the runner's pipeline (its compute stage: state check, estimators,
        model pass, law, safety filter), without backend I/O or recording."""
        if not self.pipe.compute(fr):
            raise RuntimeError(f"benchmark state faults: {self.pipe.status.fault}")
        return fr.tau

    def floor(self, q, dq):
        """The Pinocchio calls the tick makes (ncic.kernel.TickKernel.pinocchio), on our own Data."""
        pin, m, d = self.pin, self.model, self.data
        pin.computeAllTerms(m, d, q, dq)
        pin.computeJointJacobiansTimeVariation(m, d, q, dq)

    def floor_frames(self, q, dq):
        """The previous floor: every point frame asked of Pinocchio (for comparison)."""
        pin, m, d, lwa = self.pin, self.model, self.data, self.lwa
        pin.computeAllTerms(m, d, q, dq)
        pin.forwardKinematics(m, d, q, dq, self.zero)
        pin.updateFramePlacements(m, d)
        for f in self.frames:
            pin.getFrameJacobian(m, d, f, lwa)
            pin.getFrameClassicalAcceleration(m, d, f, lwa)

    def policy(self, state, obj, q, dq):
        return self.ctrl.policy(state.t, q, dq, obj, state.f_ext)

    def run(self, n: int, warmup: int = 200) -> dict:
        pc = time.perf_counter_ns
        tick, floor, floor_frames, policy = self.tick, self.floor, self.floor_frames, self.policy
        do_policy = self.ideal
        frame = self.frame
        for _ in range(warmup):
            args = self.next_inputs()
            tick(frame(*args))
            floor(args[2], args[3])
            floor_frames(args[2], args[3])
            if do_policy:
                policy(*args)
        T = np.zeros(n)
        F = np.zeros(n)
        F2 = np.zeros(n)
        P = np.zeros(n)
        recomputed = 0
        gc.collect()
        gc_was = gc.isenabled()
        gc.disable()  # the real-time loop freezes/disables gc too (loop.gc); no collector pauses here
        try:
            for i in range(n):
                args = self.next_inputs()
                q, dq = args[2], args[3]
                fr = frame(*args)
                a = pc()
                tick(fr)
                b = pc()
                floor(q, dq)
                c = pc()
                if do_policy:
                    policy(*args)
                d = pc()
                floor_frames(q, dq)
                e = pc()
                T[i], F[i], P[i], F2[i] = b - a, c - b, d - c, e - d
                recomputed += self.ctrl.out.t == args[0].t
        finally:
            if gc_was:
                gc.enable()
        T /= 1e3
        F /= 1e3
        P /= 1e3
        F2 /= 1e3
        ts, fs, f2 = _stats(T), _stats(F), _stats(F2)
        out = {"tick_us": ts, "floor_us": fs, "ratio": ts["median"] / fs["median"],
               "ratio_p99": ts["p99"] / fs["p99"], "p99_over_median": ts["p99"] / ts["median"],
               "floor": "computeAllTerms + computeJointJacobiansTimeVariation",
               "floor_frames_us": f2, "ratio_frames": ts["median"] / f2["median"], "n": n,
               "recomputed": recomputed / n,
               "active_spheres": self.active, "spheres": len(self.ctrl.sphere_names), "dof": self.m,
               "point_frames": len(self.frames), "law": self.session.run_settings.controller.kind,
               "acceleration": self.session.run_settings.controller.acceleration,
               "task_space": self.session.run_settings.robot.task_space}
        if do_policy:
            ps = _stats(P)
            out["policy_us"] = ps
            out["policy_ratio"] = ps["median"] / fs["median"]
        return out

    def profile(self, n: int, sort: str = "tottime", top: int = 20) -> str:
        for _ in range(200):
            self.tick(self.frame(*self.next_inputs()))
        inputs = [self.frame(*self.next_inputs()) for _ in range(n)]
        pr = cProfile.Profile()
        tick = self.tick
        pr.enable()
        for fr in inputs:
            tick(fr)
        pr.disable()
        s = io.StringIO()
        pstats.Stats(pr, stream=s).strip_dirs().sort_stats(sort).print_stats(top)
        return s.getvalue()


def build_tick_bench(name: str, quick: bool) -> TickBench | str:
    case = tick_case(name)
    if isinstance(case, str):
        return case
    raw, capture_s = case.raw, 0.1 if quick else 0.25
    if case.moving_object:
        raw = _place_object_in(raw, capture_s)
    session, samples = capture(raw, capture_s)
    return TickBench(session, samples)


def bench_tick(name: str, quick: bool) -> dict:
    b = build_tick_bench(name, quick)
    if isinstance(b, str):
        return {"skipped": b}
    return b.run(500 if quick else 3000)


def scaling_raw(k: int) -> dict:
    """Panda translation with k spheres spread along the arm (link points and joint frames) and
    one static object point: half of the spheres (every other one) get a radius that contains it."""
    from ncic.config import parse
    from ncic.controller import Controller
    from ncic.runner import load_robot_for

    raw = _load_raw("config/panda_demo.yaml")
    links = [f"panda_link{i}" for i in range(1, 8)]
    spheres = []
    for i in range(k):
        link = links[i % len(links)]
        frac = (0.15 + 0.7 * ((i // len(links)) % 10) / 9.0) if k > len(links) else 0.5
        spheres.append({"name": f"s{i}", "at": {"link": link, "fraction": frac}, "radius": 0.1, "Mo": 0.5,
                        "Bo": 10, "Ko": 100})
    spheres[-1] = {"name": "ee", "at": "end_effector", "radius": 0.1, "Mo": 0.5, "Bo": 10, "Ko": 100}
    raw["controller"]["spheres"] = spheres
    cfg = parse(raw)
    robot = load_robot_for(cfg)
    ctrl = Controller(cfg, robot)
    q0 = ctrl.run.robot.q0  # the simulated arm's start posture
    C = ctrl.model.update(q0, np.zeros(ctrl.m)).C3
    obj = C[len(C) // 2] + np.array([0.05, 0.0, 0.0])  # near a mid-arm point
    d = np.linalg.norm(C - obj, axis=1)
    for i, s in enumerate(spheres):  # every other sphere (the EE's among them when k is even) contains it
        s["radius"] = float(d[i] + 0.08) if (i % 2 == 1 or k == 1) else float(max(d[i] - 0.08, 0.01))
    raw["objects"] = [{"kind": "point", "name": "object", "position": [float(x) for x in obj]}]
    return raw


def bench_scaling(quick: bool) -> dict:
    """``tick.scaling``: tick and floors against the number of spheres (see module docstring)."""
    rows = {}
    for k in SCALING_K:
        raw = scaling_raw(k)
        session, samples = capture(raw, 0.05 if quick else 0.1)
        r = TickBench(session, samples).run(400 if quick else 2000)
        rows[str(k)] = {"tick_us": r["tick_us"]["median"], "floor_us": r["floor_us"]["median"],
                        "floor_frames_us": r["floor_frames_us"]["median"], "active": r["active_spheres"],
                        "spheres": k, "p99_us": r["tick_us"]["p99"]}
    act = np.array([rows[str(k)]["active"] for k in SCALING_K], dtype=float)
    frames = np.array([float(k) for k in SCALING_K])
    tick = np.array([rows[str(k)]["tick_us"] for k in SCALING_K])
    ff = np.array([rows[str(k)]["floor_frames_us"] for k in SCALING_K])
    slope = float(np.polyfit(act, tick, 1)[0]) if np.ptp(act) > 0 else float("nan")
    frame_slope = float(np.polyfit(frames, ff, 1)[0])
    return {"rows": rows, "us_per_active_sphere": slope, "pinocchio_us_per_frame": frame_slope,
            "note": "tick fitted against the number of active spheres; the new tick makes no per-frame "
                    "Pinocchio call (every point from its joint's data.J / data.dJ columns), so the per-frame "
                    "Pinocchio cost it avoids is pinocchio_us_per_frame (getFrameJacobian + "
                    "getFrameClassicalAcceleration)"}


# ------------------------------------------------------------------------------------------
# closed-loop simulation
# ------------------------------------------------------------------------------------------
def bench_sim(name: str, quick: bool) -> dict:
    """``tools/bench_sim.py``: the case (and for fig11 also fig11_fast) -> {case: result}."""
    import bench_sim as bs

    return {c: bs.bench_sim(c, quick) for c in ((name, f"{name}_fast") if f"{name}_fast" in bs.CASES else (name,))}


# ------------------------------------------------------------------------------------------
# startup
# ------------------------------------------------------------------------------------------
_STARTUP_CHILD = r"""
import json, os, sys, time
t_main = time.time()
import ncic.runner as R
import ncic.cli as C
t_import = time.time()
first = {}
class S(R.Session):
    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        self.observer = self._first
    def _first(self, state, objects, out):
        if not first:
            first["t"] = time.time()
R.Session = S
rc = C.main(["run", "config/demo.yaml", "--duration", "0.001", "--no-record", "--quiet"])
print("NCIC_BENCH " + json.dumps({"t_main": t_main, "t_import": t_import, "t_first_tick": first.get("t"),
                                  "t_end": time.time(), "rc": rc}))
sys.stdout.flush()
os._exit(0)
"""


def bench_startup(quick: bool) -> dict:
    """Spawn → first tick of ``ncic run config/demo.yaml`` (median of a few runs), plus the
    plain ``ncic`` console command's wall time for a 1 ms run."""
    runs = []
    for _ in range(2 if quick else 5):
        t0 = time.time()
        p = subprocess.run([PY, "-c", _STARTUP_CHILD], cwd=ROOT, capture_output=True, text=True, timeout=120)
        t1 = time.time()
        line = next((ln for ln in p.stdout.splitlines() if ln.startswith("NCIC_BENCH ")), None)
        if line is None or p.returncode != 0:
            return {"error": (p.stderr or p.stdout)[-800:]}
        d = json.loads(line[len("NCIC_BENCH "):])
        runs.append({"interpreter_s": d["t_main"] - t0, "import_s": d["t_import"] - d["t_main"],
                     "first_tick_s": d["t_first_tick"] - t0, "process_wall_s": t1 - t0})
    out = {k: float(np.median([r[k] for r in runs])) for k in runs[0]}
    exe = Path(PY).with_name("ncic")
    cmd = [str(exe)] if exe.exists() else [PY, "-m", "ncic"]
    t0 = time.time()
    p = subprocess.run(cmd + ["run", "config/demo.yaml", "--duration", "0.001", "--no-record", "--quiet"],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    out["cli_wall_s"] = time.time() - t0
    out["cli_rc"] = p.returncode
    out["runs"] = len(runs)
    out["startup_s"] = out["first_tick_s"]
    return out


#: the startup child with numba's compile events timed: seconds per compiled function, its own
#: part (callees compiled for it excluded) and with them
_COLD_CHILD = r"""
import time
from numba.core import event
_stack, _own, _with = [], {}, {}
class _Timer(event.Listener):
    def on_start(self, ev):
        _stack.append([time.perf_counter(), 0.0])
    def on_end(self, ev):
        t0, inner = _stack.pop()
        d = time.perf_counter() - t0
        f = ev.data["dispatcher"].py_func
        name = f.__module__ + "." + f.__name__
        _own[name] = _own.get(name, 0.0) + d - inner
        _with[name] = _with.get(name, 0.0) + d
        if _stack:
            _stack[-1][1] += d
event.register("numba:compile", _Timer())
""" + _STARTUP_CHILD.replace('"rc": rc}', '"rc": rc, "compile": {k: [_own[k], _with[k]] for k in _own}}')
assert '"compile":' in _COLD_CHILD  # (the startup child's JSON line is where the times go)


def bench_cold_start(quick: bool) -> dict:
    """``ncic run config/demo.yaml`` from spawn to its first tick with an empty numba cache (a
    fresh install: every kernel the run needs is compiled), its CPU time, the seconds numba spent
    per compiled function, and the same start again on the cache that run wrote (warm)."""
    import resource

    with tempfile.TemporaryDirectory(prefix="ncic_cold_cache_") as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache, "NCIC_QUIET_COMPILE": "1"}
        out: dict = {}
        for label in ("cold", "warm"):
            ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
            t0 = time.time()
            p = subprocess.run([PY, "-c", _COLD_CHILD], cwd=ROOT, capture_output=True, text=True, timeout=600,
                               env=env)
            ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
            line = next((ln for ln in p.stdout.splitlines() if ln.startswith("NCIC_BENCH ")), None)
            if line is None or p.returncode != 0:
                return {"error": (p.stderr or p.stdout)[-800:]}
            d = json.loads(line[len("NCIC_BENCH "):])
            out[f"{label}_start_s"] = d["t_first_tick"] - t0
            out[f"{label}_cpu_s"] = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
            comp = d["compile"]
            out[f"{label}_compile_s"] = sum(own for own, _ in comp.values())
            if label == "cold":
                out["compiled_functions"] = len(comp)
                # the law is the second process's (ncic.precompile): the run loads it unless it came too late
                out["law_compiled_by_run"] = "ncic.kernel._law" in comp
                out["compile_top"] = [{"function": k, "own_s": v[0], "with_callees_s": v[1]}
                                      for k, v in sorted(comp.items(), key=lambda kv: -kv[1][0])[:12]]
    return out


# ------------------------------------------------------------------------------------------
# soak
# ------------------------------------------------------------------------------------------
_SOAK_CHILD = r"""
import json, os, signal, sys, tempfile, time
from pathlib import Path
from ncic.config import load_config
from ncic.runner import Session
t_end, every, max_wall = float(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3])
def rss_kb():
    with open("/proc/self/status") as f:
        for ln in f:
            if ln.startswith("VmRSS:"):
                return int(ln.split()[1])
cfg, _ = load_config("config/demo.yaml", [])
nxt = [0.0]
stopped = [False]
t_wall0 = time.monotonic()
def obs(state, objects, out):
    t = state.t
    if t + 1e-9 >= nxt[0]:
        wall = time.monotonic() - t_wall0
        print("NCIC_SOAK " + json.dumps({"t": t, "wall": wall, "rss_kb": rss_kb()}))
        sys.stdout.flush()
        nxt[0] += every
        if wall > max_wall and not stopped[0]:  # wall budget spent: stop the run as SIGINT does
            stopped[0] = True
            os.kill(os.getpid(), signal.SIGINT)
with tempfile.TemporaryDirectory() as d:
    s = Session(cfg, progress=False, record=True, out=str(Path(d) / "soak.mcap"), fast=True,
                duration=t_end + 0.5 * every, observer=obs)
    r = s.run()
    print("NCIC_SOAK_END " + json.dumps({"ticks": r.ticks, "wall": r.wall_time, "fault": r.fault,
                                         "dropped": r.recorder_dropped, "truncated": stopped[0],
                                         "mcap_mb": (Path(d) / "soak.mcap").stat().st_size / 1e6}))
"""


def bench_soak(quick: bool, t1: float | None = None, t2: float | None = None,
               max_wall: float | None = None) -> dict:
    """RSS of a recorded ``--fast`` run of config/demo.yaml at simulated times t1 and t2.

    The run stops early when it has used ``max_wall`` seconds of wall time (a slow tick makes a
    10-minute simulation take far longer than the benchmark may): the growth is then measured
    from the reference sample (t1, or a third of the way into the run when t1 was not reached)
    to the last sample and extrapolated linearly to the requested t2 − t1 (``extrapolated``).
    t1 excludes the warm-up: RSS rises during the first seconds by design while the recorder's
    shared-memory ring and the loop's timing ring are first written (their pages get touched);
    when t1 is not reached the reference is the run's midpoint and ``reached_t1`` is false."""
    t1 = t1 if t1 is not None else (10.0 if quick else 60.0)
    t2 = t2 if t2 is not None else (30.0 if quick else 600.0)
    max_wall = max_wall if max_wall is not None else (12.0 if quick else 240.0)
    every = max(0.5, min(30.0, t2 / 60.0))
    p = subprocess.run([PY, "-c", _SOAK_CHILD, str(t2), str(every), str(max_wall)], cwd=ROOT,
                       capture_output=True, text=True, timeout=max_wall + 600)
    pts = [json.loads(ln[10:]) for ln in p.stdout.splitlines() if ln.startswith("NCIC_SOAK ")]
    end = [json.loads(ln[14:]) for ln in p.stdout.splitlines() if ln.startswith("NCIC_SOAK_END ")]
    if p.returncode != 0 or len(pts) < 2 or not end:
        return {"error": (p.stderr or p.stdout)[-800:] or "too few samples"}
    end = end[0]
    last = pts[-1]
    reached_t1 = last["t"] >= t1 - 1e-6
    ref_t = t1 if reached_t1 else last["t"] / 2.0
    a = min(pts, key=lambda x: abs(x["t"] - ref_t))
    b = min(pts, key=lambda x: abs(x["t"] - t2)) if not end["truncated"] else last
    span = b["t"] - a["t"]
    growth = (b["rss_kb"] - a["rss_kb"]) / 1024.0
    rate = growth / span * 60.0 if span > 0 else float("nan")
    extrapolated = bool(end["truncated"]) or abs(span - (t2 - t1)) > 1.5 * every
    # no verdict from a run that never left the warm-up
    growth_target = None if not reached_t1 else (rate * (t2 - t1) / 60.0 if extrapolated else growth)
    # the loop's per-tick timing ring (ncic.loop: 25 B/tick, np.zeros pages touched as it fills,
    # capacity min(600 000, run ticks)) grows RSS by design until it wraps
    ring_mb = max(0.0, min(b["t"], 600.0) - min(a["t"], 600.0)) * 1000.0 * 25 / 1e6
    return {"config": "config/demo.yaml", "record": True, "t1_requested_s": t1, "t2_requested_s": t2,
            "t1_s": a["t"], "t2_s": b["t"], "rss1_mb": a["rss_kb"] / 1024.0, "rss2_mb": b["rss_kb"] / 1024.0,
            "growth_measured_mb": growth, "growth_mb_per_min": rate, "extrapolated": extrapolated,
            "growth_mb": growth_target, "reached_t1": reached_t1, "loop_stats_ring_mb": ring_mb,
            "growth_excl_ring_mb_per_min": (growth - ring_mb) / span * 60.0 if span > 0 else float("nan"),
            "truncated": end["truncated"],
            "max_wall_s": max_wall, "wall_s": end["wall"], "fault": end["fault"] if not end["truncated"] else None,
            "dropped": end["dropped"], "mcap_mb": end["mcap_mb"],
            "curve": [(round(x["t"], 3), round(x["rss_kb"] / 1024.0, 2)) for x in pts]}


# ------------------------------------------------------------------------------------------
# the other benchmarks
# ------------------------------------------------------------------------------------------
def _run_tool(script: str, args: list[str]) -> dict:
    with tempfile.TemporaryDirectory() as d:
        js = Path(d) / "out.json"
        t0 = time.monotonic()
        p = subprocess.run([PY, str(ROOT / "tools" / script), *args, "--json", str(js)], cwd=ROOT,
                           capture_output=True, text=True, timeout=900)
        wall = time.monotonic() - t0
        if p.returncode != 0 or not js.exists():
            return {"error": (p.stderr or p.stdout)[-800:], "rc": p.returncode}
        out = json.loads(js.read_text())
    out["_wall_s"] = wall
    return out


def bench_loop(quick: bool) -> dict:
    return _run_tool("bench_loop.py", ["--seconds", "1" if quick else "5"])


def bench_record(quick: bool) -> dict:
    return _run_tool("bench_record.py", ["--seconds", "0.5" if quick else "3"])


def bench_can(quick: bool) -> dict:
    return _run_tool("bench_can.py", ["--cycles", "300" if quick else "2000"])


# ------------------------------------------------------------------------------------------
# report
# ------------------------------------------------------------------------------------------
def _verdict(value: float | None, rule: str) -> str:
    if value is None or not np.isfinite(value):
        return "n/a"
    op, thr = rule.split()
    ok = value <= float(thr) if op == "<=" else value >= float(thr)
    return "pass" if ok else "MISS"


def _fmt_startup(st: dict) -> str:
    return (f"first tick {st['first_tick_s']:.3f} s after spawn (interpreter {st['interpreter_s']:.3f} s, imports "
            f"{st['import_s']:.3f} s); `ncic run --duration 0.001` wall {st['cli_wall_s']:.3f} s")


def _fmt_cold(cs: dict) -> str:
    top = ", ".join(f"{r['function'].rsplit('.', 1)[-1]} {r['own_s']:.1f}" for r in cs["compile_top"][:6])
    return (f"empty numba cache: first tick {cs['cold_start_s']:.1f} s after spawn ({cs['cold_cpu_s']:.1f} s CPU, "
            f"{cs['cold_compile_s']:.1f} s compiling {cs['compiled_functions']} functions; most: {top} s; the law "
            f"{'compiled here' if cs.get('law_compiled_by_run') else 'loaded: the second process compiled it'}); "
            f"then on that cache {cs['warm_start_s']:.2f} s")


def _fmt_soak(sk: dict) -> str:
    ex = (f" (stopped at the {sk['max_wall_s']:g} s wall budget, extrapolated to "
          f"{sk['t2_requested_s'] - sk['t1_requested_s']:g} s: "
          + (f"{sk['growth_mb']:+.2f} MB" if sk["reached_t1"] else
             f"none: t1 = {sk['t1_requested_s']:g} s NOT reached, the samples include the warm-up")
          + ")") if sk["extrapolated"] else ""
    return (f"RSS {sk['rss1_mb']:.1f} MB at {sk['t1_s']:.1f} s -> {sk['rss2_mb']:.1f} MB at "
            f"{sk['t2_s']:.1f} s sim: {sk['growth_measured_mb']:+.2f} MB "
            f"({sk['growth_mb_per_min']:+.2f} MB/min; loop timing ring {sk['loop_stats_ring_mb']:.2f} MB "
            f"of it by design, {sk['growth_excl_ring_mb_per_min']:+.2f} MB/min without it){ex}; "
            f"{sk['wall_s']:.0f} s wall")


def _fmt_loop(lp: dict) -> str:
    return "; ".join(f"{k} p99 {v['error_us']['p99']:.1f} µs, max {v['error_us']['max']:.0f}, missed {v['missed']}"
                     for k, v in lp["results"].items())


def _fmt_record(rc: dict) -> str:
    lps = "; ".join(f"{x['mode']} late p99 {x['lateness_us']['p99']:.1f} µs push p99 "
                    f"{x['push_us']['p99']:.1f} µs dropped {x.get('dropped', 0)}" for x in rc["loops"])
    return f"{rc['throughput']['messages_per_s']:.0f} msg/s inline; {lps}"


def _fmt_can(cn: dict) -> str:
    def master(r: dict) -> str:
        if "cpu_master_p50_us" not in r:
            return ""
        return (f" (master CPU p50 {r['cpu_master_p50_us']:.0f} µs, p99 {r['cpu_master_p99_us']:.0f}; "
                f"receive threads {r['rx_threads']})")
    return "; ".join(f"{r['drives']} drives {r['path']} p50 {r['p50_us']:.0f} µs p99 {r['p99_us']:.0f} µs{master(r)}"
                     for r in cn["rows"])


#: the one-line sections of the table after the tick and sim rows, in print order
_SECTION_FORMATS = (("startup", _fmt_startup), ("cold_start", _fmt_cold), ("soak", _fmt_soak), ("loop", _fmt_loop),
                    ("record", _fmt_record), ("can", _fmt_can))


def targets(res: dict) -> list[dict]:
    rows = []
    for case, r in res.get("tick", {}).items():
        if "ratio" in r:
            rows.append({"name": f"tick.{case}.ratio", "value": r["ratio"], "target": TARGETS["tick_ratio"]})
            rows.append({"name": f"tick.{case}.p99_over_median", "value": r["p99_over_median"],
                         "target": TARGETS["tick_p99"]})
    sc = res.get("tick_scaling")
    if sc and "us_per_active_sphere" in sc:
        rows.append({"name": "tick.scaling.us_per_active_sphere", "value": sc["us_per_active_sphere"],
                     "target": TARGETS["tick_per_sphere"]})
    import bench_sim as bs

    rows += bs.target_rows(res.get("sim", {}))
    if "startup_s" in res:
        rows.append({"name": "startup_s", "value": res["startup_s"], "target": TARGETS["startup_s"]})
    if "cold_start_s" in res:
        rows.append({"name": "cold_start_s", "value": res["cold_start_s"], "target": TARGETS["cold_start_s"]})
    for r in res.get("can", {}).get("rows", []):  # the master side's CPU per cycle, 7 drives, lean codec
        if r.get("drives") == 7 and "cpu_master_p50_us" in r and r.get("paced", True):
            fd = "FD" in r.get("path", "")  # (the CAN FD row: one TPDO per drive)
            rows.append({"name": "can.7_drives_fd.master_cpu_us" if fd else "can.7_drives.master_cpu_us",
                         "value": r["cpu_master_p50_us"], "target": TARGETS["can.master_cpu_us"]})
    soak = res.get("soak")
    if soak and soak.get("growth_mb") is not None:
        rows.append({"name": "soak.growth_mb", "value": soak["growth_mb"], "target": TARGETS["soak.growth_mb"]})
    for r in rows:
        r["verdict"] = _verdict(r["value"], r["target"])
        r["pass"] = r["verdict"] == "pass"
    return rows


def table(res: dict) -> str:
    L = []
    ticks = res.get("tick", {})
    if ticks:
        L.append(f"{'tick case':<28} {'tick med':>9} {'p99':>8} {'floor med':>9} {'p99':>7} {'ratio':>6} "
                 f"{'p99/med':>7} {'old floor':>9} {'ratio':>6} {'policy med':>10} {'p99':>8} {'pol/floor':>9}"
                 "  active/k")
        L.append("-" * 138)
        for case, r in ticks.items():
            if "skipped" in r or "error" in r:
                L.append(f"{case:<28} " + (f"skipped: {r['skipped']}" if "skipped" in r else f"ERROR {r['error']}"))
                continue
            t, f = r["tick_us"], r["floor_us"]
            p = r.get("policy_us")
            pol = f"{p['median']:>10.1f} {p['p99']:>8.1f} {r['policy_ratio']:>9.2f}" if p else f"{'-':>10} " \
                f"{'-':>8} {'-':>9}"
            f2 = r["floor_frames_us"]
            L.append(f"{case:<28} {t['median']:>9.1f} {t['p99']:>8.1f} {f['median']:>9.1f} {f['p99']:>7.1f} "
                     f"{r['ratio']:>6.2f} {r['p99_over_median']:>7.2f} {f2['median']:>9.1f} {r['ratio_frames']:>6.2f} "
                     f"{pol}  {r['active_spheres']}/{r['spheres']}")
        L.append("(µs per call; floor = the tick's own Pinocchio calls, computeAllTerms + "
                 "computeJointJacobiansTimeVariation; ratio = median tick / median floor; old floor = those plus "
                 "forwardKinematics, updateFramePlacements and per point frame getFrameJacobian + "
                 "getFrameClassicalAcceleration)")
        mc = res.get("machine")
        if mc and mc.get("stalls"):
            L.append(f"machine: a {mc['stall_us']:.1f} µs stall every {mc['stall_period_us']:.0f} µs of wall time "
                     f"(a busy loop's view: the timer tick); a tick of d µs is hit with probability "
                     f"d/{mc['stall_period_us']:.0f}: of ticks longer than {mc['stall_period_us'] / 100:.1f} µs more "
                     "than 1 % are hit, so their p99 is a hit tick (about median + stall)")
        L.append("")
    sc = res.get("tick_scaling")
    if sc and "rows" in sc:
        L.append(f"{'tick.scaling (Panda translation)':<34} {'spheres':>7} {'active':>6} {'tick med':>9} {'p99':>8} "
                 f"{'floor':>7} {'old floor':>9}")
        for k, r in sc["rows"].items():
            L.append(f"{'tick.scaling.' + k + '.tick_us':<34} {r['spheres']:>7} {r['active']:>6} {r['tick_us']:>9.1f} "
                     f"{r['p99_us']:>8.1f} {r['floor_us']:>7.1f} {r['floor_frames_us']:>9.1f}")
        L.append(f"fitted: {sc['us_per_active_sphere']:.3f} µs per active sphere (tick); Pinocchio per point frame "
                 f"(old floor): {sc['pinocchio_us_per_frame']:.3f} µs, not paid by the tick")
        L.append("")
    elif sc:
        L.append(f"tick.scaling ERROR {sc.get('error')}")
    import bench_sim as bs

    L += bs.lines(res.get("sim", {}))
    for name, fmt in _SECTION_FORMATS:
        r = res.get(name)
        if r:
            L.append(f"{name:<12} " + (f"ERROR {r['error'][-200:]}" if "error" in r else
                                       f"skipped: {r['skipped']}" if "skipped" in r else fmt(r)))
    tg = res.get("targets", [])
    if tg:
        L.append("")
        L.append(f"{'target':<36} {'value':>10} {'goal':>8}  verdict")
        for r in tg:
            v = r["value"]
            L.append(f"{r['name']:<36} {v:>10.3f} {r['target']:>8}  {r['verdict']}" if abs(v) >= 0.01 else
                     f"{r['name']:<36} {v:>10.2e} {r['target']:>8}  {r['verdict']}")
    return "\n".join(L)


def machine_stalls(seconds: float = 0.3) -> dict:
    """The machine's periodic stalls as a busy loop sees them: ~6 µs chunks of pure Python timed
    back to back for ``seconds``; a chunk more than 3 µs over the median was interrupted. Here
    (a VM) that is a ~8 µs stall every ~0.93 ms of wall time: the guest's timer tick. A tick of
    d µs is hit with probability d / period, so for a tick longer than period / 100 more than 1 %
    of the ticks are hit and the p99 is a hit tick, about median + stall, whatever it computes."""
    pc = time.perf_counter_ns
    starts, durs = [], []
    gc_was = gc.isenabled()
    gc.disable()
    try:
        end = pc() + int(seconds * 1e9)
        while True:
            a = pc()
            x = 0
            for i in range(180):
                x += i
            b = pc()
            starts.append(a)
            durs.append(b - a)
            if b > end:
                break
    finally:
        if gc_was:
            gc.enable()
    d, t = np.asarray(durs) / 1e3, np.asarray(starts) / 1e3
    med = float(np.median(d))
    hit = d > med + 3.0
    gaps = np.diff(t[hit])
    return {"chunk_us": med, "stalls": int(hit.sum()), "hit_fraction": float(hit.mean()),
            "stall_period_us": float(np.median(gaps)) if gaps.size else float("nan"),
            "stall_us": float(np.median(d[hit] - med)) if hit.any() else 0.0}


# ------------------------------------------------------------------------------------------
# main
# ------------------------------------------------------------------------------------------
def all_names() -> list[str]:
    return ([f"tick.{c}" for c in TICK_CASES] + ["tick.scaling"] + [f"sim.{c}" for c in SIM_CASES]
            + ["startup", "cold_start", "loop", "record", "can", "soak"])


def selected(names: list[str], only: str | None) -> list[str]:
    if not only:
        return names
    pats = [p.strip() for p in only.split(",") if p.strip()]
    return [n for n in names if any(fnmatch.fnmatch(n, p) or n == p or n.startswith(p + ".") for p in pats)]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 epilog="items: " + ", ".join(all_names()))
    ap.add_argument("--quick", action="store_true", help="short version (well under a minute)")
    ap.add_argument("--only", metavar="PATTERN", help="comma-separated names or globs, e.g. 'tick.*,sim.fig11'")
    ap.add_argument("--json", metavar="FILE", help="write all results as JSON")
    ap.add_argument("--profile", metavar="CASE", help="cProfile top entries of the tick of CASE (e.g. "
                                                       "planar4_8spheres) and exit")
    ap.add_argument("--profile-sort", default="tottime", help="pstats sort key (tottime, cumulative)")
    ap.add_argument("--profile-top", type=int, default=20)
    ap.add_argument("--soak-s", metavar="T1,T2", help="soak sample times [s sim] (default 60,600; quick 10,30)")
    ap.add_argument("--soak-max-wall", type=float, metavar="S",
                    help="wall budget of the soak [s] (default 240; quick 12); beyond it: extrapolated")
    a = ap.parse_args(argv)

    if a.profile:
        case = a.profile.removeprefix("tick.")
        if case not in TICK_CASES:
            print(f"bench: --profile: unknown case {case!r}; one of {', '.join(TICK_CASES)}", file=sys.stderr)
            return 2
        b = build_tick_bench(case, a.quick)
        if isinstance(b, str):
            print(f"bench: {case} skipped: {b}", file=sys.stderr)
            return 1
        n = 500 if a.quick else 3000
        print(f"cProfile of tick.{case}: {n} ticks (profiling overhead inflates small calls)")
        print(b.profile(n, a.profile_sort, a.profile_top))
        return 0

    names = selected(all_names(), a.only)
    if not names:
        print(f"bench: --only {a.only!r} matches nothing; items: {', '.join(all_names())}", file=sys.stderr)
        return 2
    soak_t = [float(x) for x in a.soak_s.split(",")] if a.soak_s else [None, None]
    res: dict = {"meta": {"quick": a.quick, "python": platform.python_version(), "platform": platform.platform(),
                          "cpus": os.cpu_count(), "numpy": np.__version__, "items": names,
                          "loadavg_start": os.getloadavg(),
                          "time": time.strftime("%Y-%m-%dT%H:%M:%S")}}
    try:
        import pinocchio

        res["meta"]["pinocchio"] = pinocchio.__version__
    except Exception:  # pragma: no cover
        pass
    if any(n.startswith("tick.") for n in names):
        res["machine"] = machine_stalls()
    t_start = time.monotonic()
    # timing-sensitive work first, subprocess benchmarks and the long soak last
    for n in names:
        t0 = time.monotonic()
        print(f"bench: {n} ...", file=sys.stderr, flush=True)
        try:
            kind, _, case = n.partition(".")
            if n == "tick.scaling":
                res["tick_scaling"] = bench_scaling(a.quick)
            elif kind == "tick":
                res.setdefault("tick", {})[case] = bench_tick(case, a.quick)
            elif kind == "sim":
                res.setdefault("sim", {}).update(bench_sim(case, a.quick))
            elif n == "startup":
                res["startup"] = bench_startup(a.quick)
                if "startup_s" in res["startup"]:
                    res["startup_s"] = res["startup"]["startup_s"]
            elif n == "cold_start":
                if a.quick and not a.only:
                    res["cold_start"] = {"skipped": "--quick (a cold compile takes ~17 s; --only cold_start runs it)"}
                else:
                    res["cold_start"] = bench_cold_start(a.quick)
                    if "cold_start_s" in res["cold_start"]:
                        res["cold_start_s"] = res["cold_start"]["cold_start_s"]
            elif n == "soak":
                res["soak"] = bench_soak(a.quick, *soak_t, a.soak_max_wall)
            elif n == "loop":
                res["loop"] = bench_loop(a.quick)
            elif n == "record":
                res["record"] = bench_record(a.quick)
            elif n == "can":
                res["can"] = bench_can(a.quick)
        except Exception as e:  # one broken item must not lose the others' figures
            err = {"error": f"{type(e).__name__}: {e}"}
            if n == "tick.scaling":
                res["tick_scaling"] = err
            elif kind in ("tick", "sim"):
                res.setdefault(kind, {})[case] = err
            else:
                res[n] = err
            print(f"bench: {n} failed: {type(e).__name__}: {e}", file=sys.stderr)
        print(f"bench: {n} done in {time.monotonic() - t0:.1f} s", file=sys.stderr, flush=True)
    res["targets"] = targets(res)
    res["meta"]["wall_s"] = time.monotonic() - t_start
    res["meta"]["loadavg_end"] = os.getloadavg()
    print(table(res))
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=2, default=float))
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
