"""The udp object source over real sockets on 127.0.0.1: datagram forms, ordering, transform,
latency, and runs of the simulated DD robot (and the CAN backend) fed by a sender.

Time in the run tests. ``--fast`` is lockstep (controller time runs as fast as the CPU allows),
so a sender on the wall clock would not line up with the simulated arm. The lockstep tests put
sender and source on the *controller's* clock (``ObjectSender.clock``, ``ObjectSource.clock``):
after every tick the feed advances the clock to the next tick's time, the sender sends every
datagram due by then over the socket, and the feed waits (bounded) until the source's thread
has received them. The tick itself never waits. The frames then reach the controller exactly
when the simulated camera's would (100 Hz, 10 ms old), and the comparison with the simulated
camera measures what the stream adds: its own noise, 5 % loss and reordering. The paced test
runs sender and run on the wall clock for real.
"""

from __future__ import annotations

import copy
import json
import socket
import time
from pathlib import Path

import jsonschema
import numpy as np
import pytest

from hal.objects.config import UdpSourceCfg
from hal.objects.datagram import HEADER, OBJECT, DatagramError, decode, encode_binary, encode_json, seq_newer
from hal.objects.sender import ObjectSender, SenderConfig, cosine_motion
from hal.objects.udp import UdpSource
from ncic.config import ConfigError, load_raw, parse
from ncic.runner import Session

ROOT = Path(__file__).resolve().parents[1]
CENTER, AMP, PERIOD = [0.47638037, 0.11720439, 0.0], [0.3, 0.0, 0.0], 4.0


def free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def wait_until(cond, timeout: float = 2.0) -> bool:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if cond():
            return True
        time.sleep(0.0005)
    return cond()


# --- the datagram ---------------------------------------------------------------------------
def test_binary_layout_and_round_trip():
    pos = np.array([[0.1, -0.2, 0.3], [1.5, 2.5, -3.5]])
    b = encode_binary(7, 123.25, "mocap", [3, 9], pos, [True, False])
    assert HEADER.size == 28 and OBJECT.size == 32 and len(b) == 28 + 2 * 32
    assert b[:4] == b"NCOB" and b[4] == 1
    assert int.from_bytes(b[6:8], "little") == 2 and int.from_bytes(b[8:12], "little") == 7
    assert np.frombuffer(b[12:20], "<f8")[0] == 123.25 and b[20:28] == b"mocap\0\0\0"
    assert int.from_bytes(b[28:32], "little") == 3 and b[32] == 1
    assert np.array_equal(np.frombuffer(b[36:60], "<f8"), pos[0])
    d = decode(b)
    assert (d.seq, d.stamp, d.frame, d.ids) == (7, 123.25, "mocap", [3, 9])
    assert np.array_equal(d.positions, pos) and d.valid.tolist() == [True, False]
    with pytest.raises(DatagramError, match="magic"):
        decode(b"NCOX" + b[4:], "binary")
    with pytest.raises(DatagramError, match="version"):
        decode(b[:4] + b"\x02" + b[5:])
    with pytest.raises(DatagramError, match="bytes for 2 objects"):
        decode(b[:-1])


def test_json_form_follows_the_schema():
    schema = json.loads((ROOT / "hal/objects/udp_datagram.schema.json").read_text())
    pos = np.array([[0.1, -0.2, 0.3]])
    j = encode_json(4294967295, 5.5, "world", [0], pos, [True], names=["led"])
    jsonschema.validate(json.loads(j), schema)
    d = decode(j)
    assert d.seq == 4294967295 and d.names == ["led"] and np.array_equal(d.positions, pos)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({"seq": 1, "stamp": 0.0, "objects": [{"position": [1, 2]}]}, schema)
    assert seq_newer(0, 4294967295) and not seq_newer(4294967295, 0) and not seq_newer(5, 5)


# --- the source over a socket ---------------------------------------------------------------
def _source(**kw) -> UdpSource:
    cfg = UdpSourceCfg.model_validate({"kind": "udp", "port": free_port(), **kw})
    src = UdpSource(cfg)
    src.configure()
    src.activate()
    return src


