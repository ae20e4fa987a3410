"""Recorder: the control loop's only handle on logging. ``push`` and ``push_tick`` never block.

Per-tick topics (``add_tick_layout`` + ``push_tick``): the control tick packs everything it logs
into one float64 row (:mod:`ncic.record.layout`); ``push_tick`` copies it into a slot of a
shared-memory row ring (:class:`ncic.record.ring.RowRing`): no pickling, no dict, ≈ 0.5 µs
(tools/bench_record.py). The writer encodes the rows as CDR messages, many at a time.

Dict messages (``push``, for /tf and /scene at ~30 Hz, and any JSON topic): snapshotted into bytes
with a C pickler whose reducer turns numpy arrays into lists (``ndarray.tolist``) — so the caller
may reuse its arrays at once. Measured per message: /joint_state (4×7) ≈ 3–4 µs, 8 spheres
≈ 9 µs, /scene ≈ 8 µs. In process mode the bytes go into a shared-memory byte ring
(:mod:`ncic.record.ring`, ≈ 2 µs); JSON encoding, MCAP framing and zstd run in the writer. A
message pushed after some rows carries the row count, so the writer writes it after them.

Bounded buffers: ``tick_slots`` rows (default max(buffer_ticks, 16384): ≥ 0.3 s of a 50× real
time run) and ``buffer_ticks × (number of JSON topics)`` messages (and, in process mode,
``ring_bytes`` bytes) wait for the writer; beyond that a sample (a row, or a message) is dropped
and counted, the writer writes a ``recorder_drop`` event and ``RecorderStats.dropped`` holds the
total. Events (``event``) use a separate unbounded queue and are never dropped.

Writer failure (the writer process killed, a write refused: disk full, file-size limit) is a
defined event, not a silent loss: :meth:`Recorder.failure` returns why (``None`` while the writer
works; cheap enough to poll every few ticks), from then on ``push``/``event`` are no-ops, and
:meth:`Recorder.close` returns at once with ``RecorderStats.error`` set instead of waiting for a
writer that is gone. What the run does about it is the runner's policy (README "Recorder
failure": control continues, stderr and the summary say so, exit 1). The file keeps every chunk
closed before the failure; ``ncic log recover`` makes it readable.
"""

from __future__ import annotations

import collections
import copyreg
import io
import json
import multiprocessing as mp
import os
import pickle
import queue
import threading
import time
from pathlib import Path
from typing import Literal

import numpy as np

from .ring import CLOSING, CONSUMED, DROPPED, LAST_DROP_T, RowRing, ShmRing
from .writer import DEFAULT_CHUNK_BYTES, EVENTS_TOPIC, McapSink, RecorderStats, process_main

_ND = np.ndarray
TICK_SLOTS = 16384
_PLAIN = (float, int, str, bool, type(None))


