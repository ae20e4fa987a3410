"""Files given to ``ncic log …`` and ``ncic replay`` as a door for hostile input (issue 14, item 3).

The source log is produced by a real short ``ncic run`` in the test (not hard-coded bytes), so
these tests follow the recorder's encoding. Cases: empty, truncated at every top-level record
boundary (and one byte past it), random bytes (with and without the MCAP magic), random byte
flips in a real log, a valid MCAP written by another program (the ``mcap`` package) with foreign
schemas and encodings, and an ncic log with one message's payload corrupted.

Property: every command ends with exit 0 (read what it could), 1 (``log check``: problems found)
or 2 with one stderr line naming the file; never a traceback (an exception escaping
``ncic.cli.main``), in bounded time. ``log recover`` never makes a file worse: the recovered file
holds at least the messages readable from its source and is itself complete.
"""

from __future__ import annotations

import json
import struct
import time
from pathlib import Path

import pytest
from fuzz_support import COUNTS, OUTCOMES, call, report
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ncic.logs.reader import MAGIC, LogError, scan

HERE = Path(__file__).resolve().parent
GOOD = HERE / "bad_configs" / "assets" / "good.yaml"
_OPLEN = struct.Struct("<BQ")
READERS = ["info", "check", "stats", "export"]


@pytest.fixture(scope="module")
def real_log(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("fuzzlog")
    out = d / "run.mcap"
    rc, _, err = call(["run", str(GOOD), "--fast", "--quiet", "--duration", "0.05", "--out", str(out)])
    assert rc == 0 and out.is_file(), err
    return out


@pytest.fixture(scope="module")
def short_log(tmp_path_factory) -> Path:
    """A real 10 ms run's log: the same top-level records as the 50 ms one (header, schemas,
    channels, one chunk per topic with its message indexes, metadata, attachments, the summary
    section, footer), with fewer messages in each chunk, so each of its ~100 cuts reads faster."""
    out = tmp_path_factory.mktemp("fuzzlog_short") / "run.mcap"
    rc, _, err = call(["run", str(GOOD), "--fast", "--quiet", "--duration", "0.01", "--out", str(out)])
    assert rc == 0 and out.is_file(), err
    return out


def _ops(data: bytes) -> list[int]:
    """The opcode of each top-level record, in file order."""
    return [data[b] for b in _boundaries(data)[:-1]]


def _boundaries(data: bytes) -> list[int]:
    """Offsets of every top-level record (after the magic), and the end."""
    pos, out = len(MAGIC), [len(MAGIC)]
    while pos + 9 <= len(data):
        _op, length = _OPLEN.unpack_from(data, pos)
        pos += 9 + length
        if pos > len(data):
            break
        out.append(pos)
    return out


def _messages(path: Path) -> int:
    try:
        return len(scan(path).messages)
    except LogError:
        return 0


def _run_readers(path: Path, tmp: Path, kind: str, replay: bool = False) -> dict[str, int]:
    codes = {}
    for cmd in READERS:
        COUNTS[f"log:{kind}"] += 1
        argv = ["log", cmd, str(path)] + (["--out-dir", str(tmp / "export")] if cmd == "export" else [])
        t0 = time.monotonic()
        rc, out, err = call(argv)
        assert time.monotonic() - t0 < 30, f"{kind} {cmd}: too slow"
        _assert_contract(cmd, rc, err, path, kind)
        codes[cmd] = rc
    # recover: never worse than the source
    COUNTS[f"log:{kind}"] += 1
    dest = tmp / "recovered.mcap"
    dest.unlink(missing_ok=True)
    rc, out, err = call(["log", "recover", str(path), "--out", str(dest)])
    _assert_contract("recover", rc, err, path, kind)
    if rc == 0:
        assert _messages(dest) >= _messages(path), f"{kind}: recover lost messages"
        s = scan(dest)
        assert s.footer and s.error is None, f"{kind}: the recovered file is not complete: {s.error}"
    codes["recover"] = rc
    if replay:
        COUNTS[f"log:{kind}"] += 1
        rc, out, err = call(["replay", str(path), "--fast", "--quiet", "--out", str(tmp / "replay.mcap")])
        _assert_contract("replay", rc, err, path, kind, allowed=(0, 2))
        codes["replay"] = rc
    for cmd, rc in codes.items():
        OUTCOMES[f"log:{kind}:{cmd}:exit{rc}"] += 1
    return codes


def _assert_contract(cmd: str, rc: int, err: str, path: Path, kind: str, allowed=None) -> None:
    allowed = allowed or ((0, 1, 2) if cmd == "check" else (0, 2))
    assert rc in allowed, f"{kind} {cmd}: exit {rc}: {err[-2000:]}"
    assert "Traceback" not in err
    if rc == 2:
        lines = err.strip().splitlines()
        assert len(lines) == 1, f"{kind} {cmd}: {lines[:4]}"
        assert lines[0].startswith(("ncic log ", "ncic replay", "ncic: ")), lines[0]
        assert str(path) in lines[0] or "--" in lines[0], f"{kind} {cmd}: the line does not name the file: {lines[0]}"


def test_real_log_reads(real_log, tmp_path):
    """The control: the real log passes every reader, check says OK, replay runs."""
    codes = _run_readers(real_log, tmp_path, "real", replay=True)
    assert codes == {"info": 0, "check": 0, "stats": 0, "export": 0, "recover": 0, "replay": 0}


def test_empty_and_missing(tmp_path):
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    for cmd in READERS + ["recover"]:
        rc, _, err = call(["log", cmd, str(empty)])
        _assert_contract(cmd, rc, err, empty, "empty")
        assert rc == 2
    rc, _, err = call(["replay", str(empty)])
    assert rc == 2 and "Traceback" not in err
    rc, _, err = call(["log", "info", str(tmp_path)])  # a directory
    assert rc == 2
    big = tmp_path / "big.mcap"
    with open(big, "wb") as fh:  # 2 GB (sparse), not MCAP: refused on its first bytes
        fh.truncate(2 << 30)
    t0 = time.monotonic()
    for cmd in READERS + ["recover"]:
        rc, _, err = call(["log", cmd, str(big)])
        _assert_contract(cmd, rc, err, big, "big")
        assert rc == 2
    assert time.monotonic() - t0 < 10


@pytest.mark.slow
def test_truncated_at_every_record_boundary(short_log, real_log, tmp_path):
    data = short_log.read_bytes()
    bounds = _boundaries(data)
    # the short log has every record of the 50 ms one, in the same order: the same cuts
    assert _ops(data) == _ops(real_log.read_bytes())
    # every boundary; one byte past every other one (inside the next record's header)
    cuts = sorted({c for i, b in enumerate(bounds) for c in ((b, b + 1) if i % 2 else (b,)) if 0 < c < len(data)}
                  | {1, len(MAGIC) - 1})
    assert len(bounds) >= 10
    for i, c in enumerate(cuts):
        f = tmp_path / "cut.mcap"
        f.write_bytes(data[:c])
        codes = _run_readers(f, tmp_path, "truncated", replay=(i % 10 == 5))
        if c >= len(MAGIC):
            assert codes["recover"] == 0, f"recover refused a file cut at {c}"


@settings(max_examples=60, derandomize=True, deadline=None, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(blob=st.binary(max_size=400), magic=st.booleans())
def test_random_bytes(blob, magic, tmp_path):
    f = tmp_path / "random.mcap"
    f.write_bytes((MAGIC if magic else b"") + blob)
    codes = _run_readers(f, tmp_path, "random")
    if not magic and not blob.startswith(MAGIC):
        assert all(rc == 2 for rc in codes.values()), codes


@settings(max_examples=40, derandomize=True, deadline=None, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(flips=st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(1, 255)), min_size=1, max_size=4),
       data=st.data())
def test_byte_flips_in_a_real_log(real_log, flips, data, tmp_path):
    buf = bytearray(real_log.read_bytes())
    for where, x in flips:
        buf[int(where * len(buf))] ^= x
    f = tmp_path / "flipped.mcap"
    f.write_bytes(bytes(buf))
    _run_readers(f, tmp_path, "flipped", replay=data.draw(st.integers(0, 9)) == 0)


def _foreign(path: Path) -> None:
    """A valid MCAP by another program: protobuf/ros2 schemas, CDR and JSON payloads, metadata
    and an attachment that are not ncic's, and a topic named like ncic's with another schema."""
    from mcap.writer import CompressionType, Writer

    with open(path, "wb") as fh:
        w = Writer(fh, compression=CompressionType.LZ4)
        w.start(profile="ros2", library="someone-else 1.0")
        s1 = w.register_schema("foo.Bar", "protobuf", b"\x0a\x03foo")
        s2 = w.register_schema("std_msgs/msg/String", "ros2msg", b"string data")
        s3 = w.register_schema("x", "jsonschema", json.dumps({"type": "object"}).encode())
        c1 = w.register_channel("/camera/image", "protobuf", s1)
        c2 = w.register_channel("/chatter", "cdr", s2)
        c3 = w.register_channel("/joint_state", "json", s3)  # an ncic topic name, foreign content
        c4 = w.register_channel("/objects", "json", s3)
        for i in range(50):
            t = 1_000_000 * i
            w.add_message(c1, t, bytes([i % 256]) * 17, t)
            w.add_message(c2, t, b"\x00\x01\x00\x00" + struct.pack("<I", 3) + b"hi\x00", t)
            w.add_message(c3, t, json.dumps({"t": "not a number", "position": "x"}).encode(), t)
            w.add_message(c4, t, json.dumps([1, 2, 3]).encode(), t)
        w.add_metadata("ncic", {"config": "robot: {name: planar4}\nloop: {duration: .inf}\n"})
        w.add_metadata("other", {"k": "v"})
        w.add_attachment(0, 0, "blob.bin", "application/octet-stream", b"\x00" * 100)
        w.finish()


def test_foreign_mcap(tmp_path):
    f = tmp_path / "foreign.mcap"
    _foreign(f)
    s = scan(f)
    assert s.footer and len(s.messages) == 200
    codes = _run_readers(f, tmp_path, "foreign", replay=True)
    assert codes["info"] == 0 and codes["replay"] == 2


def _rewrite_with(path: Path, dest: Path, corrupt) -> None:
    """Copy a log record by record (mcap's own reader and writer), passing each message's bytes
    through ``corrupt(topic, index, data)``."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(path, "rb") as fin, open(dest, "wb") as fout:
        r = make_reader(fin)
        w = Writer(fout)
        w.start()
        sch, chan, counts = {}, {}, {}
        for m in r.iter_metadata():
            w.add_metadata(m.name, m.metadata)
        for a in r.iter_attachments():
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        for schema, channel, msg in r.iter_messages():
            if schema is not None and schema.id not in sch:
                sch[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in chan:
                chan[channel.id] = w.register_channel(channel.topic, channel.message_encoding,
                                                      sch.get(channel.schema_id, 0), channel.metadata)
            k = counts[channel.topic] = counts.get(channel.topic, -1) + 1
            w.add_message(chan[channel.id], msg.log_time, corrupt(channel.topic, k, msg.data), msg.publish_time)
        w.finish()


@pytest.mark.parametrize("how", ["garbage", "empty", "truncated", "wrong_type", "huge_array"])
def test_ncic_log_with_a_corrupted_message(real_log, tmp_path, how):
    def corrupt(topic, k, data):
        if k != 3 or topic not in ("/joint_state", "/objects", "/events", "/virtual_spheres"):
            return data
        return {"garbage": b"\xff\xfe{not json", "empty": b"", "truncated": data[: len(data) // 2],
                "wrong_type": json.dumps({"t": "x", "position": None, "positions": "no", "torque": {"a": 1}}).encode(),
                "huge_array": json.dumps({"t": 0.0, "positions": [[1e308] * 3] * 2000}).encode()}[how]

    f = tmp_path / f"corrupt_{how}.mcap"
    _rewrite_with(real_log, f, corrupt)
    _run_readers(f, tmp_path, "corrupted message", replay=True)


def test_fuzz_counts_logs():
    figures = report("log:")
    if sum(figures.values()) < 200:
        pytest.skip("only part of the module ran")