def test_order_duplicates_loss_transform_and_latency():
    # sender frame: rotated 90° about z, then shifted; 2 ms clock offset; ids 5 and 6 by config
    src = _source(points=[{"name": "a", "id": 5}, {"name": "b", "id": 6}], frame="trk",
                  transform={"rpy_deg": [0, 0, 90], "translation": [1.0, 2.0, 0.5]}, clock_offset_s=0.002)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        now = time.time()
        def send(seq, p=(0.1, 0.2, 0.3), frame="trk", ids=(5, 6), fmt=encode_binary):
            tx.sendto(fmt(seq, now - 0.012, frame, list(ids), [p, (0, 0, 0)][: len(ids)], [True, False][: len(ids)]),
                      src.address)
        for seq in (10, 11, 11, 9, 14):   # a duplicate, a late frame, a gap of 2
            send(seq)
        send(15, frame="other")           # another frame id: dropped
        send(16, fmt=encode_json, ids=(6,))
        tx.sendto(b"{not json", src.address)
        assert wait_until(lambda: src.counts["received"] == 8)
        c = src.counts
        assert (c["accepted"], c["duplicate"], c["out_of_order"], c["lost"], c["wrong_frame"], c["malformed"]) == \
            (4, 1, 1, 3, 1, 1)  # accepted 10, 11, 14, 16; lost 12, 13, 15 (15 came in another frame id)
        r = src.read(100.0)  # the JSON frame: only b (id 6) in it, at R (0.1, 0.2, 0.3) + t
        assert r.valid.tolist() == [False, True]
        np.testing.assert_allclose(r.positions[1], [1.0 - 0.2, 2.0 + 0.1, 0.5 + 0.3], atol=1e-12)
        # captured 12 ms before `now` on the sender's clock, which is 2 ms behind: 10 ms old on arrival
        assert 0.0099 < src.stats()["latency_p50_s"] < 0.03
    finally:
        tx.close()
        src.close()


def test_transform_maps_sender_frame_to_world():
    src = _source(points=["a"], transform={"rpy_deg": [0, 0, 90], "translation": [1.0, 2.0, 0.5]})
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        tx.sendto(encode_json(1, time.time(), "w", [0], [[0.1, 0.2, 0.3]], [True]), src.address)
        assert wait_until(lambda: src.frames == 1)
        r = src.read(5.0)
        np.testing.assert_allclose(r.positions[0], [1.0 - 0.2, 2.0 + 0.1, 0.5 + 0.3], atol=1e-12)
        assert r.valid.tolist() == [True] and r.stamp <= 5.0
        T = np.array([[0, 0, 1, 0.1], [1, 0, 0, 0.2], [0, 1, 0, 0.3], [0, 0, 0, 1]], dtype=float)
        src2 = _source(points=["a"], transform={"matrix": T.tolist()})
        try:
            tx.sendto(encode_binary(1, time.time(), "w", [0], [[1.0, 2.0, 3.0]], [True]), src2.address)
            assert wait_until(lambda: src2.frames == 1)
            np.testing.assert_allclose(src2.read(1.0).positions[0], T[:3, :3] @ [1, 2, 3] + T[:3, 3], atol=1e-12)
        finally:
            src2.close()
    finally:
        tx.close()
        src.close()


def test_port_in_use_is_a_config_error():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    try:
        cfg = UdpSourceCfg.model_validate({"kind": "udp", "port": s.getsockname()[1], "points": ["a"]})
        with pytest.raises(ConfigError, match=r"^objects\.source\.port: cannot bind"):
            UdpSource(cfg).configure()
    finally:
        s.close()


# --- runs -----------------------------------------------------------------------------------
def fig21_raw(rate_hz: float = 500.0, duration: float = 4.5) -> dict:
    """Fig. 21's DD robot, robust law, measured mode; Kalman object estimator (the stream is noisy
    and loses frames: the FIR's uniform sampling would restart at every loss)."""
    raw = load_raw(ROOT / "config/paper/fig21_moving_object.yaml")
    raw.pop("_source")
    raw["controller"]["estimator"]["objects"] = "kalman"
    raw["controller"]["estimator"]["kalman_noise_std"] = 0.003
    raw["controller"].pop("rate_hz")
    raw["loop"] = {"rate_hz": rate_hz, "duration": duration}
    raw["record"] = {"enabled": False}
    return raw


