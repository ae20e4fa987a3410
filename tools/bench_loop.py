#!/usr/bin/env python
"""Benchmark the fixed-rate loop at 1 kHz: how well does each way of looping hold the period?

Variants, run one after another in this process:

* ``ncic+fifo``  — :class:`ncic.loop.FixedRateLoop`, absolute deadlines, sleep + 200 µs spin,
  under SCHED_FIFO (plus mlockall and gc freeze) when permitted, otherwise noted and run
  without;
* ``ncic``       — the same loop with the default scheduler;
* ``naive``      — ``while True: work(); time.sleep(period)``.

For the ncic loop the period error is the lateness (wake-up − absolute deadline). The naive
loop has no deadlines, so its error is ``interval − period`` per tick, and its "missed"
count is the number of 1 ms grid slots it fell behind over the run (its drift in ticks).
``mean period`` is the mean interval between wake-ups.

    python tools/bench_loop.py [--seconds 10 | --quick] [--rate 1000] [--work-us 0] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import numpy as np

from ncic.loop import FixedRateLoop, LoopConfig, MonotonicClock, RealtimeGuard, Tick


def _busy(work_ns: int) -> None:
    if work_ns > 0:
        end = time.monotonic_ns() + work_ns
        while time.monotonic_ns() < end:
            pass


def _pct(x: np.ndarray) -> dict[str, float]:
    if x.size == 0:
        return {"p50": 0.0, "p99": 0.0, "p999": 0.0, "max": 0.0}
    p = np.percentile(x, [50, 99, 99.9])
    return {"p50": float(p[0]), "p99": float(p[1]), "p999": float(p[2]), "max": float(x.max())}


def run_ncic(rate_hz: float, seconds: float, work_ns: int, fifo: bool, spin_ns: int) -> dict:
    n = int(round(seconds * rate_hz))
    cfg = LoopConfig(rate_hz=rate_hz, spin_ns=spin_ns, max_consecutive_overruns=None,
                     sched_fifo_priority=80 if fifo else None, cpu_affinity=None, mlockall=fifo,
                     gc="freeze" if fifo else "default")
    loop = FixedRateLoop(cfg, MonotonicClock(spin_ns))

    def cb(t: Tick) -> bool:
        _busy(work_ns)
        return True

    with RealtimeGuard(cfg) as g:
        st = loop.run(cb, max_ticks=n)
    lat_us = st.timing["lateness_ns"] / 1e3
    return {
        "ticks": st.ticks, "seconds": st.duration_ns * 1e-9, "mean_period_us": st.mean_period_ns / 1e3,
        "error_us": _pct(lat_us), "missed": st.missed_deadlines, "overruns": st.overruns,
        "compute_us": _pct(st.timing["compute_ns"] / 1e3), "notes": g.warnings,
        "error_kind": "lateness (wake - deadline)",
    }


def run_naive(rate_hz: float, seconds: float, work_ns: int) -> dict:
    n = int(round(seconds * rate_hz))
    period_s = 1.0 / rate_hz
    P = 1e9 / rate_hz
    wakes = np.zeros(n, dtype=np.int64)
    now = time.monotonic_ns
    for i in range(n):
        wakes[i] = now()
        _busy(work_ns)
        time.sleep(period_s)
    end = now()
    intervals = np.diff(wakes)
    err_us = (intervals - P) / 1e3
    elapsed = end - wakes[0]
    behind = max(0, int(elapsed // P) - n)  # grid slots that got no tick
    return {
        "ticks": n, "seconds": elapsed * 1e-9, "mean_period_us": float(intervals.mean() / 1e3),
        "error_us": _pct(err_us), "missed": behind, "overruns": None, "notes": [],
        "error_kind": "interval - period",
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="duration per variant [s] (default 10)")
    ap.add_argument("--quick", action="store_true", help="2 s per variant")
    ap.add_argument("--rate", type=float, default=1000.0, help="loop rate [Hz] (default 1000)")
    ap.add_argument("--work-us", type=float, default=0.0, help="busy work per tick [us] (default 0)")
    ap.add_argument("--spin-us", type=float, default=200.0, help="final spin of the ncic loop [us]")
    ap.add_argument("--json", metavar="FILE", help="write the results as JSON")
    a = ap.parse_args(argv)
    seconds = 2.0 if a.quick else a.seconds
    if not seconds > 0 or not a.rate > 0:
        print("bench_loop: --seconds and --rate must be > 0", file=sys.stderr)
        return 2
    work_ns, spin_ns = int(a.work_us * 1e3), int(a.spin_us * 1e3)

    results = {
        "ncic+fifo": run_ncic(a.rate, seconds, work_ns, True, spin_ns),
        "ncic": run_ncic(a.rate, seconds, work_ns, False, spin_ns),
        "naive": run_naive(a.rate, seconds, work_ns),
    }
    P_us = 1e6 / a.rate
    print(f"loop benchmark: {a.rate:g} Hz ({P_us:g} us), {seconds:g} s per variant, "
          f"work {a.work_us:g} us/tick, {os.cpu_count()} CPUs, {platform.platform()}")
    hdr = (f"{'variant':<10} {'ticks':>7} {'mean period us':>15} {'p50 us':>8} {'p99 us':>8} {'p99.9 us':>9} "
           f"{'max us':>9} {'missed':>7} {'overruns':>8}")
    print(hdr)
    print("-" * len(hdr))
    for name, r in results.items():
        e = r["error_us"]
        ov = "-" if r["overruns"] is None else str(r["overruns"])
        print(f"{name:<10} {r['ticks']:>7} {r['mean_period_us']:>15.3f} {e['p50']:>8.1f} {e['p99']:>8.1f} "
              f"{e['p999']:>9.1f} {e['max']:>9.1f} {r['missed']:>7} {ov:>8}")
    print("period error: ncic = lateness (wake - absolute deadline); naive = interval - period")
    for name, r in results.items():
        dev = (r["mean_period_us"] - P_us) / P_us * 100
        print(f"mean period {name}: {r['mean_period_us']:.3f} us ({dev:+.2f} % vs {P_us:g} us)")
        for note in r["notes"]:
            print(f"  note ({name}): {note}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"rate_hz": a.rate, "seconds": seconds, "work_us": a.work_us, "spin_us": a.spin_us,
                       "cpus": os.cpu_count(), "platform": platform.platform(), "results": results},
                      f, indent=2)
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
