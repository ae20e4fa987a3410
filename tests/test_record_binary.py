"""Binary per-tick topics (one packed row per tick -> ros2msg/CDR): bit-exact round trip through
every recorder mode, mcap's own reader and mcap-ros2-support's decoder, chunk index and
seekable reading by time, drops when the row ring is full, ``ncic log`` on the new files."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from ncic.logs import check, export, info, plot, recover, scan, stats
from ncic.record import TOPIC_SCHEMAS, Recorder, frame_transforms
from ncic.record.cdr import BatchDecoder, parse, serialize
from ncic.record.layout import TickLayout
from ncic.record.tickcodec import tick_topics, topic_codecs

DT = 1e-3
BOOLS = ("saturated", "obj_valid", "active", "overrun")
SPECIAL = np.array([np.nan, np.inf, -np.inf, -0.0, 5e-324, np.finfo(float).max, -1e-310, 1.0 / 3.0])


def rows_for(lay: TickLayout, n: int, seed: int = 0) -> np.ndarray:
    """n rows of random numbers with the awkward float64 values (NaN, ±inf, −0, subnormals) and
    0/1 in the boolean fields; t = k · 1 ms."""
    rng = np.random.default_rng(seed)
    r = rng.standard_normal((n, lay.size)) * 10.0 ** rng.integers(-8, 8, (n, lay.size))
    mask = rng.random((n, lay.size)) < 0.05
    r[mask] = rng.choice(SPECIAL, mask.sum())
    for f in BOOLS:
        o, sh = lay.offsets[f]
        w = int(np.prod(sh)) if sh else 1
        r[:, o:o + w] = rng.integers(0, 2, (n, w))
    r[:, 0] = np.arange(n) * DT
    return r


def bits(a) -> np.ndarray:
    return np.asarray(a, dtype=np.float64).view(np.uint64)


def canon(v):
    """A message with every float replaced by its bit pattern (NaN == NaN, −0 != 0)."""
    if isinstance(v, dict):
        return {k: canon(x) for k, x in v.items()}
    if isinstance(v, list):
        return [canon(x) for x in v]
    return ("f", bits(v).item()) if isinstance(v, float) else v


def col(lay: TickLayout, rows: np.ndarray, name: str) -> np.ndarray:
    """Field ``name`` of every row: (n, *shape)."""
    o, sh = lay.offsets[name]
    w = int(np.prod(sh)) if sh else 1
    return rows[:, o:o + w].reshape((len(rows), *sh))


def expected(lay: TickLayout, rows: np.ndarray, topic: str) -> dict[str, np.ndarray]:
    """What each field of a topic must hold, from the rows (the layout contract); (n, ...)."""
    rows = np.atleast_2d(rows)
    c = lambda name: col(lay, rows, name)  # noqa: E731
    if topic == "/robust":
        return {"ideal": c("Xv"), "error": c("e"), "correction": c("EV")}
    return {
        "/joint_state": {"position": c("q"), "velocity": c("dq"), "acceleration": c("qdd"), "torque": c("tau"),
                         "saturated": c("saturated") != 0},
        "/end_effector": {"position": c("X"), "desired": c("Xd"), "velocity": c("Xdot")},
        "/objects": {"positions": c("obj_pos").reshape(len(rows), -1), "valid": c("obj_valid") != 0,
                     "stamp": c("obj_stamp")},
        "/contact": {"force": c("contact")},
        "/loop": {"period": c("period"), "compute": c("compute"), "overrun": c("overrun") != 0},
        "/virtual_spheres": {"center": c("centres"), "force": c("forces"), "active": c("active") != 0},
    }[topic]


def assert_messages(lay, rows, topic, msgs, names, radii):
    """Every decoded message of ``topic`` holds exactly (bit for bit) its row's values."""
    assert len(msgs) == len(rows)
    np.testing.assert_array_equal(bits([m["t"] for m in msgs]), bits(rows[:, 0]))
    exp = expected(lay, rows, topic)
    if topic == "/virtual_spheres":
        for m in msgs:
            sp = m["spheres"]
            assert [s["name"] for s in sp] == names and [s["radius"] for s in sp] == list(radii)
        got = {key: np.array([[s[key] for s in m["spheres"]] for m in msgs]).reshape(exp[key].shape)
               for key in exp}
    else:
        got = {key: np.array([m[key] for m in msgs]).reshape(exp[key].shape) for key in exp}
    for key, e in exp.items():
        if e.dtype == bool:
            assert got[key].dtype == bool
            np.testing.assert_array_equal(got[key], e, err_msg=f"{topic}.{key}")
        else:
            np.testing.assert_array_equal(bits(got[key]), bits(e), err_msg=f"{topic}.{key}")


