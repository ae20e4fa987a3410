"""The per-tick row (:mod:`ncic.record.layout`) as CDR messages, a whole batch at a time.

For each per-tick topic, :func:`topic_codecs` builds the run's fixed CDR message (its bytes
with zeros where the numbers go, from :mod:`ncic.record.cdr`) and, for every number in it, the
row column it comes from. :class:`TickEncoder` lays out one *tick record*: the MCAP Message
records of all the tick topics back to back (opcode, length, channel, sequence, log and
publish time, CDR data), so that a batch of n rows becomes n tick records with two numpy
scatters (the float64 values, the bools) and two for the times and sequence numbers. No
per-message Python work: measured in tools/bench_record.py.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

from .cdr import parse, serialize
from .layout import TickLayout
from .schemas import ROS2MSG

TICK_TOPICS = ["/joint_state", "/end_effector", "/objects", "/virtual_spheres", "/contact", "/loop"]
MESSAGE_HEADER = 31  # opcode(1) length(8) channel(2) sequence(4) log_time(8) publish_time(8)


def tick_topics(layout: TickLayout) -> list[str]:
    return TICK_TOPICS + (["/robust"] if layout.robust else [])


def _prototype(topic: str, lay: TickLayout, names: list[str], radii: np.ndarray) -> tuple[dict, dict]:
    """(message dict with the run's sizes and constants (sphere names and radii, the object
    source's kind), {leaf path: (row field, start)})."""
    m, k, p = lay.m, lay.k, lay.p
    z = lambda n: [0.0] * n  # noqa: E731
    if topic == "/joint_state":
        msg = {"position": z(m), "velocity": z(m), "acceleration": z(m), "torque": z(m), "saturated": [False] * m}
        cols = {"position": ("q", 0), "velocity": ("dq", 0), "acceleration": ("qdd", 0), "torque": ("tau", 0),
                "saturated": ("saturated", 0)}
    elif topic == "/end_effector":
        msg = {"position": z(3), "desired": z(3), "velocity": z(3)}
        cols = {"position": ("X", 0), "desired": ("Xd", 0), "velocity": ("Xdot", 0)}
    elif topic == "/objects":
        msg = {"positions": z(3 * p), "valid": [False] * p, "stamp": 0.0, "latency": 0.0, "source": lay.source}
        cols = {"positions": ("obj_pos", 0), "valid": ("obj_valid", 0), "stamp": ("obj_stamp", 0),
                "latency": ("obj_latency", 0)}
    elif topic == "/virtual_spheres":
        msg = {"spheres": [{"name": str(names[i]), "center": z(3), "radius": float(radii[i]), "force": z(3),
                            "active": False} for i in range(k)]}
        cols = {}
        for i in range(k):
            cols[f"spheres.{i}.center"] = ("centres", 3 * i)
            cols[f"spheres.{i}.force"] = ("forces", 3 * i)
            cols[f"spheres.{i}.active"] = ("active", i)
    elif topic == "/contact":
        msg = {"force": z(3)}
        cols = {"force": ("contact", 0)}
    elif topic == "/loop":
        msg = {"period": 0.0, "compute": 0.0, "overrun": False}
        cols = {"period": ("period", 0), "compute": ("compute", 0), "overrun": ("overrun", 0)}
    elif topic == "/robust":
        msg = {"ideal": z(3), "error": z(3), "correction": z(3)}
        cols = {"ideal": ("Xv", 0), "error": ("e", 0), "correction": ("EV", 0)}
    else:
        raise KeyError(topic)
    cols["t"] = ("t", 0)
    return {"t": 0.0, **msg}, cols


@dataclass
class TopicCodec:
    """One topic's fixed CDR message and where its numbers come from in the row."""

    topic: str
    schema_name: str
    schema_text: str
    template: bytes  # CDR message with the run's constants, zeros where the numbers go
    f8: list[tuple[int, int, int]]  # (byte offset in message, row column, count): float64 leaves
    bools: list[tuple[int, int, int]]  # the same for bool leaves (row value != 0)
    paths: dict[int, str]  # row column of a leaf -> its path in the message ("spheres.3.force")
    width: int  # layout.size
    unknown_nan: tuple[int, ...] = ()  # row columns that are NaN (unknown), not 0, when not given

    def encode_dict(self, msg: dict) -> bytes:
        """One message from a dict shaped like the JSON topic (``push`` to a binary topic, e.g.
        a tick the control loop logs outside the row path). Missing fields are 0 / false;
        nested lists (/objects positions) are flattened; names and radii are the run's; a
        missing /objects latency is NaN (unknown)."""
        row = np.zeros(self.width)
        row[list(self.unknown_nan)] = np.nan
        for col, path in self.paths.items():
            v = msg
            try:
                for key in path.split("."):
                    v = v[int(key)] if isinstance(v, list) else v[key]
            except (KeyError, IndexError, TypeError):
                continue
            a = np.ravel(np.asarray(v, dtype=float))
            n = next(n for _o, c, n in self.f8 + self.bools if c == col)
            row[col:col + min(n, len(a))] = a[:n]
        if "t" in msg:
            row[0] = float(msg["t"])
        return self.encode(row)

    def encode(self, row: np.ndarray) -> bytes:
        """One message from one row (the reference for the batch path)."""
        b = bytearray(self.template)
        for off, col, n in self.f8:
            b[off:off + 8 * n] = np.asarray(row[col:col + n], dtype="<f8").tobytes()
        for off, col, n in self.bools:
            b[off:off + n] = (np.asarray(row[col:col + n]) != 0).astype(np.uint8).tobytes()
        return bytes(b)


def topic_codecs(lay: TickLayout, names: list[str], radii) -> list[TopicCodec]:
    radii = np.asarray(radii, dtype=float).reshape(-1)
    if len(names) != lay.k or len(radii) != lay.k:
        raise ValueError(f"tick layout has {lay.k} spheres: got {len(names)} names, {len(radii)} radii")
    out = []
    for topic in tick_topics(lay):
        name, text = ROS2MSG[topic]
        _, defs = parse(text)
        proto, cols = _prototype(topic, lay, list(names), radii)
        data, leaves = serialize(defs, proto)
        float_leaves, bools, paths = [], [], {}
        for path, off, dt, n in leaves:
            if path not in cols:
                continue  # a constant of the run (sphere radius)
            field, start = cols[path]
            col = lay.offsets[field][0] + start
            (float_leaves if dt == "<f8" else bools).append((off, col, n))
            paths[col] = path
            if dt not in ("<f8", "|u1"):
                raise AssertionError(f"{topic}.{path}: unexpected leaf type {dt}")
        nan = (lay.offsets["obj_latency"][0],) if topic == "/objects" else ()
        out.append(TopicCodec(topic, name, text, data, float_leaves, bools, paths, lay.size, nan))
    return out


class TickEncoder:
    """n rows -> n tick records (the MCAP Message records of every tick topic, back to back)."""

    def __init__(self, codecs: list[TopicCodec], channel_ids: list[int]):
        self.codecs = codecs
        self.channel_ids = channel_ids
        tmpl = bytearray()
        self.record_offsets: list[int] = []  # start of each topic's Message record in a tick record
        f8_pos, f8_col, b_pos, b_col, t_pos, s_pos = [], [], [], [], [], []
        for c, cid in zip(codecs, channel_ids):
            base = len(tmpl)
            self.record_offsets.append(base)
            tmpl += struct.pack("<BQHIQQ", 0x05, MESSAGE_HEADER - 9 + len(c.template), cid, 0, 0, 0)
            tmpl += c.template
            d = base + MESSAGE_HEADER
            for off, col, n in c.f8:
                for i in range(n):
                    f8_pos.append(d + off + 8 * i)
                    f8_col.append(col + i)
            for off, col, n in c.bools:
                b_pos.extend(range(d + off, d + off + n))
                b_col.extend(range(col, col + n))
            t_pos += [base + 15, base + 23]
            s_pos.append(base + 11)
        self.template = np.frombuffer(bytes(tmpl), np.uint8)
        self.size = len(tmpl)
        self.f8_cols = np.asarray(f8_col, dtype=np.intp)
        self.f8_bytes = (np.asarray(f8_pos, dtype=np.intp)[:, None] + np.arange(8)).reshape(-1)
        self.b_cols = np.asarray(b_col, dtype=np.intp)
        self.b_bytes = np.asarray(b_pos, dtype=np.intp)
        self.t_bytes = (np.asarray(t_pos, dtype=np.intp)[:, None] + np.arange(8)).reshape(-1)
        self.n_t = len(t_pos)
        self.s_bytes = (np.asarray(s_pos, dtype=np.intp)[:, None] + np.arange(4)).reshape(-1)
        self.n_s = len(s_pos)

    def encode(self, rows: np.ndarray, ns: np.ndarray, seq0: int) -> np.ndarray:
        """(n, size) uint8: the tick records of ``rows`` (n, layout.size) at log times ``ns``."""
        n = len(rows)
        raw = np.empty((n, self.size), np.uint8)
        raw[:] = self.template
        raw[:, self.f8_bytes] = np.ascontiguousarray(rows[:, self.f8_cols], dtype="<f8").view(np.uint8)
        if len(self.b_cols):
            raw[:, self.b_bytes] = rows[:, self.b_cols] != 0
        t = np.repeat(ns.astype("<u8")[:, None], self.n_t, axis=1)
        raw[:, self.t_bytes] = t.view(np.uint8)
        s = np.repeat((seq0 + np.arange(n, dtype=np.int64)).astype("<u4")[:, None], self.n_s, axis=1)
        raw[:, self.s_bytes] = s.view(np.uint8)
        return raw


def rows_to_ns(t: np.ndarray) -> np.ndarray:
    """Vectorised :func:`ncic.record.writer.to_ns`: round(t · 1e9), non-finite or negative -> 0."""
    t = np.asarray(t, dtype=float)
    ok = np.isfinite(t) & (t >= 0.0)
    return np.where(ok, np.rint(np.where(ok, t, 0.0) * 1e9), 0.0).astype(np.int64)


def scene_from_row(lay: TickLayout, row: np.ndarray, names: list[str], radii: np.ndarray,
                   frame_id: str = "world") -> dict:
    """``/scene`` (:func:`ncic.record.schemas.scene_update`) from one row: the spheres coloured by
    activity, the valid object points, the forces of the active spheres as arrows from their
    centres — what ``ncic.runner`` builds in the control process, derived in the writer."""
    from .schemas import scene_update

    o = lay.offsets
    c0, a0, f0 = o["centres"][0], o["active"][0], o["forces"][0]
    p0, v0 = o["obj_pos"][0], o["obj_valid"][0]
    centres = row[c0:c0 + 3 * lay.k].reshape(-1, 3)
    forces = row[f0:f0 + 3 * lay.k].reshape(-1, 3)
    active = row[a0:a0 + lay.k] != 0
    pts = row[p0:p0 + 3 * lay.p].reshape(-1, 3)
    valid = row[v0:v0 + lay.p] != 0
    return scene_update(float(row[0]),
                        [(names[i], centres[i], float(radii[i]), bool(active[i])) for i in range(lay.k)],
                        [pts[j] for j in range(lay.p) if valid[j]],
                        [(centres[i], forces[i]) for i in range(lay.k) if active[i]], frame_id=frame_id)
