"""The live stream (issue 13) with a real WebSocket client: what a Foxglove client receives from
``ncic run --live`` is what the log of the same run holds, a client that never reads changes
nothing, and a port in use is a bad-input error (exit 2) before anything moves.

The client is the ``websockets`` package speaking the Foxglove WebSocket protocol. It offers
both subprotocol names, ``foxglove.websocket.v1`` and ``foxglove.sdk.v1`` (the same protocol;
foxglove-sdk >= 0.17 accepts only the new name, as the Foxglove app offers both).
"""

from __future__ import annotations

import json
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("foxglove")
websockets_sync = pytest.importorskip("websockets.sync.client")
from websockets.exceptions import ConnectionClosed  # noqa: E402

from ncic.cli import main as ncic_main  # noqa: E402
from ncic.live import LiveStream  # noqa: E402
from ncic.live.stream import package_resolver, parse_address  # noqa: E402
from ncic.logs.reader import scan  # noqa: E402
from ncic.record import TOPIC_SCHEMAS  # noqa: E402
from ncic.record.cdr import BatchDecoder  # noqa: E402
from ncic.record.layout import TickLayout, tick_messages  # noqa: E402
from ncic.record.schemas import ROS2MSG  # noqa: E402
from ncic.replay import compare_torques  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "config" / "demo.yaml"
SUBPROTOCOLS = ["foxglove.websocket.v1", "foxglove.sdk.v1"]
# the demo arm, two spheres, measured accelerations (cheap); the object starts next to sphere
# joint3 (centre (0.141, 0.341), r = 0.1) and enters it at t ≈ 0.17 s, so forces are non-zero
CHEAP = ["--set", "controller.acceleration=measured", "--set",
         "controller.spheres=[{name: joint4, at: {frame: j4}, radius: 0.1, Mo: 0.5, Bo: 40, Ko: 200},"
         " {name: joint3, at: {frame: j3}, radius: 0.1, Mo: 0.5, Bo: 40, Ko: 200}]",
         "--set", "objects[0].motion={kind: linear, start: [0.0, 0.40, 0], velocity: [0.35, 0, 0]}"]
STREAMED = {"/tf", "/scene", "/end_effector", "/virtual_spheres", "/objects", "/contact", "/events",
            "/joint_state", "/loop", "/robot_description"}
TIMEOUT = 180.0  # s: a bound for one test on a loaded 2-core machine


class _Proc:
    """``python -m ncic.cli ...`` in a subprocess; stderr read on a thread, the port parsed."""

    def __init__(self, *args: str) -> None:
        self.p = subprocess.Popen([sys.executable, "-m", "ncic", *args], cwd=ROOT, stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True)
        self.err: list[str] = []
        self.port: int | None = None
        self._have_port = threading.Event()
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self) -> None:
        for line in self.p.stderr:
            self.err.append(line)
            if line.startswith("ncic: live: ws://"):
                self.port = int(line.strip().rsplit(":", 1)[1])
                self._have_port.set()
        self._have_port.set()

    def wait_port(self, timeout: float = 120.0) -> int:
        assert self._have_port.wait(timeout), "no 'ncic: live: ws://' line on stderr"
        assert self.port is not None, "".join(self.err)
        return self.port

    def finish(self, timeout: float = TIMEOUT) -> tuple[int, str, str]:
        try:
            out, _ = self.p.communicate(timeout=timeout)
        finally:
            if self.p.poll() is None:
                self.p.kill()
                self.p.wait(10)
        self._t.join(10)
        return self.p.returncode, out, "".join(self.err)


def _connect(port: int, **kw):
    return websockets_sync.connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, open_timeout=30,
                                   max_size=None, **kw)


def _handshake(ws, want: set[str]) -> tuple[dict, dict[int, dict]]:
    """serverInfo, then advertisements until every topic of ``want`` is advertised."""
    info = json.loads(ws.recv(timeout=30))
    chans: dict[int, dict] = {}
    deadline = time.monotonic() + 30
    while not want <= {c["topic"] for c in chans.values()}:
        assert time.monotonic() < deadline, f"advertised {sorted(c['topic'] for c in chans.values())}"
        m = ws.recv(timeout=30)
        if isinstance(m, str):
            j = json.loads(m)
            if j["op"] == "advertise":
                chans.update({c["id"]: c for c in j["channels"]})
    return info, chans


def _subscribe(ws, chans: dict[int, dict]) -> dict[int, str]:
    subs = {i: c["topic"] for i, c in enumerate(chans.values())}
    ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": i, "channelId": cid}
                                                             for i, cid in enumerate(chans)]}))
    return subs


def _message_data(m: bytes) -> tuple[int, int, bytes]:
    """Binary opcode 0x01 MessageData: subscription id (u32), log time (u64 ns), payload."""
    assert m[0] == 0x01
    sid, ns = struct.unpack_from("<IQ", m, 1)
    return sid, ns, m[13:]


