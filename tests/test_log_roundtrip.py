"""Logs of real runs through the daemon (issue 6, items 2, 3, 6): every sample round-trips, a
SIGKILLed run loses at most one chunk and recovers, the Foxglove topics are well-formed and
physically right, ``log stats`` agrees with the run summary, ``log plot`` draws the run."""

from __future__ import annotations

import glob
import json
import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from ncic.cli import main
from ncic.config import load_config
from ncic.logs import check, recover, stats
from ncic.logs.reader import scan
from ncic.logs.validate import compile_schema
from ncic.record.cdr import BatchDecoder
from ncic.record.schemas import binary_json_schema
from ncic.robots import load_robot
from ncic.runner import Session

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "config" / "demo.yaml"
CHEAP = ["controller.acceleration=measured",
         "controller.spheres=[{name: joint4, at: {frame: j4}, radius: 0.1, Mo: 0.5, Bo: 40, Ko: 200},"
         " {name: joint3, at: {frame: j3}, radius: 0.1, Mo: 0.5, Bo: 40, Ko: 200}]"]
TOPICS = ["/joint_state", "/end_effector", "/objects", "/virtual_spheres", "/contact", "/loop", "/tf", "/scene",
          "/events"]


def _session(out: Path, sets=(), duration: float = 3.0, observer=None, config: Path = DEMO) -> Session:
    cfg, _ = load_config(config, list(sets))
    return Session(cfg, base_dir=config.parent, out=out, fast=True, duration=duration, progress=False,
                   observer=observer)


# ------------------------------------------------------------------ 5 s at 1 kHz
#: 5 s = 50 chunks of 100 ms and 152 /tf, /scene frames: every assertion below (each tick's sample
#: and time, the 30 Hz decimation, the schema of every message, a clean summary section) is about
#: the sequence of chunks, which repeats every 100 ms; a 60 s run (35 s of suite time) checked the
#: same things 12 times more often. The recorder's sustained throughput is tools/bench_record.py's.
ROUND_TRIP_S = 5.0


@pytest.mark.slow
def test_round_trip_every_sample(tmp_path):
    out = tmp_path / "long.mcap"
    n_ticks = int(ROUND_TRIP_S * 1000)
    got: dict[str, list] = {"t": [], "q": [], "tau": []}

    def observe(state, _objects, o):
        got["t"].append(state.t)
        got["q"].append(np.array(state.q, dtype=float))
        got["tau"].append(np.array(o.tau, dtype=float))

    summary = _session(out, CHEAP, duration=ROUND_TRIP_S, observer=observe).run()
    assert summary.fault is None and summary.recorder_dropped == 0 and summary.recorder_error is None
    assert summary.ticks == n_ticks == len(got["t"])
    s = scan(out)
    assert not s.truncated and s.error is None
    js = [(ns, m) for _t, ns, m in s.decoded("/joint_state")]
    assert len(js) == summary.ticks
    ns = np.array([n for n, _ in js], dtype=np.int64)
    t = np.array([m["t"] for _, m in js])
    assert np.all(np.diff(ns) == 1_000_000)  # log time: exactly 1 ms apart, strictly increasing
    assert np.all(np.abs(np.diff(t) - 1e-3) < 1e-9) and t[0] == 0.0
    np.testing.assert_array_equal(ns, np.round(t * 1e9).astype(np.int64))
    np.testing.assert_array_equal(t, np.asarray(got["t"]))
    q = np.array([m["position"] for _, m in js])
    tau = np.array([m["torque"] for _, m in js])
    assert np.max(np.abs(q - np.asarray(got["q"]))) <= 1e-12
    # the recorded torque is the safety-filtered command; nothing saturates in this scenario
    assert not any(any(m["saturated"]) for _, m in js)
    assert np.max(np.abs(tau - np.asarray(got["tau"]))) <= 1e-12
    assert np.max(np.abs(tau)) > 1.0  # the spheres pushed: a non-trivial record
    # the official reader (indexed, through the summary section) sees the same, and every
    # message validates against its channel's JSON Schema
    from mcap.reader import make_reader

    with open(out, "rb") as f:
        r = make_reader(f)
        summ = r.get_summary()
        counts = {summ.channels[c].topic: n for c, n in summ.statistics.channel_message_counts.items()}
        assert counts["/joint_state"] == counts["/loop"] == counts["/objects"] == n_ticks
        assert counts["/tf"] == counts["/scene"] == len(range(0, n_ticks, 33))  # every 33rd tick (30 Hz)
        per: dict[int, list[bytes]] = {}
        for _schema, channel, message in r.iter_messages(log_time_order=False):
            per.setdefault(channel.id, []).append(message.data)
        assert sum(map(len, per.values())) == sum(counts.values())
        for cid, datas in per.items():  # JSON topics, or the binary (CDR) per-tick topics
            ch = summ.channels[cid]
            sch = summ.schemas[ch.schema_id]
            if ch.message_encoding == "cdr":
                chk, objs = compile_schema(binary_json_schema(sch.name)), BatchDecoder(sch.data).decode_all(datas)
            else:
                chk, objs = compile_schema(json.loads(sch.data)), [json.loads(d) for d in datas]
            for o in objs:
                errs: list[str] = []
                chk(o, "", errs)
                assert not errs, (ch.topic, errs[:3])
    assert check(out).ok


