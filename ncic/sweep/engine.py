"""Where sweep tasks run: Dask distributed, an embedded LocalCluster or an existing scheduler.

:func:`open_client` is the only place that knows which: by default a ``LocalCluster`` on
127.0.0.1 with one single-threaded worker *process* per core (the runs are CPU-bound Python,
so threads would share one GIL), or ``Client(scheduler)`` for a running cluster
(``dask scheduler`` / ``dask worker tcp://HOST:8786`` on the machines, ``ncic`` installed on
each). :func:`run_tasks` submits the tasks and yields their results as they complete, with a
progress line on stderr; a worker that dies mid-task has its task rescheduled on another
worker by the scheduler (``distributed.scheduler.allowed-failures``, default 3 deaths per
task), so every task yields exactly once. Ctrl-C cancels what is not done and re-raises
``KeyboardInterrupt`` after the results already yielded.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

from ncic.report import reporter


@contextlib.contextmanager
def _sigint_ignored():
    """Ignore SIGINT while the cluster starts its processes: an ignored signal stays ignored
    across fork/exec, so a Ctrl-C in the terminal (sent to the whole process group) reaches the
    client, which cancels cleanly, instead of killing every worker mid-run with a traceback."""
    main = threading.current_thread() is threading.main_thread()
    old = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
    try:
        yield
    finally:
        if main:
            signal.signal(signal.SIGINT, old)


@contextlib.contextmanager
def _quiet_from_sigint():
    """From a Ctrl-C on, Dask's teardown is quiet (:func:`_quiet_teardown`): the interrupt
    cuts the client's calls short, and its event loop thread can log the traceback of a callback
    they left half made before this thread reaches the sweep's ``finally`` (seen on CI: a
    ``NameError`` from tornado's ``_run_callback``). Then the previous handler runs (Python's
    raises ``KeyboardInterrupt``). Main thread only; restored on exit."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.getsignal(signal.SIGINT)

    def on_sigint(signum, frame):
        if old is signal.SIG_IGN:  # (an ignored Ctrl-C stays ignored)
            return None
        _quiet_teardown()
        if callable(old):
            return old(signum, frame)
        raise KeyboardInterrupt

    signal.signal(signal.SIGINT, on_sigint)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


@contextlib.contextmanager
def open_client(workers: int | None = None, scheduler: str | None = None) -> Iterator[Any]:
    """A ``distributed.Client``: to ``scheduler`` (``tcp://HOST:PORT``) if given, else to an
    embedded ``LocalCluster`` of ``workers`` processes (default: one per core) on 127.0.0.1,
    closed on exit."""
    from distributed import Client, LocalCluster

    if scheduler:
        try:
            client = Client(scheduler, timeout="10s")
        except (OSError, TimeoutError) as e:
            from ncic.config import ConfigError

            raise ConfigError(f"--scheduler: cannot connect to {scheduler}: {e}") from None
        try:
            with _quiet_from_sigint():
                yield client
        finally:
            _quiet_teardown()
            client.close()
        return
    n = workers or os.cpu_count() or 1
    with _sigint_ignored():
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address="127.0.0.1:0", silence_logs=logging.ERROR)
    client = Client(cluster)
    try:
        with _quiet_from_sigint():
            yield client
    finally:
        _quiet_teardown()
        client.close()
        with _sigint_ignored():  # a second Ctrl-C while the workers shut down: let them
            cluster.close()


def _quiet_teardown() -> None:
    """Closing a client mid-sweep (Ctrl-C) can make Dask's comm layer log a ``CommClosedError``
    traceback from its event loop; the sweep reports the interruption itself, in one line."""
    for name in ("tornado.application", "distributed.batched", "distributed.client", "distributed.comm"):
        logging.getLogger(name).setLevel(logging.CRITICAL)


