"""Fixed-rate control loop: owns the clock and nothing else (the tick itself: :mod:`ncic.tick`).

Usage, libfranka style::

    cfg = run.loop.loop_config(fast=False, duration=5.0)   # run = ncic.resolve.resolve(config, robot)
    loop = FixedRateLoop(cfg, MonotonicClock(spin_ns=cfg.spin_ns))
    warnings = apply_realtime(cfg)             # before run(); one line per refused option
    stats = loop.run(lambda tick: controller_step(tick), max_ticks=None)
    if stats.stop_reason is StopReason.OVERRUNS: ...   # the caller turns it into a safe stop

Timing model (all integers in nanoseconds):

* tick ``k`` is served at the absolute deadline ``t0 + slot·P`` (``P`` the period, ``t0`` the
  start). Deadlines are absolute, so sleep error never accumulates (no drift): the mean period
  is exactly ``P`` whatever the per-tick jitter.
* *lateness* (the wake-up's period error) = actual wake time − scheduled deadline, ≥ 0.
* *compute* = time from wake-up until the callback returned.
* *overrun*: the callback finished after the next deadline. The loop then does **not** run a
  burst of catch-up ticks: it serves only the most recent deadline that has already passed,
  at once, and counts the deadlines in between as *missed*. A callback that takes 3 periods
  at tick 10 (deadline ``10P``) ends at ``13P + ε``: deadlines ``11P`` and ``12P`` are missed,
  ``13P`` is served ``ε`` late. ``Tick.dt_ns`` tells the callback the real step (here ``3P``).
* after ``max_consecutive_overruns`` overruns in a row the loop stops with
  ``StopReason.OVERRUNS``.

Nothing in the per-tick path allocates: one :class:`Tick` object is reused and the timing of
every tick goes into preallocated numpy ring buffers.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import enum
import errno
import gc
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

__all__ = [
    "Clock",
    "FixedRateLoop",
    "LoopConfig",
    "LoopStats",
    "MonotonicClock",
    "Percentiles",
    "RealtimeGuard",
    "STATS_CAPACITY",
    "SteppedClock",
    "StopReason",
    "Tick",
    "apply_realtime",
]


# --------------------------------------------------------------------------------------------
# clocks
# --------------------------------------------------------------------------------------------
class Clock(Protocol):
    """What the loop needs from a clock: integer ns time and sleeping to an absolute deadline."""

    def now_ns(self) -> int: ...

    def sleep_until(self, deadline_ns: int) -> None: ...


class MonotonicClock:
    """Wall clock: ``time.monotonic_ns``; sleeps to ``spin_ns`` before the deadline, then spins.

    ``time.sleep`` wakes late by the kernel's timer slack (50 µs for normal threads) plus
    scheduling latency; the final busy-wait absorbs that so the wake-up lands on the deadline.
    The spin holds the GIL and one core for ``spin_ns`` per tick; 200 µs at 1 kHz is 20 % of a
    core. ``spin_ns = 0`` disables spinning.
    """

    def __init__(self, spin_ns: int = 200_000):
        if spin_ns < 0:
            raise ValueError(f"spin_ns must be >= 0, got {spin_ns}")
        self.spin_ns = int(spin_ns)

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def sleep_until(self, deadline_ns: int) -> None:
        now = time.monotonic_ns
        spin = self.spin_ns
        remaining = deadline_ns - now()
        # loop: a signal handler may end the sleep early (PEP 475 retries, but be robust)
        while remaining > spin:
            time.sleep((remaining - spin) * 1e-9)
            remaining = deadline_ns - now()
        while now() < deadline_ns:
            pass


class SteppedClock:
    """Simulated clock for tests and ``--fast`` runs: never sleeps.

    ``sleep_until`` jumps the time to the deadline, so each tick advances time by exactly one
    period and tick ``k`` sees ``t_ns == k·P``. ``advance(ns)`` lets a callback simulate
    compute time (e.g. to exercise overrun handling deterministically).
    """

    def __init__(self, start_ns: int = 0):
        self._t = int(start_ns)

    def now_ns(self) -> int:
        return self._t

    def sleep_until(self, deadline_ns: int) -> None:
        if deadline_ns > self._t:
            self._t = int(deadline_ns)

    def advance(self, ns: int) -> None:
        if ns < 0:
            raise ValueError("a clock does not go backwards")
        self._t += int(ns)


# --------------------------------------------------------------------------------------------
# configuration and real-time options
# --------------------------------------------------------------------------------------------
_GC_MODES = ("default", "disable", "freeze")


#: ring size of the per-tick timing buffers (10 min at 1 kHz)
STATS_CAPACITY = 600_000


@dataclass(kw_only=True)
class LoopConfig:
    """Loop rate and real-time options. The values come from the run config (``loop.*``, built by
    :meth:`ncic.resolve.LoopSettings.loop_config`, the one place their defaults are filled in):
    every option is given, none has a default of its own here.

    Give ``rate_hz`` or ``period_ns`` (``period_ns`` wins when both are given and they agree
    to within 1 ns; otherwise ValueError). After construction both are set and consistent.

    * ``spin_ns``: busy-wait before each deadline (used by :class:`MonotonicClock` built via
      :meth:`make_clock`).
    * ``max_consecutive_overruns``: stop after this many overruns in a row (``None`` = never).
    * ``sched_fifo_priority``: SCHED_FIFO priority 1..99 for the calling thread (``None`` = off).
      Threads created afterwards inherit it; start recorder/logging threads before
      :func:`apply_realtime` or lower them explicitly.
    * ``cpu_affinity``: CPUs to pin the calling thread to (``None`` = leave as is).
    * ``mlockall``: lock current and future pages in RAM (no page faults in the loop).
    * ``gc``: ``"default"``, ``"disable"`` (collect, then disable during run), ``"freeze"``
      (collect, ``gc.freeze()`` then disable during run; restored afterwards).
    * ``stats_capacity``: ring size of the per-tick timing buffers (percentiles cover the
      last ``stats_capacity`` ticks; counts and maxima cover the whole run).
    """

    rate_hz: float | None = None
    period_ns: int | None = None
    spin_ns: int
    max_consecutive_overruns: int | None
    sched_fifo_priority: int | None
    cpu_affinity: list[int] | None
    mlockall: bool
    gc: str
    stats_capacity: int = STATS_CAPACITY

    def __post_init__(self) -> None:
        if self.period_ns is None:
            if self.rate_hz is None or not self.rate_hz > 0 or not np.isfinite(self.rate_hz):
                raise ValueError(f"rate_hz must be > 0, got {self.rate_hz}")
            self.period_ns = int(round(1e9 / self.rate_hz))
        else:
            if int(self.period_ns) <= 0:
                raise ValueError(f"period_ns must be > 0, got {self.period_ns}")
            self.period_ns = int(self.period_ns)
            if self.rate_hz is not None and abs(int(round(1e9 / self.rate_hz)) - self.period_ns) > 1:
                raise ValueError(f"rate_hz {self.rate_hz} and period_ns {self.period_ns} disagree")
        if self.period_ns <= 0:
            raise ValueError(f"period must be >= 1 ns (rate_hz {self.rate_hz})")
        self.rate_hz = 1e9 / self.period_ns
        if self.spin_ns < 0:
            raise ValueError(f"spin_ns must be >= 0, got {self.spin_ns}")
        if self.max_consecutive_overruns is not None and self.max_consecutive_overruns < 1:
            raise ValueError("max_consecutive_overruns must be >= 1 or None, "
                             f"got {self.max_consecutive_overruns}")
        if self.gc not in _GC_MODES:
            raise ValueError(f"gc must be one of {_GC_MODES}, got {self.gc!r}")
        if self.stats_capacity < 1:
            raise ValueError(f"stats_capacity must be >= 1, got {self.stats_capacity}")
        if self.cpu_affinity is not None:
            self.cpu_affinity = [int(c) for c in self.cpu_affinity]

    @property
    def period_s(self) -> float:
        return self.period_ns * 1e-9

    def make_clock(self) -> MonotonicClock:
        return MonotonicClock(spin_ns=self.spin_ns)


def _errno_text(e: OSError) -> str:
    code = errno.errorcode.get(e.errno, str(e.errno)) if e.errno is not None else "?"
    return f"{code}: {e.strerror or e}"


_MCL_CURRENT, _MCL_FUTURE = 1, 2


def _libc() -> ctypes.CDLL:
    return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)


def apply_realtime(cfg: LoopConfig) -> list[str]:
    """Apply the real-time options of ``cfg`` to the calling thread; never raises.

    Returns one warning line per option that could not be applied (not permitted, not Linux,
    invalid value), saying what the loop does instead. An empty list means all applied.
    """
    warnings: list[str] = []
    if cfg.sched_fifo_priority is not None:
        prio = int(cfg.sched_fifo_priority)
        if not hasattr(os, "sched_setscheduler"):
            warnings.append(f"sched_fifo_priority={prio}: SCHED_FIFO not available on {sys.platform}; "
                            "running with the default scheduler")
        else:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
            except (OSError, ValueError, OverflowError) as e:
                why = _errno_text(e) if isinstance(e, OSError) else str(e)
                hint = " (needs root or CAP_SYS_NICE / an rtprio limit)" if getattr(e, "errno", None) == \
                    errno.EPERM else ""
                warnings.append(f"sched_fifo_priority={prio}: refused ({why}){hint}; "
                                "running with the default scheduler")
    if cfg.cpu_affinity is not None:
        cpus = list(cfg.cpu_affinity)
        if not hasattr(os, "sched_setaffinity"):
            warnings.append(f"cpu_affinity={cpus}: not available on {sys.platform}; not pinned")
        else:
            try:
                os.sched_setaffinity(0, cpus)
            except (OSError, ValueError, OverflowError) as e:
                why = _errno_text(e) if isinstance(e, OSError) else str(e)
                warnings.append(f"cpu_affinity={cpus}: refused ({why}); not pinned")
            else:
                # Linux accepts a set that merely intersects the online CPUs: say what was dropped
                got = sorted(os.sched_getaffinity(0))
                dropped = sorted(set(cpus) - set(got))
                if dropped:
                    warnings.append(f"cpu_affinity={cpus}: CPUs {dropped} not available; pinned to {got}")
    if cfg.mlockall:
        if not sys.platform.startswith("linux"):
            warnings.append(f"mlockall: not available on {sys.platform}; memory not locked")
        else:
            try:
                libc = _libc()
                if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
                    err = ctypes.get_errno()
                    code = errno.errorcode.get(err, err)
                    warnings.append(f"mlockall: refused ({code}: {os.strerror(err)}; "
                                    "needs root or a large RLIMIT_MEMLOCK); memory not locked")
            except (OSError, AttributeError) as e:
                warnings.append(f"mlockall: libc not usable ({e}); memory not locked")
    return warnings


class RealtimeGuard:
    """Context manager: :func:`apply_realtime` on enter, restore scheduler/affinity/memory on exit.

    ``guard.warnings`` holds the lines from :func:`apply_realtime`. Used by the benchmark to run
    variants with and without SCHED_FIFO in one process.
    """

    def __init__(self, cfg: LoopConfig):
        self.cfg = cfg
        self.warnings: list[str] = []

    def __enter__(self) -> RealtimeGuard:
        self._policy = os.sched_getscheduler(0) if hasattr(os, "sched_getscheduler") else None
        self._param = os.sched_getparam(0) if hasattr(os, "sched_getparam") else None
        self._affinity = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
        self.warnings = apply_realtime(self.cfg)
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            if self._policy is not None and self._param is not None:
                os.sched_setscheduler(0, self._policy, self._param)
        except OSError:
            pass
        try:
            if self._affinity is not None:
                os.sched_setaffinity(0, self._affinity)
        except OSError:
            pass
        if self.cfg.mlockall and sys.platform.startswith("linux"):
            try:
                _libc().munlockall()
            except (OSError, AttributeError):
                pass


# --------------------------------------------------------------------------------------------
# tick, stats
# --------------------------------------------------------------------------------------------
@dataclass(slots=True)
class Tick:
    """What the callback sees each tick. One object is reused: do not keep a reference.

    ``k`` callback count (0, 1, 2, …); ``slot`` deadline index (``slot > k`` after missed
    deadlines); ``t_ns`` scheduled time since start = ``slot·P``; ``dt_ns`` scheduled time since
    the previous tick (``P``, or a multiple after missed deadlines; ``P`` on the first tick);
    ``lateness_ns`` this wake-up's period error, actual − scheduled; ``period_ns`` actual time
    since the previous wake-up (``P`` on the first tick); ``last_compute_ns`` compute time of
    the previous tick (0 on the first); ``last_overrun`` whether the previous tick overran;
    ``missed`` deadlines skipped just before this tick.
    """

    k: int = 0
    slot: int = 0
    t_ns: int = 0
    dt_ns: int = 0
    lateness_ns: int = 0
    period_ns: int = 0
    last_compute_ns: int = 0
    last_overrun: bool = False
    missed: int = 0

    @property
    def t(self) -> float:
        """Scheduled time since start [s]."""
        return self.t_ns * 1e-9

    @property
    def dt(self) -> float:
        """Scheduled step since the previous tick [s]."""
        return self.dt_ns * 1e-9


class StopReason(enum.StrEnum):
    CALLBACK = "callback"  # the callback returned False
    MAX_TICKS = "max_ticks"
    STOP_REQUESTED = "stop_requested"  # stop() from another thread or a signal handler
    OVERRUNS = "overruns"  # max_consecutive_overruns reached: the caller must safe-stop


@dataclass(frozen=True)
class Percentiles:
    """p50 / p99 / p99.9 / max of a timing series [ns]."""

    p50: float
    p99: float
    p999: float
    max: float

    @staticmethod
    def of(x: np.ndarray) -> Percentiles:
        if x.size == 0:
            return Percentiles(0.0, 0.0, 0.0, 0.0)
        p = np.percentile(x, [50.0, 99.0, 99.9])
        return Percentiles(float(p[0]), float(p[1]), float(p[2]), float(x.max()))

    def us(self) -> dict[str, float]:
        return {"p50": self.p50 / 1e3, "p99": self.p99 / 1e3, "p999": self.p999 / 1e3, "max": self.max / 1e3}


@dataclass
class LoopStats:
    """Summary of one :meth:`FixedRateLoop.run`.

    ``lateness``/``compute`` percentiles are over the last ``stats_capacity`` ticks;
    ``max_lateness_ns``/``max_compute_ns`` and the counts over the whole run. ``duration_ns``
    from start to the end of the last callback; ``mean_period_ns`` between the first and the
    last wake-up. ``timing`` holds the per-tick arrays in chronological order
    (``lateness_ns``, ``compute_ns``, ``overrun``, ``missed``).
    """

    period_ns: int
    ticks: int
    overruns: int
    missed_deadlines: int
    lateness: Percentiles
    compute: Percentiles
    max_lateness_ns: int
    max_compute_ns: int
    duration_ns: int
    mean_period_ns: float
    stop_reason: StopReason | None
    stop_detail: str = ""
    timing: dict[str, np.ndarray] = field(default_factory=dict, repr=False)

    def as_dict(self) -> dict:
        return {
            "period_ns": self.period_ns, "ticks": self.ticks, "overruns": self.overruns,
            "missed_deadlines": self.missed_deadlines, "lateness_us": self.lateness.us(),
            "compute_us": self.compute.us(), "duration_s": self.duration_ns * 1e-9,
            "mean_period_us": self.mean_period_ns / 1e3,
            "stop_reason": None if self.stop_reason is None else str(self.stop_reason),
            "stop_detail": self.stop_detail,
        }

    def summary(self) -> str:
        lateness, compute = self.lateness.us(), self.compute.us()
        return (f"{self.ticks} ticks, mean period {self.mean_period_ns / 1e3:.3f} us "
                f"(nominal {self.period_ns / 1e3:.3f}), lateness p50/p99/p99.9/max "
                f"{lateness['p50']:.1f}/{lateness['p99']:.1f}/{lateness['p999']:.1f}/{lateness['max']:.1f} us, "
                f"compute p99 "
                f"{compute['p99']:.1f} us, {self.overruns} overruns, {self.missed_deadlines} missed, "
                f"stop: {self.stop_reason}")


def _with_max(p: Percentiles, max_ns: int) -> Percentiles:
    """Percentiles over the ring, max over the whole run."""
    return Percentiles(p.p50, p.p99, p.p999, float(max(max_ns, p.max)))


# --------------------------------------------------------------------------------------------
# the loop
# --------------------------------------------------------------------------------------------
class FixedRateLoop:
    """Runs ``callback(tick) -> bool`` at absolute deadlines ``t0 + slot·P`` (see module doc).

    Latest tick's timing, cheap to read from the callback (values of the *previous* tick while
    a callback runs, except ``last_period_s`` and ``last_lateness_s`` which are this wake-up's):
    ``last_period_s``, ``last_lateness_s``, ``last_compute_s``, ``last_overrun``.
    """

    def __init__(self, cfg: LoopConfig, clock: Clock | None = None):
        self.cfg = cfg
        self.clock: Clock = clock if clock is not None else cfg.make_clock()
        self._stop = False
        self.last_period_ns = 0
        self.last_lateness_ns = 0
        self.last_compute_ns = 0
        self.last_overrun = False
        self.stats: LoopStats | None = None
        self._alloc(1)

    # -- cheap accessors for the /loop log topic
    @property
    def last_period_s(self) -> float:
        return self.last_period_ns * 1e-9

    @property
    def last_lateness_s(self) -> float:
        return self.last_lateness_ns * 1e-9

    @property
    def last_compute_s(self) -> float:
        return self.last_compute_ns * 1e-9

    def stop(self) -> None:
        """Ask the loop to exit after the current tick. Thread- and signal-handler-safe.

        Called before :meth:`run` (e.g. a signal during start-up) it makes run() stop after
        its first tick."""
        self._stop = True

    def _alloc(self, cap: int) -> None:
        self._cap = cap
        self.lateness_ns = np.zeros(cap, dtype=np.int64)
        self.compute_ns = np.zeros(cap, dtype=np.int64)
        self.overrun = np.zeros(cap, dtype=bool)
        self.missed = np.zeros(cap, dtype=np.int64)
        # np.zeros maps pages lazily: touch them now, so the resident size does not grow while
        # the loop runs (no page faults in the loop, no apparent memory growth in a soak)
        for a in (self.lateness_ns, self.compute_ns, self.overrun, self.missed):
            a.fill(0)

    def run(self, callback: Callable[[Tick], bool], max_ticks: int | None = None, *,
            collect: bool = True) -> LoopStats:
        """Call ``callback`` once per period until it returns False, ``max_ticks`` ticks ran,
        :meth:`stop` was called, or ``max_consecutive_overruns`` overruns in a row.

        ``collect`` (with ``gc`` "freeze" or "disable"): a full garbage-collection pass before the
        first tick. False for a run that continues one that just ended (the safe stop after an
        overrun storm): the pass over a large heap takes hundreds of ms, and there the drives are
        enabled and the watchdog armed.

        An exception from the callback propagates (after the gc mode is restored and
        ``self.stats`` is filled with the ticks so far).
        """
        cfg = self.cfg
        if max_ticks is not None and max_ticks < 1:
            raise ValueError(f"max_ticks must be >= 1 or None, got {max_ticks}")
        cap = cfg.stats_capacity if max_ticks is None else min(cfg.stats_capacity, max_ticks)
        if cap != self._cap:
            self._alloc(cap)
        lat_a, comp_a, over_a, miss_a = self.lateness_ns, self.compute_ns, self.overrun, self.missed

        gc_was_enabled = gc.isenabled()
        if cfg.gc != "default":
            if collect:
                gc.collect()
            if cfg.gc == "freeze":
                gc.freeze()  # survivors move to the permanent generation: never scanned
            gc.disable()

        period_ns = cfg.period_ns
        max_over = cfg.max_consecutive_overruns
        clock = self.clock
        now = clock.now_ns
        sleep_until = clock.sleep_until
        tick = Tick()
        self.last_compute_ns = 0
        self.last_overrun = False

        k = 0
        slot = 0
        prev_slot = 0
        consecutive = 0
        n_over = 0
        n_missed = 0
        max_lat = 0
        max_comp = 0
        missed_before = 0
        reason: StopReason | None = None
        detail = ""
        t0 = now()
        first_wake = prev_wake = t0
        end = t0
        try:
            while True:
                deadline = t0 + slot * period_ns
                sleep_until(deadline)
                wake = now()
                lateness = wake - deadline
                period = wake - prev_wake if k else period_ns
                tick.k = k
                tick.slot = slot
                tick.t_ns = slot * period_ns
                tick.dt_ns = (slot - prev_slot) * period_ns if k else period_ns
                tick.lateness_ns = lateness
                tick.period_ns = period
                tick.last_compute_ns = self.last_compute_ns
                tick.last_overrun = self.last_overrun
                tick.missed = missed_before
                self.last_period_ns = period
                self.last_lateness_ns = lateness
                if k == 0:
                    first_wake = wake

                cont = callback(tick)

                end = now()
                compute = end - wake
                next_slot = slot + 1
                overrun = end > t0 + next_slot * period_ns
                if overrun:
                    latest = (end - t0) // period_ns  # most recent deadline already passed: serve it now
                    missed_before = latest - next_slot
                    next_slot = latest
                    n_over += 1
                    n_missed += missed_before
                    consecutive += 1
                else:
                    missed_before = 0
                    consecutive = 0
                i = k % cap
                lat_a[i] = lateness
                comp_a[i] = compute
                over_a[i] = overrun
                miss_a[i] = missed_before
                if lateness > max_lat:
                    max_lat = lateness
                if compute > max_comp:
                    max_comp = compute
                self.last_compute_ns = compute
                self.last_overrun = overrun
                prev_wake = wake
                prev_slot = slot
                slot = next_slot
                k += 1

                if not cont:
                    reason = StopReason.CALLBACK
                    break
                if self._stop:
                    reason = StopReason.STOP_REQUESTED
                    break
                if max_over is not None and consecutive >= max_over:
                    reason = StopReason.OVERRUNS
                    detail = (f"{consecutive} consecutive overruns (last compute {compute / 1e3:.1f} us, "
                              f"lateness {lateness / 1e3:.1f} us, period {period_ns / 1e3:.1f} us)")
                    break
                if max_ticks is not None and k >= max_ticks:
                    reason = StopReason.MAX_TICKS
                    break
        finally:
            self._stop = False  # consumed; a stop() before run() is not lost (it ends tick 0)
            if cfg.gc != "default":
                if cfg.gc == "freeze":
                    gc.unfreeze()
                if gc_was_enabled:
                    gc.enable()
            self.stats = self._make_stats(k, n_over, n_missed, max_lat, max_comp, t0, first_wake, prev_wake,
                                          end, reason, detail)
        return self.stats

    def _make_stats(self, k: int, n_over: int, n_missed: int, max_lat: int, max_comp: int, t0: int,
                    first_wake: int, last_wake: int, end: int, reason: StopReason | None,
                    detail: str) -> LoopStats:
        cap = self._cap
        n = min(k, cap)
        if k <= cap:
            order = slice(0, n)
            timing = {"lateness_ns": self.lateness_ns[order].copy(),
                      "compute_ns": self.compute_ns[order].copy(),
                      "overrun": self.overrun[order].copy(), "missed": self.missed[order].copy()}
        else:  # ring wrapped: oldest entry sits at k % cap
            s = k % cap
            timing = {name: np.concatenate((a[s:], a[:s])) for name, a in
                      (("lateness_ns", self.lateness_ns), ("compute_ns", self.compute_ns),
                       ("overrun", self.overrun), ("missed", self.missed))}
        mean_period = (last_wake - first_wake) / (k - 1) if k > 1 else float(self.cfg.period_ns)
        return LoopStats(
            period_ns=self.cfg.period_ns, ticks=k, overruns=n_over, missed_deadlines=n_missed,
            lateness=_with_max(Percentiles.of(timing["lateness_ns"]), max_lat),
            compute=_with_max(Percentiles.of(timing["compute_ns"]), max_comp),
            max_lateness_ns=max_lat, max_compute_ns=max_comp, duration_ns=end - t0,
            mean_period_ns=mean_period, stop_reason=reason, stop_detail=detail, timing=timing)
