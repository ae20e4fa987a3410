"""Recorder benchmark: throughput, and 1 kHz loop jitter with recording off / thread / process.

    python tools/bench_record.py [--seconds 3] [--json FILE]

Messages per tick (one realistic 7-DoF, 8-sphere, 3-object tick): /joint_state, /end_effector,
/objects, /virtual_spheres, /contact, /loop at 1 kHz, plus /tf (8 frames) and /scene every
``--viz-every`` ticks (1 = all topics at 1 kHz, the worst case the chunk size is chosen for).
The loop uses absolute deadlines, sleeps until 200 µs before the deadline and spins the rest;
lateness = wake time − deadline.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from ncic.record import TOPIC_SCHEMAS, Recorder, frame_transforms, scene_update

TOPICS = ["/joint_state", "/end_effector", "/objects", "/virtual_spheres", "/contact", "/loop", "/tf", "/scene"]


class Tick:
    """Builds one tick's messages from preallocated arrays (as a careful controller would)."""

    def __init__(self, dof: int = 7, n_spheres: int = 8, n_obj: int = 3):
        self.q = np.zeros(dof)
        self.dq = np.zeros(dof)
        self.centers = np.zeros((n_spheres, 3))
        self.forces = np.zeros((n_spheres, 3))
        self.obj = np.zeros((n_obj, 3))
        self.n_spheres = n_spheres

    def messages(self, k: int, t: float, viz: bool) -> list[tuple[str, dict]]:
        s = np.sin(t)
        self.q[:] = s
        self.dq[:] = np.cos(t)
        self.centers[:, 0] = s
        self.forces[:, 1] = s
        self.obj[:, 2] = t
        out = [
            ("/joint_state", {"t": t, "position": self.q, "velocity": self.dq, "acceleration": self.dq,
                              "torque": self.q}),
            ("/end_effector", {"t": t, "position": self.centers[0], "desired": self.centers[1],
                               "velocity": self.centers[2]}),
            ("/objects", {"t": t, "positions": self.obj, "valid": [True] * len(self.obj)}),
            ("/virtual_spheres", {"t": t, "spheres": [
                {"name": f"s{i}", "center": self.centers[i], "radius": 0.1, "force": self.forces[i],
                 "active": bool(i % 2)} for i in range(self.n_spheres)]}),
            ("/contact", {"t": t, "force": self.forces[0]}),
            ("/loop", {"t": t, "period": 1e-3, "compute": 4e-5, "overrun": False}),
        ]
        if viz:
            out.append(("/tf", {**frame_transforms(t, [("world", f"link{i}", self.centers[i], (0, 0, 0, 1))
                                                       for i in range(self.n_spheres)])}))
            out.append(("/scene", scene_update(
                t, [(f"s{i}", self.centers[i], 0.1, bool(i % 2)) for i in range(self.n_spheres)],
                list(self.obj), [(self.centers[i], self.forces[i] * 10) for i in range(self.n_spheres)])))
        return out


def throughput(tmp: Path, n_ticks: int = 2000) -> dict:
    """Inline recording as fast as possible: messages/s and bytes/s (JSON in, file out)."""
    tick = Tick()
    rec = Recorder(tmp / "tp.mcap", {"ncic": {"version": "bench"}}, mode="inline")
    h = {tp: rec.add_topic(tp, TOPIC_SCHEMAS[tp]) for tp in TOPICS}
    from ncic.record.writer import encode

    json_bytes = 0
    per_tick_bytes = 0
    t0 = time.perf_counter()
    for k in range(n_ticks):
        t = k * 1e-3
        for tp, m in tick.messages(k, t, True):
            rec.push(h[tp], t, m)
    dt = time.perf_counter() - t0
    stats = rec.close()
    for _tp, m in tick.messages(0, 0.0, True):
        per_tick_bytes += len(encode(m))
    json_bytes = per_tick_bytes * n_ticks
    return {
        "messages": stats.messages, "seconds": dt, "messages_per_s": stats.messages / dt,
        "json_bytes_per_s": json_bytes / dt, "file_bytes_per_s": stats.bytes / dt,
        "json_bytes_per_tick": per_tick_bytes, "json_bytes_per_100ms_chunk": per_tick_bytes * 100,
        "compression_ratio": json_bytes / stats.bytes, "file_bytes_per_s_at_1kHz": stats.bytes / (n_ticks * 1e-3),
    }