# ------------------------------------------------------------------ SIGKILL
_KILL_SCRIPT = textwrap.dedent("""
    import sys
    from pathlib import Path
    import numpy as np
    from ncic.config import load_config
    from ncic.runner import Session

    if __name__ == "__main__":
        out, tfile, config = sys.argv[1], sys.argv[2], sys.argv[3]
        cfg, _ = load_config(config, sys.argv[4:])
        last = np.memmap(tfile, dtype=float, mode="r+", shape=(1,))

        def observe(state, _objects, _out):  # the last tick the controller completed
            last[0] = state.t

        Session(cfg, base_dir=Path(config).parent, out=out, fast=False, duration=60.0, progress=False,
                observer=observe).run()
""")


def _start_paced(tmp_path: Path, name: str, t_kill: float = 0.58):
    script = tmp_path / "paced.py"
    script.write_text(_KILL_SCRIPT)
    tfile = tmp_path / f"{name}.t"
    np.memmap(tfile, dtype=float, mode="w+", shape=(1,))[:] = -1.0
    out = tmp_path / f"{name}.mcap"
    p = subprocess.Popen([sys.executable, str(script), str(out), str(tfile), str(DEMO), *CHEAP,
                          "loop.rate_hz=200"], start_new_session=True, stderr=subprocess.PIPE)
    last = np.memmap(tfile, dtype=float, mode="r", shape=(1,))
    deadline = time.monotonic() + 60
    # run until t_kill of controller time (≈ wall time: paced). Chunks close every 100 ms of log
    # time, so 0.58 s (five chunks closed) is near the worst case: the open chunk then holds ≈ 80 ms
    while last[0] < t_kill:
        assert p.poll() is None, p.stderr.read().decode()
        assert time.monotonic() < deadline
        time.sleep(0.02)
    return p, out, last


def _last_t(path: Path) -> float:
    return max(m["t"] for _t, _ns, m in scan(path).decoded("/joint_state"))


def test_sigkill_of_the_whole_run_loses_at_most_one_chunk(tmp_path):
    p, out, last = _start_paced(tmp_path, "killed")
    try:
        os.killpg(p.pid, signal.SIGKILL)  # control process *and* its writer process
        p.wait(10)
        t_kill = float(last[0])
    finally:
        for f in glob.glob(f"/dev/shm/ncic-rec-{p.pid}-*"):  # nobody left to unlink the ring
            os.unlink(f)
    r = check(out)
    assert r.truncated and not r.ok and any("truncated" in x for x in r.problems)
    assert r.last_t is not None and r.last_t == _last_t(out)
    lost = t_kill - r.last_t
    print(f"\nSIGKILL: last tick t = {t_kill:.3f} s, last recorded t = {r.last_t:.3f} s: lost {lost * 1e3:.1f} ms")
    assert 0.0 <= lost <= 0.1 + 2 * 0.005 + 1e-9  # the open chunk (< 100 ms) + ticks in flight (5 ms each)
    assert r.lost_bound_s == pytest.approx(0.1)
    rec = tmp_path / "recovered.mcap"
    rep = recover(out, rec)
    assert rep.source_truncated and rep.messages == r.messages
    r2 = check(rec)
    assert r2.ok and not r2.truncated, r2.problems
    assert _last_t(rec) == r.last_t
    # CLI agrees
    assert main(["log", "check", str(out)]) == 1
    assert main(["log", "recover", str(out), "--out", str(tmp_path / "cli.mcap")]) == 0
    assert main(["log", "check", str(tmp_path / "cli.mcap")]) == 0