def udp_raw(raw: dict, port: int) -> dict:
    r = copy.deepcopy(raw)
    r["objects"] = {"source": {"kind": "udp", "port": port, "points": ["led"], "rate_hz": 100}}
    r["backend"].pop("camera", None)
    return r


class LockstepFeed:
    """Observer that runs sender and source on the controller's clock (see the module docstring)."""

    def __init__(self, session: Session, sender: ObjectSender) -> None:
        self.s, self.sender, self.t = session, sender, 0.0
        self.period = session.period
        session.source.clock = lambda: self.t
        sender.clock = lambda: self.t
        sender.pump(0.0)
        self.trace: list[tuple] = []
        self.stop_at = np.inf

    def __call__(self, state, objects, out) -> None:
        self.trace.append((state.t, *out.X3[:2], float(np.linalg.norm(out.forces3[0])), float(self.s.controller.fade)))
        self.t = state.t + self.period
        if self.t < self.stop_at:
            self.sender.pump(self.t)
        src = self.s.source
        assert wait_until(lambda: src.counts["received"] >= self.sender.sent, 2.0), "datagram not received"


def run_reference(raw: dict) -> np.ndarray:
    ref = copy.deepcopy(raw)
    ref["backend"]["camera"] = {"rate_hz": 100, "latency_s": 0.01, "noise": 0.003}
    tr = []
    s = Session(parse(ref), fast=True, progress=False, record=False,
                observer=lambda st, ob, out: tr.append((st.t, *out.X3[:2], float(np.linalg.norm(out.forces3[0])),
                                                         1.0)))
    assert s.run().exit_code == 0
    return np.array(tr)


def run_udp_lockstep(raw: dict, stop_at: float = np.inf, out=None, **sender_kw):
    port = free_port()
    s = Session(parse(udp_raw(raw, port)), fast=True, progress=False, record=out is not None, out=out)
    cfg = SenderConfig(port=port, rate_hz=100, latency_s=0.01, noise=0.003, loss=0.05, reorder=0.05, seed=3,
                       **sender_kw)
    sender = ObjectSender(cfg, cosine_motion(CENTER, AMP, PERIOD), epoch=0.0, clock=lambda: 0.0)
    feed = LockstepFeed(s, sender)
    feed.stop_at = stop_at
    s.observer = feed
    try:
        summary = s.run()
    finally:
        sender.stop()
    return summary, np.array(feed.trace), s, sender


@pytest.mark.slow
def test_udp_stream_matches_the_simulated_camera():
    """100 Hz, 10 ms, ±3 mm, 5 % loss, 5 % reordering: the end-effector path stays within 3 mm of
    the simulated camera's run (same rate, latency and noise level; measured 1.5 mm) while the
    object pushes it 72 mm away; the peak virtual force within 15 % (measured 1 %)."""
    raw = fig21_raw()
    ref = run_reference(raw)
    summary, tr, s, sender = run_udp_lockstep(raw)
    assert summary.exit_code == 0 and summary.fault is None
    st = s.source.stats()
    assert sender.dropped > 10 and sender.reordered > 10 and st["out_of_order"] > 5
    assert st["lost"] >= sender.dropped  # a lost frame and a late one both leave a gap
    assert 0.0095 < st["latency_p50_s"] < 0.0125
    n = min(len(ref), len(tr))
    X0 = ref[0, 1:3]
    push = np.max(np.linalg.norm(ref[:n, 1:3] - X0, axis=1))
    dev = np.max(np.linalg.norm(tr[:n, 1:3] - ref[:n, 1:3], axis=1))
    assert push > 0.03  # the object really pushes the arm
    assert dev < 0.003, f"end-effector differs by {dev * 1e3:.2f} mm (push {push * 1e3:.1f} mm)"
    assert abs(tr[:n, 3].max() - ref[:n, 3].max()) < 0.15 * ref[:n, 3].max()


