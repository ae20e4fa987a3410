"""ncic replay: a recording re-run through the controller reproduces its torques exactly, and a
changed parameter changes them only where it acts (issue 6, item 5)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ncic.cli import main
from ncic.logs._series import topic_messages
from ncic.logs.reader import scan
from ncic.replay import compare_torques, recorded_torques, replay

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "config" / "demo.yaml"
# the demo arm with two spheres and measured accelerations (cheap): the object passing along
# y = 0.40 m enters sphere joint3 (centre (0.141, 0.341), r = 0.1) at t ≈ 0.89 s
TWO_SPHERES = ("controller.spheres=[{name: joint4, at: {frame: j4}, radius: 0.1, Mo: 0.5, Bo: 40, Ko: 200},"
               " {name: joint3, at: {frame: j3}, radius: 0.1, Mo: 0.5, Bo: 40, Ko: 200}]")
# the object's path is pinned here (left to right along y = 0.40) so that these tests do not
# depend on how the demo scenario is tuned
PATH = "objects[0].motion={kind: linear, start: [-0.25, 0.40, 0], velocity: [0.35, 0, 0]}"
BASE = ["--set", "controller.acceleration=measured", "--set", TWO_SPHERES, "--set", PATH]


def _run(out: Path, *extra: str, duration: float = 1.5) -> Path:
    rc = main(["run", str(DEMO), "--fast", "--quiet", "--duration", str(duration), "--out", str(out),
               *BASE, *extra])
    assert rc == 0
    return out


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Path:
    return _run(tmp_path_factory.mktemp("replay") / "run.mcap")


def _active(path: Path, name: str) -> tuple[np.ndarray, np.ndarray]:
    ts, act = [], []
    for _t, _ns, m in scan(path).decoded("/virtual_spheres"):
        ts.append(m["t"])
        act.append(next(s["active"] for s in m["spheres"] if s["name"] == name))
    return np.asarray(ts), np.asarray(act)


def test_unchanged_replay_reproduces_every_torque(recorded, tmp_path):
    summary = replay(recorded, [], tmp_path / "same.mcap")
    assert summary.fault is None and summary.ticks == 1500
    ta, qa = recorded_torques(recorded)
    tb, qb = recorded_torques(tmp_path / "same.mcap")
    assert len(ta) == len(tb) == 1500
    np.testing.assert_array_equal(ta, tb)
    assert np.max(np.abs(qa - qb)) <= 1e-9
    # the run is not trivial: the sphere did push (else "equal torques" would prove little)
    _, act = _active(recorded, "joint3")
    assert act.sum() > 100 and np.max(np.abs(qa)) > 1.0


def test_changed_stiffness_changes_torques_only_once_the_sphere_is_active(recorded, tmp_path):
    out = tmp_path / "stiff.mcap"
    summary = replay(recorded, ["controller.spheres[1].Ko=400"], out)
    assert summary.fault is None
    c = compare_torques(recorded, out)
    t, act = _active(recorded, "joint3")
    t_on = t[np.argmax(act)]
    # Ko enters eq. (12) only through the sphere's penetration: identical before contact
    assert c["ticks"] == 1500 and c["same_times"]
    assert c["first_difference_t"] is not None and c["first_difference_t"] >= t_on - 1e-9
    assert c["max_abs_diff"] > 0.1  # N m: twice the stiffness is felt
    ta, qa = recorded_torques(recorded)
    _, qb = recorded_torques(out)
    before = ta < t_on
    assert np.max(np.abs(qa[before] - qb[before])) <= 1e-12
    # the new log records the changed config
    meta = {m.name: dict(m.metadata) for m in scan(out).metadata}["ncic"]
    assert "Ko: 400" in meta["config"]


def test_recorded_objects_are_the_input(tmp_path):
    """Replay from /objects (the hardware mode) with the scenario's objects removed: the
    torques still match, so the recorded stream alone drove the spheres."""
    src = _run(tmp_path / "fir.mcap", "--set", "controller.estimator.objects=fir")
    out = tmp_path / "rec.mcap"
    summary = replay(src, ["objects=[]"], out, objects="recorded")
    assert summary.fault is None
    c = compare_torques(src, out)
    assert c["ticks"] == 1500 and c["max_abs_diff"] <= 1e-9
    _, act = _active(out, "joint3")
    assert act.sum() > 100
    # ... and without the recorded objects (scenario, emptied) the sphere never acts
    bare = replay(src, ["objects=[]"], tmp_path / "bare.mcap", objects="scenario")
    assert bare.peak_virtual_force["joint3"] == 0.0
    assert compare_torques(src, tmp_path / "bare.mcap")["max_abs_diff"] > 0.1
    cfg = {m.name: dict(m.metadata) for m in scan(out).metadata}["ncic"]["config"]
    assert "kind: replay" in cfg and str(src.resolve()) in cfg
    # /objects names where its frames came from: the recording, not a simulated camera
    assert {o["source"] for o in topic_messages(scan(out), "/objects")[1]} == {"recorded"}
    assert {o["source"] for o in topic_messages(scan(src), "/objects")[1]} == {"simulated"}


def test_cli_replay(recorded, tmp_path, capsys):
    out = tmp_path / "cli.mcap"
    assert main(["replay", str(recorded), "--fast", "--quiet", "--out", str(out),
                 "--set", "controller.spheres[1].Bo=80"]) == 0
    text = capsys.readouterr().out
    assert "vs source" in text and "differ" in text and out.is_file()
    # bad inputs: exit 2 with one line
    assert main(["replay", str(tmp_path / "missing.mcap"), "--fast"]) == 2
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file")
    assert main(["replay", str(junk), "--fast"]) == 2
    assert main(["replay", str(recorded), "--fast", "--set", "controller.nonsense=1"]) == 2
    assert main(["replay", str(recorded), "--fast", "--out", str(recorded)]) == 2
    err = capsys.readouterr().err
    assert "no such file" in err and "not an MCAP file" in err and "controller.nonsense" in err


def test_replay_duration_follows_the_log(tmp_path):
    """A run shortened with --duration (not in the config text) replays for as long as it ran."""
    src = _run(tmp_path / "short.mcap", duration=0.25)
    s = replay(src, [], tmp_path / "short2.mcap")
    assert s.ticks == 250
    ev = [m for _t, _ns, m in scan(src).decoded("/events")]
    assert [e["kind"] for e in ev] == ["start", "stop"] and ev[-1]["t"] == pytest.approx(0.25, abs=1e-12)


def to_binary(src: Path, dst: Path) -> Path:
    """Rewrite a JSON-topic log as the binary one a run with a tick layout writes: same metadata,
    attachments, /tf, /scene, /events; the per-tick topics as rows through push_tick."""
    from ncic.record import Recorder
    from ncic.record.layout import TickLayout, row_from_messages

    s = scan(src)
    first = {tp: next(m for _t, _n, m in s.decoded(tp)) for tp in ("/joint_state", "/virtual_spheres", "/objects")}
    sp = first["/virtual_spheres"]["spheres"]
    lay = TickLayout(m=len(first["/joint_state"]["position"]), k=len(sp),
                     p=len(np.reshape(first["/objects"]["positions"], (-1, 3))))
    rec = Recorder(dst, {m.name: dict(m.metadata) for m in s.metadata if m.name != "ncic.record"},
                   [(a.name, a.media_type, a.data) for a in s.attachments], mode="inline")
    rec.add_tick_layout(lay, [x["name"] for x in sp], [x["radius"] for x in sp])
    json_topics = {"/tf", "/scene"}
    h = {tp: rec.add_topic(tp, sch) for tp, sch in s.schema_of_topic().items() if tp in json_topics}
    tick: dict[int, dict] = {}
    for tp, ns, m in s.decoded():
        if tp == "/events":
            rec.event(m["t"], m["kind"], m["reason"], m.get("data"))
        elif tp in json_topics:
            rec.push(h[tp], ns / 1e9, m)
        else:
            tick.setdefault(ns, {})[tp] = m
    for ns in sorted(tick):
        rec.push_tick(row_from_messages(lay, tick[ns]))
    assert rec.close().dropped == 0
    return dst


@pytest.mark.slow
def test_replay_of_a_binary_log(recorded, tmp_path):
    """The same run as binary (CDR) topics: the recorded torques and objects read back the same,
    and replaying it reproduces every torque, as for the JSON log."""
    binary = to_binary(recorded, tmp_path / "bin.mcap")
    assert {ch.message_encoding for ch in scan(binary).channels.values()} == {"cdr", "json"}
    ta, qa = recorded_torques(recorded)
    tb, qb = recorded_torques(binary)
    np.testing.assert_array_equal(ta, tb)
    np.testing.assert_array_equal(qa, qb)
    summary = replay(binary, [], tmp_path / "same.mcap")
    assert summary.fault is None and summary.ticks == 1500
    tc, qc = recorded_torques(tmp_path / "same.mcap")
    np.testing.assert_array_equal(ta, tc)
    assert np.max(np.abs(qa - qc)) <= 1e-9
    # the recorded objects (replay --objects recorded) read back the same
    from ncic.replay import RecordedObjects

    oa, ob = RecordedObjects.from_scan(scan(recorded)), RecordedObjects.from_scan(scan(binary))
    np.testing.assert_array_equal(oa.t, ob.t)
    np.testing.assert_array_equal(oa.stamps, ob.stamps)
    np.testing.assert_array_equal(np.array(oa.positions), np.array(ob.positions))
    np.testing.assert_array_equal(np.array(oa.valid), np.array(ob.valid))