def test_sigkill_of_the_control_process_only_leaves_a_complete_file(tmp_path):
    """The writer process outlives its parent: it drains the ring and finishes the file."""
    p, out, last = _start_paced(tmp_path, "orphan")
    os.kill(p.pid, signal.SIGKILL)
    p.wait(10)
    t_kill = float(last[0])
    deadline = time.monotonic() + 20
    while True:  # the orphaned writer finishes on its own
        r = check(out) if out.exists() else None
        if r is not None and not r.truncated:
            break
        assert time.monotonic() < deadline
        time.sleep(0.1)
    assert r.ok, r.problems
    kinds = [m["kind"] for _t, _ns, m in scan(out).decoded("/events")]
    assert "recorder_orphaned" in kinds
    assert t_kill - _last_t(out) <= 0.005 + 1e-9  # nothing but the tick in flight is lost


# ------------------------------------------------------------------ Foxglove
OFFICIAL_FRAME_TRANSFORMS = {  # foxglove-sdk schemas/jsonschema/FrameTransforms.json (descriptions cut)
    "type": "object", "required": ["transforms"],
    "properties": {"transforms": {"type": "array", "items": {
        "type": "object", "required": ["timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"],
        "properties": {
            "timestamp": {"type": "object", "properties": {"sec": {"type": "integer", "minimum": 0},
                                                           "nsec": {"type": "integer", "minimum": 0,
                                                                    "maximum": 999999999}}},
            "parent_frame_id": {"type": "string"}, "child_frame_id": {"type": "string"},
            "translation": {"type": "object", "required": ["x", "y", "z"],
                            "properties": {k: {"type": "number"} for k in "xyz"}},
            "rotation": {"type": "object", "required": ["x", "y", "z", "w"],
                         "properties": {k: {"type": "number"} for k in "xyzw"}}}}}}}
#: required fields of foxglove.SceneUpdate / SceneEntity (foxglove-sdk SceneUpdate.json)
OFFICIAL_ENTITY_REQUIRED = ["timestamp", "frame_id", "id", "lifetime", "frame_locked", "metadata", "arrows",
                            "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"]


@pytest.fixture(scope="module")
def demo_log(tmp_path_factory):
    out = tmp_path_factory.mktemp("fox") / "demo.mcap"
    summary = _session(out, CHEAP, duration=3.0).run()
    return out, summary


def _fk_check(path: Path, robot_name: str) -> tuple[float, list[str]]:
    s = scan(path)
    robot = load_robot(name=robot_name)
    m = robot.model
    d = m.createData()
    js = {ns: msg for _t, ns, msg in s.decoded("/joint_state")}
    err, frames = 0.0, []
    for _t, ns, msg in s.decoded("/tf"):
        pin.framesForwardKinematics(m, d, np.asarray(js[ns]["position"]))
        for tr in msg["transforms"]:
            assert tr["parent_frame_id"] == "world"
            o = d.oMf[m.getFrameId(tr["child_frame_id"])]
            p = np.array([tr["translation"][k] for k in "xyz"])
            qt = np.array([tr["rotation"][k] for k in "xyzw"])
            R = pin.Quaternion(qt[3], *qt[:3]).toRotationMatrix()
            err = max(err, float(np.linalg.norm(p - o.translation)), float(np.abs(R - o.rotation).max()))
        frames = [tr["child_frame_id"] for tr in msg["transforms"]]
    return err, frames