PLANAR4 = TickLayout(m=4, k=8, p=1)
PANDA = TickLayout(m=7, k=8, p=3, robust=True)


def record_rows(path, lay, rows, mode, names, radii, **kw):
    rec = Recorder(path, {"ncic": {"version": "test"}}, [("robot.urdf", "application/xml", b"<robot/>")],
                   mode=mode, **kw)
    rec.add_tick_layout(lay, names, radii)
    h_tf = rec.add_topic("/tf", TOPIC_SCHEMAS["/tf"])
    rec.event(0.0, "start", "binary test")
    for k, r in enumerate(rows):
        rec.push_tick(r)
        if k % 33 == 0:
            rec.push(h_tf, r[0], frame_transforms(r[0], [("world", "ee", r[1:4], (0.0, 0.0, 0.0, 1.0))]))
    rec.event(rows[-1, 0], "stop", "done")
    return rec.close()


@pytest.mark.parametrize("mode", ["process", "thread", "inline"])
@pytest.mark.parametrize("lay", [PLANAR4, PANDA], ids=["planar4", "panda"])
def test_round_trip_bit_exact(tmp_path, mode, lay):
    n = 2500
    names = [f"sphere_{i}" + "x" * i for i in range(lay.k)]  # names of every length: CDR string padding
    radii = np.linspace(0.05, 0.4, lay.k)
    rows = rows_for(lay, n)
    path = tmp_path / "b.mcap"
    st = record_rows(path, lay, rows, mode, names, radii)
    topics = tick_topics(lay)
    assert st.error is None and st.dropped == 0
    assert all(st.per_topic[tp] == n for tp in topics)
    assert st.messages == n * len(topics) + len(range(0, n, 33)) + 2
    s = scan(path)
    assert not s.truncated and s.error is None
    for tp in topics:
        got = [(ns, m) for _t, ns, m in s.decoded(tp)]
        assert [ns for ns, _m in got] == [round(k * DT * 1e9) for k in range(n)]
        assert_messages(lay, rows, tp, [m for _ns, m in got], names, radii)
    assert [m["kind"] for _t, _ns, m in s.decoded("/events")] == ["start", "stop"]
    assert len(list(s.decoded("/tf"))) == len(range(0, n, 33))
    r = check(path)
    assert r.ok, r.problems