def snapshot(v):
    """Deep copy into plain Python values (dict/list/float/int/str/bool/None)."""
    t = type(v)
    if t in _PLAIN:
        return v
    if t is _ND:
        return v.tolist()
    if t is dict:
        return {k: snapshot(x) for k, x in v.items()}
    if t is list or t is tuple:
        return [snapshot(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return np.asarray(v).tolist()
    if isinstance(v, dict):
        return {k: snapshot(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [snapshot(x) for x in v]
    if isinstance(v, (float, int, str)):
        return v
    raise TypeError(f"cannot record a {t.__name__}")


def _as_list(a: np.ndarray):
    return (list, (a.tolist(),))


class _Pickler(pickle.Pickler):
    dispatch_table = copyreg.dispatch_table.copy()
    dispatch_table[np.ndarray] = _as_list
    for _t, _py in ((np.float64, float), (np.float32, float), (np.int64, int), (np.int32, int),
                    (np.bool_, bool)):
        dispatch_table[_t] = lambda x, _py=_py: (_py, (_py(x),))


class Packer:
    """Reusable pickler: message -> bytes with numpy arrays already turned into lists."""

    def __init__(self):
        self._buf = io.BytesIO()
        self._p = _Pickler(self._buf, protocol=pickle.HIGHEST_PROTOCOL)

    def dumps(self, obj) -> bytes:
        b = self._buf
        b.seek(0)
        b.truncate()
        self._p.clear_memo()
        self._p.dump(obj)
        return b.getvalue()


class Recorder:
    """Record topics to an MCAP file off the control hot path.

    mode: "process" (default; writer in a separate process fed through a shared-memory ring —
    measured to disturb a 1 kHz loop least, see tools/bench_record.py), "thread" (writer thread
    in this process; contends for the GIL) or "inline" (synchronous; tests and tools).
    """

    def __init__(
        self,
        path: Path | str,
        metadata: dict[str, dict[str, str]] | None = None,
        attachments=(),
        buffer_ticks: int = 2000,
        mode: Literal["process", "thread", "inline"] = "process",
        chunk_ms: float = 100.0,
        chunk_bytes: int = DEFAULT_CHUNK_BYTES,
        ring_bytes: int | None = None,
        start_method: str = "spawn",
        start_timeout: float = 30.0,
        tick_slots: int | None = None,
    ):
        if mode not in ("process", "thread", "inline"):
            raise ValueError(f"mode must be process|thread|inline, not {mode!r}")
        if buffer_ticks < 1:
            raise ValueError("buffer_ticks must be >= 1")
        self.path = Path(path)
        self.mode = mode
        self.buffer_ticks = int(buffer_ticks)
        # per-tick rows waiting for the writer: ≥ 0.3 s of a 50× real-time 1 kHz run (16 MiB for
        # a 7-joint, 8-sphere row) so that a writer stall of a few chunks drops nothing
        self.tick_slots = max(self.buffer_ticks, TICK_SLOTS) if tick_slots is None else int(tick_slots)
        if self.tick_slots < 1:
            raise ValueError("tick_slots must be >= 1")
        self._topics: dict[str, int] = {EVENTS_TOPIC: -1}
        self._n_topics = 1
        self._cap = self.buffer_ticks
        self._dropped = 0
        self._pushed = 0
        self._last_drop_t = 0.0
        self._closed = False
        self._failure: str | None = None
        self._stats: RecorderStats | None = None
        self._pack = Packer().dumps
        self._layout = None
        self._rows: RowRing | None = None
        self._n_pending = 0
        metadata = metadata or {}
        attachments = [(str(n), str(m), bytes(d)) for n, m, d in attachments]
        if mode == "inline":
            self._sink = McapSink(self.path, metadata, attachments, chunk_ms, chunk_bytes)
        elif mode == "thread":
            self._sink = McapSink(self.path, metadata, attachments, chunk_ms, chunk_bytes)
            self._q: collections.deque = collections.deque()
            self._ev: collections.deque = collections.deque()
            self._consumed = 0
            self._stop = threading.Event()
            self._error: str | None = None
            self._thread = threading.Thread(target=self._thread_main, name="ncic-recorder", daemon=True)
            self._thread.start()
        else:
            ctx = mp.get_context(start_method)
            nbytes = ring_bytes if ring_bytes is not None else max(1 << 20, self.buffer_ticks * 8192)
            self._ring = ShmRing(capacity=nbytes)
            self._ctrl = ctx.Queue()
            self._result = ctx.Queue()
            self._proc = ctx.Process(
                target=process_main,
                args=(self._ring.name, self._ctrl, self._result, str(self.path), metadata, attachments,
                      chunk_ms, chunk_bytes, os.getpid()),
                name="ncic-recorder",
                daemon=False,
            )
            self._proc.start()
            tag, rest = "timeout", [f"writer process did not start within {start_timeout:g} s"]
            deadline = time.monotonic() + start_timeout
            while time.monotonic() < deadline:
                try:
                    tag, *rest = self._result.get(timeout=0.05)
                    break
                except queue.Empty:
                    if not self._proc.is_alive():  # e.g. spawn could not re-import __main__
                        tag, rest = "died", [f"writer process exited with code {self._proc.exitcode}"]
                        break
            if tag != "started":
                self._proc.join(1.0)
                self._ring.close()
                raise RuntimeError(f"recorder writer failed to start: {rest[-1]}")

    # ------------------------------------------------------------------ topics
    def add_topic(self, topic: str, schema: dict) -> int:
        """Register a topic with its JSON Schema; returns the handle ``push`` takes."""
        if topic in self._topics:
            return self._topics[topic]
        if self._closed:
            raise RuntimeError("recorder is closed")
        handle = len(self._topics) - 1
        self._topics[topic] = handle
        self._n_topics += 1
        self._cap = self.buffer_ticks * self._n_topics
        if self.mode == "process":
            # through the ring, so it is ordered before the topic's first message; may wait
            rec = self._pack(("topic", handle, topic, json.dumps(schema)))
            deadline = time.monotonic() + 10.0
            while not self._ring.try_write(rec):
                if time.monotonic() > deadline:
                    raise RuntimeError("recorder ring full while registering a topic")
                time.sleep(0.001)
            self._pushed += 1  # the writer counts this record as consumed too
        elif self.mode == "thread":
            self._q.append(("topic", handle, topic, schema))
        else:
            self._sink.add_topic(handle, topic, schema)
        return handle

    # ------------------------------------------------------------------ hot path
    def push(self, handle: int, t: float, msg: dict) -> None:
        """Queue one message at controller time t [s]. Never blocks; drops (counted) when full."""
        if self._closed:
            return
        mode = self.mode
        if mode == "process":
            ring = self._ring
            # with a row ring: the rows pushed so far, so the writer keeps this message after them
            item = (handle, t, msg) if self._rows is None else (handle, t, msg, self._rows.hdr[0])
            if self._pushed - ring.hdr[CONSUMED] >= self._cap or not ring.try_write(self._pack(item)):
                self._drop(t)
                return
            self._pushed += 1
        elif mode == "thread":
            if self._pushed - self._consumed >= self._cap:
                self._drop(t)
                return
            item = (handle, t, msg) if self._rows is None else (handle, t, msg, self._rows.hdr[0])
            self._q.append(self._pack(item))
            self._pushed += 1
        else:
            try:
                self._flush_pending()
                self._sink.write(handle, t, msg)
            except OSError as e:  # disk full, file-size limit: the writer is this process
                self._fail(f"{type(e).__name__}: {e}")
                return
            self._pushed += 1

    def add_tick_layout(self, layout, sphere_names: list[str], radii, *, scene_every: int = 0) -> None:
        """Register the per-tick row layout (:mod:`ncic.record.layout`) and its topics.

        After this, :meth:`push_tick` takes one row per tick; the writer encodes the rows of
        the per-tick topics (``ncic.record.tickcodec.tick_topics``) as CDR messages with ros2msg
        schemas (``ncic.record.schemas.ROS2MSG``). Once per recorder; the names and radii are
        the run's constants (they go into every /virtual_spheres message).

        ``scene_every`` > 0: the writer derives ``/scene`` from every scene_every-th row (the
        rows' sphere centres, activity, forces and valid object points): the control process
        then neither builds nor pushes /scene (≈ 35 µs a /scene in the control process).
        """
        from .tickcodec import tick_topics

        if self._closed:
            raise RuntimeError("recorder is closed")
        if self._layout is not None:
            raise RuntimeError("a tick layout is already registered")
        names = [str(n) for n in sphere_names]
        radii = np.asarray(radii, dtype=float).reshape(-1).copy()
        if len(names) != layout.k or len(radii) != layout.k:
            raise ValueError(f"layout has {layout.k} spheres: got {len(names)} names and {len(radii)} radii")
        scene_every = int(scene_every)
        for topic in tick_topics(layout) + (["/scene"] if scene_every > 0 else []):
            if topic in self._topics:
                raise ValueError(f"{topic} is already a JSON topic of this recorder: call add_tick_layout before "
                                 "add_topic (after it, add_topic of a per-tick topic returns its binary handle)")
        self._layout = layout
        self._tick_names, self._tick_radii = names, radii  # read by a live stream attached later
        handles = []
        for topic in tick_topics(layout):  # handles for push(): a dict for a binary topic is encoded as CDR
            handles.append(len(self._topics) - 1)
            self._topics[topic] = handles[-1]
            self._n_topics += 1
        opts = {}
        if scene_every > 0:
            opts = {"scene_every": scene_every, "scene_handle": len(self._topics) - 1}
            self._topics["/scene"] = opts["scene_handle"]  # written by the writer; push nothing to it
        self._cap = self.buffer_ticks * self._n_topics
        self._width = layout.size
        if self.mode == "inline":
            self._sink.add_tick_layout(layout, names, radii, handles, **opts)
            self._pending = np.empty((256, layout.size))
            self._n_pending = 0
            return
        self._rows = RowRing(slots=self.tick_slots, width=layout.size)
        if self.mode == "thread":
            self._q.append(("layout", layout, names, radii, handles, self._rows, opts))
            return
        rec = self._pack(("layout", layout, names, radii, handles, self._rows.name, self._rows.slots, opts))
        deadline = time.monotonic() + 10.0
        while not self._ring.try_write(rec):
            if time.monotonic() > deadline:
                raise RuntimeError("recorder ring full while registering the tick layout")
            time.sleep(0.001)
        self._pushed += 1

    def push_tick(self, row: np.ndarray) -> None:
        """Queue one per-tick row (copied; the caller may reuse it at once). Never blocks.

        Process and thread mode: one copy of the row into a shared-memory slot; a full ring
        drops the row (one dropped sample, counted, reported as a ``recorder_drop`` event).
        """
        if self._closed:
            return
        rows = self._rows
        if rows is not None:
            hdr = rows.hdr
            w = hdr[0]
            if w - hdr[1] >= rows.slots:
                self._drop(row[0])
                return
            rows.arr[w % rows.slots] = row
            hdr[0] = w + 1  # publish after the copy
            return
        if self._layout is None:
            raise RuntimeError("push_tick before add_tick_layout")
        # inline: batch rows so the sink encodes them with numpy, many at a time
        self._pending[self._n_pending] = row
        self._n_pending += 1
        if self._n_pending == len(self._pending):
            self._flush_pending()

    def tick_room(self) -> int:
        """Free row slots (process/thread mode; inline: always room). A lockstep (``--fast``)
        run that must not drop can wait while this is low: push_tick itself never blocks."""
        rows = self._rows
        if rows is None:
            return 1 << 62
        return int(rows.slots - (rows.hdr[0] - rows.hdr[1]))

    def _flush_pending(self) -> None:
        if self.mode == "inline" and self._layout is not None and self._n_pending:
            self._sink.write_rows(self._pending[: self._n_pending])
            self._n_pending = 0

    def _drop(self, t: float) -> None:
        self._dropped += 1
        self._last_drop_t = t
        if self.mode == "process":
            self._ring.hdr_d[LAST_DROP_T] = float(t)
            self._ring.hdr[DROPPED] = self._dropped

    def event(self, t: float, kind: str, reason: str, data: dict | None = None) -> None:
        """Write an /events message; never dropped."""
        if self._closed:
            return
        data = None if data is None else snapshot(data)
        if self.mode == "process":
            self._ctrl.put(("event", float(t), str(kind), str(reason), data))
        elif self.mode == "thread":
            self._ev.append((float(t), str(kind), str(reason), data))
        else:
            try:
                self._flush_pending()
                self._sink.event(t, kind, reason, data)
            except OSError as e:
                self._fail(f"{type(e).__name__}: {e}")

    # ------------------------------------------------------------------ writer failure
    def _fail(self, why: str) -> None:
        if self._failure is None:
            self._failure = why
        self._closed = True  # push/event are no-ops from now on; close() still collects the stats

    def failure(self) -> str | None:
        """Why the writer stopped working (killed, a write failed), or ``None`` while it works.

        Process mode: one ``waitpid(WNOHANG)`` (the writer exits on any error, and a killed one
        is gone); the writer's own error message when it sent one. Thread mode: the thread's
        exception. Inline: the ``OSError`` a write raised.
        """
        if self._failure is not None or self._stats is not None:
            return self._failure
        if self.mode == "process":
            if not self._proc.is_alive():
                err = None
                try:
                    # what it said before exiting, if anything: already in the pipe (an exited
                    # process has flushed its queue), so no wait on the control path
                    tag, *rest = self._result.get_nowait()
                    if tag == "stats":
                        self._early_stats = rest
                        err = rest[1]
                except (queue.Empty, OSError, EOFError):
                    pass
                self._fail(err or f"writer process exited with code {self._proc.exitcode}")
        elif self.mode == "thread":
            if self._error is not None or not self._thread.is_alive():
                self._fail(self._error or "writer thread exited")
        return self._failure

    @property
    def dropped(self) -> int:
        return self._dropped

    @property
    def topics(self) -> dict[str, int]:
        return dict(self._topics)

    # ------------------------------------------------------------------ writer thread
    def _thread_main(self) -> None:
        sink = self._sink
        rows = None  # the RowRing, from the "layout" item (so no row is read before the layout)
        try:
            while True:
                stopping = self._stop.is_set()
                n = 0
                while self._q:
                    item = self._q.popleft()
                    if type(item) is bytes:
                        item = pickle.loads(item)
                    if len(item) == 4 and type(item[0]) is int:  # pushed after item[3] rows: write those first
                        while rows is not None and rows.hdr[1] < item[3]:
                            sink.write_rows(rows.read_available(limit=item[3] - rows.hdr[1]))
                        sink.write(*item[:3])
                    elif len(item) == 3:
                        sink.write(*item)
                    elif item[0] == "layout":
                        sink.add_tick_layout(item[1], item[2], item[3], item[4], **item[6])
                        rows = item[5]
                    else:
                        sink.add_topic(item[1], item[2], item[3])
                    self._consumed += 1 if type(item[0]) is int else 0
                    n += 1
                if rows is not None:
                    batch = rows.read_available(limit=8192)
                    if len(batch):
                        sink.write_rows(batch)
                        n += len(batch)
                while self._ev:
                    sink.event(*self._ev.popleft())
                sink.report_drops(self._dropped, self._last_drop_t)
                if stopping:
                    return
                if n == 0:
                    sink.poll()
                    time.sleep(0.001)
        except BaseException as e:
            self._error = f"{type(e).__name__}: {e}"

    # ------------------------------------------------------------------ close
    def close(self, timeout: float = 30.0) -> RecorderStats:
        """Flush everything, write the summary section; returns the stats. Safe to call twice."""
        if self._stats is not None:
            return self._stats
        self._closed = True
        if self.mode == "inline":
            try:
                self._flush_pending()
                self._sink.report_drops(self._dropped, self._last_drop_t)
                self._stats = self._sink.close(dropped=self._dropped, error=self._failure)
            except OSError as e:
                self._fail(f"{type(e).__name__}: {e}")
                size = self.path.stat().st_size if self.path.exists() else 0
                self._stats = RecorderStats(str(self.path), self._sink.messages, size, self._dropped, {}, 0,
                                            self._failure)
        elif self.mode == "thread":
            self._stop.set()
            self._thread.join(timeout)
            err = self._error
            if self._thread.is_alive():
                err = "writer thread did not finish in time"
            err = err or self._failure
            try:
                self._stats = self._sink.close(dropped=self._dropped, error=err)
            except OSError as e:
                err = err or f"{type(e).__name__}: {e}"
                size = self.path.stat().st_size if self.path.exists() else 0
                self._stats = RecorderStats(str(self.path), self._sink.messages, size, self._dropped, {}, 0, err)
            if self._rows is not None:
                self._rows.close()
        else:
            self._ring.hdr[CLOSING] = 1
            self._ctrl.put(("close",))
            stats, err = None, None
            early = getattr(self, "_early_stats", None)
            if early is not None:  # failure() already took the writer's last word
                stats, err = early
            else:
                deadline = time.monotonic() + timeout
                while True:  # a dead writer sends nothing: do not wait the full timeout for it
                    try:
                        tag, *rest = self._result.get(timeout=0.05)
                    except queue.Empty:
                        if not self._proc.is_alive():
                            try:
                                tag, *rest = self._result.get(timeout=0.2)
                            except queue.Empty:
                                err = f"writer process exited with code {self._proc.exitcode}"
                                break
                        elif time.monotonic() > deadline:
                            err = "writer process did not finish in time"
                            break
                        else:
                            continue
                    if tag == "stats":
                        stats, err = rest
                        break
            self._proc.join(timeout)
            if self._proc.is_alive():
                self._proc.kill()
                self._proc.join(1.0)
            if stats is None:
                size = self.path.stat().st_size if self.path.exists() else 0
                stats = RecorderStats(str(self.path), 0, size, self._dropped, {}, 0, err or "writer died")
            stats.dropped = self._dropped
            err = err or self._failure
            if err and not stats.error:
                stats.error = err
            self._ring.close()
            if self._rows is not None:
                self._rows.close()
            self._ctrl.close()
            self._result.close()
            self._stats = stats
        return self._stats

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
