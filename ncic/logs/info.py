"""`ncic log info`: what a recording holds."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .reader import scan

NORMAL_EVENT_KINDS = {"start", "stop", "info", "config", "scenario", "phase"}


def info(path: str | Path) -> dict:
    """Duration, topics with counts and rates, metadata, attachments, events and faults."""
    s = scan(path)
    per: dict[str, list[int]] = {channel.topic: [] for channel in s.channels.values()}
    for m in s.messages:
        per.setdefault(s.topic_of(m.channel_id), []).append(m.log_time)
    all_t = [t for v in per.values() for t in v]
    t0 = min(all_t) / 1e9 if all_t else 0.0
    t_end = max(all_t) / 1e9 if all_t else 0.0
    schemas = {channel.topic: (s.schemas[channel.schema_id].name if channel.schema_id in s.schemas else "")
               for channel in s.channels.values()}
    topics = {}
    for topic, ts in sorted(per.items()):
        a = np.asarray(ts, dtype=np.int64)
        span = (a.max() - a.min()) / 1e9 if len(a) > 1 else 0.0
        topics[topic] = {
            "count": len(a),
            "rate_hz": (len(a) - 1) / span if span > 0 else 0.0,
            "schema": schemas.get(topic, ""),
        }
    events = [m for _tp, _ns, m in s.decoded("/events")]
    faults = [e for e in events if str(e.get("kind")) not in NORMAL_EVENT_KINDS]
    return {
        "path": str(path),
        "file_bytes": s.file_size,
        "complete": s.footer and s.summary,
        "truncated": s.truncated,
        "unreadable_bytes": s.unreadable_bytes,
        "start_s": t0,
        "end_s": t_end,
        "duration_s": t_end - t0,
        "messages": len(s.messages),
        "chunks": s.chunks_ok,
        "topics": topics,
        "metadata": {m.name: dict(m.metadata) for m in s.metadata},
        "attachments": [{"name": a.name, "media_type": a.media_type, "bytes": len(a.data)}
                        for a in s.attachments],
        "events": events,
        "faults": faults,
    }


def format_info(d: dict, max_events: int = 12) -> str:
    """Human-readable summary of :func:`info`."""
    state = "complete" if d["complete"] else ("TRUNCATED" if d["truncated"] else "no summary")
    lines = [
        f"{d['path']}  ({d['file_bytes'] / 1e6:.2f} MB, {state}"
        + (f", {d['unreadable_bytes']} B unreadable" if d["unreadable_bytes"] else "") + ")",
        f"time {d['start_s']:.3f} .. {d['end_s']:.3f} s  (duration {d['duration_s']:.3f} s), "
        f"{d['messages']} messages in {d['chunks']} chunks",
        "",
        f"{'topic':<20} {'messages':>9} {'rate [Hz]':>10}  schema",
    ]
    for topic, t in d["topics"].items():
        lines.append(f"{topic:<20} {t['count']:>9} {t['rate_hz']:>10.1f}  {t['schema']}")
    for name, meta in d["metadata"].items():
        lines.append("")
        lines.append(f"metadata '{name}':")
        for k, v in meta.items():
            first_line = v.splitlines()[0] if v else ""
            more = f"  (+{len(v.splitlines()) - 1} lines)" if len(v.splitlines()) > 1 else ""
            lines.append(f"  {k}: {first_line[:80]}{more}")
    for a in d["attachments"]:
        lines.append(f"attachment {a['name']} ({a['media_type']}, {a['bytes']} B)")
    lines.append("")
    lines.append(f"events: {len(d['events'])}, faults: {len(d['faults'])}")
    for e in d["events"][:max_events]:
        mark = "!" if e in d["faults"] else " "
        lines.append(f" {mark} {e.get('t', 0.0):10.4f} s  {e.get('kind')}: {e.get('reason')}")
    if len(d["events"]) > max_events:
        lines.append(f"   … {len(d['events']) - max_events} more")
    return "\n".join(lines)