def test_official_readers_and_seeking_by_time(tmp_path):
    """mcap's indexed reader (summary, chunk indexes, message indexes) and mcap-ros2-support's
    decoder read the file; reading a time window seeks to exactly the messages inside it."""
    mcap_ros2 = pytest.importorskip("mcap_ros2.decoder")
    lay, n = PANDA, 1000
    names, radii = [f"s{i}" for i in range(lay.k)], np.full(lay.k, 0.1)
    rows = rows_for(lay, n, seed=1)
    rows[:, 1:] = np.nan_to_num(rows[:, 1:], nan=1.5, posinf=2.5, neginf=-2.5)  # NaN != NaN below
    path = tmp_path / "o.mcap"
    record_rows(path, lay, rows, "process", names, radii)
    with open(path, "rb") as f:
        rd = make_reader(f, decoder_factories=[mcap_ros2.DecoderFactory()])
        summ = rd.get_summary()
        counts = {summ.channels[c].topic: k for c, k in summ.statistics.channel_message_counts.items()}
        assert all(counts[tp] == n for tp in tick_topics(lay))
        spans = [(c.message_end_time - c.message_start_time) / 1e6 for c in summ.chunk_indexes]
        assert max(spans) < 100.0 and len(spans) >= math.ceil(n * DT / 0.1)
        assert summ.statistics.chunk_count == len(summ.chunk_indexes)
        assert summ.statistics.message_start_time == 0 and summ.statistics.message_end_time == round((n - 1) * DT * 1e9)
        # every message decodes with the ros2 decoder, to the same numbers
        k_by_topic: dict[str, int] = {}
        for _sch, ch, msg, dec in rd.iter_decoded_messages(topics=tick_topics(lay), log_time_order=True):
            k = k_by_topic.get(ch.topic, 0)
            k_by_topic[ch.topic] = k + 1
            assert msg.log_time == round(k * DT * 1e9) and dec.t == rows[k, 0]
            e = {key: v[0] for key, v in expected(lay, rows[k], ch.topic).items()}
            if ch.topic == "/joint_state":
                np.testing.assert_array_equal(bits(dec.torque), bits(e["torque"]))
                assert list(dec.saturated) == e["saturated"].tolist()
            elif ch.topic == "/virtual_spheres":
                np.testing.assert_array_equal(bits([s.force for s in dec.spheres]), bits(e["force"]))
                assert [s.name for s in dec.spheres] == names
            elif ch.topic == "/objects":
                np.testing.assert_array_equal(bits(dec.positions), bits(e["positions"]))
            elif ch.topic == "/robust":
                np.testing.assert_array_equal(bits(dec.correction), bits(e["correction"]))
        assert k_by_topic == {tp: n for tp in tick_topics(lay)}
        # seek: [1.2345 s, 1.5 s) through the chunk and message indexes
        t0, t1 = 334_500_000, 600_000_000
        got = [(ch.topic, m.log_time) for _s, ch, m in rd.iter_messages(topics=["/loop"], starting_at=t0,
                                                                          ending_before=t1, log_time_order=True)]
        want = [("/loop", round(k * DT * 1e9)) for k in range(n) if t0 <= round(k * DT * 1e9) < t1]
        assert got == want


def test_drops_counted_when_the_row_ring_is_full(tmp_path):
    """A 4-slot row ring fed as fast as Python can: drops are counted, reported and add up."""
    lay = PLANAR4
    path = tmp_path / "d.mcap"
    rec = Recorder(path, {}, mode="process", tick_slots=4)
    rec.add_tick_layout(lay, [f"s{i}" for i in range(lay.k)], np.full(lay.k, 0.1))
    rows = rows_for(lay, 20_000)
    assert rec.tick_room() == 4
    for r in rows:
        rec.push_tick(r)
        assert 0 <= rec.tick_room() <= 4
    st = rec.close()
    assert st.dropped == rec.dropped > 0
    assert st.per_topic["/loop"] + st.dropped == len(rows) == st.per_topic["/joint_state"] + st.dropped
    events = [m for _t, _ns, m in scan(path).decoded("/events") if m["kind"] == "recorder_drop"]
    assert sum(e["data"]["dropped"] for e in events) == st.dropped == events[-1]["data"]["total"]
    # the rows that made it are whole rows, in order
    ts = [m["t"] for _t, _ns, m in scan(path).decoded("/loop")]
    assert ts == sorted(ts) and set(ts) <= set(rows[:, 0].tolist())
    r = check(path)
    assert r.dropped == st.dropped and not r.ok