def test_foxglove_topics_validate_and_match_the_arm(demo_log):
    jsonschema = pytest.importorskip("jsonschema")
    out, _ = demo_log
    s = scan(out)
    sch = s.validation_schemas()  # JSON Schema per topic (the binary topics' decoded form too)
    names = {ch.topic: s.schemas[ch.schema_id].name for ch in s.channels.values()}
    assert names["/tf"] == "foxglove.FrameTransforms" and names["/scene"] == "foxglove.SceneUpdate"
    own = {t: jsonschema.Draft202012Validator(x) for t, x in sch.items()}
    official = jsonschema.Draft202012Validator(OFFICIAL_FRAME_TRANSFORMS)
    n = 0
    for topic, _ns, m in s.decoded():  # the reference validator, every message of the run
        own[topic].validate(m)
        n += 1
        if topic == "/tf":
            official.validate(m)
        if topic == "/scene":
            assert set(m) >= {"deletions", "entities"}
            for e in m["entities"]:
                assert all(k in e for k in OFFICIAL_ENTITY_REQUIRED)
    assert n == len(s.messages)
    # planar4: world -> base -> link1..4 -> ee, link length 0.2 m (docs/paper.md I1): a chain
    err, frames = _fk_check(out, "planar4")
    assert err < 1e-12
    assert frames == ["base", "link1", "link2", "link3", "link4", "ee"]
    for _t, _ns, m in s.decoded("/tf"):
        p = np.array([[tr["translation"][k] for k in "xyz"] for tr in m["transforms"]])
        np.testing.assert_allclose(np.linalg.norm(np.diff(p[1:], axis=0), axis=1), 0.2, atol=1e-12)


def test_scene_spheres_coloured_by_activity_and_forces_as_arrows(demo_log):
    from ncic.record.schemas import ACTIVE_COLOR, IDLE_COLOR

    out, _ = demo_log
    s = scan(out)
    vs = {ns: m for _t, ns, m in s.decoded("/virtual_spheres")}
    n_active = 0
    for _t, ns, m in s.decoded("/scene"):
        ent = {e["id"]: e for e in m["entities"]}
        spheres = vs[ns]["spheres"]
        prims = ent["virtual_spheres"]["spheres"]
        assert len(prims) == len(spheres)
        arrows = ent["virtual_forces"]["arrows"]
        active = [sp for sp in spheres if sp["active"] and np.linalg.norm(sp["force"]) > 0]
        assert len(arrows) == len(active)
        for sp, pr in zip(spheres, prims):
            assert pr["color"] == (ACTIVE_COLOR if sp["active"] else IDLE_COLOR)
            assert pr["size"]["x"] == pytest.approx(2 * sp["radius"])
            assert [pr["pose"]["position"][k] for k in "xyz"] == sp["center"]
        for sp, ar in zip(active, arrows):
            f = np.asarray(sp["force"])
            qt = ar["pose"]["orientation"]
            R = pin.Quaternion(qt["w"], qt["x"], qt["y"], qt["z"]).toRotationMatrix()
            np.testing.assert_allclose(R[:, 0], f / np.linalg.norm(f), atol=1e-12)  # +x along F
            n_active += 1
    assert n_active > 5


def test_force_arrows_are_one_centimetre_per_newton(demo_log):
    out, _ = demo_log
    s = scan(out)
    vs = {ns: m for _t, ns, m in s.decoded("/virtual_spheres")}
    for _t, ns, m in s.decoded("/scene"):
        arrows = next(e for e in m["entities"] if e["id"] == "virtual_forces")["arrows"]
        active = [sp for sp in vs[ns]["spheres"] if sp["active"] and np.linalg.norm(sp["force"]) > 0]
        for sp, ar in zip(active, arrows):
            length = ar["shaft_length"] + ar["head_length"]
            assert length == pytest.approx(0.01 * np.linalg.norm(sp["force"]), rel=1e-12)


def test_panda_frames_are_its_forward_kinematics(tmp_path):
    cfg_path = tmp_path / "panda.yaml"
    cfg_path.write_text(textwrap.dedent("""
        name: panda_tf
        robot: {name: panda, task_space: translation, q0: [0.0, -0.5, 0.0, -2.0, 0.0, 1.6, 0.8]}
        controller:
          acceleration: measured
          Me: 1
          Be: 20
          Ke: 100
          joint: {Mj: 0.01, Bj: 0.2, Kj: 1.0}
          spheres:
            - {name: link4, at: {frame: panda_link4}, radius: 0.15, Mo: 0.5, Bo: 20, Ko: 100}
        objects:
          - {kind: point, name: object, motion: {kind: linear, start: [0.3, -0.4, 0.6], velocity: [0, 0.4, 0]}}
    """))
    out = tmp_path / "panda.mcap"
    summary = _session(out, duration=0.3, config=cfg_path).run()
    assert summary.fault is None
    err, frames = _fk_check(out, "panda")
    assert err < 1e-12
    assert frames[0] == "panda_link0" and "panda_link7" in frames and "panda_hand_tcp" in frames