@pytest.mark.slow
def test_stopping_the_sender_fades_the_forces_out(tmp_path):
    """The sender stops at t = 1.0 s while the object is inside the sphere: the virtual force fades
    out (safety.object_timeout_s 0.2 s + fade_s 0.2 s) continuously, the run ends normally and the
    stale stream is on /events."""
    from ncic.logs.reader import scan

    raw = fig21_raw(duration=2.0)
    summary, tr, s, _ = run_udp_lockstep(raw, stop_at=1.0, out=tmp_path / "run.mcap")
    assert summary.exit_code == 0 and summary.fault is None
    t, F, fade = tr[:, 0], tr[:, 3], tr[:, 4]
    assert F[(t > 0.9) & (t < 1.0)].max() > 5.0           # active when the stream stops
    assert np.all(fade[t > 1.0 + 0.2 + 0.2 + 0.02] == 0.0) and np.all(F[t > 1.45] == 0.0)
    assert np.max(np.abs(np.diff(fade))) <= s.period / 0.2 + 1e-9  # no jump
    events = [m for _, _, m in scan(tmp_path / "run.mcap").decoded("/events")]
    stale = [e for e in events if e.get("kind") == "sensor"]
    assert stale and "no frame for 0.2 s" in stale[0]["reason"]
    stop = [e for e in events if e.get("kind") == "stop"][-1]
    assert "udp" in json.dumps(stop) and "latency_p50_s" in json.dumps(stop)


def test_udp_paced_run_on_the_wall_clock():
    """A real-time run (paced at 200 Hz) with a sender thread on the wall clock: frames arrive with
    their 10 ms latency, the arm is pushed, and stopping the sender mid-run fades the forces out
    without a fault."""
    raw = fig21_raw(rate_hz=200.0, duration=2.0)
    port = free_port()
    rec = []
    s = Session(parse(udp_raw(raw, port)), fast=False, progress=False, record=False,
                observer=lambda st, ob, out: rec.append((st.t, float(np.linalg.norm(out.forces3[0])))))
    cfg = SenderConfig(port=port, rate_hz=100, latency_s=0.01, noise=0.003, loss=0.05, reorder=0.05, seed=1,
                       duration=1.3)
    sender = ObjectSender(cfg, cosine_motion(CENTER, AMP, PERIOD), epoch=time.time()).start()
    try:
        summary = s.run()
    finally:
        sender.stop()
    assert summary.exit_code == 0 and summary.fault is None
    st = s.source.stats()
    assert st["frames"] > 50 and 0.009 < st["latency_p50_s"] < 0.05
    t, F = np.array(rec).T
    assert F.max() > 1.0
    assert np.all(F[t > t[-1] - 0.05] == 0.0)  # faded out at the end (the stream stopped at 1.3 s wall)


@pytest.mark.slow
def test_udp_stream_into_the_can_backend():
    """The same stream (as JSON) into the CAN backend with simulated CiA 402 drives (no simulated
    objects): the arm avoids the streamed object as on the sim backend with the simulated camera,
    within 3 mm (measured 0.8 mm of a 137 mm push)."""
    raw = load_raw(ROOT / "config/demo_can.yaml")
    raw.pop("_source")
    raw["controller"]["estimator"]["objects"] = "kalman"
    raw["controller"]["estimator"]["kalman_noise_std"] = 0.003
    raw["loop"] = {"rate_hz": 500, "duration": 2.5}
    raw["record"] = {"enabled": False}
    raw["backend"]["buses"][0]["channel"] = f"objects_can_{free_port()}"
    sim = copy.deepcopy(raw)
    sim["backend"] = {"kind": "sim", "camera": {"rate_hz": 100, "latency_s": 0.01, "noise": 0.003}}
    sim["objects"] = [{"kind": "point", "name": "led", "motion": {"kind": "cosine", "center": CENTER,
                                                                   "amplitude": AMP, "period": PERIOD}}]
    ref = []
    s_ref = Session(parse(sim), fast=True, progress=False, record=False,
                    observer=lambda st, ob, out: ref.append((st.t, *out.X3[:2])))
    assert s_ref.run().exit_code == 0
    summary, tr, s, sender = run_udp_lockstep(raw, fmt="json")  # the JSON form this time
    assert type(s.backend).__name__ == "CanBackend" and s.backend.world is None
    assert summary.exit_code == 0 and summary.fault is None
    ref = np.array(ref)
    n = min(len(ref), len(tr))
    push = np.max(np.linalg.norm(ref[:n, 1:3] - ref[0, 1:3], axis=1))
    dev = np.max(np.linalg.norm(tr[:n, 1:3] - ref[:n, 1:3], axis=1))
    assert push > 0.02 and dev < 0.003, (push, dev)


