"""Object sources: where the object points of a tick come from (``objects.source.kind``).

A source delivers :class:`hal.base.ObjectReading` (world-frame positions, validity, the
capture stamp in controller time) at its own rate. Live sources (``udp``, ``camera``) run a
worker thread that publishes complete frames; :meth:`ObjectSource.read` never waits: it
returns the newest complete frame (a reference swap, atomic under the GIL).

Lifecycle (as the drive backends', after ros2_control)::

    configure()  open the socket / device / file, check the calibration  -> ConfigError (exit 2)
    activate()   start the worker
    read(t)      the newest frame, its stamp in controller time
    deactivate() stop the worker
    close()      release; safe twice

**Time.** A live frame carries its capture time on the host's wall clock
(``time.time()``; a sender's stamp plus ``clock_offset_s``). The first tick that sees the frame
gives it the controller stamp ``t − (now − capture)``: the frame's true age subtracted from the
tick's time. In a paced run this is the fixed map wall → controller time (up to the loop's
lateness, microseconds); in a lockstep ``--fast`` run it still states the frame's real age. The
stamp is fixed once per frame (the estimators count a frame by its stamp). A file replayed with
``pace: controller`` is stamped on the controller's timeline directly (frame i at i/fps).

**Events.** A worker that dies, a stream that goes stale (no frame for ``stale_s``) and one that
comes back are queued for the runner's ``/events`` (:meth:`pop_events`); the stale reading
itself is handled by the runner's object fade (``safety.object_timeout_s``, ``fade_s``).
"""

from __future__ import annotations

import collections
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from hal.base import ObjectReading


@dataclass(frozen=True)
class Frame:
    """One complete frame: positions (p, 3) world, valid (p,), host capture time [s, wall clock],
    its receive/processing time, and a controller stamp when the source knows it (files)."""

    positions: np.ndarray
    valid: np.ndarray
    capture: float
    received: float
    index: int
    stamp: float | None = None


class LatencyStats:
    """A ring of the last latencies (receive − capture) [s]: p50, p95, max, mean."""

    def __init__(self, capacity: int = 4096) -> None:
        self._x = np.zeros(capacity)
        self._n = 0

    def push(self, v: float) -> None:
        self._x[self._n % self._x.size] = v
        self._n += 1

    def summary(self) -> dict[str, float]:
        x = self._x[: min(self._n, self._x.size)]
        if x.size == 0:
            return {}
        return {"latency_p50_s": float(np.median(x)), "latency_p95_s": float(np.percentile(x, 95)),
                "latency_max_s": float(np.max(x)), "latency_mean_s": float(np.mean(x)),
                "latency_last_s": float(self._x[(self._n - 1) % self._x.size])}