def _decoders(chans: dict[int, dict]) -> dict[str, object]:
    """Per topic, a decoder for what the channel advertises: CDR with its ros2msg schema (the
    per-tick topics, as in the log) or JSON."""
    out = {}
    for c in chans.values():
        if c["encoding"] == "cdr":
            assert c["schemaEncoding"] == "ros2msg"
            out[c["topic"]] = BatchDecoder(c["schema"]).decode_one
        else:
            assert c["encoding"] == "json" and c["schemaEncoding"] == "jsonschema"
            out[c["topic"]] = json.loads
    return out


def _collect(ws, subs: dict[int, str], decode: dict[str, object] | None = None) -> list[tuple[str, int, dict]]:
    """Every message until the server closes the connection (the run ended)."""
    got = []
    deadline = time.monotonic() + TIMEOUT
    try:
        while time.monotonic() < deadline:
            m = ws.recv(timeout=max(1.0, deadline - time.monotonic()))
            if isinstance(m, bytes) and m[:1] == b"\x01":
                sid, ns, data = _message_data(m)
                topic = subs[sid]
                got.append((topic, ns, (decode or {}).get(topic, json.loads)(data)))
    except ConnectionClosed:
        pass
    return got


def _logged(path: Path) -> dict[str, dict[int, list[dict]]]:
    out: dict[str, dict[int, list[dict]]] = {}
    for topic, ns, m in scan(path).decoded():
        out.setdefault(topic, {}).setdefault(ns, []).append(m)
    return out


# ------------------------------------------------------------------ the stream equals the log
def _check_stream_equals_log(got, log: dict[str, dict[int, list[dict]]], urdf_text: str) -> dict[str, int]:
    counts: dict[str, int] = {}
    for topic, ns, msg in got:
        counts[topic] = counts.get(topic, 0) + 1
        if topic == "/robot_description":
            assert msg == {"data": urdf_text}
            continue
        # the same tick (log time) holds the same message, value for value
        assert ns in log.get(topic, {}), f"{topic} at {ns} ns is not in the log"
        assert msg in log[topic][ns]
    return counts


@pytest.mark.slow
def test_run_live_stream_equals_log(tmp_path):
    mcap = tmp_path / "live.mcap"
    proc = _Proc("run", str(DEMO), "--fast", "--quiet", "--duration", "0.4", "--out", str(mcap), *CHEAP,
                 "--live", "127.0.0.1:0", "--live-wait", "60")
    try:
        with _connect(proc.wait_port()) as ws:
            assert ws.subprotocol in SUBPROTOCOLS
            info, chans = _handshake(ws, STREAMED)
            assert info["op"] == "serverInfo" and info["name"] == "ncic"
            assert "assets" in info["capabilities"]  # package:// meshes of the URDF are served
            for c in chans.values():  # the log's schemas, as the log's writer names them
                if c["topic"] in ROS2MSG:  # per-tick topics: CDR with the log's ros2msg schema
                    assert (c["encoding"], c["schemaEncoding"]) == ("cdr", "ros2msg")
                    assert (c["schemaName"], c["schema"]) == ROS2MSG[c["topic"]]
                elif c["topic"] in TOPIC_SCHEMAS:
                    assert (c["encoding"], c["schemaEncoding"]) == ("json", "jsonschema")
                    assert json.loads(c["schema"]) == TOPIC_SCHEMAS[c["topic"]]
                    assert c["schemaName"] == TOPIC_SCHEMAS[c["topic"]]["title"]
            got = _collect(ws, _subscribe(ws, chans), _decoders(chans))
    finally:
        rc, out, err = proc.finish()
    assert rc == 0, err
    log = _logged(mcap)
    counts = _check_stream_equals_log(got, log, (ROOT / "urdf" / "planar4.urdf").read_text())
    for topic in ("/tf", "/scene", "/end_effector", "/virtual_spheres", "/objects", "/contact", "/joint_state"):
        assert counts.get(topic, 0) >= 2, (topic, counts)
    assert counts["/robot_description"] >= 1
    # the events (start, stop) reach the client too, and no more than the log has
    kinds = [m["kind"] for tp, _ns, m in got if tp == "/events"]
    assert {"start", "stop"} <= set(kinds)
    # a sphere was active while streamed: the values compared above are not all zeros
    assert any(s["active"] for tp, _ns, m in got if tp == "/virtual_spheres" for s in m["spheres"])
    assert "ncic: live: waiting up to 60 s" in err