@pytest.mark.slow
def test_replay_of_a_udp_run_reads_the_recorded_objects(tmp_path):
    """A run fed by the udp source replays from its log: the recorded /objects drive the replay
    (no socket is opened) and it reproduces the recorded torques."""
    from ncic.replay import compare_torques, replay

    raw = fig21_raw(duration=1.5)
    summary, _, _, _ = run_udp_lockstep(raw, out=tmp_path / "run.mcap")
    assert summary.exit_code == 0
    rs = replay(tmp_path / "run.mcap", out=tmp_path / "replay.mcap")
    assert rs.exit_code == 0
    cmp = compare_torques(tmp_path / "run.mcap", tmp_path / "replay.mcap")
    assert cmp["max_abs_diff"] < 1e-6, cmp


def test_objects_topic_names_the_source_and_the_frame_latency(tmp_path):
    """Issue 11 item 6: every /objects message of a udp run says ``source: udp`` and carries the
    latency (receive − capture) of the frame the tick read: NaN before the first frame, then the
    sender's 10 ms plus at most one tick of the lockstep clock (the datagram is received at the
    next tick's time); the per-tick values are the source's own latency samples."""
    from ncic.logs import check, stats
    from ncic.logs.reader import scan

    raw = fig21_raw(duration=0.3)
    summary, _, s, _ = run_udp_lockstep(raw, out=tmp_path / "run.mcap")
    assert summary.exit_code == 0
    obs = [m for _, _, m in scan(tmp_path / "run.mcap").decoded("/objects")]
    assert len(obs) == summary.ticks and {m["source"] for m in obs} == {"udp"}
    lat = np.array([m["latency"] for m in obs])
    seen = np.array([any(m["valid"]) for m in obs])
    assert np.isnan(lat[~seen & (np.cumsum(seen) == 0)]).all()  # before the first frame: unknown
    known = lat[np.isfinite(lat)]
    assert known.size > 0.8 * len(obs)
    assert np.all((known >= 0.01 - 1e-9) & (known <= 0.01 + s.period + 1e-9)), (known.min(), known.max())
    assert np.median(known) == pytest.approx(s.source.stats()["latency_p50_s"], abs=s.period)
    assert check(tmp_path / "run.mcap").ok
    st = stats(tmp_path / "run.mcap")["objects"]  # ncic log stats: the source and the latency
    assert st["source"] == "udp" and st["latency_s"]["p50"] == pytest.approx(np.median(known), abs=1e-12)


def test_simulated_source_logs_its_camera_latency(tmp_path):
    """The simulated camera shows the world as it was ``latency_s`` ago: /objects says
    ``source: simulated`` and that latency on every tick (0 for the ideal camera)."""
    from ncic.logs.reader import scan

    raw = fig21_raw(duration=0.1)
    raw["backend"]["camera"] = {"rate_hz": 100, "latency_s": 0.01, "noise": 0.003}
    raw["record"] = {"enabled": True}
    out = tmp_path / "sim.mcap"
    assert Session(parse(raw), fast=True, progress=False, record=True, out=out).run().exit_code == 0
    obs = [m for _, _, m in scan(out).decoded("/objects")]
    assert obs and all(m["source"] == "simulated" and m["latency"] == 0.01 for m in obs)
