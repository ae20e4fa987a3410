"""The MCAP side of the recorder: CDR per-tick rows, JSON messages, time-bounded zstd chunks.

This runs off the control hot path: in the writer process (``mode="process"``), in the writer
thread (``mode="thread"``) or synchronously (``mode="inline"``, tests and tools).

Encodings: the per-tick topics of a tick layout are CDR with ros2msg schemas, a batch of rows at
a time (:mod:`ncic.record.tickcodec`); ``/events``, ``/tf``, ``/scene`` and any topic registered
with ``add_topic`` are JSON with their JSON Schema.

Chunking: a chunk is closed *before* a message (or the part of a row batch) that would stretch
the open chunk's log-time span to ≥ ``chunk_ms``, so every chunk spans < chunk_ms of log time
and a SIGKILL loses at most that much (closed chunks are handed to the kernel at once).
``chunk_bytes`` is only a backstop: 100 ms at 1 kHz of the Panda row is 110 kB of CDR (1.1 kB a
tick), 1 MiB holds ~0.9 s. A wall-clock rule closes a chunk left open for 2 × chunk_ms when the
controller stalls.

Compression: zstd at level −3 (one of zstd's "fast" levels: standard zstd frames, which every
MCAP reader and Foxglove decompress). Measured on the Panda row (1.1 kB of CDR a tick, float64
signals), whole writer: level 3 82 000 ticks per CPU-second at 856 B/tick in the file, level 1
99 000 at 854 B, level −3 130 000 at 888 B (lz4 compresses worse than zstd −3 and is no
faster). A 50× real-time run needs 50 000 ticks/s plus /tf and /scene: level −3 leaves the
writer ~2× headroom on one core for 4 % more bytes than level 1 (tools/bench_record.py).
"""

from __future__ import annotations

import collections
import json
import math
import os
import signal
import struct
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from .schemas import TOPIC_SCHEMAS, schema_name
from .tickcodec import TickEncoder, rows_to_ns, scene_from_row, topic_codecs

try:
    import orjson as _orjson

    _ORJSON_OPTS = _orjson.OPT_SERIALIZE_NUMPY
except ImportError:  # plain json: correct, slower
    _orjson = None

DEFAULT_CHUNK_BYTES = 1 << 20
EVENTS_TOPIC = "/events"
ZSTD_LEVEL = -3  # zstd's fast mode; see the module docstring
SCENE_HANDLE = -2  # the writer's own /scene channel when it derives /scene from the rows
MIN_BATCH = 128  # rows the writer process waits for before encoding (or BATCH_WAIT_S)
BATCH_WAIT_S = 0.005
MAGIC = b"\x89MCAP0\r\n"
_MSG = struct.Struct("<BQHIQQ")  # Message record header: opcode, length, channel, sequence, log, publish
_CHUNK_HEAD = struct.Struct("<BQQQQII")  # opcode, length, start, end, uncompressed size, crc, len("zstd")
_MI_HEAD = struct.Struct("<BQHI")  # MessageIndex: opcode, length, channel, entries byte length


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


def _encode_std(msg) -> bytes:
    return json.dumps(msg, default=_json_default, separators=(",", ":")).encode()


def encode(msg: dict) -> bytes:
    """Compact JSON. Non-finite floats are written as NaN/Infinity tokens (Python reads them).

    orjson when installed (≈ 12× faster on /scene: float formatting is most of the cost, and a
    50× real-time run writes 1500 /scene messages a second); the same values as ``json.dumps``
    (shortest round-trip floats). A message with a null in it (orjson writes NaN as null) or a
    type orjson refuses is re-encoded by ``json``.
    """
    if _orjson is not None:
        try:
            b = _orjson.dumps(msg, default=_json_default, option=_ORJSON_OPTS)
        except TypeError:
            return _encode_std(msg)
        return b if b"null" not in b else _encode_std(msg)
    return _encode_std(msg)


def to_ns(t: float) -> int:
    """log_time = publish_time = round(t · 1e9) ns; negative or non-finite t clamps to 0."""
    if not math.isfinite(t) or t < 0.0:
        return 0
    return int(round(t * 1e9))