@pytest.mark.slow
def test_replay_live_stream_equals_log(tmp_path):
    src = tmp_path / "src.mcap"  # the log to replay: written in-process (the replay is what is tested)
    assert ncic_main(["run", str(DEMO), "--fast", "--quiet", "--duration", "0.3", "--out", str(src), *CHEAP]) == 0
    out_log = tmp_path / "replay.mcap"
    proc = _Proc("replay", str(src), "--fast", "--quiet", "--out", str(out_log), "--live", "127.0.0.1:0",
                 "--live-wait", "60")
    try:
        with _connect(proc.wait_port()) as ws:
            _info, chans = _handshake(ws, STREAMED)
            got = _collect(ws, _subscribe(ws, chans), _decoders(chans))
    finally:
        rc, _out, err = proc.finish()
    assert rc == 0, err
    counts = _check_stream_equals_log(got, _logged(out_log), (ROOT / "urdf" / "planar4.urdf").read_text())
    assert counts.get("/end_effector", 0) >= 2 and counts.get("/scene", 0) >= 1


# ------------------------------------------------------------------ a client that never reads
def _summary(out: str) -> list[str]:
    """The summary lines that depend on the run only (not on wall time or the file name)."""
    return [ln for ln in out.splitlines() if not ln.startswith(("  duration", "  loop", "  log"))]


@pytest.mark.slow
def test_stalled_client_changes_nothing(tmp_path, capsys):
    common = ["--fast", "--quiet", "--duration", "0.3", *CHEAP]
    ref = tmp_path / "ref.mcap"  # the reference run without a stream, in-process through the same CLI
    assert ncic_main(["run", str(DEMO), *common, "--out", str(ref)]) == 0
    ref_out = capsys.readouterr().out
    live = tmp_path / "live.mcap"
    proc = _Proc("run", str(DEMO), *common, "--out", str(live), "--live", "127.0.0.1:0", "--live-wait", "60",
                 "--live-linger", "0")
    try:
        # max_queue=1: the client's reader stops taking frames off the socket at once, so the
        # server meets a full TCP window; the client subscribes and then never reads. Nor does
        # it read the server's close: leaving the block would wait websockets' default 10 s
        # close_timeout for it (the server has exited by then, its close is not what is tested)
        with _connect(proc.wait_port(), max_queue=1, close_timeout=0.5) as ws:
            _info, chans = _handshake(ws, STREAMED)
            _subscribe(ws, chans)
            rc, out, err = proc.finish()
    finally:
        if proc.p.poll() is None:
            proc.finish()
    assert rc == 0, err
    assert _summary(out) == _summary(ref_out) and "max |X - X_d|" in ref_out
    assert "DROPPED" not in out and "DROPPED" not in ref_out  # the recorder dropped nothing in either
    c = compare_torques(ref, live)
    assert c["ticks"] == c["ticks_a"] == c["ticks_b"] > 0 and c["same_times"] and c["ticks_differing"] == 0
    assert not any(m["kind"] == "recorder_drop" for _t, _ns, m in scan(live).decoded("/events"))


