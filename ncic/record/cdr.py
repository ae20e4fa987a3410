"""ros2msg schemas and CDR (XCDR1, little endian) encoding for the per-tick topics.

Foxglove and ``mcap-ros2-support`` decode ``message_encoding="cdr"`` channels whose schema
(encoding ``"ros2msg"``) is the message definition text, followed by the definitions it depends
on, each after a ``====…`` line and ``MSG: pkg/Type`` (the rosbag2 convention).

CDR rules used here (OMG CDR as ROS 2 writes it): a 4-byte encapsulation header
``00 01 00 00`` (CDR, little endian), then the fields in order; every primitive is aligned to
its own size *relative to the end of the header*; a string is ``uint32 n`` (bytes + 1), the
bytes and a NUL; an unbounded sequence ``T[]`` is ``uint32 count`` then the elements; a fixed
array ``T[N]`` is the N elements; a nested message is its fields, inline.

With the sizes of a run fixed (joints, spheres and their names, object points), every message
of a topic has the same bytes except the numbers, at fixed offsets: :func:`serialize` returns
those offsets (*leaves*), the writer fills whole batches through a numpy structured dtype
(:mod:`ncic.record.mcapfast`), and :class:`BatchDecoder` reads a channel back the same way.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

HEADER = b"\x00\x01\x00\x00"  # CDR_LE
SEPARATOR = "=" * 80

# primitive -> (numpy dtype, size)
PRIMS: dict[str, str] = {
    "bool": "u1", "byte": "u1", "char": "u1", "uint8": "u1", "int8": "i1",
    "uint16": "<u2", "int16": "<i2", "uint32": "<u4", "int32": "<i4",
    "uint64": "<u8", "int64": "<i8", "float32": "<f4", "float64": "<f8",
}


@dataclass(frozen=True)
class Field:
    type: str  # primitive name, "string", or a message type "pkg/Type"
    name: str
    array: int | None  # None: scalar; -1: unbounded sequence; N: fixed array of N


def parse(text: str) -> tuple[str, dict[str, list[Field]]]:
    """Parse a ros2msg schema (main definition + ``MSG:`` sections) into {type: fields}.

    Returns ("", defs) where defs[""] is the main message. Comments, constants and default
    values are skipped; bounded types (``T[<=N]``, ``string<=N``) are read as unbounded.
    """
    defs: dict[str, list[Field]] = {"": []}
    cur = defs[""]
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        if line.startswith("MSG:"):
            name = line[4:].strip()
            cur = defs.setdefault(_short(name), [])
            continue
        if set(line) == {"="}:
            continue
        parts = line.split()
        if len(parts) < 2 or "=" in parts[1]:  # constant "T NAME=value": not part of the layout
            continue
        typ, name = parts[0], parts[1]
        array = None
        if "[" in typ:
            typ, rest = typ.split("[", 1)
            n = rest.rstrip("]")
            array = -1 if (n == "" or n.startswith("<=")) else int(n)
        if typ.startswith("string<=") or typ.startswith("wstring"):
            typ = "string"
        cur.append(Field(typ, name, array))
    return "", defs


def _short(t: str) -> str:
    """pkg/msg/Type -> pkg/Type (both spellings appear in the wild)."""
    parts = t.split("/")
    return f"{parts[0]}/{parts[-1]}" if len(parts) == 3 else t


def _resolve(defs: dict[str, list[Field]], t: str, scope: str) -> list[Field]:
    s = _short(t)
    if s in defs:
        return defs[s]
    if "/" not in s and scope:  # a bare type name refers to the enclosing package
        pkg = scope.split("/")[0]
        if f"{pkg}/{s}" in defs:
            return defs[f"{pkg}/{s}"]
    raise KeyError(f"ros2msg: no definition for type {t!r}")


Leaf = tuple[str, int, str, int]  # (path, byte offset from message start, numpy dtype, count)


class _Out:
    def __init__(self):
        self.buf = bytearray(HEADER)
        self.leaves: list[Leaf] = []

    def align(self, n: int) -> None:
        self.buf += bytes((-(len(self.buf) - 4)) % n)


def serialize(defs: dict[str, list[Field]], msg: dict, root: str = "") -> tuple[bytes, list[Leaf]]:
    """CDR bytes of ``msg`` (a dict shaped like the definition) and the offsets of its numbers.

    Sequence lengths and strings come from ``msg``; numbers may be given (they are encoded) or
    are what a batch encoder fills in later through the leaves.
    """
    out = _Out()
    _ser(defs, defs[root], msg, "", root, out)
    return bytes(out.buf), out.leaves


def _ser(defs, fields: list[Field], msg: dict, prefix: str, scope: str, out: _Out) -> None:
    for f in fields:
        path = f"{prefix}{f.name}"
        v = msg.get(f.name) if isinstance(msg, dict) else None
        if f.type in PRIMS:
            dt = np.dtype(PRIMS[f.type])
            if f.array is None:
                vals = np.asarray([0 if v is None else v], dtype=dt)
            else:
                vals = np.asarray([] if v is None else v, dtype=dt).reshape(-1)
                if f.array == -1:
                    out.align(4)
                    out.buf += struct.pack("<I", len(vals))
                elif len(vals) != f.array:
                    raise ValueError(f"{path}: {len(vals)} values for {f.type}[{f.array}]")
            if len(vals):
                out.align(dt.itemsize)
                out.leaves.append((path, len(out.buf), dt.str, len(vals)))
                out.buf += vals.tobytes()
        elif f.type == "string":
            items = [v or ""] if f.array is None else list(v or [])
            if f.array == -1:
                out.align(4)
                out.buf += struct.pack("<I", len(items))
            for s in items:
                b = str(s).encode()
                out.align(4)
                out.buf += struct.pack("<I", len(b) + 1) + b + b"\x00"
        else:
            sub = _resolve(defs, f.type, scope)
            sub_scope = _short(f.type) if "/" in f.type else scope
            if f.array is None:
                _ser(defs, sub, v or {}, f"{path}.", sub_scope, out)
            else:
                items = list(v or [])
                if f.array == -1:
                    out.align(4)
                    out.buf += struct.pack("<I", len(items))
                for i, item in enumerate(items):
                    _ser(defs, sub, item, f"{path}.{i}.", sub_scope, out)


class _In:
    def __init__(self, buf: bytes):
        if len(buf) < 4 or buf[1] != 1:
            raise ValueError("CDR: not a little-endian CDR message (encapsulation header)")
        self.buf = buf
        self.pos = 4
        self.leaves: list[Leaf] = []
        self.consts: list[tuple[int, int]] = []  # byte ranges (lengths, strings) the layout depends on

    def align(self, n: int) -> None:
        self.pos += (-(self.pos - 4)) % n

    def u32(self) -> int:
        self.align(4)
        self.consts.append((self.pos, 4))
        (n,) = struct.unpack_from("<I", self.buf, self.pos)
        self.pos += 4
        return n


def deserialize(defs: dict[str, list[Field]], buf: bytes, root: str = "") -> tuple[dict, list[Leaf], list]:
    """(dict, leaves, constant byte ranges) of one CDR message (pure Python; the reference)."""
    inp = _In(buf)
    try:
        msg = _de(defs, defs[root], "", root, inp)
    except (struct.error, IndexError, UnicodeDecodeError) as e:
        raise ValueError(f"CDR: message does not match its definition ({e})") from None
    if inp.pos > len(buf):
        raise ValueError("CDR: message shorter than its definition")
    if len(buf) - inp.pos > 7:  # more than alignment padding: not this type
        raise ValueError(f"CDR: {len(buf) - inp.pos} bytes after the end of the message")
    return msg, inp.leaves, inp.consts


def _de(defs, fields: list[Field], prefix: str, scope: str, inp: _In) -> dict:
    out: dict = {}
    for f in fields:
        path = f"{prefix}{f.name}"
        if f.type in PRIMS:
            dt = np.dtype(PRIMS[f.type])
            n = 1 if f.array is None else (inp.u32() if f.array == -1 else f.array)
            vals = []
            if n:
                inp.align(dt.itemsize)
                inp.leaves.append((path, inp.pos, dt.str, n))
                vals = np.frombuffer(inp.buf, dt, n, inp.pos).tolist()
                inp.pos += n * dt.itemsize
            if f.type == "bool":
                vals = [bool(x) for x in vals]
            out[f.name] = vals[0] if f.array is None else vals
        elif f.type == "string":
            n = 1 if f.array is None else (inp.u32() if f.array == -1 else f.array)
            items = []
            for _ in range(n):
                length = inp.u32()
                inp.consts.append((inp.pos, length))
                items.append(inp.buf[inp.pos:inp.pos + max(length - 1, 0)].decode())
                inp.pos += length
            out[f.name] = items[0] if f.array is None else items
        else:
            sub = _resolve(defs, f.type, scope)
            sub_scope = _short(f.type) if "/" in f.type else scope
            if f.array is None:
                out[f.name] = _de(defs, sub, f"{path}.", sub_scope, inp)
            else:
                n = inp.u32() if f.array == -1 else f.array
                out[f.name] = [_de(defs, sub, f"{path}.{i}.", sub_scope, inp) for i in range(n)]
    return out


def _builder(proto: dict, leaf_ix: dict[str, tuple[int, bool]]):
    """Compile ``f(L, j)`` that rebuilds a message like ``proto`` from the j-th row of every
    leaf's value list L[i] (one generated dict/list literal: no per-message walking)."""

    def expr(v, path: str) -> str:
        if path in leaf_ix:
            i, scalar = leaf_ix[path]
            return f"L[{i}][j][0]" if scalar else f"L[{i}][j]"
        if isinstance(v, dict):
            pre = f"{path}." if path else ""
            return "{" + ", ".join(f"{k!r}: {expr(x, pre + k)}" for k, x in v.items()) + "}"
        if isinstance(v, list) and v and isinstance(v[0], dict):
            return "[" + ", ".join(expr(x, f"{path}.{i}") for i, x in enumerate(v)) + "]"
        return repr(v)  # constants: strings, names, empty sequences

    return eval(f"lambda L, j: {expr(proto, '')}")  # noqa: S307 - generated from a parsed schema