def loop(mode: str | None, tmp: Path, seconds: float, viz_every: int, work_us: float) -> dict:
    """1 kHz loop for ``seconds``; mode None = no recording."""
    tick = Tick()
    rec = None
    if mode is not None:
        rec = Recorder(tmp / f"loop_{mode}.mcap", {"ncic": {"version": "bench"}}, mode=mode)
        h = {tp: rec.add_topic(tp, TOPIC_SCHEMAS[tp]) for tp in TOPICS}
    period = 1e-3
    n = int(seconds / period)
    late = np.zeros(n)
    push = np.zeros(n)
    a = np.random.default_rng(0).standard_normal((7, 7))
    t_start = time.perf_counter() + 0.05
    for k in range(n):
        deadline = t_start + k * period
        rem = deadline - time.perf_counter() - 2e-4
        if rem > 0:
            time.sleep(rem)
        while time.perf_counter() < deadline:
            pass
        now = time.perf_counter()
        late[k] = now - deadline
        w_end = now + work_us * 1e-6  # stand-in for the control law's compute
        while time.perf_counter() < w_end:
            a @ a
        if rec is not None:
            t = k * period
            msgs = tick.messages(k, t, k % viz_every == 0)  # the controller builds these anyway
            p0 = time.perf_counter()
            for tp, m in msgs:
                rec.push(h[tp], t, m)
            push[k] = time.perf_counter() - p0
    out = {"mode": mode or "off", "ticks": n}
    for name, arr in (("lateness", late), ("push", push)):
        out[name + "_us"] = {q: float(np.percentile(arr, p) * 1e6)
                             for q, p in (("p50", 50), ("p99", 99), ("p99.9", 99.9))}
        out[name + "_us"]["max"] = float(arr.max() * 1e6)
    out["overruns"] = int(np.sum(late + push > period))
    if rec is not None:
        st = rec.close()
        out["dropped"] = st.dropped
        out["messages"] = st.messages
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--viz-every", type=int, default=20, help="publish /tf and /scene every N ticks")
    ap.add_argument("--work-us", type=float, default=40.0, help="simulated control compute per tick [µs]")
    ap.add_argument("--json", help="write the results to this file")
    a = ap.parse_args(argv)
    try:
        os.sched_setaffinity(0, os.sched_getaffinity(0))
    except (AttributeError, OSError):
        pass
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        tp = throughput(tmp)
        loops = [loop(m, tmp, a.seconds, a.viz_every, a.work_us) for m in (None, "thread", "process")]
    print(f"throughput (inline, all 8 topics every tick): {tp['messages_per_s']:.0f} msg/s, "
          f"{tp['json_bytes_per_s'] / 1e6:.2f} MB/s JSON in, {tp['file_bytes_per_s'] / 1e6:.2f} MB/s file out "
          f"(zstd ×{tp['compression_ratio']:.1f}); {tp['json_bytes_per_tick']} B JSON per tick = "
          f"{tp['json_bytes_per_100ms_chunk'] / 1e3:.0f} kB per 100 ms chunk; "
          f"{tp['file_bytes_per_s_at_1kHz'] / 1e6:.2f} MB of file per s at 1 kHz")
    print(f"\n1 kHz loop, {a.seconds:g} s each, {a.work_us:g} µs compute, /tf+/scene every {a.viz_every} ticks")
    hdr = (f"{'recording':<10} {'late p50':>9} {'p99':>8} {'p99.9':>8} {'max':>8}  "
           f"{'push p50':>9} {'p99':>8} {'max':>8} {'overruns':>8} {'dropped':>8}")
    print(hdr + "\n" + "-" * len(hdr))
    for r in loops:
        la, pu = r["lateness_us"], r["push_us"]
        print(f"{r['mode']:<10} {la['p50']:>9.1f} {la['p99']:>8.1f} {la['p99.9']:>8.1f} {la['max']:>8.1f}  "
              f"{pu['p50']:>9.1f} {pu['p99']:>8.1f} {pu['max']:>8.1f} {r['overruns']:>8} {r.get('dropped', 0):>8}")
    print("(µs; lateness = wake − deadline; push = all pushes of one tick)")
    if a.json:
        Path(a.json).write_text(json.dumps({"throughput": tp, "loops": loops, "args": vars(a)}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