class ObjectSource(ABC):
    """Base of every object source; live sources run :meth:`_run` in a worker thread."""

    kind = "?"
    #: a worker thread (live sources) or none (the simulated source reads in the tick)
    threaded = True

    def __init__(self, names: list[str], planes: tuple = (), rate_hz: float | None = None,
                 stale_s: float = 0.2) -> None:
        self.names = tuple(names)
        self.planes = tuple(planes)
        #: the nominal frame rate [Hz] (the FIR object estimator's sample period), if known
        self.rate_hz = rate_hz
        self.stale_s = float(stale_s)
        self.state = "unconfigured"
        self.frames = 0          # complete frames published
        self.latency = LatencyStats()
        #: receive − capture [s] of the frame the last :meth:`read` returned (NaN: no frame yet);
        #: logged per tick on ``/objects``
        self.latency_s = float("nan")
        self.error: str | None = None  # why the worker stopped
        self._latest: Frame | None = None
        self._pending: collections.deque[Frame] = collections.deque(maxlen=256)  # controller-paced frames
        self._seen: tuple[int, float] | None = None  # (frame index, its controller stamp)
        self._events: collections.deque[tuple[str, str, dict]] = collections.deque(maxlen=64)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._stale = False
        self._t_wall0 = time.monotonic()
        self._t_now = 0.0  # the controller time of the last read (controller-paced files)
        self._cond = threading.Condition()
        #: the receiver's clock [s]: the wall clock; a lockstep test may run sender and source on the
        #: controller's clock instead (both sides then agree on what "now" is)
        self.clock: Callable[[], float] = time.time
        #: controller-paced files only: the longest a read waits for the frame due at its time
        #: (0: never; an offline lockstep replay that must see every frame sets it)
        self.sync_wait_s = 0.0
        #: the controller stamp of the frame the worker publishes next (None: no more frames)
        self.expected_next: float | None = None

    # --- lifecycle ------------------------------------------------------------------------
    def configure(self) -> None:
        if self.state != "unconfigured":
            return
        self._on_configure()
        self.state = "inactive"

    def activate(self) -> None:
        if self.state == "unconfigured":
            self.configure()
        if self.state != "inactive":
            return
        self._stop.clear()
        self._t_wall0 = time.monotonic()
        if self.threaded:
            self._thread = threading.Thread(target=self._worker, name=f"ncic-objects-{self.kind}", daemon=True)
            self._thread.start()
        self.state = "active"

    def deactivate(self) -> None:
        if self.state != "active":
            return
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self.state = "inactive"

    def close(self) -> None:
        if self.state == "closed":
            return
        try:
            self.deactivate()
        finally:
            self._on_close()
            self.state = "closed"

    def __enter__(self) -> ObjectSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- the tick side --------------------------------------------------------------------
    def read(self, t: float) -> ObjectReading:
        """The newest complete frame, stamped in controller time (never waits)."""
        self._t_now = t
        f = self._newest(t)
        self._check_stale()
        n = len(self.names)
        if f is None:
            self.latency_s = float("nan")
            return ObjectReading(t, np.zeros((n, 3)), np.zeros(n, dtype=bool), None, None, self.planes)
        self.latency_s = f.received - f.capture
        if self._seen is None or self._seen[0] != f.index:
            if f.stamp is not None:
                stamp = f.stamp
            else:
                stamp = min(t, t - (self.clock() - f.capture))
            if self._seen is not None and stamp <= self._seen[1]:
                stamp = self._seen[1] + 1e-9  # a newer frame is a newer sample
            self._seen = (f.index, stamp)
        return ObjectReading(self._seen[1], f.positions, f.valid, None, None, self.planes)

    def _newest(self, t: float) -> Frame | None:
        if self.sync_wait_s > 0.0:
            self._sync(t)
        if not self._pending:
            return self._latest
        with self._cond:  # controller-paced: the newest frame whose stamp is not in the future
            while len(self._pending) > 1 and self._pending[1].stamp <= t:
                self._pending.popleft()
            if self._pending[0].stamp <= t:
                self._latest = self._pending[0]
            self._cond.notify_all()
        return self._latest

    def _sync(self, t: float) -> None:
        deadline = time.monotonic() + self.sync_wait_s
        with self._cond:
            self._cond.notify_all()
            while (self.expected_next is not None and self.expected_next <= t and not self._stop.is_set()
                   and self.state == "active" and time.monotonic() < deadline):
                self._cond.wait(0.005)

    def pop_events(self) -> list[tuple[str, str, dict]]:
        """(kind, message, data) queued by the source since the last call (for ``/events``)."""
        if not self._events:
            return []
        out = []
        while self._events:
            out.append(self._events.popleft())
        return out

    def stats(self) -> dict[str, Any]:
        """Counters and latencies for ``ncic sensors check`` and the run's ``/events``."""
        wall = max(time.monotonic() - self._t_wall0, 1e-9)
        return {"kind": self.kind, "frames": self.frames, "rate_hz": self.frames / wall,
                "error": self.error, **self.latency.summary(), **self._extra_stats()}

    def describe(self) -> str:
        return self.kind

    # --- the worker side ------------------------------------------------------------------
    def publish(self, positions: np.ndarray, valid: np.ndarray, capture: float,
                stamp: float | None = None) -> None:
        """A complete frame (called from the worker). ``capture`` is host wall-clock time."""
        now = self.clock()
        f = Frame(np.asarray(positions, dtype=float), np.asarray(valid, dtype=bool), float(capture), now,
                  self.frames, stamp)
        if stamp is not None:
            with self._cond:
                self._pending.append(f)
                self._cond.notify_all()
        else:
            self._latest = f  # one reference swap: the tick sees the old frame or the new one
        self.latency.push(now - capture)
        self.frames += 1

    def event(self, kind: str, message: str, **data: Any) -> None:
        self._events.append((kind, f"objects.source ({self.kind}): {message}", data))

    def wait_for_controller(self, stamp: float, lookahead_s: float) -> bool:
        """Controller-paced files: block the *worker* until the controller is within
        ``lookahead_s`` of ``stamp``; False when stopping."""
        with self._cond:
            while not self._stop.is_set():
                if stamp <= self._t_now + lookahead_s and len(self._pending) < self._pending.maxlen - 1:
                    return True
                self._cond.wait(0.05)
        return False

    def _worker(self) -> None:
        try:
            self._run()
        except Exception as e:  # noqa: BLE001 - a dead sensor is reported, not raised in the tick
            self.error = f"{type(e).__name__}: {e}"
            self.event("sensor", f"stopped: {self.error}", error=self.error)
        finally:
            with self._cond:
                self.expected_next = None
                self._cond.notify_all()

    def _check_stale(self) -> None:
        f = self._latest
        if f is None or not self.threaded:
            return
        stale = self.clock() - f.received > self.stale_s
        if stale and not self._stale:
            self.event("sensor", f"no frame for {self.stale_s:g} s (stale; the object fade takes over)",
                       frames=self.frames)
        elif self._stale and not stale:
            self.event("sensor", "frames again", frames=self.frames)
        self._stale = stale

    # --- what a source implements ---------------------------------------------------------
    @abstractmethod
    def _on_configure(self) -> None: ...

    def _run(self) -> None:  # noqa: B027 - threaded sources override it
        pass

    def _on_close(self) -> None:  # noqa: B027 - optional hook
        pass

    def _extra_stats(self) -> dict[str, Any]:
        return {}
