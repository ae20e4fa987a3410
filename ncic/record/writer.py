"""The MCAP side of the recorder: JSON encoding, time-bounded zstd chunks, drop events.

This runs off the control hot path: in the writer process (``mode="process"``), in the writer
thread (``mode="thread"``) or synchronously (``mode="inline"``, tests and tools).

Chunking: a chunk is closed *before* a message that would stretch the open chunk's log-time span
to ≥ ``chunk_ms``, so every chunk spans < chunk_ms of log time and a SIGKILL
loses at most that much (the data of closed chunks is already handed to the kernel with
``Writer.flush``). ``chunk_bytes`` is only a backstop. Measured (tools/bench_record.py; 7 joints,
8 spheres, 3 objects): the six ncic topics are 1.15 kB of JSON per tick, 5.2 kB with /tf (8 frames)
and /scene added, so a 100 ms chunk at 1 kHz holds 115 kB — 517 kB with every topic at 1 kHz —
before zstd (×13); the backstop DEFAULT_CHUNK_BYTES = 1 MiB is above that and never decides.
A wall-clock rule closes a chunk left open for 2 × chunk_ms when the controller stalls.
"""

from __future__ import annotations

import json
import math
import os
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.writer import CompressionType, Writer

from .schemas import TOPIC_SCHEMAS, schema_name

DEFAULT_CHUNK_BYTES = 1 << 20
EVENTS_TOPIC = "/events"


