"""ncic log: info, check, recover, plot, export, stats, CLI — on synthetic logs with known numbers."""

from __future__ import annotations

import argparse
import csv
import math

import numpy as np
import pytest

from ncic.logs import ExportError, check, export, info, plot, stats
from ncic.logs.cli import register_log_commands
from ncic.logs.validate import validate
from ncic.record import TOPIC_SCHEMAS, Recorder

DT = 1e-3
N = 2000  # 2 s at 1 kHz
A_ERR = 0.003  # tracking error amplitude [m]: |e| = A |sin(2π t / 0.5)|
SAT = (500, 750)  # joint 0 saturated on ticks [500, 750) -> 0.25 s


def write_log(path, n=N, skip_contact=(), bad_at=None):
    rec = Recorder(path, {"ncic": {"version": "t", "config": "x: 1\n", "urdf_sha256": "0" * 64}}, mode="inline")
    h = {tp: rec.add_topic(tp, TOPIC_SCHEMAS[tp]) for tp in
         ["/joint_state", "/end_effector", "/objects", "/virtual_spheres", "/contact", "/loop"]}
    rec.event(0.0, "start", "synthetic")
    for k in range(n):
        t = k * DT
        xd = np.array([0.5 * math.cos(t), 0.5 * math.sin(t), 0.0])
        x = xd + [A_ERR * math.sin(2 * math.pi * t / 0.5), 0.0, 0.0]
        sat = [SAT[0] <= k < SAT[1], False]
        rec.push(h["/joint_state"], t, {"t": t, "position": [t, -t], "velocity": [1.0, -1.0],
                                        "acceleration": [0.0, 0.0], "torque": [10.0 if sat[0] else 1.0, 0.5],
                                        "saturated": sat})
        pos = x[:2].tolist() if bad_at == k else x  # a wrong message: 2-vector where 3 are required
        rec.push(h["/end_effector"], t, {"t": t, "position": pos, "desired": xd, "velocity": [0.0, 0.0, 0.0]})
        xo = 0.3 - 0.1 * t
        rec.push(h["/objects"], t, {"t": t, "positions": [[xo, 0.0, 0.0], [9.0, 9.0, 0.0]], "valid": [True, False]})
        f0 = 5.0 if k == 1234 else 1.0
        rec.push(h["/virtual_spheres"], t, {"t": t, "spheres": [
            {"name": "s0", "center": [0.0, 0.0, 0.0], "radius": 0.1, "force": [0.0, f0, 0.0], "active": True},
            {"name": "s1", "center": [1.0, 0.0, 0.0], "radius": 0.2, "force": [0.6, 0.8, 0.0], "active": False}]})
        if k not in skip_contact:
            rec.push(h["/contact"], t, {"t": t, "force": [0.0, 0.0, 2.5 if k == 777 else 0.1]})
        over = k % 100 == 99
        rec.push(h["/loop"], t, {"t": t, "period": 1.5e-3 if over else 1e-3, "compute": 2e-5, "overrun": over})
    rec.event((n - 1) * DT, "fault", "synthetic fault", {"joint": 0})
    return rec.close()


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    p = tmp_path_factory.mktemp("logs") / "run.mcap"
    write_log(p)
    return p


def test_info(log):
    d = info(log)
    assert d["complete"] and not d["truncated"]
    assert d["duration_s"] == pytest.approx((N - 1) * DT)
    assert d["topics"]["/joint_state"]["count"] == N
    assert d["topics"]["/loop"]["rate_hz"] == pytest.approx(1000.0, rel=1e-9)
    assert d["metadata"]["ncic"]["config"] == "x: 1\n"
    assert [f["reason"] for f in d["faults"]] == ["synthetic fault"]


def test_check_clean_and_problems(log, tmp_path):
    r = check(log)
    assert r.ok and r.exit_code == 0 and r.messages == 6 * N + 2 and not r.gaps
    bad = tmp_path / "bad.mcap"
    write_log(bad, n=300, skip_contact=range(100, 105), bad_at=42)
    r = check(bad)
    assert r.exit_code == 1
    assert r.invalid == {"/end_effector": 1}
    assert any("/end_effector @ 0.042000 s" in p and "minItems" in p for p in r.problems)
    assert r.gaps == [("/contact", pytest.approx(0.099), pytest.approx(0.006))]


def test_check_truncated_file(log, tmp_path):
    cut = tmp_path / "cut.mcap"
    data = log.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    r = check(cut)
    assert r.truncated and r.exit_code == 1 and 0 < r.unreadable_bytes < len(data) // 2
    assert 0 < r.messages < 6 * N


