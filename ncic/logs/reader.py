"""Tolerant sequential reading of an MCAP file, including a truncated or damaged tail.

Top-level records are framed ``opcode(1) length(8) body``; the scan walks them from the start,
parses each complete one with ``mcap.stream_reader.StreamReader`` and each chunk with
``breakup_chunk`` (CRC checked), and stops at the first record that does not fit in the file.
Everything before that point is usable, so a file whose writer was SIGKILLed loses only the
chunk being written (the open chunk lives in the writer's memory and never reached the file).
"""

from __future__ import annotations

import contextlib
import gc
import io
import json
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

from mcap.data_stream import ReadDataStream
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    DataEnd,
    Footer,
    Header,
    Message,
    Metadata,
    Schema,
    Statistics,
)
from mcap.stream_reader import StreamReader

MAGIC = b"\x89MCAP0\r\n"

try:
    import orjson as _orjson
except ImportError:
    _orjson = None


def loads(data: bytes):
    """JSON message -> Python (orjson when installed; ``json`` for NaN/Infinity tokens)."""
    if _orjson is not None:
        try:
            return _orjson.loads(data)
        except ValueError:
            pass
    return json.loads(data)
_OPLEN = struct.Struct("<BQ")


class LogError(Exception):
    """The file is not an MCAP file at all (missing, empty, wrong magic), or a message in it does
    not decode (the readers that need every message stop there; ``ncic log check`` reports it)."""


@dataclass
class LogScan:
    path: str
    file_size: int
    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[Message] = field(default_factory=list)
    metadata: list[Metadata] = field(default_factory=list)
    attachments: list[Attachment] = field(default_factory=list)
    statistics: Statistics | None = None
    data_end: bool = False
    footer: bool = False
    summary: bool = False
    chunks_ok: int = 0
    chunks_bad: int = 0
    good_bytes: int = 0  # bytes of whole records that were read (magic included)
    bad_bytes: int = 0  # bytes of damaged chunks that could not be decoded
    tail_bytes: int = 0  # bytes after the last whole record (incomplete record, no footer)
    tail_chunk_span_ns: tuple[int, int] | None = None  # log-time span of a cut chunk, if readable
    error: str | None = None

    @property
    def truncated(self) -> bool:
        return not self.footer

    @property
    def unreadable_bytes(self) -> int:
        return self.bad_bytes + self.tail_bytes

    def topic_of(self, channel_id: int) -> str:
        channel = self.channels.get(channel_id)
        return channel.topic if channel else f"<channel {channel_id}>"

    def schema_of_topic(self) -> dict[str, dict | None]:
        """Decoded JSON Schema per topic (None where it is missing or not JSON)."""
        out: dict[str, dict | None] = {}
        for channel in self.channels.values():
            s = self.schemas.get(channel.schema_id)
            try:
                out[channel.topic] = json.loads(s.data) if s is not None and s.encoding == "jsonschema" else None
            except ValueError:
                out[channel.topic] = None
        return out

    def validation_schemas(self) -> dict[str, dict | None]:
        """Per topic, the JSON Schema its decoded messages satisfy: the channel's own for JSON
        topics, :func:`ncic.record.schemas.binary_json_schema` for ncic's ros2msg/CDR topics."""
        from ncic.record.schemas import binary_json_schema

        out = self.schema_of_topic()
        for cid, channel in self.channels.items():
            if self.is_cdr(cid):
                out[channel.topic] = binary_json_schema(self.schemas[channel.schema_id].name)
        return out

    def is_cdr(self, channel_id: int) -> bool:
        channel = self.channels.get(channel_id)
        schema = self.schemas.get(channel.schema_id) if channel else None
        return (channel is not None and channel.message_encoding == "cdr"
                and schema is not None and schema.encoding == "ros2msg")

    def cdr_decoder(self, channel_id: int):
        """The :class:`ncic.record.cdr.BatchDecoder` of a CDR channel (cached)."""
        from ncic.record.cdr import BatchDecoder

        cache = self.__dict__.setdefault("_cdr", {})
        if channel_id not in cache:
            cache[channel_id] = BatchDecoder(self.schemas[self.channels[channel_id].schema_id].data)
        return cache[channel_id]

    def decoded(self, topic: str | None = None):
        """Yield (topic, log_time_ns, dict) for JSON and CDR (ros2msg) messages, in file order
        (of one topic when given). CDR messages are decoded a channel at a time with numpy."""
        ids = None
        if topic is not None:
            ids = {cid for cid, channel in self.channels.items() if channel.topic == topic}
        msgs = [m for m in self.messages if ids is None or m.channel_id in ids]
        cdr: dict[int, list] = {cid: [] for cid in self.channels if self.is_cdr(cid)}
        for m in msgs:
            b = cdr.get(m.channel_id)
            if b is not None:
                b.append(m.data)
        dec = {}
        with no_gc():
            for cid, bufs in cdr.items():
                if bufs:
                    try:
                        dec[cid] = iter(self.cdr_decoder(cid).decode_all(bufs))
                    except (ValueError, IndexError, struct.error, UnicodeDecodeError) as e:
                        raise LogError(f"{self.path}: a {self.topic_of(cid)} message does not decode as its "
                                       f"CDR schema ({e}); `ncic log check` lists the damage") from None
        for m in msgs:
            decoder = dec.get(m.channel_id)
            if decoder is not None:
                yield self.topic_of(m.channel_id), m.log_time, next(decoder)
                continue
            try:
                msg = loads(m.data)
            except (ValueError, UnicodeDecodeError) as e:
                raise LogError(f"{self.path}: a {self.topic_of(m.channel_id)} message at log time {m.log_time} ns "
                               f"is not JSON ({e}); `ncic log check` lists the damage") from None
            yield self.topic_of(m.channel_id), m.log_time, msg


