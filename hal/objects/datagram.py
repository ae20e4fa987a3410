"""The object datagram of ``hal/objects/udp_datagram.md``: one JSON form, one fixed binary form.

Binary (little-endian, ``struct``): a 28-byte header then 32 bytes per object::

    offset size  field
    0      4     magic  b"NCOB"
    4      1     version (1)
    5      1     flags (0, reserved)
    6      2     count  (uint16, objects that follow)
    8      4     seq    (uint32, sender's frame counter; wraps)
    12     8     stamp  (float64, sender's capture time [s])
    20     8     frame  (ASCII frame id, NUL-padded)
    28+32i 4     id     (uint32)
           1     valid  (uint8, 0 or 1)
           3     padding
           24    x, y, z (3 × float64, metres in the sender's frame)

JSON (UTF-8): ``{"version": 1, "seq": 12, "stamp": 1765900000.25, "frame": "mocap",
"objects": [{"id": 0, "name": "led", "position": [x, y, z], "valid": true}]}``
(``hal/objects/udp_datagram.schema.json``). A JSON datagram starts with ``{``, a binary one
with ``N``.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass

import numpy as np

MAGIC = b"NCOB"
VERSION = 1
HEADER = struct.Struct("<4sBBHId8s")
OBJECT = struct.Struct("<IB3x3d")
MAX_OBJECTS = (65507 - HEADER.size) // OBJECT.size


class DatagramError(ValueError):
    """A datagram that does not follow the format."""


@dataclass
class Datagram:
    seq: int
    stamp: float
    frame: str
    ids: list[int | None]
    names: list[str | None]
    positions: np.ndarray  # (n, 3)
    valid: np.ndarray      # (n,) bool


def encode_binary(seq: int, stamp: float, frame: str, ids, positions, valid) -> bytes:
    positions = np.asarray(positions, dtype=float).reshape(-1, 3)
    frame_id = frame.encode("ascii")
    if len(frame_id) > 8:
        raise DatagramError("frame id: at most 8 ASCII characters")
    out = [HEADER.pack(MAGIC, VERSION, 0, len(positions), seq & 0xFFFFFFFF, float(stamp), frame_id)]
    for i, p, v in zip(ids, positions, valid):
        out.append(OBJECT.pack(int(i), 1 if v else 0, *map(float, p)))
    return b"".join(out)


def encode_json(seq: int, stamp: float, frame: str, ids, positions, valid, names=None) -> bytes:
    positions = np.asarray(positions, dtype=float).reshape(-1, 3)
    objs = []
    for k, (i, p, v) in enumerate(zip(ids, positions, valid)):
        o = {"id": int(i), "position": [float(x) for x in p], "valid": bool(v)}
        if names is not None:
            o["name"] = names[k]
        objs.append(o)
    return json.dumps({"version": VERSION, "seq": int(seq) & 0xFFFFFFFF, "stamp": float(stamp), "frame": frame,
                       "objects": objs}, separators=(",", ":")).encode()


def _decode_binary(data: bytes) -> Datagram:
    if len(data) < HEADER.size:
        raise DatagramError(f"binary datagram of {len(data)} bytes is shorter than its header")
    magic, version, _flags, count, seq, stamp, frame = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise DatagramError("bad magic")
    if version != VERSION:
        raise DatagramError(f"version {version} (this receiver reads {VERSION})")
    if len(data) != HEADER.size + count * OBJECT.size:
        raise DatagramError(f"{len(data)} bytes for {count} objects (expected {HEADER.size + count * OBJECT.size})")
    pos = np.zeros((count, 3))
    valid = np.zeros(count, dtype=bool)
    ids: list[int | None] = []
    for k in range(count):
        i, v, x, y, z = OBJECT.unpack_from(data, HEADER.size + k * OBJECT.size)
        ids.append(i)
        pos[k] = (x, y, z)
        valid[k] = v == 1
    return Datagram(seq, stamp, frame.rstrip(b"\0").decode("ascii", "replace"), ids, [None] * count, pos, valid)


def _decode_json(data: bytes) -> Datagram:
    try:
        d = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DatagramError(f"not JSON: {e}") from None
    if not isinstance(d, dict) or d.get("version", VERSION) != VERSION:
        raise DatagramError("not a version-1 object datagram")
    try:
        seq, stamp, objs = int(d["seq"]), float(d["stamp"]), d["objects"]
        frame = str(d.get("frame", ""))
        n = len(objs)
        pos = np.zeros((n, 3))
        valid = np.zeros(n, dtype=bool)
        ids: list[int | None] = []
        names: list[str | None] = []
        for k, o in enumerate(objs):
            p = o["position"]
            if len(p) != 3:
                raise DatagramError("position: 3 numbers")
            pos[k] = [float(x) for x in p]
            valid[k] = bool(o.get("valid", True))
            ids.append(int(o["id"]) if o.get("id") is not None else None)
            names.append(str(o["name"]) if o.get("name") is not None else None)
    except (KeyError, TypeError, ValueError) as e:
        raise DatagramError(f"bad field: {e}") from None
    if not math.isfinite(stamp):
        raise DatagramError("stamp: must be finite")
    return Datagram(seq & 0xFFFFFFFF, stamp, frame, ids, names, pos, valid)


def decode(data: bytes, fmt: str = "auto") -> Datagram:
    """Parse one datagram (``fmt``: auto | json | binary); :class:`DatagramError` if malformed."""
    if not data:
        raise DatagramError("empty datagram")
    is_json = data[:1] == b"{"
    if fmt == "json" or (fmt == "auto" and is_json):
        return _decode_json(data)
    if fmt == "binary" or (fmt == "auto" and data[:4] == MAGIC):
        return _decode_binary(data)
    raise DatagramError("neither JSON nor the binary form")


def seq_newer(seq: int, last: int) -> bool:
    """Serial-number order (RFC 1982) on 32 bits: ``seq`` is after ``last``."""
    d = (seq - last) & 0xFFFFFFFF
    return 0 < d < 0x80000000