class Progress:
    """``[####······] 7/12 runs  5 ok  2 failed  3 resumed  0:14 elapsed  ETA 0:09`` on stderr
    (redrawn in place on a terminal, a line every few seconds otherwise)."""

    def __init__(self, total: int, resumed: int = 0, label: str = "runs", enabled: bool = True) -> None:
        self.total, self.resumed, self.label = total, resumed, label
        self.ok = self.failed = 0
        self.enabled = enabled and reporter.has_err
        self.tty = self.enabled and reporter.err_is_tty
        self.t0 = time.monotonic()
        self._last = 0.0
        self._shown = -1  # runs done at the last line drawn

    @property
    def done(self) -> int:
        return self.ok + self.failed

    def add(self, ok: bool) -> None:
        if ok:
            self.ok += 1
        else:
            self.failed += 1
        self.draw()

    @staticmethod
    def _hms(s: float) -> str:
        s = int(round(s))
        return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"

    def line(self) -> str:
        elapsed = time.monotonic() - self.t0
        todo = self.total - self.resumed
        frac = (self.resumed + self.done) / max(self.total, 1)
        bar = "#" * int(24 * frac)
        eta = self._hms(elapsed / self.done * (todo - self.done)) if self.done else "?"
        res = f"  {self.resumed} resumed" if self.resumed else ""
        return (f"[{bar:<24}] {self.resumed + self.done}/{self.total} {self.label}  {self.ok} ok  "
                f"{self.failed} failed{res}  {self._hms(elapsed)} elapsed  ETA {eta}")

    def draw(self, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if not force and now - self._last < (0.25 if self.tty else 5.0) and self.done < self.total - self.resumed:
            return
        self._last, self._shown = now, self.done
        reporter.progress(self.line(), overwrite=self.tty)

    def close(self) -> None:
        if self.enabled:
            if self._shown != self.done:
                self.draw(force=True)
            if self.tty:
                reporter.progress("", overwrite=False)


def run_tasks(client, fn: Callable[..., Any], jobs: list[tuple[str, tuple]], *,
              progress: Progress | None = None, ok: Callable[[Any], bool] = lambda r: True,
              poll_s: float = 0.2, cancellable: bool = False) -> Iterator[tuple[str, Any, BaseException | None]]:
    """Submit ``fn(*args)`` for each ``(key, args)``; yield ``(key, result, None)`` or
    ``(key, None, exception)`` as each completes (a task that raised, or whose workers kept
    dying). The Dask key is ``key``, so a key already on the cluster is computed once.
    Ctrl-C (or closing the generator) cancels the tasks not yet yielded; ``cancellable``: each
    task also gets ``cancel=<name>``, a ``distributed.Event`` set then, which a running task
    polls to stop early (Dask cannot interrupt a running task: ``ncic.sweep.task``)."""
    import uuid

    from distributed import Event, as_completed

    extra: dict[str, Any] = {}
    event = None
    if cancellable:
        event = Event(f"ncic-sweep-cancel-{uuid.uuid4().hex}", client=client)
        extra["cancel"] = event.name
    futures = {client.submit(fn, *args, key=key, pure=False, **extra): key for key, args in jobs}
    pending = dict(futures)
    completed = as_completed(list(futures))
    try:
        while pending:
            batch = completed.next_batch(block=False)
            if not batch:
                if progress is not None:
                    progress.draw()
                time.sleep(poll_s)
                continue
            for fut in batch:
                key = pending.pop(fut)
                try:
                    result, err = fut.result(), None
                except Exception as e:  # noqa: BLE001 - reported per task (KilledWorker, the task's error)
                    result, err = None, e
                fut.release()
                if progress is not None:
                    progress.add(err is None and ok(result))
                yield key, result, err
    finally:
        if pending:
            if event is not None:
                try:
                    event.set()  # the running tasks stop their runs (before the cancel forgets them)
                except Exception:  # noqa: BLE001 - a scheduler gone cancels nothing anyway
                    pass
            client.cancel(list(pending))
        if progress is not None:
            progress.close()
