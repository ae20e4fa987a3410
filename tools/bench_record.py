"""Recorder benchmark: the per-tick row path (push_tick -> shared-memory row ring -> CDR writer).

    python tools/bench_record.py [--seconds 3] [--rate-seconds 10] [--json FILE]

Layouts (ncic.record.layout.TickLayout) are the real ones of the two demos with 8 spheres:
planar4 (m = 4 joints, config/demo.yaml's 8 spheres, 1 object point) and Panda (m = 7, the 5
spheres of config/panda_demo.yaml + 3, 1 object point); 6 per-tick topics each.

Sections:

* ``writer``: the writer alone (McapSink.write_rows: CDR encoding with numpy, MCAP records,
  zstd chunks of 100 ms of log time), ticks/s and messages/s, bytes per tick; and the old JSON
  path (one dict per topic, ``McapSink.write``) for comparison.
* ``rate``: a producer pushing rows at 50 000 per second (50× real time of a 1 kHz loop, busy
  pacing, one core) plus /tf and /scene as dicts every 33 rows (30 Hz of controller time) into
  the default process-mode recorder for ``--rate-seconds``: push_tick cost in the control
  process (median, p99), rows dropped, writer CPU.
* ``loops``: a 1 kHz loop with ``--work-us`` of compute for ``--seconds``, recording off /
  thread / process: lateness (wake − deadline) and the cost of the tick's pushes.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from ncic.record import TOPIC_SCHEMAS, Recorder, frame_transforms
from ncic.record.layout import TickLayout
from ncic.record.tickcodec import tick_topics
from ncic.record.writer import McapSink, encode

PLANAR4_SPHERES = ["link1_mid", "link2_mid", "link3_mid", "link4_mid", "joint2", "joint3", "joint4", "ee"]
PANDA_SPHERES = ["elbow", "forearm", "wrist", "hand", "ee", "link2_mid", "link3_mid", "link5_mid"]
CASES = {
    "planar4": (TickLayout(m=4, k=8, p=1), PLANAR4_SPHERES, np.full(8, 0.1)),
    "panda": (TickLayout(m=7, k=8, p=1), PANDA_SPHERES, np.array([0.15, 0.15, 0.12, 0.1, 0.08, 0.1, 0.1, 0.1])),
}
RATE_HZ = 50_000.0  # 50× real time of a 1 kHz loop
VIZ_EVERY = 33  # /tf and /scene at 30 Hz of controller time, as ncic.runner


def signal_rows(lay: TickLayout, n: int, t0: float = 0.0) -> np.ndarray:
    """Smooth per-column signals (what a run records: compresses like real data, not like noise)."""
    t = t0 + np.arange(n) * 1e-3
    w = 0.5 + np.arange(lay.size) * 0.37
    rows = np.sin(np.outer(t, w) + np.arange(lay.size))
    for f in ("saturated", "obj_valid", "active", "overrun"):
        o, sh = lay.offsets[f]
        k = int(np.prod(sh)) if sh else 1
        rows[:, o:o + k] = rows[:, o:o + k] > 0.9
    rows[:, 0] = t
    return rows


def build_tf(lay: TickLayout, row: np.ndarray) -> dict:
    """/tf as ncic.runner builds it (one frame per sphere centre here, as a stand-in for the links)."""
    c0 = lay.offsets["centres"][0]
    c = row[c0:c0 + 3 * lay.k].reshape(-1, 3)
    return frame_transforms(float(row[0]), [("world", f"link{i}", c[i], (0.0, 0.0, 0.0, 1.0)) for i in range(lay.k)])


def build_scene(lay: TickLayout, names: list[str], radii, row: np.ndarray) -> dict:
    """/scene as ncic.runner's record_scene builds it in the control process."""
    from ncic.record.tickcodec import scene_from_row

    return scene_from_row(lay, row, names, radii)


def viz(lay: TickLayout, names: list[str], row: np.ndarray) -> tuple[dict, dict]:
    return build_tf(lay, row), build_scene(lay, names, np.full(lay.k, 0.1), row)