class McapSink:
    """Writes the MCAP file itself: records from ``mcap.records``, chunks built here.

    ``handle`` ids are the Recorder's, mapped to MCAP channel ids. JSON topics (``add_topic``)
    take one dict per message (:meth:`write`); the per-tick topics of a tick layout
    (:meth:`add_tick_layout`) take whole batches of rows (:meth:`write_rows`) and are encoded as
    CDR with numpy (:mod:`ncic.record.tickcodec`): mcap's ``Writer.add_message`` costs ≈ 10 µs a
    message in Python, more than the 3 µs a message that a 50× real-time run leaves.
    The file is what ``mcap.writer.Writer`` writes: header, metadata, attachments, schemas and
    channels (top level, before the first chunk that uses them), zstd chunks each followed by
    its message indexes, then data end and the summary (schemas, channels, statistics, chunk,
    attachment and metadata indexes, summary offsets) and the footer.
    """

    def __init__(
        self,
        path: str | Path,
        metadata: dict[str, dict[str, str]],
        attachments=(),
        chunk_ms: float = 100.0,
        chunk_bytes: int = DEFAULT_CHUNK_BYTES,
        zstd_level: int = ZSTD_LEVEL,
    ):
        self.path = str(path)
        self._f = open(self.path, "wb")
        self._pos = 0
        self._rb = RecordBuilder()
        self._zstd = zstandard.ZstdCompressor(level=zstd_level)
        self._schemas: list[Schema] = []
        self._channel_recs: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._channel_counts: dict[int, int] = {}
        self._t_min: int | None = None
        self._t_max = 0
        self._out(MAGIC)
        self._record(Header(profile="", library="ncic"))
        for name, data in (metadata or {}).items():
            self._add_metadata(str(name), {str(k): str(v) for k, v in data.items()})
        # how much a crash can lose: `ncic log check` reads this back for a truncated file
        self._add_metadata("ncic.record", {"chunk_ms": f"{chunk_ms:g}", "chunk_bytes": str(int(chunk_bytes)),
                                           "compression": f"zstd level {zstd_level}"})
        for name, media_type, data in attachments or ():
            off = self._pos
            att = Attachment(create_time=0, log_time=0, name=name, media_type=media_type, data=data)
            self._record(att)
            self._attachment_indexes.append(AttachmentIndex(
                offset=off, length=self._pos - off, create_time=0, log_time=0, data_size=len(data),
                name=name, media_type=media_type))
        self._f.flush()
        self._chunk_ns = int(chunk_ms * 1e6)
        self._chunk_bytes = int(chunk_bytes)
        self._chunk_t0: int | None = None  # log-time span [t0, t1] of the open chunk
        self._chunk_t1 = 0
        self._chunk_wall0 = 0.0
        self._chunk_wall_s = 2.0 * chunk_ms / 1000.0
        self._segs: list = []  # the open chunk's records (bytes or uint8 arrays)
        self._seg_bytes = 0
        self._idx: dict[int, list] = {}  # channel id -> [(log times, offsets) arrays or lists]
        self._channels: dict[int, int] = {}
        self._topics: dict[int, str] = {}
        self._seq: dict[int, int] = {}
        self._ticks: TickEncoder | None = None
        self._cdr: dict[int, object] = {}  # handle -> TopicCodec of a binary topic
        self._scene: tuple | None = None  # (every, handle, layout, names, radii): /scene from rows
        self._tick_seq = 0
        self.per_topic: dict[str, int] = {}
        self.messages = 0
        self.last_ns = 0
        self.chunks = 0
        self.reported_drops = 0
        self.closed = False
        self.events_handle = -1
        self.add_topic(self.events_handle, EVENTS_TOPIC, TOPIC_SCHEMAS[EVENTS_TOPIC])

    # ------------------------------------------------------------------ low level
    def _out(self, b) -> None:
        self._f.write(b)
        self._pos += len(b)

    def _record(self, rec) -> None:
        rec.write(self._rb)
        self._out(self._rb.end())

    def _add_metadata(self, name: str, data: dict[str, str]) -> None:
        off = self._pos
        self._record(Metadata(name=name, metadata=data))
        self._metadata_indexes.append(MetadataIndex(offset=off, length=self._pos - off, name=name))

    def _register(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes,
                  message_encoding: str, metadata: dict[str, str] | None = None) -> int:
        sch = Schema(id=len(self._schemas) + 1, name=schema_name, encoding=schema_encoding, data=schema_data)
        self._schemas.append(sch)
        channel = Channel(id=len(self._channel_recs) + 1, topic=topic, message_encoding=message_encoding,
                     schema_id=sch.id, metadata=dict(metadata or {}))
        self._channel_recs.append(channel)
        # top level, before any chunk: the open chunk is still in memory and comes after
        self._record(sch)
        self._record(channel)
        self._channel_counts[channel.id] = 0
        return channel.id

    # ------------------------------------------------------------------ topics
    def add_topic(self, handle: int, topic: str, schema: dict) -> None:
        cid = self._register(topic, schema_name(topic, schema), "jsonschema", json.dumps(schema).encode(), "json")
        self._channels[handle] = cid
        self._topics[handle] = topic
        self._seq[handle] = 0
        self.per_topic.setdefault(topic, 0)

    def add_tick_layout(self, layout, sphere_names, radii, handles: list[int] | None = None,
                        scene_every: int = 0, scene_handle: int = SCENE_HANDLE) -> None:
        """Register the CDR channels of the per-tick topics of ``layout`` (once per file).

        ``handles`` (one per tick topic) let :meth:`write` take dicts for these topics too.
        ``scene_every`` > 0: the writer derives ``/scene`` (``foxglove.SceneUpdate``, JSON) from
        every scene_every-th row itself (:func:`ncic.record.tickcodec.scene_from_row`), so the
        control process neither builds nor pushes it."""
        if self._ticks is not None:
            raise RuntimeError("a tick layout is already registered")
        if scene_every:
            self.add_topic(scene_handle, "/scene", TOPIC_SCHEMAS["/scene"])
            self._scene = (int(scene_every), scene_handle, layout, list(sphere_names),
                           np.asarray(radii, dtype=float).reshape(-1))
        codecs = topic_codecs(layout, list(sphere_names), radii)
        cids = []
        for j, c in enumerate(codecs):
            cid = self._register(c.topic, c.schema_name, "ros2msg", c.schema_text.encode(), "cdr")
            cids.append(cid)
            self.per_topic.setdefault(c.topic, 0)
            if handles is not None:
                handle = handles[j]
                self._channels[handle], self._topics[handle], self._seq[handle] = cid, c.topic, 0
                self._cdr[handle] = c
        self._ticks = TickEncoder(codecs, cids)
        self._tick_width = layout.size

    # ------------------------------------------------------------------ chunks
    def _open(self, ns_lo: int, ns_hi: int, now: float | None) -> None:
        if self._chunk_t0 is None:
            self._chunk_t0, self._chunk_t1 = ns_lo, ns_hi
            self._chunk_wall0 = time.monotonic() if now is None else now
        else:
            self._chunk_t0 = min(self._chunk_t0, ns_lo)
            self._chunk_t1 = max(self._chunk_t1, ns_hi)

    def _would_stretch(self, lo: int, hi: int) -> bool:
        return self._chunk_t0 is not None and (
            max(hi, self._chunk_t1) - min(lo, self._chunk_t0) >= self._chunk_ns
            or self._seg_bytes >= self._chunk_bytes)

    def write(self, handle: int, t: float, msg, now: float | None = None) -> None:
        """Encode and add one message: msg a dict (or already-encoded JSON bytes); a dict for a
        binary per-tick topic is encoded as its CDR message (TopicCodec.encode_dict)."""
        stamp_ns = to_ns(t)
        if self._would_stretch(stamp_ns, stamp_ns):  # it would make the chunk span ≥ chunk_ms (also a late event)
            self.flush()
        self._open(stamp_ns, stamp_ns, now)
        codec = self._cdr.get(handle)
        if codec is not None:
            data = codec.encode_dict(msg)
        else:
            data = msg if isinstance(msg, bytes) else encode(msg)
        seq = self._seq[handle]
        self._seq[handle] = seq + 1
        cid = self._channels[handle]
        rec = _MSG.pack(0x05, 22 + len(data), cid, seq & 0xFFFFFFFF, stamp_ns, stamp_ns) + data
        index = self._idx.get(cid)
        if index is None:
            index = self._idx[cid] = ([], [], [], [])  # JSON: times, offsets; rows: time arrays, offset arrays
        index[0].append(stamp_ns)
        index[1].append(self._seg_bytes)
        self._segs.append(rec)
        self._seg_bytes += len(rec)
        self._count(cid, 1, stamp_ns, stamp_ns)
        self.per_topic[self._topics[handle]] += 1

    def _count(self, cid: int, n: int, lo: int, hi: int) -> None:
        self.messages += n
        self._channel_counts[cid] += n
        self._t_min = lo if self._t_min is None else min(self._t_min, lo)
        self._t_max = max(self._t_max, hi)
        if hi > self.last_ns:
            self.last_ns = hi

    def write_rows(self, rows: np.ndarray, now: float | None = None) -> None:
        """Add a batch of per-tick rows (n, layout.size): one message per tick topic per row."""
        enc = self._ticks
        if enc is None:
            raise RuntimeError("write_rows before add_tick_layout")
        rows = np.asarray(rows, dtype=float).reshape(-1, self._tick_width)
        ns_all = rows_to_ns(rows[:, 0])
        i, n = 0, len(rows)
        while i < n:
            stamp_ns = ns_all[i:]
            # largest prefix that keeps the open chunk < chunk_ms (and under chunk_bytes)
            if self._chunk_t0 is None:
                lo0, hi0 = int(stamp_ns[0]), int(stamp_ns[0])
            else:
                lo0, hi0 = self._chunk_t0, self._chunk_t1
            span = np.maximum(np.maximum.accumulate(stamp_ns), hi0) - np.minimum(np.minimum.accumulate(stamp_ns), lo0)
            k = int(np.argmax(span >= self._chunk_ns)) if span[-1] >= self._chunk_ns else len(stamp_ns)
            room = max(0, (self._chunk_bytes - self._seg_bytes) // enc.size)
            k = min(k, room)
            if k == 0:
                if self._chunk_t0 is None:
                    k = 1  # a single tick always goes in (an empty chunk cannot be too long)
                else:
                    self.flush()
                    continue
            part = rows[i:i + k]
            pns = stamp_ns[:k]
            lo, hi = int(pns.min()), int(pns.max())
            self._open(lo, hi, now)
            raw = enc.encode(part, pns, self._tick_seq)
            base = self._seg_bytes + np.arange(k, dtype=np.int64) * enc.size
            for cid, off in zip(enc.channel_ids, enc.record_offsets):
                index = self._idx.get(cid)
                if index is None:
                    index = self._idx[cid] = ([], [], [], [])
                index[2].append(pns)
                index[3].append(base + off)
                self._count(cid, k, lo, hi)
            for c in enc.codecs:
                self.per_topic[c.topic] += k
            self._segs.append(raw)
            self._seg_bytes += raw.size
            if self._scene is not None:
                every, scene_handle, lay, names, radii = self._scene
                for j in range(-self._tick_seq % every, k, every):
                    self.write(scene_handle, float(part[j, 0]), scene_from_row(lay, part[j], names, radii), now)
            self._tick_seq += k
            i += k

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

    def _finish_chunk(self) -> None:
        if self._chunk_t0 is None:
            return
        data = b"".join(s if isinstance(s, bytes) else s.data for s in self._segs)
        comp = self._zstd.compress(data)
        start = self._pos
        self._out(_CHUNK_HEAD.pack(0x06, 8 + 8 + 8 + 4 + 4 + 4 + 8 + len(comp), self._chunk_t0, self._chunk_t1,
                                   len(data), zlib.crc32(data), 4) + b"zstd" + struct.pack("<Q", len(comp)))
        self._out(comp)
        chunk_len = self._pos - start
        mi_start = self._pos
        offsets = {}
        parts = []
        for cid in sorted(self._idx):
            ts, offs, time_arrays, offset_arrays = self._idx[cid]
            t = np.concatenate(time_arrays + [np.asarray(ts, dtype=np.int64)])
            o = np.concatenate(offset_arrays + [np.asarray(offs, dtype=np.int64)])
            if len(t) > 1 and np.any(np.diff(t) < 0):  # readers expect log-time order in an index
                order = np.argsort(t, kind="stable")
                t, o = t[order], o[order]
            ent = np.empty((len(t), 2), "<u8")
            ent[:, 0] = t
            ent[:, 1] = o
            offsets[cid] = mi_start + sum(len(p) for p in parts)
            parts.append(_MI_HEAD.pack(0x07, 2 + 4 + ent.nbytes, cid, ent.nbytes) + ent.tobytes())
        self._out(b"".join(parts))
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=self._chunk_t0, message_end_time=self._chunk_t1, chunk_start_offset=start,
            chunk_length=chunk_len, message_index_offsets=offsets, message_index_length=self._pos - mi_start,
            compression="zstd", compressed_size=len(comp), uncompressed_size=len(data)))
        self.chunks += 1
        self._segs = []
        self._seg_bytes = 0
        self._idx = {}
        self._chunk_t0 = None

    def flush(self) -> None:
        """Close the open chunk and hand everything to the kernel."""
        self._finish_chunk()
        self._f.flush()

    def close(self, dropped: int = 0, error: str | None = None) -> RecorderStats:
        if not self.closed:
            self._finish_chunk()
            self._record(DataEnd(data_section_crc=0))
            summary_start = self._pos
            groups = [(Opcode.SCHEMA, self._schemas), (Opcode.CHANNEL, self._channel_recs),
                      (Opcode.STATISTICS, [Statistics(
                          message_count=self.messages, schema_count=len(self._schemas),
                          channel_count=len(self._channel_recs), attachment_count=len(self._attachment_indexes),
                          metadata_count=len(self._metadata_indexes), chunk_count=len(self._chunk_indexes),
                          message_start_time=self._t_min or 0, message_end_time=self._t_max,
                          channel_message_counts=dict(self._channel_counts))]),
                      (Opcode.CHUNK_INDEX, self._chunk_indexes),
                      (Opcode.ATTACHMENT_INDEX, self._attachment_indexes),
                      (Opcode.METADATA_INDEX, self._metadata_indexes)]
            offsets = []
            for opcode, recs in groups:
                group_start = self._pos
                for r in recs:
                    self._record(r)
                offsets.append(SummaryOffset(group_opcode=opcode, group_start=group_start,
                                             group_length=self._pos - group_start))
            summary_offset_start = self._pos
            for offset in offsets:
                self._record(offset)
            self._record(Footer(summary_start=summary_start, summary_offset_start=summary_offset_start,
                                summary_crc=0))
            self._out(MAGIC)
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

    from .ring import CLOSING, CONSUMED, DROPPED, LAST_DROP_T, RowRing, ShmRing

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    ring = ShmRing(name=ring_name)
    rows = None  # RowRing of the per-tick rows, once a tick layout is registered
    sink = None
    err = None
    orphaned = False
    try:
        sink = McapSink(path, metadata, attachments, chunk_ms, chunk_bytes)
        result.put(("started", None))
        consumed = 0

        last_rows = time.monotonic()
        held: collections.deque = collections.deque()  # messages waiting for the rows pushed before them

        def drain(all_rows: bool = False) -> int:
            """Write what the rings hold. Rows are taken in batches of ≥ MIN_BATCH (or after
            BATCH_WAIT_S): encoding 10 rows at a time costs twice as much CPU per row as 100."""
            nonlocal consumed, rows, last_rows
            n = 0
            while True:
                recs = ring.read_available(limit=4096)
                for rec in recs:
                    item = pickle.loads(rec)
                    if len(item) == 4 and type(item[0]) is int:  # pushed after item[3] rows: held
                        # until those are written, so that the file stays in time order without
                        # cutting the row batches into the 33-row pieces between two /tf
                        if held or (rows is not None and rows.hdr[1] < item[3]):
                            held.append(item)
                        else:
                            sink.write(item[0], item[1], item[2])
                    elif len(item) == 3:
                        sink.write(item[0], item[1], item[2])
                    elif item[0] == "layout":  # ("layout", layout, names, radii, handles, ring, slots, opts)
                        sink.add_tick_layout(item[1], item[2], item[3], item[4], **item[7])
                        rows = RowRing(slots=item[6], width=item[1].size, name=item[5])
                    else:  # ("topic", handle, topic, schema_json)
                        sink.add_topic(item[1], item[2], json.loads(item[3]))
                consumed += len(recs)
                ring.hdr[CONSUMED] = consumed
                n += len(recs)
                # rows after the byte records: a layout is always read before its first row
                batch = None
                if rows is not None:
                    now = time.monotonic()
                    if all_rows or rows.hdr[0] - rows.hdr[1] >= MIN_BATCH or now - last_rows >= BATCH_WAIT_S:
                        batch = rows.read_available(limit=8192)
                        last_rows = now
                if batch is not None and len(batch):
                    sink.write_rows(batch)
                    n += len(batch)
                    while held and held[0][3] <= rows.hdr[1]:
                        sink.write(*held.popleft()[:3])
                elif not recs:
                    if all_rows:
                        while held:
                            sink.write(*held.popleft()[:3])
                    return n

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
                drain(all_rows=True)
                sink.report_drops(int(ring.hdr[DROPPED]), ring.hdr_d[LAST_DROP_T])
                break
            if os.getppid() != parent_pid:
                drain(all_rows=True)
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
        if rows is not None:
            rows.close(unlink=orphaned)
        ring.close(unlink=orphaned)

