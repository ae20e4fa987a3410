"""Live-stream benchmark: loop lateness of a paced run with and without a Foxglove client.

    python tools/bench_live.py [--seconds 5] [--rounds 3] [--rate 1000] [--json FILE]

One paced run (the demo arm, measured accelerations, two spheres; recording on, as ``ncic run``
does) per variant and round, variants interleaved (in reverse order every other round) so that
slow drifts of the machine's load hit every variant alike:

* ``off``           no live stream;
* ``live, no client`` the server listening, nobody connected;
* ``live, slow client`` a client (its own process) subscribed to every channel that reads one
  message every 50 ms: its TCP window fills, the server drops its oldest messages;
* ``live, client``  a client that reads as fast as it can.

The table holds the medians over rounds of the loop's lateness p50 / p99 / max [µs] and
overruns, and p99 relative to ``off`` measured in the same round (median of the ratios).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SETS = ["controller.acceleration=measured",
        "controller.spheres=[{name: joint4, at: {frame: j4}, radius: 0.1, Mo: 0.5, Bo: 40, Ko: 200},"
        " {name: joint3, at: {frame: j3}, radius: 0.1, Mo: 0.5, Bo: 40, Ko: 200}]",
        "objects[0].motion={kind: linear, start: [0.0, 0.40, 0], velocity: [0.35, 0, 0]}"]

CLIENT = r"""
import json, sys, time
from websockets.sync.client import connect
port, delay, lifetime, n_channels = int(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4])
end = time.monotonic() + lifetime
with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.websocket.v1", "foxglove.sdk.v1"],
             open_timeout=30, max_size=None, max_queue=4) as ws:
    ws.recv(timeout=30)
    chans = {}
    while len(chans) < n_channels:
        m = ws.recv(timeout=30)
        if isinstance(m, str) and json.loads(m)["op"] == "advertise":
            chans.update({c["id"]: c for c in json.loads(m)["channels"]})
    ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": i, "channelId": c}
                                                             for i, c in enumerate(chans)]}))
    n = 0
    try:
        while time.monotonic() < end:
            ws.recv(timeout=60)
            n += 1
            if delay:
                time.sleep(delay)
    except Exception:
        pass