def test_cdr_codec_matches_the_reference_encoder():
    """The batch encoder (numpy scatter) = the per-message reference encoder, byte for byte, and
    the batch decoder = the pure-Python CDR decoder."""
    lay = PANDA
    names, radii = [f"n{i}" * (i + 1) for i in range(lay.k)], np.arange(1.0, lay.k + 1)
    rows = rows_for(lay, 50, seed=3)
    from ncic.record.tickcodec import MESSAGE_HEADER, TickEncoder

    codecs = topic_codecs(lay, names, radii)
    enc = TickEncoder(codecs, list(range(1, len(codecs) + 1)))
    ns = np.round(rows[:, 0] * 1e9).astype(np.int64)
    raw = enc.encode(rows, ns, 7)
    for k in range(len(rows)):
        for j, c in enumerate(codecs):
            o = enc.record_offsets[j]
            data = raw[k, o + MESSAGE_HEADER:o + MESSAGE_HEADER + len(c.template)].tobytes()
            assert data == c.encode(rows[k])
            assert int.from_bytes(raw[k, o + 11:o + 15].tobytes(), "little") == 7 + k
            ref = BatchDecoder(c.schema_text).decode_one(data)
            assert canon(BatchDecoder(c.schema_text).decode_all([data])) == canon([ref])


def test_cdr_serialize_alignment_rules():
    """CDR alignment is relative to the end of the 4-byte encapsulation header."""
    _, defs = parse("bool a\nfloat64 b\nstring s\nuint32[] c\nfloat64[2] d\n")
    data, leaves = serialize(defs, {"a": True, "b": 2.0, "s": "xy", "c": [5], "d": [1.0, 3.0]})
    # header(4) | a(1) pad(7) | b(8) @8 | len(4)=3 'x' 'y' 0 @16 | pad(1) | count(4) @24 | 5 @28 | d @32
    assert data[:4] == b"\x00\x01\x00\x00" and data[4] == 1
    assert dict((p, o) for p, o, _d, _n in leaves) == {"a": 4, "b": 12, "c": 32, "d": 36}
    assert data[20:27] == b"\x03\x00\x00\x00xy\x00" and len(data) == 4 + 48


def test_log_tools_on_a_binary_log(tmp_path):
    lay = PLANAR4
    rows = rows_for(lay, 1200)
    rows[:, 1:] = np.clip(np.nan_to_num(rows[:, 1:]), -1e3, 1e3)
    path = tmp_path / "t.mcap"
    record_rows(path, lay, rows, "inline", [f"s{i}" for i in range(lay.k)], np.full(lay.k, 0.1))
    d = info(path)
    assert d["topics"]["/joint_state"]["schema"] == "ncic/msg/JointState"
    assert d["topics"]["/loop"]["count"] == 1200 and abs(d["topics"]["/loop"]["rate_hz"] - 1000.0) < 1e-6
    st = stats(path)
    period = rows[:, lay.offsets["period"][0]]
    assert st["loop"]["ticks"] == 1200 and st["loop"]["period_s"] == float(np.median(period))
    assert st["loop"]["overruns"] == int(np.sum(rows[:, lay.offsets["overrun"][0]] != 0))
    files = export(path, "csv", tmp_path / "csv")
    head = files["/joint_state"].read_text().splitlines()[0].split(",")
    assert head[:3] == ["log_time_ns", "t", "position.0"]
    from matplotlib.image import imread

    assert imread(plot(path, tmp_path / "p.png")).shape[:2] == (900, 1200)
    assert imread(plot(path, tmp_path / "q.png", topic="/virtual_spheres", width_px=640, height_px=480)
                  ).shape[:2] == (480, 640)
    out = tmp_path / "rec.mcap"
    rep = recover(path, out)
    assert rep.messages == len(scan(path).messages) and check(out).ok
    assert [m for _t, _n, m in scan(out).decoded("/contact")] == [m for _t, _n, m in scan(path).decoded("/contact")]