_MSG_HEAD = struct.Struct("<HIQQ")


def chunk_records(chunk: Chunk) -> list:
    """The Message, Schema and Channel records of a chunk (CRC checked when the chunk has one).

    Same result as ``mcap.stream_reader.breakup_chunk``, ≈ 5× faster on message records (one
    ``unpack_from`` per message instead of a stream read per field): a 1 kHz run holds ~6 000
    messages a second of log."""
    if chunk.compression == "zstd":
        import zstandard

        data = zstandard.decompress(chunk.data, chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        import lz4.frame

        data = lz4.frame.decompress(chunk.data)
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise ValueError(f"unsupported chunk compression {chunk.compression!r}")
    if len(data) != chunk.uncompressed_size:
        raise ValueError(f"chunk decompresses to {len(data)} B, {chunk.uncompressed_size} announced")
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise ValueError("chunk CRC mismatch")
    out: list = []
    pos, n = 0, len(data)
    unpack_op, unpack_msg = _OPLEN.unpack_from, _MSG_HEAD.unpack_from
    while pos < n:
        if pos + 9 > n:
            raise ValueError("chunk ends inside a record header")
        opcode, length = unpack_op(data, pos)
        end = pos + 9 + length
        if end > n:
            raise ValueError("chunk ends inside a record")
        if opcode == 0x05:
            cid, seq, log_time, pub_time = unpack_msg(data, pos + 9)
            out.append(Message(channel_id=cid, sequence=seq, log_time=log_time, publish_time=pub_time,
                               data=data[pos + 31:end]))
        elif opcode in (0x03, 0x04):  # Schema, Channel
            stream = ReadDataStream(io.BytesIO(data[pos + 9:end]))
            out.append((Schema if opcode == 0x03 else Channel).read(stream))
        pos = end
    return out


def _parse_one(raw: bytes):
    return next(iter(StreamReader(io.BytesIO(raw), skip_magic=True, emit_chunks=True).records))


@contextlib.contextmanager
def no_gc():
    """Pause the cyclic garbage collector while building many acyclic objects (messages, dicts):
    its collections are triggered by allocation counts and would rescan them again and again."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


def scan(path: str | Path) -> LogScan:
    """Read every whole record of the file; see the module docstring."""
    with no_gc():
        return _scan(path)


def _scan(path: str | Path) -> LogScan:
    p = Path(path)
    if not p.is_file():
        raise LogError(f"{p}: no such file")
    with open(p, "rb") as handle:  # the magic first: a large file that is not MCAP is never read whole
        head = handle.read(len(MAGIC))
    if head != MAGIC:
        raise LogError(f"{p}: not an MCAP file (bad or missing magic)")
    data = p.read_bytes()
    out = LogScan(path=str(p), file_size=len(data))
    pos = len(MAGIC)
    n = len(data)
    while pos < n:
        if pos + 9 > n:
            out.error = "file ends inside a record header"
            break
        opcode, length = _OPLEN.unpack_from(data, pos)
        end = pos + 9 + length
        if end > n:
            out.error = (f"file ends inside a record (opcode 0x{opcode:02x}, {length} bytes announced, "
                         f"{n - pos - 9} present)")
            if opcode == 0x06 and n - pos - 9 >= 16:  # chunk: its first fields are start/end log time
                out.tail_chunk_span_ns = struct.unpack_from("<QQ", data, pos + 9)
            break
        if opcode == 0x07:  # MessageIndex: not needed for a sequential read (and slow to parse)
            pos = end
            continue
        raw = data[pos:end]
        try:
            rec = _parse_one(raw)
        except Exception as e:  # a record that is whole but does not parse
            out.error = f"unparsable record at byte {pos}: {type(e).__name__}: {e}"
            break
        if isinstance(rec, Chunk):
            try:
                inner = chunk_records(rec)
            except Exception as e:
                out.chunks_bad += 1
                out.bad_bytes += end - pos
                out.error = f"damaged chunk at byte {pos}: {type(e).__name__}: {e}"
                pos = end
                continue
            out.chunks_ok += 1
            for r in inner:
                if isinstance(r, Message):
                    out.messages.append(r)
                elif isinstance(r, Schema):
                    out.schemas[r.id] = r
                elif isinstance(r, Channel):
                    out.channels[r.id] = r
        elif isinstance(rec, Message):
            out.messages.append(rec)
        elif isinstance(rec, Schema):
            out.schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            out.channels[rec.id] = rec
        elif isinstance(rec, Header):
            out.header = rec
        elif isinstance(rec, Metadata):
            out.metadata.append(rec)
        elif isinstance(rec, Attachment):
            out.attachments.append(rec)
        elif isinstance(rec, Statistics):
            out.statistics = rec
        elif isinstance(rec, DataEnd):
            out.data_end = True
        elif isinstance(rec, Footer):
            out.footer = True
            out.summary = rec.summary_start != 0
            pos = end
            if data[pos : pos + len(MAGIC)] == MAGIC:
                pos += len(MAGIC)
            else:
                out.error = "footer not followed by the closing magic"
            break
        pos = end
    out.good_bytes = pos - out.bad_bytes
    out.tail_bytes = n - pos
    return out