def test_ideal_mode_frames_are_at_the_recorded_posture(tmp_path):
    out = tmp_path / "ideal.mcap"
    _session(out, duration=1.2).run()  # the arm moves from t ≈ 0.9 s (the object reaches joint3)
    err, _ = _fk_check(out, "planar4")
    assert err < 1e-12


def test_foxglove_layout_names_the_recorded_topics(demo_log):
    layout = json.loads((ROOT / "config" / "foxglove_layout.json").read_text())
    text = json.dumps(layout)
    out, _ = demo_log
    recorded = {ch.topic for ch in scan(out).channels.values()}
    used = set()
    for panel in layout["configById"].values():
        used |= set(panel.get("topics", {}))
        for p in panel.get("paths", []):
            used.add(p["value"].split(".")[0])
    # besides the recorded topics: the live stream's /robot_description and the layout's user
    # scripts' outputs (computed from recorded topics; tests/test_foxglove_layout.py)
    scripts = {re.search(r'export const output = "([^"]+)"', n["sourceCode"]).group(1)
               for n in layout.get("userNodes", {}).values()}
    assert used and used <= recorded | {"/robot_description"} | scripts, used - recorded - scripts
    inputs = {t for n in layout.get("userNodes", {}).values()
              for t in json.loads(re.search(r"export const inputs = (\[.*?\]);", n["sourceCode"]).group(1))}
    assert inputs <= recorded
    assert {"/tf", "/scene", "/end_effector", "/virtual_spheres"} <= used | inputs
    assert "/move_base_simple" not in text  # no ROS-only leftovers


# ------------------------------------------------------------------ stats and plot
def test_stats_agree_with_the_run_summary(demo_log):
    out, summary = demo_log
    d = stats(out)
    sp = d["spheres"]
    assert set(sp) == set(summary.peak_virtual_force)
    for name, peak in summary.peak_virtual_force.items():
        assert sp[name]["peak_force_N"] == pytest.approx(peak, rel=1e-12, abs=1e-12)
    assert max(summary.peak_virtual_force.values()) > 10.0
    dmin = min(v["min_distance_m"] for v in sp.values() if v["min_distance_m"] is not None)
    assert dmin == pytest.approx(summary.min_object_distance, abs=1e-12)
    assert d["contact_peak_N"] == pytest.approx(summary.peak_contact_force, abs=1e-12)
    assert d["tracking_error_m"]["max"] == pytest.approx(summary.max_ee_deviation, rel=1e-12)
    assert d["loop"]["ticks"] == summary.ticks and d["loop"]["overruns"] == 0
    assert d["saturation_s"]["any"] == 0.0


def test_stats_contact_run(tmp_path):
    cfg = ROOT / "config" / "paper" / "fig04_contact_conventional.yaml"
    out = tmp_path / "contact.mcap"
    summary = _session(out, duration=1.0, config=cfg).run()
    d = stats(out)
    assert summary.peak_contact_force > 0.1
    assert d["contact_peak_N"] == pytest.approx(summary.peak_contact_force, rel=1e-12)


def test_stats_cli_is_one_screen(demo_log, capsys):
    out, summary = demo_log
    assert main(["log", "stats", str(out)]) == 0
    text = capsys.readouterr().out
    lines = text.rstrip().splitlines()
    assert len(lines) <= 24 and max(len(x) for x in lines) <= 110
    assert f"{summary.peak_virtual_force['joint3']:.3f}" in text


def test_plot_is_the_requested_size(demo_log, tmp_path):
    from PIL import Image

    out, _ = demo_log
    png = tmp_path / "run.png"
    assert main(["log", "plot", str(out), "--out", str(png), "--width", "1400", "--height", "1000"]) == 0
    with Image.open(png) as im:
        assert im.size == (1400, 1000)
        a = np.asarray(im.convert("L"), dtype=float)
    assert a.std() > 10  # something is drawn