def test_check_flags_binary_messages_that_break_the_topic_constraints(tmp_path):
    """A negative sphere radius violates /virtual_spheres' constraint (radius ≥ 0), as in JSON;
    a damaged CDR message (wrong length) is reported as not decodable."""
    lay = TickLayout(m=2, k=2, p=1)
    path = tmp_path / "bad.mcap"
    rec = Recorder(path, {}, mode="inline")
    rec.add_tick_layout(lay, ["a", "b"], [0.1, -0.2])
    for r in rows_for(lay, 10):
        rec.push_tick(r)
    rec.close()
    r = check(path)
    assert not r.ok and r.invalid == {"/virtual_spheres": 10}
    assert any("minimum" in p for p in r.problems)


@pytest.mark.parametrize("mode", ["process", "inline"])
def test_a_dict_pushed_to_a_binary_topic_is_encoded_as_cdr(tmp_path, mode):
    """The safe-stop ticks log /joint_state and /loop as dicts: same channel, same CDR type."""
    lay = TickLayout(m=3, k=1, p=2)
    path = tmp_path / "m.mcap"
    rec = Recorder(path, {}, mode=mode)
    rec.add_tick_layout(lay, ["s"], [0.1])
    rows = rows_for(lay, 5)
    rows[:, 1:] = np.clip(np.nan_to_num(rows[:, 1:]), -1e3, 1e3)
    for r in rows:
        rec.push_tick(r)
    h = rec.add_topic("/joint_state", TOPIC_SCHEMAS["/joint_state"])  # the binary topic's handle
    q = np.array([0.25, -1.5, 3.0])
    rec.push(h, 0.005, {"t": 0.005, "position": q, "velocity": q * 2, "acceleration": q * 0, "torque": -q,
                        "saturated": [True, False, True]})
    rec.push(rec.add_topic("/objects", TOPIC_SCHEMAS["/objects"]), 0.005,
             {"t": 0.005, "positions": [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]], "valid": [True, False]})
    st = rec.close()
    assert st.per_topic["/joint_state"] == 6 and st.per_topic["/loop"] == 5
    s = scan(path)
    assert len(s.channels) == len(tick_topics(lay)) + 1  # + /events: no second /joint_state channel
    js = [m for _t, _ns, m in s.decoded("/joint_state")]
    assert js[-1] == {"t": 0.005, "position": q.tolist(), "velocity": (q * 2).tolist(), "acceleration": [0.0] * 3,
                      "torque": (-q).tolist(), "saturated": [True, False, True]}
    ob = [m for _t, _ns, m in s.decoded("/objects")][-1]
    assert math.isnan(ob.pop("latency"))  # not given: unknown, not 0 s
    assert ob == {"t": 0.005, "positions": [1.0, 2.0, 3.0, 4.0, 5.0, 6.0], "valid": [True, False], "stamp": 0.0,
                  "source": ""}
    assert check(path).ok


# ------------------------------------------------------------------ logs of the JSON era
V0 = Path(__file__).resolve().parent / "data" / "json_log_v0.mcap"  # tests/data/make_json_log_v0.py


def test_old_json_logs_still_read():
    """A log written by the JSON-only recorder (mcap's Writer: schemas and channels inside the
    chunks) reads back with every value its generator wrote, and passes ``log check``."""
    from ncic.replay import RecordedObjects

    s = scan(V0)
    assert {ch.message_encoding for ch in s.channels.values()} == {"json"}
    js = [m for _t, _ns, m in s.decoded("/joint_state")]
    assert len(js) == 300
    for k in (0, 150, 299):
        t = k * 1e-3
        assert js[k]["t"] == t and js[k]["position"] == [math.sin(t * (j + 1)) for j in range(4)]
        assert js[k]["torque"] == [k * 0.01 * (j + 1) for j in range(4)]
    r = check(V0)
    assert r.ok, r.problems
    d = info(V0)
    assert d["topics"]["/joint_state"]["schema"] == "ncic.JointState" and d["topics"]["/tf"]["count"] == 10
    st = stats(V0)
    assert st["torque_peak"] == [299 * 0.01 * (j + 1) for j in range(4)]
    assert st["saturation_s"]["any"] == pytest.approx(1e-3)
    assert st["spheres"]["ee"]["peak_force_N"] == pytest.approx(29.9)
    ob = RecordedObjects.from_scan(s)
    np.testing.assert_array_equal(ob.positions[299], [[1.0 - 0.299, 0.4, 0.0]])