@dataclass
class RecorderStats:
    """What a closed recording holds. ``dropped`` counts samples the bounded buffer refused."""

    path: str
    messages: int
    bytes: int
    dropped: int
    per_topic: dict[str, int] = field(default_factory=dict)
    chunks: int = 0
    error: str | None = None


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, (set, tuple)):
        return list(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def encode(msg: dict) -> bytes:
    """Compact JSON. Non-finite floats are written as NaN/Infinity tokens (Python reads them)."""
    return json.dumps(msg, default=_json_default, separators=(",", ":")).encode()


def to_ns(t: float) -> int:
    """log_time = publish_time = round(t · 1e9) ns; negative or non-finite t clamps to 0."""
    if not math.isfinite(t) or t < 0.0:
        return 0
    return int(round(t * 1e9))


class McapSink:
    """Owns the mcap Writer. ``handle`` ids are the Recorder's, mapped to MCAP channel ids."""

    def __init__(
        self,
        path: str | Path,
        metadata: dict[str, dict[str, str]],
        attachments=(),
        chunk_ms: float = 100.0,
        chunk_bytes: int = DEFAULT_CHUNK_BYTES,
    ):
        self.path = str(path)
        self._f = open(self.path, "wb")
        self._w = Writer(self._f, chunk_size=chunk_bytes, compression=CompressionType.ZSTD)
        self._w.start(profile="", library="ncic")
        for name, data in (metadata or {}).items():
            self._w.add_metadata(str(name), {str(k): str(v) for k, v in data.items()})
        # how much a crash can lose: `ncic log check` reads this back for a truncated file
        self._w.add_metadata("ncic.record", {"chunk_ms": f"{chunk_ms:g}", "chunk_bytes": str(int(chunk_bytes))})
        for name, media_type, data in attachments or ():
            self._w.add_attachment(create_time=0, log_time=0, name=name, media_type=media_type, data=data)
        self._f.flush()
        self._chunk_ns = int(chunk_ms * 1e6)
        self._chunk_t0: int | None = None  # log-time span [t0, t1] of the open chunk
        self._chunk_t1 = 0
        self._chunk_wall0 = 0.0
        self._chunk_wall_s = 2.0 * chunk_ms / 1000.0
        self._channels: dict[int, int] = {}
        self._topics: dict[int, str] = {}
        self._seq: dict[int, int] = {}
        self.per_topic: dict[str, int] = {}
        self.messages = 0
        self.last_ns = 0
        self.chunks = 0
        self.reported_drops = 0
        self.closed = False
        self.events_handle = -1
        self.add_topic(self.events_handle, EVENTS_TOPIC, TOPIC_SCHEMAS[EVENTS_TOPIC])

    def add_topic(self, handle: int, topic: str, schema: dict) -> None:
        sid = self._w.register_schema(schema_name(topic, schema), "jsonschema", json.dumps(schema).encode())
        self._channels[handle] = self._w.register_channel(topic, "json", sid)
        self._topics[handle] = topic
        self._seq[handle] = 0
        self.per_topic.setdefault(topic, 0)

    def write(self, handle: int, t: float, msg, now: float | None = None) -> None:
        """Encode and add one message (msg: dict, or already-encoded JSON bytes)."""
        ns = to_ns(t)
        if self._chunk_t0 is not None and (
            max(ns, self._chunk_t1) - min(ns, self._chunk_t0) >= self._chunk_ns
        ):  # adding it would make the chunk span ≥ chunk_ms (also for a late, out-of-order event)
            self.flush()
        if self._chunk_t0 is None:
            self._chunk_t0 = self._chunk_t1 = ns
            self._chunk_wall0 = time.monotonic() if now is None else now
        elif ns < self._chunk_t0:
            self._chunk_t0 = ns
        elif ns > self._chunk_t1:
            self._chunk_t1 = ns
        data = msg if isinstance(msg, bytes) else encode(msg)
        seq = self._seq[handle]
        self._seq[handle] = seq + 1
        self._w.add_message(self._channels[handle], log_time=ns, data=data, publish_time=ns, sequence=seq)
        self.messages += 1
        if ns > self.last_ns:
            self.last_ns = ns
        topic = self._topics[handle]
        self.per_topic[topic] += 1

    def event(self, t: float, kind: str, reason: str, data: dict | None = None) -> None:
        msg = {"t": float(t), "kind": str(kind), "reason": str(reason)}
        if data is not None:
            msg["data"] = data
        self.write(self.events_handle, t, msg)

    def report_drops(self, total: int, last_t: float) -> None:
        """Write one ``recorder_drop`` event for the drops since the last report."""
        if total > self.reported_drops:
            new = total - self.reported_drops
            self.reported_drops = total
            self.event(last_t, "recorder_drop", f"recorder buffer full: {new} sample(s) dropped",
                       {"dropped": new, "total": total})

    def poll(self, now: float | None = None) -> None:
        """Close a chunk that has been open too long in wall time (controller stalled)."""
        if self._chunk_t0 is not None:
            now = time.monotonic() if now is None else now
            if now - self._chunk_wall0 >= self._chunk_wall_s:
                self.flush()

    def flush(self) -> None:
        if self._chunk_t0 is not None:
            self._w.flush()
            self.chunks += 1
        self._chunk_t0 = None

    def close(self, dropped: int = 0, error: str | None = None) -> RecorderStats:
        if not self.closed:
            if self._chunk_t0 is not None:
                self.chunks += 1
            self._w.finish()
            self._f.close()
            self.closed = True
        return RecorderStats(
            path=self.path,
            messages=self.messages,
            bytes=os.path.getsize(self.path),
            dropped=dropped,
            per_topic=dict(self.per_topic),
            chunks=self.chunks,
            error=error,
        )


# ---------------------------------------------------------------------- writer process
def process_main(ring_name: str, ctrl, result, path: str, metadata, attachments, chunk_ms: float,
                 chunk_bytes: int, parent_pid: int, poll_s: float = 0.001) -> None:
    """Body of the writer process: drain the shared-memory ring and the control queue.

    SIGINT/SIGTERM are ignored: a Ctrl-C reaches the whole process group, and the control
    process must be the one that stops, then closes the recorder. If the control process dies
    without closing (SIGKILL, crash), this process notices the re-parenting, writes what the
    ring still holds plus an event, and finishes the file so it still has its summary.
    """
    import pickle
    import queue

    from .ring import CLOSING, CONSUMED, DROPPED, LAST_DROP_T, ShmRing

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    ring = ShmRing(name=ring_name)
    sink = None
    err = None
    orphaned = False
    try:
        sink = McapSink(path, metadata, attachments, chunk_ms, chunk_bytes)
        result.put(("started", None))
        consumed = 0

        def drain() -> int:
            nonlocal consumed
            n = 0
            while True:
                recs = ring.read_available(limit=4096)
                if not recs:
                    return n
                for rec in recs:
                    item = pickle.loads(rec)
                    if len(item) == 3:
                        sink.write(item[0], item[1], item[2])
                    else:  # ("topic", handle, topic, schema_json)
                        sink.add_topic(item[1], item[2], json.loads(item[3]))
                consumed += len(recs)
                ring.hdr[CONSUMED] = consumed
                n += len(recs)

        closing = False

        def handle(msg) -> bool:
            """Apply one control message; True when it is the close request."""
            if msg[0] == "event":
                sink.event(*msg[1:])
            return msg[0] == "close"

        while True:
            n = drain()
            while True:
                try:
                    msg = ctrl.get_nowait()
                except queue.Empty:
                    break
                closing = handle(msg) or closing
            sink.report_drops(int(ring.hdr[DROPPED]), ring.hdr_d[LAST_DROP_T])
            if closing or ring.hdr[CLOSING]:
                # CLOSING is set before ("close",) is queued, and a multiprocessing.Queue put is
                # delivered by a feeder thread: wait for "close" so that the events queued just
                # before it (the run's "stop") are not lost.
                deadline = time.monotonic() + 5.0
                while not closing and time.monotonic() < deadline:
                    try:
                        closing = handle(ctrl.get(timeout=0.05))
                    except queue.Empty:
                        continue
                drain()
                sink.report_drops(int(ring.hdr[DROPPED]), ring.hdr_d[LAST_DROP_T])
                break
            if os.getppid() != parent_pid:
                drain()
                orphaned = True
                sink.event(sink.last_ns / 1e9, "recorder_orphaned",
                           "control process exited without closing the recorder")
                break
            if n == 0:
                sink.poll()
                time.sleep(poll_s)
    except BaseException as e:  # report, then still try to leave a readable file
        err = f"{type(e).__name__}: {e}"
    stats = None
    if sink is not None:
        try:
            stats = sink.close(dropped=int(ring.hdr[DROPPED]), error=err)
        except BaseException as e:
            err = f"{type(e).__name__}: {e}"
    try:
        result.put(("stats", stats, err))
    finally:
        ring.close(unlink=orphaned)

