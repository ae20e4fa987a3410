"""Loop watchdog: a daemon thread that calls ``on_stall(reason)`` once if the loop stops ticking.

The loop calls :meth:`Watchdog.kick` every tick (one ``time.monotonic_ns()`` and an attribute
store, ~0.1 µs). The thread wakes every ``check_s`` (default ``k_periods·period_s / 4``) and,
when the last kick is older than ``k_periods·period_s``, calls ``on_stall`` exactly once
(the daemon passes a function that commands the HAL's safe stop). Detection latency is
therefore between ``k`` periods and ``k`` periods + ``check_s`` (+ thread wake-up latency).

Scope: this thread needs the GIL to run. It catches a loop that blocks in I/O, sleeps, waits
on a lock or is descheduled — anything that releases the GIL. A hang *holding* the GIL (a C
extension spinning without releasing it) stops this thread too: that case needs a watchdog
outside the process (drive-side command timeout / CANopen heartbeat consumer).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

__all__ = ["Watchdog"]


class Watchdog:
    """``Watchdog(period_s, k_periods, on_stall)``; ``start()``, ``kick()``, ``stop()``.

    Armed at :meth:`start` (the start counts as a kick). ``fired`` / ``reason`` tell whether
    and why it fired. ``stop()`` is idempotent and may be called before ``start()``.
    An exception raised by ``on_stall`` is kept in ``error`` (the thread does not die noisily).
    """

    def __init__(self, period_s: float, k_periods: int, on_stall: Callable[[str], None],
                 check_s: float | None = None, name: str = "ncic-watchdog"):
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0, got {period_s}")
        if k_periods < 1:
            raise ValueError(f"k_periods must be >= 1, got {k_periods}")
        self.period_s = float(period_s)
        self.k_periods = int(k_periods)
        self.limit_ns = int(round(self.k_periods * self.period_s * 1e9))
        # Checking every period would make this thread contend for the GIL at the loop rate;
        # a quarter of the limit bounds the extra detection latency to 25 %.
        self.check_s = float(check_s) if check_s is not None else self.k_periods * self.period_s / 4.0
        if not self.check_s > 0:
            raise ValueError(f"check_s must be > 0, got {check_s}")
        self.on_stall = on_stall
        self.name = name
        self.fired = False
        self.reason: str | None = None
        self.fired_at_ns: int | None = None
        self.error: BaseException | None = None
        self._last_kick = time.monotonic_ns()
        self._stop_event = threading.Event()
        self._thread: threading.Thread | None = None

    def kick(self) -> None:
        """Called by the loop every tick: cheap, lock-free (an int store is atomic under the GIL)."""
        self._last_kick = time.monotonic_ns()

    @property
    def last_kick_ns(self) -> int:
        return self._last_kick

    def start(self) -> None:
        if self._thread is not None:
            raise RuntimeError("watchdog already started")
        self._last_kick = time.monotonic_ns()
        self._stop_event.clear()
        self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread (idempotent; safe before start and from on_stall itself)."""
        self._stop_event.set()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout=max(1.0, 4 * self.check_s))

    def _run(self) -> None:
        wait = self._stop_event.wait
        limit = self.limit_ns
        while not wait(self.check_s):
            age = time.monotonic_ns() - self._last_kick
            if age > limit and not self.fired:
                self.fired = True
                self.fired_at_ns = time.monotonic_ns()
                self.reason = (f"watchdog: no loop tick for {age / 1e6:.1f} ms "
                               f"(limit {limit / 1e6:.1f} ms = {self.k_periods} periods of "
                               f"{self.period_s * 1e3:.3g} ms)")
                try:
                    self.on_stall(self.reason)
                except BaseException as e:  # noqa: BLE001 - keep it, the daemon reports it
                    self.error = e
                return  # fires once; nothing left to watch