def writer_throughput(tmp: Path, case: str, n: int = 30_000, batch: int = 500) -> dict:
    lay, names, radii = CASES[case]
    rows = signal_rows(lay, n)
    s = McapSink(tmp / f"w_{case}.mcap", {"ncic": {"version": "bench"}})
    s.add_tick_layout(lay, names, radii)
    t0 = time.perf_counter()
    for i in range(0, n, batch):
        s.write_rows(rows[i:i + batch])
    st = s.close()
    dt = time.perf_counter() - t0
    return {"case": case, "ticks": n, "topics": len(tick_topics(lay)), "seconds": dt, "ticks_per_s": n / dt,
            "messages_per_s": st.messages / dt, "file_bytes_per_tick": st.bytes / n,
            "cdr_bytes_per_tick": s_bytes_per_tick(lay, names, radii), "chunks": st.chunks}


def s_bytes_per_tick(lay, names, radii) -> int:
    from ncic.record.tickcodec import topic_codecs

    return sum(len(c.template) for c in topic_codecs(lay, names, radii))


def json_throughput(tmp: Path, case: str, n: int = 2000) -> dict:
    """The old path for comparison: one JSON dict per topic and tick through McapSink.write."""
    from ncic.record.layout import tick_messages

    lay, names, radii = CASES[case]
    rows = signal_rows(lay, n)
    msgs = [tick_messages(lay, r, names, radii) for r in rows]  # built outside the timing
    s = McapSink(tmp / f"j_{case}.mcap", {})
    h = {}
    for i, tp in enumerate(tick_topics(lay)):
        s.add_topic(i, tp, TOPIC_SCHEMAS[tp])
        h[tp] = i
    t0 = time.perf_counter()
    for r, ms in zip(rows, msgs):
        for tp, m in ms:
            s.write(h[tp], float(r[0]), m)
    st = s.close()
    dt = time.perf_counter() - t0
    return {"case": case, "ticks": n, "ticks_per_s": n / dt, "messages_per_s": st.messages / dt,
            "json_bytes_per_tick": sum(len(encode(m)) for _tp, m in msgs[0]), "file_bytes_per_tick": st.bytes / n}


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def rate(tmp: Path, case: str, seconds: float, rate_hz: float = RATE_HZ, scene_in_writer: bool = False) -> dict:
    """Push rows at rate_hz (busy pacing) into the process-mode recorder, and every VIZ_EVERY rows
    /tf and /scene built and pushed as dicts (or /tf only, /scene derived by the writer):
    control-process cost per tick (push_tick, and the /tf + /scene work amortised), drops, writer CPU."""
    lay, names, radii = CASES[case]
    n = int(seconds * rate_hz)
    block = signal_rows(lay, 10_000)
    rec = Recorder(tmp / f"rate_{case}.mcap", {"ncic": {"version": "bench"}})
    rec.add_tick_layout(lay, names, radii, scene_every=VIZ_EVERY if scene_in_writer else 0)
    h_tf = rec.add_topic("/tf", TOPIC_SCHEMAS["/tf"])
    h_sc = None if scene_in_writer else rec.add_topic("/scene", TOPIC_SCHEMAS["/scene"])
    wpid = rec._proc.pid
    cpu0 = _cpu_s(wpid)
    cost = np.zeros(n)
    viz_cost = []
    row = np.empty(lay.size)
    period = 1.0 / rate_hz
    clock = time.perf_counter
    t_start = clock() + 0.02
    for k in range(n):
        deadline = t_start + k * period
        while clock() < deadline:
            pass
        row[:] = block[k % len(block)]
        row[0] = k * 1e-3  # controller time: 1 ms per tick
        c0 = clock()
        rec.push_tick(row)
        cost[k] = clock() - c0
        if k % VIZ_EVERY == 0:
            c0 = clock()
            rec.push(h_tf, row[0], build_tf(lay, row))
            if h_sc is not None:
                rec.push(h_sc, row[0], build_scene(lay, names, radii, row))
            viz_cost.append(clock() - c0)
    wall = clock() - t_start
    lag = 0
    rows = rec._rows
    if rows is not None:
        lag = int(rows.hdr[0] - rows.hdr[1])  # rows still waiting when the producer stopped
    cpu1 = _cpu_s(wpid)
    t_close = clock()
    st = rec.close()
    close_s = clock() - t_close
    return {"case": case, "scene": "writer" if scene_in_writer else "control", "rows": n, "rate_hz": n / wall,
            "target_rate_hz": rate_hz, "seconds": wall,
            "push_tick_us": {"p50": float(np.median(cost) * 1e6), "p99": float(np.percentile(cost, 99) * 1e6),
                             "max": float(cost.max() * 1e6), "mean": float(np.mean(cost) * 1e6)},
            "viz_us_p50": float(np.median(viz_cost) * 1e6),
            # everything recording costs the control process, per tick: the row, plus the
            # /tf (+ /scene) building and pushing of every VIZ_EVERY-th tick spread over the ticks
            # (medians: on a loaded machine a mean is dominated by preemptions inside the timing)
            "recording_us_per_tick": float((np.median(cost) + np.median(viz_cost) / VIZ_EVERY) * 1e6),
            "recording_us_per_tick_mean": float((np.sum(cost) + np.sum(viz_cost)) / n * 1e6),
            "dropped": st.dropped, "messages": st.messages, "backlog_rows_at_end": lag, "close_s": close_s,
            "writer_cpu_fraction": (cpu1 - cpu0) / wall, "file_mb": st.bytes / 1e6,
            # load-independent: rows the writer handled per second of its own CPU time
            "writer_rows_per_cpu_s": (n - st.dropped - lag) / max(cpu1 - cpu0, 1e-9),
            "loadavg_1min": os.getloadavg()[0]}