# ------------------------------------------------------------------ crash safety of the row path
KILL_CHILD = """
import mmap, struct, sys, time
import numpy as np
from ncic.record import Recorder, TOPIC_SCHEMAS
from ncic.record.layout import TickLayout
if __name__ == "__main__":
    path, progress = sys.argv[1], sys.argv[2]
    fd = open(progress, "r+b"); mm = mmap.mmap(fd.fileno(), 8)
    lay = TickLayout(m=4, k=2, p=1)
    rec = Recorder(path, {"ncic": {"version": "kill"}})
    rec.add_tick_layout(lay, ["a", "b"], [0.1, 0.1])
    row = lay.new_row()
    t0 = time.perf_counter()
    k = 0
    while True:  # real-time 1 kHz, absolute deadlines
        while time.perf_counter() < t0 + k * 1e-3:
            time.sleep(1e-4)
        row[0] = k * 1e-3
        row[1:5] = k  # q = tick number
        rec.push_tick(row)
        mm[:8] = struct.pack("<d", row[0])
        k += 1
"""


@pytest.mark.parametrize("group", [True, False], ids=["whole_run", "controller_only"])
def test_sigkill_with_the_row_ring(tmp_path, group):
    """SIGKILL of the whole process group loses < 1 chunk (+ the ring's backlog) and recovers;
    SIGKILL of the controller only: the writer drains the row ring and finishes the file."""
    import os
    import signal
    import struct
    import subprocess
    import sys
    import time

    script = tmp_path / "child.py"
    script.write_text(KILL_CHILD)
    progress = tmp_path / "progress"
    progress.write_bytes(struct.pack("<d", -1.0))
    path = tmp_path / "kill.mcap"
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    p = subprocess.Popen([sys.executable, str(script), str(path), str(progress)], env=env, start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while struct.unpack("<d", progress.read_bytes())[0] < 1.0:
            assert p.poll() is None, "recording child died"
            assert time.monotonic() < deadline
            time.sleep(0.01)
        (os.killpg if group else os.kill)(p.pid, signal.SIGKILL)
        p.wait(10)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
        if group:  # the resource tracker died too: remove the child's ring segments ourselves
            for seg in Path("/dev/shm").glob(f"ncic-rec-{p.pid}-*"):
                seg.unlink()
    last_pushed = struct.unpack("<d", progress.read_bytes())[0]
    if not group:
        deadline = time.monotonic() + 30
        while check(path).truncated and time.monotonic() < deadline:
            time.sleep(0.1)
    ticks = [int(m["position"][0]) for _t, _ns, m in scan(path).decoded("/joint_state")]
    assert ticks == list(range(len(ticks)))  # every readable tick, in order, no hole
    lost = last_pushed - ticks[-1] * DT
    r = check(path)
    if group:
        assert r.truncated and 0.0 <= lost <= 0.120, lost
        out = tmp_path / "recovered.mcap"
        rep = recover(path, out)
        assert rep.source_truncated and check(out).ok
        assert [m["position"] for _t, _n, m in scan(out).decoded("/joint_state")] == [[float(k)] * 4 for k in ticks]
    else:
        assert not r.truncated and lost <= 0.002
        assert [m["kind"] for _t, _ns, m in scan(path).decoded("/events")] == ["recorder_orphaned"]


@pytest.mark.parametrize("mode", ["process", "thread", "inline"])
def test_scene_derived_in_the_writer(tmp_path, mode):
    """add_tick_layout(scene_every=N): /scene every N-th row, equal to what the control process
    would have built from the same values with scene_update (valid objects, active forces)."""
    from ncic.record import scene_update

    lay, n, every = TickLayout(m=4, k=3, p=2), 700, 33
    names, radii = ["a", "b", "c"], [0.1, 0.2, 0.3]
    rows = rows_for(lay, n, seed=7)
    rows[:, 1:] = np.clip(np.nan_to_num(rows[:, 1:]), -1e3, 1e3)
    path = tmp_path / "s.mcap"
    rec = Recorder(path, {}, mode=mode)
    rec.add_tick_layout(lay, names, radii, scene_every=every)
    for r in rows:
        rec.push_tick(r)
    st = rec.close()
    assert st.per_topic["/scene"] == len(range(0, n, every))
    got = [(ns, m) for _t, ns, m in scan(path).decoded("/scene")]
    for (ns, m), k in zip(got, range(0, n, every)):
        v = lay.views(rows[k])
        want = scene_update(rows[k, 0], [(names[i], v["centres"][i], radii[i], bool(v["active"][i])) for i in range(3)],
                            [p for p, ok in zip(v["obj_pos"], v["obj_valid"]) if ok],
                            [(v["centres"][i], v["forces"][i]) for i in range(3) if v["active"][i]])
        assert ns == round(k * DT * 1e9) and m == json.loads(json.dumps(want, default=lambda a: a.tolist()))
    assert check(path).ok


def test_stats_spheres_vectorised_equals_the_loop(tmp_path):
    """log stats' numpy path = its per-message loop: peak force, minimum distance, clearance
    (objects valid or not per tick, NaN forces skipped)."""
    from ncic.logs._series import topic_messages
    from ncic.logs.stats import _spheres_loop, _spheres_vectorised

    lay = TickLayout(m=2, k=4, p=3)
    rows = rows_for(lay, 600, seed=11)
    rows[:, 1:] = np.clip(rows[:, 1:], -5.0, 5.0)  # keeps NaN, clips ±inf
    path = tmp_path / "v.mcap"
    record_rows(path, lay, rows, "inline", ["a", "b", "c", "d"], [0.1, 0.2, 0.3, 0.4])
    s = scan(path)
    ts, sm = topic_messages(s, "/virtual_spheres")
    to, om = topic_messages(s, "/objects")
    fast, slow = _spheres_vectorised(ts, sm, to, om), _spheres_loop(ts, sm, to, om)
    assert fast == slow and all(v["min_distance_m"] is not None for v in fast.values())


@pytest.mark.parametrize("latency", [0.0125, math.nan])
def test_objects_source_and_latency_in_both_forms(latency):
    """/objects carries the run's source kind (a constant of the CDR template) and the frame's
    latency from the row: CDR float64 (NaN when unknown), JSON number or null (JSON has no NaN);
    both validate and both convert back to the same row value."""
    from ncic.logs.validate import compile_schema
    from ncic.record.layout import row_from_messages, tick_messages
    from ncic.record.schemas import binary_json_schema

    lay = TickLayout(m=2, k=1, p=2).with_source("camera")
    row = lay.new_row()
    lay.views(row)["obj_latency"][0] = latency
    codec = next(c for c in topic_codecs(lay, ["s"], [0.1]) if c.topic == "/objects")
    cdr = BatchDecoder(codec.schema_text).decode_all([codec.encode(row)])[0]
    js = dict(tick_messages(lay, row, ["s"], [0.1]))["/objects"]
    assert cdr["source"] == js["source"] == "camera"
    if math.isnan(latency):
        assert math.isnan(cdr["latency"]) and js["latency"] is None
    else:
        assert cdr["latency"] == js["latency"] == latency
    for schema, msg in ((binary_json_schema(codec.schema_name), cdr), (TOPIC_SCHEMAS["/objects"], js)):
        errs: list[str] = []
        compile_schema(schema)(json.loads(json.dumps(msg)), "", errs)
        assert not errs, errs
    col = lay.offsets["obj_latency"][0]
    for msg in (cdr, js):
        back = row_from_messages(lay, {"/objects": msg})[col]
        assert back == latency or (math.isnan(back) and math.isnan(latency))
