"""Recorder: round trip, chunk time bound, drops, close, crash safety (SIGKILL)."""

from __future__ import annotations

import json
import math
import os
import signal
import struct
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from ncic.logs import check, recover, scan
from ncic.logs.validate import validate
from ncic.record import TOPIC_SCHEMAS, Recorder, frame_transforms, scene_update

DT = 1e-3
SIX = ["/joint_state", "/end_effector", "/objects", "/virtual_spheres", "/contact", "/loop"]


class Gen:
    """Deterministic tick k -> messages, built into *preallocated* arrays mutated in place
    (as the controller does), so a recorder that kept references instead of copies would fail."""

    def __init__(self):
        self.q = np.zeros(4)
        self.v3 = np.zeros((4, 3))

    def msgs(self, k: int) -> list[tuple[str, dict]]:
        t = k * DT
        self.q[:] = [math.sin(t * (j + 1)) for j in range(4)]
        self.v3[:] = [[math.cos(t * (j + 1)), k * 1e-4 * j, 0.0] for j in range(4)]
        return [
            ("/joint_state", {"t": t, "position": self.q, "velocity": self.q * 2.0,
                              "acceleration": self.q * -1.0, "torque": self.q * 3.5}),
            ("/end_effector", {"t": t, "position": self.v3[0], "desired": self.v3[1], "velocity": self.v3[2]}),
            ("/objects", {"t": t, "positions": self.v3[:2], "valid": [True, k % 3 == 0]}),
            ("/virtual_spheres", {"t": t, "spheres": [
                {"name": f"s{i}", "center": self.v3[i], "radius": 0.05 * (i + 1), "force": self.v3[3 - i],
                 "active": bool((k + i) % 2)} for i in range(3)]}),
            ("/contact", {"t": t, "force": self.v3[3]}),
            ("/loop", {"t": t, "period": DT + 1e-7 * (k % 7), "compute": np.float64(4e-5), "overrun": k % 500 == 0}),
        ]


def plain(m):
    """What JSON gives back for a message (arrays -> lists, numpy scalars -> floats)."""
    return json.loads(json.dumps(m, default=lambda o: o.tolist() if hasattr(o, "tolist") else o))


def record(path: Path, mode: str, n_ticks: int, **kw) -> tuple[Recorder, dict]:
    rec = Recorder(path, {"ncic": {"version": "test", "config": "a: 1\nb: [2, 3]\n", "urdf_sha256": "ab" * 32}},
                   [("robot.urdf", "application/xml", b"<robot name='r'/>")], mode=mode, **kw)
    h = {tp: rec.add_topic(tp, TOPIC_SCHEMAS[tp]) for tp in SIX}
    g = Gen()
    rec.event(0.0, "start", "test run", {"ticks": n_ticks})
    for k in range(n_ticks):
        for tp, m in g.msgs(k):
            rec.push(h[tp], k * DT, m)
    rec.event((n_ticks - 1) * DT, "stop", "done")
    return rec, h