print(n)
"""

VARIANTS = ["off", "live, no client", "live, slow client", "live, client"]


def one_run(variant: str, seconds: float, rate: float, out: Path) -> dict:
    from ncic.config import load_config
    from ncic.live import LiveStream
    from ncic.runner import Session

    cfg, _raw = load_config(ROOT / "config" / "demo.yaml", SETS + [f"loop.rate_hz={rate:g}"])
    s = Session(cfg, base_dir=ROOT / "config", out=out, fast=False, duration=seconds, progress=False)
    client = None
    live = None
    if variant != "off":
        wants_client = variant != "live, no client"
        live = LiveStream("127.0.0.1", 0, wait_s=60.0 if wants_client else 0.0, linger_s=0.0, announce=False)
        if wants_client:
            delay = "0.05" if variant == "live, slow client" else "0"
            client = subprocess.Popen([sys.executable, "-c", CLIENT, str(live.port), delay, str(seconds + 3), "10"],
                                      stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        s.live = live
    try:
        summary = s.run()
    finally:
        stats = live.close() if live is not None else None
        received = None
        if client is not None:
            try:
                received = int((client.communicate(timeout=40)[0] or "0").strip() or 0)
            except (subprocess.TimeoutExpired, ValueError):
                client.kill()
                client.wait(5)
    lp = summary.loop
    return {"variant": variant, "p50_us": lp["lateness_p50_us"], "p99_us": lp["lateness_p99_us"],
            "max_us": lp["lateness_max_us"], "overruns": lp["overruns"], "compute_p50_us": lp["compute_p50_us"],
            "recorder_dropped": summary.recorder_dropped,
            "live_sent": None if stats is None else stats.sent,
            "live_dropped": None if stats is None else stats.dropped,
            "client_received": received,
            "burst_p99_us": None if stats is None or not stats.sent else stats.burst_p99_us,
            "burst_max_us": None if stats is None or not stats.sent else stats.burst_max_us}


def hot_path(n: int = 20000, reps: int = 5) -> dict[str, float]:
    """µs per call of what the loop pays: a push that is not due, and one that is (copy + queue)."""
    import numpy as np

    from ncic.live import LiveStream
    from ncic.record import scene_update
    from ncic.record.layout import TickLayout

    now = [0.0]
    live = LiveStream("127.0.0.1", 0, clock=lambda: now[0], linger_s=0.0, announce=False, queue_len=1 << 30)
    lay = TickLayout(m=7, k=8, p=3)
    live.add_tick_layout(lay, [f"s{i}" for i in range(8)], np.full(8, 0.1))
    live.add_topic("/scene")
    client = subprocess.Popen([sys.executable, "-c", CLIENT, str(live.port), "0", "60", "7"], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    out: dict[str, float] = {}
    try:
        deadline = time.monotonic() + 60
        while not live.subscribed and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.5)
        row = lay.new_row()
        scene = scene_update(0.0, [(f"s{i}", np.zeros(3), 0.1, i % 2 == 0) for i in range(8)], [np.ones(3)] * 3,
                             [(np.zeros(3), np.ones(3))] * 4)

        def timed(fn, advance: float) -> float:
            ts = []
            for _ in range(reps):
                t0 = time.perf_counter()
                for _ in range(n):
                    now[0] += advance
                    fn()
                ts.append((time.perf_counter() - t0) / n * 1e6)
                live._q.clear()
            return statistics.median(ts)

        out["push_tick, not due"] = timed(lambda: live.push_tick(row), 0.0)
        out["push_tick, due (row copy into the queue)"] = timed(lambda: live.push_tick(row), 1.0)
        out["push /scene dict, not due"] = timed(lambda: live.push("/scene", 0.0, scene), 0.0)
        out["push /scene dict, due (by reference into the queue)"] = timed(lambda: live.push("/scene", 0.0, scene), 1.0)
    finally:
        live.close()
        client.kill()
        client.wait(5)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="controller seconds per run")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--rate", type=float, default=1000.0, help="loop rate [Hz]")
    ap.add_argument("--json", help="write the raw results here")
    a = ap.parse_args(argv)
    rows: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="ncic-bench-live-") as tmp:
        for r in range(a.rounds):
            for v in (VARIANTS if r % 2 == 0 else VARIANTS[::-1]):  # order alternates per round
                res = one_run(v, a.seconds, a.rate, Path(tmp) / f"{r}-{VARIANTS.index(v)}.mcap")
                res["round"] = r
                rows.append(res)
                print(f"  round {r} {v:18s} p99 {res['p99_us']:8.1f} us  max {res['max_us']:8.1f} us  "
                      f"overruns {res['overruns']}", file=sys.stderr)
                time.sleep(0.5)
    ref = {r["round"]: r["p99_us"] for r in rows if r["variant"] == "off"}
    print(f"\nloop lateness, paced {a.rate:g} Hz, {a.seconds:g} s per run, medians of {a.rounds} rounds")
    print(f"{'variant':20s} {'p50 us':>9s} {'p99 us':>9s} {'max us':>9s} {'overruns':>9s} {'p99/off':>8s} "
          f"{'sent':>7s} {'dropped':>8s} {'received':>9s} {'burst':>6s} {'burst':>6s}")
    print(f"{'':106s}{'p99 us':>6s} {'max us':>6s}")
    table = {}
    for v in VARIANTS:
        rs = [r for r in rows if r["variant"] == v]

        def med(key, rs=rs):
            xs = [r[key] for r in rs if r[key] is not None]
            return statistics.median(xs) if xs else None

        ratio = statistics.median(r["p99_us"] / max(ref[r["round"]], 1e-9) for r in rs)
        table[v] = {k: med(k) for k in ("p50_us", "p99_us", "max_us", "overruns", "live_sent", "live_dropped",
                                        "client_received", "burst_p99_us", "burst_max_us")}
        table[v]["p99_ratio_to_off"] = ratio
        t = table[v]
        f = lambda x, w=9: f"{x:{w}.0f}" if x is not None else f"{'-':>{w}s}"  # noqa: E731
        print(f"{v:20s} {t['p50_us']:9.1f} {t['p99_us']:9.1f} {t['max_us']:9.1f} {t['overruns']:9.0f} "
              f"{ratio:8.2f} {f(t['live_sent'], 7)} {f(t['live_dropped'], 8)} {f(t['client_received'])} "
              f"{f(t['burst_p99_us'], 6)} {f(t['burst_max_us'], 6)}")
    hot = hot_path()
    print("\nhot path (control thread), client subscribed, 7 joints / 8 spheres / 3 objects; median of 5 x 20000 calls")
    for k, v in hot.items():
        print(f"  {k:44s} {v:7.2f} us")
    if a.json:
        Path(a.json).write_text(json.dumps({"rate_hz": a.rate, "seconds": a.seconds, "rounds": a.rounds,
                                            "table": table, "hot_path_us": hot, "runs": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
