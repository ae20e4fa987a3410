"""Fixed-rate loop, real-time options and watchdog: timing asserted numerically.

Wall-clock tests run the loop under SCHED_FIFO when the process may (root here) so that a
noisy 2-core VM does not turn a scheduling hiccup into a failure; the guard restores the
scheduler afterwards. They still pass without it on a quiet machine.
"""

from __future__ import annotations

import gc
import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from ncic.loop import (
    FixedRateLoop,
    LoopConfig,
    MonotonicClock,
    RealtimeGuard,
    SteppedClock,
    StopReason,
    Tick,
    apply_realtime,
)
from ncic.watchdog import Watchdog

MS = 1_000_000


def loop_config(**options) -> LoopConfig:
    """A loop configuration with every option given (LoopConfig has no defaults of its own; the
    run's come from ``loop.*`` through ncic.resolve): 1 kHz, 200 us spin, stop after 10 overruns
    in a row, no real-time options, unless a test asks for others."""
    given = dict(rate_hz=1000.0, spin_ns=200_000, max_consecutive_overruns=10, sched_fifo_priority=None,
                 cpu_affinity=None, mlockall=False, gc="default")
    given.update(options)
    return LoopConfig(**given)


def _rt_guard() -> RealtimeGuard:
    return RealtimeGuard(loop_config(sched_fifo_priority=50))


# ---------------------------------------------------------------------------------------------
# configuration
# ---------------------------------------------------------------------------------------------
def test_config_rate_and_period_resolve_consistently():
    c = loop_config(rate_hz=1000.0)
    assert c.period_ns == 1_000_000 and c.rate_hz == 1000.0
    c = loop_config(rate_hz=None, period_ns=2_600_000)  # the paper's 2.6 ms robust loop
    assert c.period_ns == 2_600_000 and c.rate_hz == pytest.approx(1e9 / 2.6e6)
    with pytest.raises(ValueError, match="disagree"):
        loop_config(rate_hz=1000.0, period_ns=2_000_000)
    with pytest.raises(ValueError, match="gc"):
        loop_config(gc="sometimes")
    with pytest.raises(ValueError, match="rate_hz"):
        loop_config(rate_hz=0.0)
    with pytest.raises(ValueError, match="max_consecutive_overruns"):
        loop_config(max_consecutive_overruns=0)
    # no option has a default of its own here (the run's come from loop.* via ncic.resolve)
    with pytest.raises(TypeError, match="max_consecutive_overruns"):
        LoopConfig(rate_hz=1000.0, spin_ns=0, sched_fifo_priority=None, cpu_affinity=None, mlockall=False,
                   gc="default")


# ---------------------------------------------------------------------------------------------
# SteppedClock: exact arithmetic
# ---------------------------------------------------------------------------------------------
def test_stepped_clock_absolute_deadlines_do_not_drift():
    # 3 kHz: P = 333_333 ns is not exact; deadlines are t0 + k*P in integers, so tick k is at
    # exactly k*P and the mean period is exactly P (no accumulated rounding).
    cfg = loop_config(rate_hz=3000.0)
    P = cfg.period_ns
    assert P == 333_333
    clock = SteppedClock(start_ns=123)
    seen = []

    def cb(t: Tick) -> bool:
        seen.append((t.k, t.t_ns, clock.now_ns(), t.lateness_ns, t.dt_ns, t.period_ns))
        return True

    st = FixedRateLoop(cfg, clock).run(cb, max_ticks=3000)
    assert st.ticks == 3000 and st.stop_reason is StopReason.MAX_TICKS
    k, t_ns, now, lat, dt, per = (np.array(c) for c in zip(*seen))
    np.testing.assert_array_equal(t_ns, k * P)
    np.testing.assert_array_equal(now, 123 + k * P)
    assert np.all(lat == 0) and np.all(dt == P) and np.all(per == P)
    assert st.mean_period_ns == P and st.overruns == 0 and st.missed_deadlines == 0
    assert st.duration_ns == 2999 * P


class OversleepingClock(SteppedClock):
    """A SteppedClock whose wake-ups come late by a known pseudo-random 0..300 us (like a
    kernel timer), to check that lateness and compute never accumulate into the schedule."""

    def __init__(self, seed: int = 1):
        super().__init__()
        self.rng = np.random.default_rng(seed)
        self.late: list[int] = []

    def sleep_until(self, deadline_ns: int) -> None:
        super().sleep_until(deadline_ns)
        j = int(self.rng.integers(0, 300_000))
        self.late.append(j)
        self.advance(j)