def test_validator_agrees_with_jsonschema():
    jsonschema = pytest.importorskip("jsonschema")
    good = {"t": 0.0, "position": [1.0, 2, 3], "desired": [0, 0, 0], "velocity": [0, 0, 0]}
    bads = [{**good, "position": [1, 2]}, {**good, "t": "0"}, {k: v for k, v in good.items() if k != "desired"},
            {**good, "velocity": [0, True, 0]}]
    s = TOPIC_SCHEMAS["/end_effector"]
    assert validate(good, s) == [] and jsonschema.Draft202012Validator(s).is_valid(good)
    for b in bads:
        assert validate(b, s) and not jsonschema.Draft202012Validator(s).is_valid(b)


def test_stats_known_values(log):
    d = stats(log)
    e = d["tracking_error_m"]
    assert e["max"] == pytest.approx(A_ERR, rel=1e-9)
    assert e["rms"] == pytest.approx(A_ERR / math.sqrt(2), rel=1e-9)  # whole periods of sin²
    lp = d["loop"]
    assert lp["overruns"] == N // 100 and lp["period_s"] == pytest.approx(1e-3)
    assert lp["jitter_s"]["max"] == pytest.approx(5e-4) and lp["jitter_s"]["p50"] == pytest.approx(0.0, abs=1e-15)
    assert d["saturation_s"]["any"] == pytest.approx((SAT[1] - SAT[0]) * DT)
    assert d["saturation_s"]["per_joint"] == [pytest.approx(0.25), 0.0]
    s0, s1 = d["spheres"]["s0"], d["spheres"]["s1"]
    # object x = 0.3 − 0.1 t: closest to s0 at the end, to s1 at the start; the invalid one ignored
    assert s0["min_distance_m"] == pytest.approx(0.3 - 0.1 * (N - 1) * DT)
    assert s0["min_clearance_m"] == pytest.approx(0.3 - 0.1 * (N - 1) * DT - 0.1)
    assert s1["min_distance_m"] == pytest.approx(0.7) and s1["min_clearance_m"] == pytest.approx(0.5)
    assert s0["peak_force_N"] == 5.0 and s1["peak_force_N"] == pytest.approx(1.0)
    assert d["contact_peak_N"] == 2.5
    from ncic.logs import format_stats

    assert len(format_stats(d).splitlines()) <= 24


def test_plot_exact_size(log, tmp_path):
    from matplotlib.image import imread

    out = plot(log, tmp_path / "p.png")
    assert imread(out).shape[:2] == (900, 1200)
    out = plot(log, tmp_path / "q.png", topic="/loop", width_px=640, height_px=480)
    assert imread(out).shape[:2] == (480, 640)


def test_export_csv(log, tmp_path):
    files = export(log, "csv", tmp_path / "csv")
    with open(files["/end_effector"]) as f:
        rows = list(csv.reader(f))
    assert rows[0][:5] == ["log_time_ns", "t", "position.0", "position.1", "position.2"]
    assert len(rows) == N + 1
    assert float(rows[1 + 1000][rows[0].index("desired.0")]) == pytest.approx(0.5 * math.cos(1.0))
    with open(files["/virtual_spheres"]) as f:
        hdr = next(csv.reader(f))
    assert "spheres.1.force.0" in hdr and "spheres.0.active" in hdr
    with open(files["/events"]) as f:
        assert len(list(csv.reader(f))) == 3


def test_export_parquet_needs_pyarrow(log, tmp_path):
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        with pytest.raises(ExportError, match="pyarrow"):
            export(log, "parquet", tmp_path)
    else:
        files = export(log, "parquet", tmp_path)
        import pyarrow.parquet as pq

        assert pq.read_table(files["/loop"]).num_rows == N


def test_cli_exit_codes(log, tmp_path, capsys):
    ap = argparse.ArgumentParser(prog="ncic")
    register_log_commands(ap.add_subparsers(dest="command"))

    def run(*argv):
        a = ap.parse_args(list(argv))
        return a.func(a)

    assert run("log", "info", str(log)) == 0
    assert run("log", "check", str(log)) == 0
    assert run("log", "stats", str(log)) == 0
    assert run("log", "check", str(tmp_path / "missing.mcap")) == 2
    err = capsys.readouterr().err
    assert err.strip().count("\n") == 0 and "no such file" in err
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file")
    assert run("log", "info", str(junk)) == 2
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(log.read_bytes()[:20000])
    assert run("log", "check", str(cut)) == 1
    assert run("log", "recover", str(cut), "-o", str(tmp_path / "fixed.mcap")) == 0
    assert run("log", "check", str(tmp_path / "fixed.mcap")) == 0
    assert run("log", "plot", str(log), "-o", str(tmp_path / "x.png"), "--width", "400", "--height", "300") == 0
    assert run("log", "export", str(log), "--out-dir", str(tmp_path / "e")) == 0
