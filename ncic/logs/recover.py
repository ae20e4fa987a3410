"""`ncic log recover`: rewrite everything readable of a (truncated) file as a complete MCAP."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from mcap.writer import CompressionType, Writer

from .reader import scan

CHUNK_NS = 100_000_000  # same ≤ 100 ms chunk rule as the recorder


@dataclass
class RecoverReport:
    source: str
    out: str
    messages: int
    topics: dict[str, int]
    source_truncated: bool
    unreadable_bytes: int


def recover(path: str | Path, out: str | Path) -> RecoverReport:
    """Copy header, schemas, channels, metadata, attachments and every readable message to ``out``,
    then write the summary section. Adds metadata ``ncic.recover`` naming the source and the loss."""
    s = scan(path)
    out = Path(out)
    if out.resolve() == Path(path).resolve():
        raise ValueError("recover: output must differ from the input")
    topics: dict[str, int] = {}
    with open(out, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile=s.header.profile if s.header else "", library="ncic-recover")
        for m in s.metadata:
            w.add_metadata(m.name, dict(m.metadata))
        w.add_metadata("ncic.recover", {
            "source": str(path), "source_truncated": str(s.truncated).lower(),
            "unreadable_bytes": str(s.unreadable_bytes), "error": s.error or "",
        })
        for a in s.attachments:
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        sid_map = {sid: w.register_schema(schema.name, schema.encoding, schema.data)
                   for sid, schema in s.schemas.items()}
        cid_map = {}
        for cid, channel in s.channels.items():
            cid_map[cid] = w.register_channel(channel.topic, channel.message_encoding,
                                              sid_map.get(channel.schema_id, 0), dict(channel.metadata))
        chunk_t0 = None
        for m in s.messages:
            if m.channel_id not in cid_map:
                continue
            if chunk_t0 is not None and m.log_time - chunk_t0 >= CHUNK_NS:
                w.flush()
                chunk_t0 = None
            if chunk_t0 is None:
                chunk_t0 = m.log_time
            w.add_message(cid_map[m.channel_id], m.log_time, m.data, m.publish_time, m.sequence)
            topic = s.channels[m.channel_id].topic
            topics[topic] = topics.get(topic, 0) + 1
        w.finish()
    return RecoverReport(str(path), str(out), sum(topics.values()), topics, s.truncated, s.unreadable_bytes)