# ------------------------------------------------------------------ port in use
def test_port_in_use_is_exit_2_before_anything_moves(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        out = tmp_path / "never.mcap"
        r = subprocess.run([sys.executable, "-m", "ncic", "run", str(DEMO), "--fast", "--quiet", "--duration",
                            "0.1", "--out", str(out), "--live", f"127.0.0.1:{port}"], cwd=ROOT,
                           capture_output=True, text=True, timeout=TIMEOUT)
    assert r.returncode == 2
    assert f"--live: cannot listen on 127.0.0.1:{port}" in r.stderr and "in use" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1  # one line, nothing else happened
    assert not out.exists() and r.stdout == ""


# ------------------------------------------------------------------ in process: throttle, handles
def test_rows_are_throttled_to_the_plot_rate_and_equal_tick_messages():
    """1 kHz rows at 100 Hz: every 10th tick reaches the client, as ``tick_messages`` has it."""
    now = [0.0]
    lay = TickLayout(m=4, k=2, p=1)
    names, radii = ["a", "b"], np.array([0.1, 0.2])
    live = LiveStream("127.0.0.1", 0, clock=lambda: now[0], linger_s=0.5, announce=False)
    live.add_tick_layout(lay, names, radii)
    try:
        with _connect(live.port) as ws:
            _info, chans = _handshake(ws, {"/end_effector", "/virtual_spheres"})
            _subscribe(ws, chans)
            deadline = time.monotonic() + 30
            while not live.subscribed:
                assert time.monotonic() < deadline
                time.sleep(0.01)
            for k in range(1000):
                now[0] = (k + 0.5) * 1e-3  # half a tick off the due times: no float ties
                row = lay.new_row()
                row[0] = k * 1e-3
                v = lay.views(row)
                v["X"][:] = [k, 2.0 * k, -k]
                v["forces"][1] = [0.5 * k, 0.0, 1.0]
                v["active"][1] = 1.0
                live.push_tick(row)
                row[:] = np.nan  # the stream copied it
            threading.Thread(target=live.close, daemon=True).start()
            got = _collect(ws, {i: c["topic"] for i, c in enumerate(chans.values())}, _decoders(chans))
    finally:
        live.close()
    ee = [(ns, m) for tp, ns, m in got if tp == "/end_effector"]
    assert [ns for ns, _m in ee] == [int(round(k * 1e-3 * 1e9)) for k in range(0, 1000, 10)]
    assert live.stats.dropped == 0
    for ns, m in ee:
        k = round(ns / 1e6)
        row = lay.new_row()
        row[0] = k * 1e-3
        v = lay.views(row)
        v["X"][:] = [k, 2.0 * k, -k]
        v["forces"][1] = [0.5 * k, 0.0, 1.0]
        v["active"][1] = 1.0
        assert m == dict(tick_messages(lay, row, names, radii))["/end_effector"]


def test_parse_address():
    assert parse_address(None) == ("127.0.0.1", 8765)
    assert parse_address("0") == ("127.0.0.1", 0)
    assert parse_address("0.0.0.0:9000") == ("0.0.0.0", 9000)
    with pytest.raises(Exception, match="out of range"):
        parse_address("70000")


def test_package_resolver_serves_only_inside_the_package(tmp_path):
    pkg = tmp_path / "share" / "mypkg"
    (pkg / "meshes").mkdir(parents=True)
    (pkg / "urdf").mkdir()
    (pkg / "meshes" / "a.stl").write_bytes(b"solid a")
    (tmp_path / "share" / "secret.txt").write_text("no")
    get = package_resolver(pkg / "urdf" / "robot.urdf")
    assert get("package://mypkg/meshes/a.stl") == b"solid a"
    assert get("package://mypkg/../secret.txt") is None
    assert get("package://otherpkg/meshes/a.stl") is None
    assert get("file:///etc/hostname") is None


def test_fanout_row_path_reaches_log_and_client_alike(tmp_path):
    """The pipeline's path: a recorder that already has its tick layout, wrapped by ``attach``;
    rows and /tf dicts pushed through the fan-out (recorder handles) reach the MCAP and the
    client as the same messages at the same log times."""
    from types import SimpleNamespace

    from ncic.record import Recorder, frame_transforms

    now = [0.0]
    lay = TickLayout(m=3, k=2, p=1)
    names, radii = ["a", "b"], np.array([0.1, 0.2])
    rec = Recorder(tmp_path / "rows.mcap", mode="inline")
    rec.add_tick_layout(lay, names, radii)
    h = {"/tf": rec.add_topic("/tf", TOPIC_SCHEMAS["/tf"])}
    urdf = (ROOT / "urdf" / "planar4.urdf").read_text()
    session = SimpleNamespace(robot=SimpleNamespace(urdf_text=urdf, urdf_path=ROOT / "urdf" / "planar4.urdf"),
                              cfg=None, _signals=0)
    live = LiveStream("127.0.0.1", 0, clock=lambda: now[0], linger_s=0.5, announce=False)
    fan, h2 = live.attach(session, rec, h)
    assert h2 is h
    with _connect(live.port) as ws:
        _info, chans = _handshake(ws, {"/end_effector", "/virtual_spheres", "/joint_state", "/tf", "/events"})
        subs = _subscribe(ws, chans)
        deadline = time.monotonic() + 30
        while not live.subscribed:
            assert time.monotonic() < deadline
            time.sleep(0.01)
        fan.event(0.0, "start", "test")
        row = lay.new_row()
        v = lay.views(row)
        for k in range(200):
            now[0] = (k + 0.5) * 1e-3
            row[0] = t = k * 1e-3
            v["q"][:] = [np.sin(k), np.cos(k), 0.1 * k]
            v["X"][:] = [k, 1.0, 2.0]
            v["centres"][0] = [0.5 * k, 0.0, 0.0]
            v["active"][0] = float(k % 3 == 0)
            fan.push_tick(row)
            if k % 5 == 0:
                fan.push(h["/tf"], t, frame_transforms(t, [("world", "link1", v["X"], (0.0, 0.0, 0.0, 1.0))]))
        threading.Thread(target=fan.close, daemon=True).start()
        got = _collect(ws, subs, _decoders(chans))
    fan.close()
    counts = _check_stream_equals_log(got, _logged(tmp_path / "rows.mcap"), urdf)
    assert counts["/end_effector"] == counts["/joint_state"] == 20  # 200 ticks at 1 kHz, 100 Hz
    # pushed every 5 ms, throttled to 30 Hz (next due = last due + 33.3 ms): t = 0, 35, 70, 100, 135, 170 ms
    assert counts["/tf"] == 6
    assert counts["/events"] == 1 and counts["/robot_description"] == 1