def read_all(path: Path):
    with open(path, "rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        msgs = [(ch.topic, m.log_time, json.loads(m.data)) for _s, ch, m in r.iter_messages(log_time_order=False)]
        md = {m.name: dict(m.metadata) for m in r.iter_metadata()}
        att = [(a.name, a.media_type, a.data) for a in r.iter_attachments()]
    return summary, msgs, md, att


def assert_round_trip(path: Path, n_ticks: int, stats) -> None:
    summary, msgs, md, att = read_all(path)
    assert md["ncic"]["config"] == "a: 1\nb: [2, 3]\n" and md["ncic"]["urdf_sha256"] == "ab" * 32
    assert att == [("robot.urdf", "application/xml", b"<robot name='r'/>")]
    per: dict[str, list] = {}
    for topic, ns, m in msgs:
        per.setdefault(topic, []).append((ns, m))
    g = Gen()
    for tp in SIX:
        assert len(per[tp]) == n_ticks, tp
        per[tp].sort(key=lambda x: x[0])
    for k in range(n_ticks):
        for tp, m in g.msgs(k):
            ns, got = per[tp][k]
            assert ns == round(k * DT * 1e9)
            assert got == plain(m), (tp, k)
    assert [m["kind"] for _ns, m in per["/events"]] == ["start", "stop"]
    assert stats.messages == 6 * n_ticks + 2 == summary.statistics.message_count
    assert stats.dropped == 0 and stats.per_topic["/loop"] == n_ticks
    assert stats.bytes == path.stat().st_size
    # every chunk spans < 100 ms of log time (crash loss bound), and the chunks cover the run
    spans = [(c.message_end_time - c.message_start_time) / 1e6 for c in summary.chunk_indexes]
    assert max(spans) < 100.0
    assert len(summary.chunk_indexes) >= math.ceil(n_ticks * DT / 0.1)
    for tp in SIX:
        assert not validate(per[tp][n_ticks // 2][1], TOPIC_SCHEMAS[tp])


def test_round_trip_process_3s(tmp_path):
    """3 s at 1 kHz × 6 topics through the default (process) recorder: every value back, over
    30 chunks (it ran 10 s: the same assertions over 100 chunks, 3 s more of the suite)."""
    n = 3_000
    rec, _ = record(tmp_path / "r.mcap", "process", n, buffer_ticks=n + 10, ring_bytes=64 << 20)
    stats = rec.close()
    assert stats.error is None
    assert_round_trip(tmp_path / "r.mcap", n, stats)


@pytest.mark.parametrize("mode", ["thread", "inline"])
def test_round_trip_thread_inline(tmp_path, mode):
    n = 1500
    rec, _ = record(tmp_path / "r.mcap", mode, n, buffer_ticks=n + 10)
    stats = rec.close()
    assert_round_trip(tmp_path / "r.mcap", n, stats)


def test_close_twice_and_push_after_close(tmp_path):
    rec, h = record(tmp_path / "c.mcap", "process", 10)
    s1 = rec.close()
    rec.push(h["/contact"], 1.0, {"t": 1.0, "force": [0, 0, 0]})
    rec.event(1.0, "late", "ignored")
    s2 = rec.close()
    assert s1 is s2 and s1.messages == 62
    assert check(tmp_path / "c.mcap").ok


@pytest.mark.parametrize("mode", ["process", "thread"])
def test_overflow_counts_drops_and_writes_event(tmp_path, mode):
    """A 1-tick buffer fed as fast as Python can: drops are counted, reported and add up."""
    path = tmp_path / "o.mcap"
    rec = Recorder(path, {}, mode=mode, buffer_ticks=1)
    h = rec.add_topic("/joint_state", TOPIC_SCHEMAS["/joint_state"])
    q = np.arange(7.0)
    n = 20_000
    for k in range(n):
        rec.push(h, k * DT, {"t": k * DT, "position": q, "velocity": q, "acceleration": q, "torque": q})
    stats = rec.close()
    assert stats.dropped == rec.dropped > 0
    assert stats.per_topic["/joint_state"] + stats.dropped == n
    s = scan(path)
    events = [m for _tp, _ns, m in s.decoded("/events")]
    drops = [e for e in events if e["kind"] == "recorder_drop"]
    assert drops and sum(e["data"]["dropped"] for e in drops) == stats.dropped
    assert drops[-1]["data"]["total"] == stats.dropped
    r = check(path)
    assert r.dropped == stats.dropped and not r.ok


def test_events_never_dropped_when_buffer_full(tmp_path):
    path = tmp_path / "e.mcap"
    rec = Recorder(path, {}, mode="process", buffer_ticks=1)
    h = rec.add_topic("/contact", TOPIC_SCHEMAS["/contact"])
    for k in range(5000):
        rec.push(h, k * DT, {"t": k * DT, "force": [1.0, 2.0, 3.0]})
        if k % 50 == 0:
            rec.event(k * DT, "fault", f"f{k}")
    rec.close()
    kinds = [m["reason"] for _tp, _ns, m in scan(path).decoded("/events") if m["kind"] == "fault"]
    assert kinds == [f"f{k}" for k in range(0, 5000, 50)]


def test_foxglove_builders_validate_and_arrow_points_along_force():
    tf = frame_transforms(1.5, [("world", "link1", [0.1, 0.2, 0.0], [0, 0, 0.6, 0.8])])
    assert not validate(tf, TOPIC_SCHEMAS["/tf"])
    assert tf["transforms"][0]["timestamp"] == {"sec": 1, "nsec": 500_000_000}
    f = np.array([-1.0, 2.0, 0.5])
    sc = scene_update(2.0, [("s0", [0, 0, 0], 0.1, True), ("s1", [1, 0, 0], 0.2, False)], [[0.3, 0, 0]],
                      [([0, 0, 0], f), ([1, 0, 0], [0, 0, 0])])
    assert not validate(sc, TOPIC_SCHEMAS["/scene"])
    sph = sc["entities"][0]["spheres"]
    assert sph[0]["size"]["x"] == pytest.approx(0.2) and sph[0]["color"] != sph[1]["color"]
    (arrow,) = sc["entities"][2]["arrows"]  # the zero force draws no arrow
    q = arrow["pose"]["orientation"]
    x, y, z, w = q["x"], q["y"], q["z"], q["w"]
    # first column of the rotation matrix = image of +x
    ex = np.array([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)])
    np.testing.assert_allclose(ex, f / np.linalg.norm(f), atol=1e-12)
    assert arrow["shaft_length"] + arrow["head_length"] == pytest.approx(0.01 * np.linalg.norm(f))


def test_standard_schemas_are_valid_json_schema():
    jsonschema = pytest.importorskip("jsonschema")
    for topic, s in TOPIC_SCHEMAS.items():
        jsonschema.Draft202012Validator.check_schema(s)
        assert s["title"], topic


# ------------------------------------------------------------------ crash safety
CHILD = textwrap.dedent("""
    import math, mmap, struct, sys, time
    import numpy as np
    from ncic.record import Recorder, TOPIC_SCHEMAS
    if __name__ == "__main__":
        path, mode, progress = sys.argv[1], sys.argv[2], sys.argv[3]
        fd = open(progress, "r+b"); mm = mmap.mmap(fd.fileno(), 8)
        rec = Recorder(path, {"ncic": {"version": "kill"}}, mode=mode)
        h = rec.add_topic("/joint_state", TOPIC_SCHEMAS["/joint_state"])
        h2 = rec.add_topic("/loop", TOPIC_SCHEMAS["/loop"])
        q = np.zeros(4)
        t0 = time.perf_counter()
        k = 0
        while True:  # real-time 1 kHz, absolute deadlines
            while time.perf_counter() < t0 + k * 1e-3:
                time.sleep(1e-4)
            t = k * 1e-3
            q[:] = k
            rec.push(h, t, {"t": t, "position": q, "velocity": q, "acceleration": q, "torque": q})
            rec.push(h2, t, {"t": t, "period": 1e-3, "compute": 1e-5, "overrun": False})
            mm[:8] = struct.pack("<d", t)   # last pushed t, read by the test after the kill
            k += 1
""")


def run_and_kill(tmp_path: Path, mode: str, group: bool, after_s: float = 1.0) -> tuple[Path, float]:
    script = tmp_path / "child.py"
    script.write_text(CHILD)
    progress = tmp_path / "progress"
    progress.write_bytes(struct.pack("<d", -1.0))
    path = tmp_path / f"kill_{mode}.mcap"
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    p = subprocess.Popen([sys.executable, str(script), str(path), mode, str(progress)], env=env,
                         start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while struct.unpack("<d", progress.read_bytes())[0] < after_s:
            assert p.poll() is None, "recording child died"
            assert time.monotonic() < deadline
            time.sleep(0.01)
        if group:
            os.killpg(p.pid, signal.SIGKILL)  # controller and writer die together
        else:
            os.kill(p.pid, signal.SIGKILL)  # only the control process
        p.wait(10)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
        if group:  # the resource tracker died too: remove the child's ring segment ourselves
            for seg in Path("/dev/shm").glob(f"ncic-rec-{p.pid}-*"):
                seg.unlink()
    last_pushed = struct.unpack("<d", progress.read_bytes())[0]
    return path, last_pushed


def _readable_joint_ticks(path: Path) -> list[int]:
    return [int(m["position"][0]) for _tp, _ns, m in scan(path).decoded("/joint_state")]


@pytest.mark.parametrize("mode,bound", [("inline", 0.100), ("process", 0.120)])
def test_sigkill_loses_at_most_one_chunk_and_recover(tmp_path, mode, bound):
    path, last_pushed = run_and_kill(tmp_path, mode, group=True)
    r = check(path)
    assert r.truncated and not r.ok and r.exit_code == 1
    ticks = _readable_joint_ticks(path)
    assert ticks == list(range(len(ticks)))  # every readable tick, in order, no hole
    lost = last_pushed - ticks[-1] * DT
    # inline: the open chunk spans < 100 ms; process: plus the ring's backlog (a few ms)
    assert 0.0 <= lost <= bound, lost
    readable = [(m.channel_id, m.log_time, m.data) for m in scan(path).messages]
    out = tmp_path / "recovered.mcap"
    rep = recover(path, out)
    assert rep.messages == len(readable) and rep.source_truncated
    r2 = check(out)
    assert r2.ok, r2.problems
    s2 = scan(out)
    topic1 = {c: ch.topic for c, ch in scan(path).channels.items()}
    assert [(s2.topic_of(m.channel_id), m.log_time, m.data) for m in s2.messages] == [
        (topic1[c], t, d) for c, t, d in readable]


def test_sigkill_of_controller_only_writer_finishes_file(tmp_path):
    """The writer process outlives a SIGKILLed controller, drains the ring and closes the file."""
    path, last_pushed = run_and_kill(tmp_path, "process", group=False)
    deadline = time.monotonic() + 30
    r = check(path)
    while r.truncated and time.monotonic() < deadline:
        time.sleep(0.1)
        r = check(path)
    assert not r.truncated, r.problems
    ticks = _readable_joint_ticks(path)
    assert ticks == list(range(len(ticks)))
    assert last_pushed - ticks[-1] * DT <= 0.002  # only what was not yet in the ring
    kinds = [m["kind"] for _tp, _ns, m in scan(path).decoded("/events")]
    assert kinds == ["recorder_orphaned"]
