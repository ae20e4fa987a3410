"""`ncic log check`: is the recording whole and well-formed?"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ncic.record.cdr import ros2msg_problems
from ncic.record.schemas import binary_json_schema

from .reader import LogScan, loads, scan
from .validate import compile_schema, schema_problems

_JSON = object()  # marker: decode this message as JSON

GAP_PERIODS = 2.0  # a gap is an inter-message interval > 2 × the topic's median period
IRREGULAR_TOPICS = {"/events"}


@dataclass
class CheckReport:
    path: str
    messages: int = 0
    truncated: bool = False
    unreadable_bytes: int = 0
    lost_s: float | None = None  # log-time span of a cut chunk, when its header survived
    last_t: float | None = None  # controller time [s] of the last data message read
    lost_bound_s: float | None = None  # truncated: data after last_t lost, at most this much (open chunk)
    invalid: dict[str, int] = field(default_factory=dict)
    non_monotonic: dict[str, int] = field(default_factory=dict)
    t_mismatch: dict[str, int] = field(default_factory=dict)
    gaps: list[tuple[str, float, float]] = field(default_factory=list)  # (topic, t [s], gap [s])
    dropped: int = 0
    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    @property
    def exit_code(self) -> int:
        return 0 if self.ok else 1


def check(path: str | Path, max_errors: int = 5) -> CheckReport:
    """Schemas valid, messages valid against them, per-topic time monotonic, gaps, drops, truncation."""
    s = scan(path)
    r = CheckReport(path=str(path), messages=len(s.messages), truncated=s.truncated,
                    unreadable_bytes=s.unreadable_bytes)
    if s.truncated:
        r.problems.append(
            f"truncated: no footer/summary; {s.unreadable_bytes} B unreadable after byte {s.good_bytes}"
            + (f" ({s.error})" if s.error else "")
        )
        if s.tail_chunk_span_ns:
            a, b = s.tail_chunk_span_ns
            r.lost_s = (b - a) / 1e9
    elif s.error:
        r.problems.append(s.error)
    if s.chunks_bad:
        r.problems.append(f"{s.chunks_bad} damaged chunk(s), {s.bad_bytes} B")
    if s.footer and not s.summary:
        r.notes.append("footer without summary section")
    if s.truncated:
        # the writer holds the open chunk in memory and closes it before it spans chunk_ms of
        # log time (ncic.record.writer): a crash loses < chunk_ms after the last chunk written
        rec_meta = next((dict(m.metadata) for m in s.metadata if m.name == "ncic.record"), {})
        try:
            r.lost_bound_s = float(rec_meta.get("chunk_ms", "100")) / 1e3
        except ValueError:
            r.lost_bound_s = None
    checks = {}
    cdr_topics: set[str] = set()
    for cid, channel in s.channels.items():
        if not s.is_cdr(cid):
            continue
        cdr_topics.add(channel.topic)
        schema_rec = s.schemas[channel.schema_id]
        probs = ros2msg_problems(schema_rec.data)
        if probs:
            r.problems.append(f"{channel.topic}: ros2msg schema invalid: {probs[0]}")
            continue
        # the binary topics keep the JSON topics' constraints (fixed lengths, radius ≥ 0, …)
        json_schema = binary_json_schema(schema_rec.name)
        if json_schema is not None:
            checks[channel.topic] = compile_schema(json_schema)
    for topic, schema in s.schema_of_topic().items():
        if topic in cdr_topics:
            continue
        if schema is None:
            r.problems.append(f"{topic}: no JSON Schema and not ros2msg/CDR")
            continue
        probs = schema_problems(schema)
        if probs:
            r.problems.append(f"{topic}: schema invalid: {probs[0]}")
        checks[topic] = compile_schema(schema)
    errors_shown = 0
    per_t: dict[str, list[int]] = {}
    decoded = _decode_cdr(s)
    for i, m in enumerate(s.messages):
        topic = s.topic_of(m.channel_id)
        per_t.setdefault(topic, []).append(m.log_time)
        obj = decoded.get(i, _JSON)
        try:
            if obj is _JSON:
                obj = loads(m.data)
            elif isinstance(obj, Exception):
                raise obj
        except ValueError as e:
            r.invalid[topic] = r.invalid.get(topic, 0) + 1
            if errors_shown < max_errors:
                kind = "not CDR of its ros2msg schema" if topic in cdr_topics else "not JSON"
                r.problems.append(f"{topic} @ {m.log_time / 1e9:.6f} s: {kind} ({e})")
                errors_shown += 1
            continue
        chk = checks.get(topic)
        if chk is not None:
            errs: list[str] = []
            chk(obj, "", errs)
            if errs:
                r.invalid[topic] = r.invalid.get(topic, 0) + 1
                if errors_shown < max_errors:
                    r.problems.append(f"{topic} @ {m.log_time / 1e9:.6f} s: {errs[0]}")
                    errors_shown += 1
        if isinstance(obj, dict):
            t = obj.get("t")
            if topic not in IRREGULAR_TOPICS and isinstance(t, (int, float)) and (r.last_t is None or t > r.last_t):
                r.last_t = float(t)
            if isinstance(t, (int, float)) and int(round(t * 1e9)) != m.log_time:
                r.t_mismatch[topic] = r.t_mismatch.get(topic, 0) + 1
            if topic == "/events" and obj.get("kind") == "recorder_drop":
                d = obj.get("data") or {}
                r.dropped += int(d.get("dropped", 0))
    for topic, n in r.invalid.items():
        r.problems.append(f"{topic}: {n} message(s) violate the schema")
    for topic, n in r.t_mismatch.items():
        r.problems.append(f"{topic}: {n} message(s) whose 't' differs from the log time")
    for topic, ts in per_t.items():
        a = np.asarray(ts, dtype=np.int64)
        d = np.diff(a)
        bad = int(np.sum(d < 0)) + (0 if topic in IRREGULAR_TOPICS else int(np.sum(d == 0)))
        if bad:
            r.non_monotonic[topic] = bad
            r.problems.append(f"{topic}: {bad} timestamp(s) not increasing")
        if topic in IRREGULAR_TOPICS or len(d) < 2:
            continue
        pos = d[d > 0]
        if not len(pos):
            continue
        period = float(np.median(pos))
        for i in np.nonzero(d > GAP_PERIODS * period)[0][:1000]:
            r.gaps.append((topic, a[i] / 1e9, d[i] / 1e9))
    if r.gaps:
        by_topic = {}
        for topic, _t, _g in r.gaps:
            by_topic[topic] = by_topic.get(topic, 0) + 1
        first = r.gaps[0]
        r.problems.append(
            f"gaps > {GAP_PERIODS:g} periods: " + ", ".join(f"{k}: {v}" for k, v in by_topic.items())
            + f" (first at {first[1]:.4f} s, {first[2] * 1e3:.1f} ms)"
        )
    if r.dropped:
        r.problems.append(f"recorder dropped {r.dropped} sample(s) (see /events recorder_drop)")
    return r


def _decode_cdr(s: LogScan) -> dict[int, object]:
    """{message index: decoded dict, or the ValueError of a message that does not decode}."""
    by_topic: dict[int, list[int]] = {}
    for i, m in enumerate(s.messages):
        if s.is_cdr(m.channel_id):
            by_topic.setdefault(m.channel_id, []).append(i)
    out: dict[int, object] = {}
    for cid, idx in by_topic.items():
        try:
            dec = s.cdr_decoder(cid)
        except Exception:  # noqa: BLE001 - the schema problem is reported on its own
            continue
        bufs = [s.messages[i].data for i in idx]
        try:
            objs = dec.decode_all(bufs)
        except Exception:  # noqa: BLE001 - some message is damaged: decode one by one
            objs = []
            for b in bufs:
                try:
                    objs.append(dec.decode_one(b))
                except Exception as e:  # noqa: BLE001
                    objs.append(ValueError(f"{type(e).__name__}: {e}"))
        out.update(zip(idx, objs))
    return out


def format_check(r: CheckReport) -> str:
    head = f"{r.path}: {'OK' if r.ok else 'PROBLEMS'} ({r.messages} messages"
    head += f", {r.unreadable_bytes} B unreadable" if r.unreadable_bytes else ""
    head += ")"
    if r.truncated:
        head += ("\n  truncated: the recording stops at t = "
                 + ("?" if r.last_t is None else f"{r.last_t:.3f} s") + " (last data written)")
        if r.lost_bound_s is not None:
            head += (f"; lost: what followed, at most the writer's open chunk (< {r.lost_bound_s * 1e3:.0f} ms"
                     " of log time) plus samples not yet handed to the writer")
        head += "\n  repair: ncic log recover FILE"
    if r.lost_s is not None:
        head += f"\n  cut chunk spans {r.lost_s * 1e3:.1f} ms of log time"
    lines = [head] + [f"  - {p}" for p in r.problems] + [f"  note: {n}" for n in r.notes]
    return "\n".join(lines)