def ros2msg_problems(text: str | bytes) -> list[str]:
    """Problems of a ros2msg schema: unknown types, nothing to decode (empty list when fine)."""
    try:
        if isinstance(text, bytes):
            text = text.decode()
        _, defs = parse(text)
    except (ValueError, UnicodeDecodeError) as e:
        return [f"unparsable: {e}"]
    if not defs[""]:
        return ["no fields"]
    out = []
    for tname, fields in defs.items():
        for f in fields:
            if f.type not in PRIMS and f.type != "string":
                try:
                    _resolve(defs, f.type, tname)
                except KeyError as e:
                    out.append(f"{tname or 'message'}.{f.name}: {e.args[0]}")
    return out


class BatchDecoder:
    """Decode many CDR messages of one channel at once.

    The first message fixes a layout (leaves + the bytes of its lengths and strings); every
    message of the same size whose layout bytes are equal is decoded with numpy in one pass,
    any other one with :func:`deserialize`. Values are bit-identical to the reference.
    """

    def __init__(self, schema_text: str | bytes):
        if isinstance(schema_text, bytes):
            schema_text = schema_text.decode()
        _, self.defs = parse(schema_text)

    def decode_one(self, buf: bytes) -> dict:
        return deserialize(self.defs, buf)[0]

    def columns(self, bufs: list[bytes]) -> tuple[dict | None, list[Leaf], dict[str, np.ndarray], np.ndarray]:
        """(prototype dict, leaves, {leaf path: (n_ok, count) array}, mask of the n messages
        decoded this way: those with the first message's size and layout bytes)."""
        n = len(bufs)
        if n == 0:
            return None, [], {}, np.zeros(0, bool)
        proto, leaves, consts = deserialize(self.defs, bufs[0])
        size = len(bufs[0])
        same = np.fromiter((len(b) == size for b in bufs), bool, n)
        idx = np.nonzero(same)[0]
        raw = np.frombuffer(b"".join(bufs[i] for i in idx), np.uint8).reshape(len(idx), size)
        ok = np.ones(len(idx), bool)
        for o, length in consts:  # sequence lengths and strings must equal the first message's
            if length:
                ok &= (raw[:, o:o + length] == raw[0, o:o + length]).all(axis=1)
        ok &= (raw[:, :4] == raw[0, :4]).all(axis=1)
        raw = raw[ok]
        idx = idx[ok]
        mask = np.zeros(n, bool)
        mask[idx] = True
        cols: dict[str, np.ndarray] = {}
        if leaves:
            dt = np.dtype({"names": [leaf[0] for leaf in leaves],
                           "formats": [(leaf[2], (leaf[3],)) for leaf in leaves],
                           "offsets": [leaf[1] for leaf in leaves], "itemsize": size})
            rec = np.ascontiguousarray(raw).view(dt).reshape(-1)
            for path, _o, _d, _c in leaves:
                cols[path] = rec[path]
        return proto, leaves, cols, mask

    def decode_all(self, bufs: list[bytes]) -> list[dict]:
        """Every message as a dict (numpy fast path where the layout allows)."""
        proto, leaves, cols, mask = self.columns(bufs)
        out: list[dict | None] = [None] * len(bufs)
        if proto is not None and mask.any():
            idx = np.nonzero(mask)[0]
            # copy out of the (unaligned, strided) records first: tolist is then ~10× faster
            lists = [(cols[p] != 0).tolist() if self._is_bool(p) else np.ascontiguousarray(cols[p]).tolist()
                     for p, *_ in leaves]
            build = _builder(proto, {p: (i, self._is_scalar(p)) for i, (p, *_r) in enumerate(leaves)})
            for j, i in enumerate(idx):
                out[i] = build(lists, j)
        for i, b in enumerate(bufs):
            if out[i] is None:
                out[i] = self.decode_one(b)
        return out  # type: ignore[return-value]

    def _field(self, path: str) -> Field:
        fields, scope, f = self.defs[""], "", None
        keys = [k for k in path.split(".") if not k.isdigit()]
        for i, k in enumerate(keys):
            f = next(x for x in fields if x.name == k)
            if i < len(keys) - 1:
                fields = _resolve(self.defs, f.type, scope)
                scope = _short(f.type) if "/" in f.type else scope
        assert f is not None
        return f

    def _is_bool(self, path: str) -> bool:
        return self._field(path).type == "bool"

    def _is_scalar(self, path: str) -> bool:
        return self._field(path).array is None