def test_jitter_and_compute_time_do_not_accumulate():
    cfg = loop_config(rate_hz=1000.0, max_consecutive_overruns=None)
    P = cfg.period_ns
    clock = OversleepingClock()
    wakes, lat = [], []

    def cb(t: Tick) -> bool:
        wakes.append(clock.now_ns())
        lat.append(t.lateness_ns)
        clock.advance(400_000)  # 0.4 ms of compute: late wake + compute < P, no overrun
        return True

    st = FixedRateLoop(cfg, clock).run(cb, max_ticks=2000)
    k = np.arange(2000)
    late = np.array(clock.late)
    np.testing.assert_array_equal(np.array(wakes) - k * P, late)  # wake k = k*P + its own jitter only
    np.testing.assert_array_equal(lat, late)
    assert st.overruns == 0 and st.missed_deadlines == 0
    assert st.mean_period_ns == pytest.approx(P, abs=300_000 / 1999)  # exact up to end-point jitter
    assert st.lateness.max == late.max() and st.compute.p50 == 400_000


def test_overrun_accounting_is_exact_with_stepped_clock():
    cfg = loop_config(rate_hz=1000.0)
    P = cfg.period_ns
    clock = SteppedClock()
    loop = FixedRateLoop(cfg, clock)
    seen: dict[int, tuple] = {}

    def cb(t: Tick) -> bool:
        seen[t.k] = (t.slot, t.t_ns, t.dt_ns, t.missed, t.last_overrun, t.last_compute_ns, t.lateness_ns)
        if t.k == 10:
            clock.advance(3 * P)  # compute takes 3 periods
        elif t.k == 20:
            clock.advance(P + P // 2)  # 1.5 periods: next deadline served half a period late
        else:
            clock.advance(1000 * t.k)  # 1 us per k of compute: recorded exactly
        return True

    st = loop.run(cb, max_ticks=40)
    assert st.stop_reason is StopReason.MAX_TICKS and st.ticks == 40  # the loop continued
    assert st.overruns == 2
    assert st.missed_deadlines == 2  # 11P and 12P; 13P is served at once (no burst catch-up)
    # tick 11 serves deadline 13P, knows it stepped 3P, 2 missed, previous overran
    assert seen[11][:6] == (13, 13 * P, 3 * P, 2, True, 3 * P)
    assert seen[11][6] == 0
    # tick 20 ends at slot 20 + 1.5P: deadline 21P served 0.5P late, nothing missed
    assert seen[21][0] == 23  # slots shifted by the 2 missed deadlines
    assert seen[21][6] == P // 2 and seen[21][3] == 0 and seen[21][4] is True
    tm = st.timing
    assert tm["overrun"].sum() == 2 and tm["overrun"][10] and tm["overrun"][20]
    assert tm["missed"][10] == 2 and tm["missed"][20] == 0
    assert tm["compute_ns"][5] == 5000 and tm["compute_ns"][10] == 3 * P
    assert st.max_lateness_ns == P // 2 and st.lateness.max == P // 2
    # the loop exposes the latest tick cheaply
    assert loop.last_compute_s == pytest.approx(39e-6) and loop.last_overrun is False


def test_consecutive_overruns_stop_the_loop_with_a_reason():
    cfg = loop_config(rate_hz=1000.0, max_consecutive_overruns=4)
    clock = SteppedClock()

    def always_late(t: Tick) -> bool:
        clock.advance(cfg.period_ns * 3 // 2)
        return True

    st = FixedRateLoop(cfg, clock).run(always_late, max_ticks=100)
    assert st.stop_reason is StopReason.OVERRUNS and st.ticks == 4 and st.overruns == 4
    assert "4 consecutive overruns" in st.stop_detail

    # alternate late/on time: overruns never consecutive => no stop
    clock2 = SteppedClock()

    def every_other(t: Tick) -> bool:
        if t.k % 2 == 0:
            clock2.advance(cfg.period_ns * 3 // 2)
        return True

    st2 = FixedRateLoop(cfg, clock2).run(every_other, max_ticks=100)
    assert st2.stop_reason is StopReason.MAX_TICKS and st2.overruns == 50


def test_callback_false_stops_and_ring_buffer_keeps_the_latest_ticks_in_order():
    cfg = loop_config(rate_hz=1000.0, stats_capacity=8)
    clock = SteppedClock()

    def cb(t: Tick) -> bool:
        clock.advance(1000 * t.k)
        return t.k < 19

    st = FixedRateLoop(cfg, clock).run(cb)
    assert st.stop_reason is StopReason.CALLBACK and st.ticks == 20
    np.testing.assert_array_equal(st.timing["compute_ns"], 1000 * np.arange(12, 20))
    assert st.max_compute_ns == 19_000
    assert st.compute.p50 == pytest.approx(np.percentile(1000 * np.arange(12, 20), 50))


def test_gc_freeze_mode_during_run_and_restored_after():
    assert gc.isenabled()
    cfg = loop_config(rate_hz=1000.0, gc="freeze")
    seen = []

    def cb(t: Tick) -> bool:
        seen.append((gc.isenabled(), gc.get_freeze_count()))
        return True

    FixedRateLoop(cfg, SteppedClock()).run(cb, max_ticks=3)
    assert all(not en and fc > 0 for en, fc in seen)
    assert gc.isenabled() and gc.get_freeze_count() == 0


def test_a_continuing_run_skips_the_full_gc_pass(monkeypatch):
    """``run(collect=False)`` (the runner's safe stop after an overrun storm, drives enabled and
    watchdog armed) starts its ticks without gc.collect() — a full pass over a large heap takes
    hundreds of ms — yet still runs frozen with the collector off; a fresh run does collect."""
    calls = []
    monkeypatch.setattr(gc, "collect", lambda *a: calls.append(a) or 0)
    cfg = loop_config(gc="freeze")
    seen = []

    def cb(t: Tick) -> bool:
        seen.append((gc.isenabled(), gc.get_freeze_count() > 0))
        return True

    loop = FixedRateLoop(cfg, SteppedClock())
    loop.run(cb, max_ticks=2)
    assert len(calls) == 1
    loop.run(cb, max_ticks=2, collect=False)
    assert len(calls) == 1 and seen == [(False, True)] * 4
    assert gc.isenabled() and gc.get_freeze_count() == 0


# ---------------------------------------------------------------------------------------------
# MonotonicClock: real time
# ---------------------------------------------------------------------------------------------
def test_monotonic_clock_sleep_until_wakes_on_the_deadline():
    clock = MonotonicClock(spin_ns=200_000)
    errs = []
    with _rt_guard():
        for _ in range(20):
            d = clock.now_ns() + 2 * MS
            clock.sleep_until(d)
            errs.append(clock.now_ns() - d)
    errs = np.array(errs)
    assert errs.min() >= 0  # never early
    assert np.median(errs) < 50_000  # the spin lands within 50 us (typically ~1 us)


def _run_real(cfg: LoopConfig, cb, max_ticks: int):
    with _rt_guard():
        return FixedRateLoop(cfg, MonotonicClock(cfg.spin_ns)).run(cb, max_ticks=max_ticks)


def test_monotonic_loop_200_ticks_at_1khz_holds_the_rate():
    cfg = loop_config(rate_hz=1000.0, max_consecutive_overruns=None)
    for _attempt in range(2):  # one retry: a VM can steal a few ms once in a while
        st = _run_real(cfg, lambda t: True, 200)
        if st.missed_deadlines == 0:
            break
    assert st.ticks == 200
    # tick 199 is scheduled at 199 ms; the run ends right after it
    assert abs(st.duration_ns * 1e-9 - 0.2) < 0.02 * 0.2
    assert abs(st.mean_period_ns - 1e6) < 0.01 * 1e6
    assert st.lateness.p50 < 100_000


def test_monotonic_overrun_of_three_periods_is_counted_and_the_loop_continues():
    cfg = loop_config(rate_hz=200.0, max_consecutive_overruns=3)  # 5 ms: robust against VM noise
    P = cfg.period_ns

    def cb(t: Tick) -> bool:
        if t.k == 10:
            time.sleep(3 * P * 1e-9)
        return True

    st = _run_real(cfg, cb, 30)
    assert st.stop_reason is StopReason.MAX_TICKS and st.ticks == 30
    assert st.timing["overrun"][10]
    assert st.timing["missed"][10] in (2, 3)
    assert st.overruns == 1 and st.missed_deadlines in (2, 3)


def test_stop_from_another_thread_exits_after_the_current_tick():
    cfg = loop_config(rate_hz=1000.0, max_consecutive_overruns=None)
    loop = FixedRateLoop(cfg, MonotonicClock())
    called = []

    def stopper():
        called.append(time.monotonic_ns())
        loop.stop()

    timer = threading.Timer(0.05, stopper)
    timer.start()
    st = loop.run(lambda t: True, max_ticks=10_000)
    exited = time.monotonic_ns()
    timer.join()
    assert st.stop_reason is StopReason.STOP_REQUESTED
    assert 10 <= st.ticks < 1000
    assert exited - called[0] < 20 * MS  # within a tick or two (+ VM noise), not the 10 s run


def test_stop_before_run_is_not_lost_and_is_consumed():
    loop = FixedRateLoop(loop_config(rate_hz=1000.0), SteppedClock())
    loop.stop()
    st = loop.run(lambda t: True, max_ticks=100)
    assert st.stop_reason is StopReason.STOP_REQUESTED and st.ticks == 1
    assert loop.run(lambda t: True, max_ticks=100).stop_reason is StopReason.MAX_TICKS


@pytest.mark.skipif(not hasattr(signal, "setitimer"), reason="needs setitimer")
def test_stop_from_a_signal_handler():
    cfg = loop_config(rate_hz=1000.0, max_consecutive_overruns=None)
    loop = FixedRateLoop(cfg, MonotonicClock())
    old = signal.signal(signal.SIGALRM, lambda *_: loop.stop())
    try:
        signal.setitimer(signal.ITIMER_REAL, 0.03)
        st = loop.run(lambda t: True, max_ticks=5000)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
    assert st.stop_reason is StopReason.STOP_REQUESTED and 5 <= st.ticks < 1000


# ---------------------------------------------------------------------------------------------
# real-time options (in a subprocess: they change the process)
# ---------------------------------------------------------------------------------------------
_RT_SNIPPET = """
import json, os, sys
from ncic.loop import LoopConfig, apply_realtime
if sys.argv[1] == 'nobody':
    os.setgid(65534); os.setuid(65534)
cfg = LoopConfig(rate_hz=1000.0, spin_ns=0, max_consecutive_overruns=None, gc="default",
                 sched_fifo_priority=int(sys.argv[2]), cpu_affinity=json.loads(sys.argv[3]), mlockall=True)
w = apply_realtime(cfg)
print(json.dumps({"warnings": w, "policy": os.sched_getscheduler(0), "fifo": os.SCHED_FIFO,
                  "affinity": sorted(os.sched_getaffinity(0))}))
"""


def _rt_subprocess(user: str, prio: int, cpus: list[int]) -> dict:
    out = subprocess.run([sys.executable, "-c", _RT_SNIPPET, user, str(prio), json.dumps(cpus)],
                         capture_output=True, text=True, timeout=60, check=True)
    return json.loads(out.stdout)


@pytest.mark.skipif(not sys.platform.startswith("linux") or os.geteuid() != 0, reason="needs root on Linux")
def test_apply_realtime_as_root_applies_everything():
    r = _rt_subprocess("root", 60, [0])
    assert r["warnings"] == [] and r["policy"] == r["fifo"] and r["affinity"] == [0]


@pytest.mark.skipif(not sys.platform.startswith("linux") or os.geteuid() != 0, reason="needs root to drop to nobody")
def test_apply_realtime_not_permitted_falls_back_with_one_warning_per_option():
    r = _rt_subprocess("nobody", 60, [0, 999])
    w = r["warnings"]
    assert r["policy"] != r["fifo"]
    assert len(w) == 3, w  # sched (EPERM), affinity (CPU 999 does not exist), mlockall (limit)
    assert w[0].startswith("sched_fifo_priority=60: refused (EPERM") and "default scheduler" in w[0]
    assert w[1] == "cpu_affinity=[0, 999]: CPUs [999] not available; pinned to [0]"
    assert w[2].startswith("mlockall: refused")


def test_apply_realtime_never_raises_on_bad_values():
    cfg = loop_config(sched_fifo_priority=1000, cpu_affinity=[10_000])
    w = apply_realtime(cfg)  # invalid priority and CPU: refused, nothing changed
    assert len(w) == 2 and w[0].startswith("sched_fifo_priority=1000") and w[1].startswith("cpu_affinity")
    if hasattr(os, "sched_getscheduler"):
        assert os.sched_getscheduler(0) != os.SCHED_FIFO


@pytest.mark.skipif(not sys.platform.startswith("linux") or os.geteuid() != 0, reason="needs root on Linux")
def test_realtime_guard_applies_fifo_and_restores_the_scheduler():
    """Permitted (root): SCHED_FIFO inside, no warning, the previous policy after."""
    before = os.sched_getscheduler(0)
    with RealtimeGuard(loop_config(sched_fifo_priority=10)) as g:
        inside = os.sched_getscheduler(0)
    assert inside == os.SCHED_FIFO and g.warnings == []
    assert os.sched_getscheduler(0) == before


_GUARD_SNIPPET = """
import json, os
from ncic.loop import LoopConfig, RealtimeGuard
os.setgid(65534); os.setuid(65534)
before = os.sched_getscheduler(0)
cfg = LoopConfig(rate_hz=1000.0, spin_ns=0, max_consecutive_overruns=None, gc="default", sched_fifo_priority=10,
                 cpu_affinity=None, mlockall=False)
with RealtimeGuard(cfg) as g:
    inside = os.sched_getscheduler(0)
print(json.dumps({"before": before, "inside": inside, "after": os.sched_getscheduler(0), "warnings": g.warnings,
                  "fifo": os.SCHED_FIFO}))
"""


@pytest.mark.skipif(not sys.platform.startswith("linux") or os.geteuid() != 0, reason="needs root to drop to nobody")
def test_realtime_guard_refused_warns_once_and_changes_nothing():
    """Not permitted (nobody): the scheduler never changes and exactly one warning says why."""
    out = subprocess.run([sys.executable, "-c", _GUARD_SNIPPET], capture_output=True, text=True, timeout=60,
                         check=True)
    r = json.loads(out.stdout)
    assert r["before"] == r["inside"] == r["after"] != r["fifo"]
    assert len(r["warnings"]) == 1 and r["warnings"][0].startswith("sched_fifo_priority=10: refused (EPERM")


# ---------------------------------------------------------------------------------------------
# watchdog
# ---------------------------------------------------------------------------------------------
def test_watchdog_fires_once_on_a_real_stall_within_k_plus_slack_periods():
    period, k = 1e-3, 20
    fired: list[tuple[int, str]] = []
    wd = Watchdog(period, k, lambda reason: fired.append((time.monotonic_ns(), reason)))
    cfg = loop_config(rate_hz=1000.0, max_consecutive_overruns=None)
    stall_at = 60
    marks = {}

    def cb(t: Tick) -> bool:
        wd.kick()
        if t.k == stall_at:
            marks["kick"] = wd.last_kick_ns
            time.sleep(0.1)  # the loop hangs for 100 ms = 5 k periods
            marks["resumed"] = time.monotonic_ns()
        return True

    wd.start()
    try:
        with _rt_guard():
            FixedRateLoop(cfg, MonotonicClock()).run(cb, max_ticks=stall_at + 40)
    finally:
        wd.stop()
        wd.stop()  # safe twice
    assert len(fired) == 1, fired  # not during the 60 regular ticks, once during the stall
    t_fire, reason = fired[0]
    delay_periods = (t_fire - marks["kick"]) / (period * 1e9)
    assert k <= delay_periods <= k + 15  # check every k/4 periods + thread wake-up slack
    assert t_fire < marks["resumed"]
    assert reason.startswith("watchdog: no loop tick for") and "20 periods" in reason
    assert wd.fired and wd.error is None


def test_watchdog_stop_before_start_and_on_stall_error_is_kept():
    wd = Watchdog(1e-3, 5, lambda r: None)
    wd.stop()  # before start: no-op
    boom = Watchdog(1e-3, 5, lambda r: (_ for _ in ()).throw(RuntimeError("hal gone")), check_s=1e-3)
    boom.start()
    time.sleep(0.05)
    boom.stop()
    boom.stop()
    assert boom.fired and isinstance(boom.error, RuntimeError)
    with pytest.raises(ValueError):
        Watchdog(0.0, 5, lambda r: None)