def loop(mode: str | None, tmp: Path, seconds: float, viz_every: int, work_us: float) -> dict:
    """1 kHz loop for ``seconds``; mode None = no recording. Panda layout."""
    lay, names, radii = CASES["panda"]
    block = signal_rows(lay, 1000)
    rec = None
    if mode is not None:
        rec = Recorder(tmp / f"loop_{mode}.mcap", {"ncic": {"version": "bench"}}, mode=mode)
        rec.add_tick_layout(lay, names, radii)
        h_tf, h_sc = rec.add_topic("/tf", TOPIC_SCHEMAS["/tf"]), rec.add_topic("/scene", TOPIC_SCHEMAS["/scene"])
    period = 1e-3
    n = int(seconds / period)
    late = np.zeros(n)
    push = np.zeros(n)
    a = np.random.default_rng(0).standard_normal((7, 7))
    row = np.empty(lay.size)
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
            row[:] = block[k % len(block)]
            row[0] = k * period
            p0 = time.perf_counter()
            vz = viz(lay, names, row) if k % viz_every == 0 else None
            rec.push_tick(row)
            if vz is not None:
                rec.push(h_tf, row[0], vz[0])
                rec.push(h_sc, row[0], vz[1])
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
    ap.add_argument("--seconds", type=float, default=3.0, help="duration of each 1 kHz loop")
    ap.add_argument("--rate-seconds", type=float, default=None,
                    help="duration of each 50 kHz push run (default: 10, or 2 when --seconds < 1)")
    ap.add_argument("--rate-hz", type=float, default=RATE_HZ, help="rows per second of the push runs (50× = 50000)")
    ap.add_argument("--viz-every", type=int, default=VIZ_EVERY, help="publish /tf and /scene every N ticks")
    ap.add_argument("--work-us", type=float, default=40.0, help="simulated control compute per tick [µs]")
    ap.add_argument("--json", help="write the results to this file")
    a = ap.parse_args(argv)
    rate_s = a.rate_seconds if a.rate_seconds is not None else (2.0 if a.seconds < 1 else 10.0)
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        writers = [writer_throughput(tmp, c) for c in CASES]
        jsons = [json_throughput(tmp, c) for c in CASES]
        rates = [rate(tmp, c, rate_s, a.rate_hz, scene_in_writer=w) for c in CASES for w in (False, True)]
        loops = [loop(m, tmp, a.seconds, a.viz_every, a.work_us) for m in (None, "thread", "process")]
    print(f"writer alone (CDR rows, zstd, 100 ms chunks) vs the JSON path ({len(tick_topics(CASES['panda'][0]))} "
          "per-tick topics)")
    hdr = (f"{'layout':<9} {'ticks/s':>9} {'msg/s':>9} {'B/tick CDR':>10} {'B/tick file':>11}   "
           f"{'JSON ticks/s':>12} {'msg/s':>8}")
    print(hdr + "\n" + "-" * len(hdr))
    for w, j in zip(writers, jsons):
        print(f"{w['case']:<9} {w['ticks_per_s']:>9.0f} {w['messages_per_s']:>9.0f} {w['cdr_bytes_per_tick']:>10} "
              f"{w['file_bytes_per_tick']:>11.0f}   {j['ticks_per_s']:>12.0f} {j['messages_per_s']:>8.0f}")
    print(f"\n{a.rate_hz:.0f} rows/s pushed for {rate_s:g} s ({a.rate_hz / 1000:g}× real time), process recorder, "
          f"/tf+/scene every {VIZ_EVERY} rows")
    hdr = (f"{'layout':<9} {'/scene by':<8} {'rate':>6} {'push_tick p50':>13} {'p99':>5} {'rec/tick':>8} "
           f"{'/tf+/scene':>10} {'dropped':>8} {'writer CPU':>10} {'rows/CPU-s':>10}")
    print(hdr + "\n" + "-" * len(hdr))
    for r in rates:
        pu = r["push_tick_us"]
        print(f"{r['case']:<9} {r['scene']:<8} {r['rate_hz']:>6.0f} {pu['p50']:>13.2f} {pu['p99']:>5.2f} "
              f"{r['recording_us_per_tick']:>8.2f} {r['viz_us_p50']:>10.1f} {r['dropped']:>8} "
              f"{r['writer_cpu_fraction'] * 100:>9.0f}% {r['writer_rows_per_cpu_s']:>10.0f}")
    print("(µs; rec/tick = what the control process spends on recording per tick: push_tick p50 plus the "
          f"/tf (and /scene) building and pushing p50 of every {VIZ_EVERY}th tick, amortised)")
    print(f"(load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores: a writer that gets less than a "
          "core drops rows)")
    print(f"\n1 kHz loop (Panda row), {a.seconds:g} s each, {a.work_us:g} µs compute, "
          f"/tf+/scene every {a.viz_every} ticks")
    hdr = (f"{'recording':<10} {'late p50':>9} {'p99':>8} {'p99.9':>8} {'max':>8}  "
           f"{'push p50':>9} {'p99':>8} {'max':>8} {'overruns':>8} {'dropped':>8}")
    print(hdr + "\n" + "-" * len(hdr))
    for r in loops:
        la, pu = r["lateness_us"], r["push_us"]
        print(f"{r['mode']:<10} {la['p50']:>9.1f} {la['p99']:>8.1f} {la['p99.9']:>8.1f} {la['max']:>8.1f}  "
              f"{pu['p50']:>9.1f} {pu['p99']:>8.1f} {pu['max']:>8.1f} {r['overruns']:>8} {r.get('dropped', 0):>8}")
    print("(µs; lateness = wake − deadline; push = all recording work of one tick: the row, plus building and "
          "pushing /tf and /scene on viz ticks)")
    if a.json:
        panda = next(w for w in writers if w["case"] == "panda")
        Path(a.json).write_text(json.dumps({
            "throughput": panda,  # bench.py's summary line reads messages_per_s
            "writer": writers, "json_writer": jsons, "rate": rates, "loops": loops,
            "targets": {"push_tick_p50_us_le": 5.0, "dropped_at_50x_eq": 0,
                        "writer_ticks_per_s_ge": RATE_HZ},
            "args": vars(a)}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
