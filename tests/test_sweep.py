"""``ncic sweep`` on Dask distributed: a LocalCluster of 2 worker processes on 127.0.0.1.

A sweep run must be the same run as ``ncic run CONFIG --set ... --fast --no-record`` (to
1e-12, on whichever worker), resume must skip finished runs, a worker killed mid-run must
cost nothing (the run is retried elsewhere, the table has it once), bad points exit 2 before
anything runs, and the step metrics must match closed forms (a second-order step response;
the paper's Fig. 9 critically damped response).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import brentq

from ncic.cli import _session, build_parser, main
from ncic.config import ConfigError
from ncic.sweep.points import build_points, split_values
from ncic.sweep.task import step_metrics

ROOT = Path(__file__).resolve().parents[1]
FIG5 = ROOT / "config" / "paper" / "fig05_contact_ncic_Ko.yaml"
FIG9 = ROOT / "config" / "paper" / "fig09_step_rotation.yaml"
KO, BO = "controller.spheres[0].Ko", "controller.spheres[0].Bo"
SHORT = "0.2"  # s of controller time: 200 ticks per run keeps the sweeps short


@pytest.fixture(scope="module")
def cluster():
    import distributed  # a dependency of ncic

    cl = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address="127.0.0.1:0", silence_logs=40)
    client = distributed.Client(cl)
    yield cl, client
    client.close()
    cl.close()


def serial_summary(config: Path, sets: list[str]):
    """``ncic run CONFIG --set ... --fast --no-record``, through the CLI's own Session builder."""
    args = build_parser().parse_args(["run", str(config), *sum((["--set", s] for s in sets), []),
                                      "--fast", "--no-record", "--quiet"])
    return _session(args, fast=True, progress=False, record=False).run()


def results(out: Path) -> dict:
    return json.loads((out / "results.json").read_text())


def assert_same_run(row: dict, s) -> None:
    """A sweep row against a serial run's RunSummary: every summary metric to 1e-12."""
    assert row["status"] == "ok" and s.fault is None
    assert row["ticks"] == s.ticks
    for name, ref in (("max_ee_deviation", s.max_ee_deviation), ("max_joint_deviation", s.max_joint_deviation),
                      ("min_distance", s.min_object_distance), ("peak_contact_force", s.peak_contact_force),
                      ("peak_virtual_force.ee", s.peak_virtual_force["ee"])):
        assert abs(row[name] - ref) <= 1e-12, (name, row[name], ref)
    # the per-sphere minimum (from the observer) equals the summary's overall one for one sphere
    assert abs(row["min_distance.ee"] - s.min_object_distance) <= 1e-12


# --- the points ------------------------------------------------------------------------------
def test_grid_values_split_outside_brackets():
    assert split_values("50,100, 200") == ["50", "100", "200"]
    assert split_values("[50, 50],[100,200]") == ["[50, 50]", "[100,200]"]
    assert split_values("{kind: hold},'a,b'") == ["{kind: hold}", "'a,b'"]


def test_grid_is_the_cartesian_product_and_zip_pairs():
    g = build_points(FIG5, [f"{KO}=100,200", f"{BO}=10,50,90"], validate=False)
    assert [(p.params[KO], p.params[BO]) for p in g] == [(k, b) for k in (100, 200) for b in (10, 50, 90)]
    assert len({p.key for p in g}) == 6
    z = build_points(FIG5, [f"{KO}=100,200,300", f"{BO}=10,50,90"], zip_=True, validate=False)
    assert [(p.params[KO], p.params[BO]) for p in z] == [(100, 10), (200, 50), (300, 90)]
    with pytest.raises(ConfigError, match="--zip"):
        build_points(FIG5, [f"{KO}=100,200", f"{BO}=10,50,90"], zip_=True, validate=False)


def test_same_resolved_config_is_one_run():
    # 100 and 100.0 resolve to the same config: one point, one key
    pts = build_points(FIG5, [f"{KO}=100,100.0,[100,100]"], validate=False)
    assert len(pts) == 2  # a scalar Ko and the diagonal [100, 100] are different (valid) spellings
    base = build_points(FIG5, [f"{KO}=100"], validate=False)[0]
    assert pts[0].key == base.key


def test_samples_are_stratified_quasi_random_points_in_the_box():
    rng = [f"{KO}=50:300", f"{BO}=5:95"]
    a = build_points(FIG5, samples=9, ranges=rng, validate=False)
    b = build_points(FIG5, samples=9, ranges=rng, validate=False)
    assert len(a) == 9 and [p.params for p in a] == [p.params for p in b]  # deterministic for a seed
    ko = np.array([p.params[KO] for p in a])
    bo = np.array([p.params[BO] for p in a])
    assert np.all((ko >= 50) & (ko < 300)) and np.all((bo >= 5) & (bo < 95))
    # Halton: the first 2^3 points fill the 8 equal bins of dim 1 (base 2), 3^2 points the 9 of dim 2 (base 3)
    assert sorted(np.floor((ko[:8] - 50) / 250 * 8).astype(int)) == list(range(8))
    assert sorted(np.floor((bo - 5) / 90 * 9).astype(int)) == list(range(9))
    c = build_points(FIG5, [f"{KO}=100,200"], samples=4, ranges=[f"{BO}=5:95"], validate=False)
    assert len(c) == 8 and {p.params[KO] for p in c} == {100, 200}
    other = build_points(FIG5, samples=9, ranges=rng, seed=1, validate=False)
    assert [p.params for p in other] != [p.params for p in a]
    with pytest.raises(ConfigError, match="--range"):
        build_points(FIG5, samples=4, ranges=[f"{BO}=9:5"], validate=False)


# --- step metrics against closed forms -------------------------------------------------------
def test_step_metrics_second_order_closed_form():
    """x(t) = 1 − e^{−ζωt}(cos ω_d t + ζ/√(1−ζ²) sin ω_d t): overshoot e^{−πζ/√(1−ζ²)}, settling
    time the last crossing of the 2 % envelope (found by root-finding the exact response)."""
    zeta, w = 0.3, 10.0
    wd = w * np.sqrt(1 - zeta**2)
    t = np.arange(0.0, 6.0, 1e-4)

    def x(t):
        return 1 - np.exp(-zeta * w * t) * (np.cos(wd * t) + zeta / np.sqrt(1 - zeta**2) * np.sin(wd * t))

    X = np.zeros((t.size, 3))
    X[:, 0] = 0.05 * x(t)  # a 5 cm step along x
    over, settle = step_metrics(t, X)
    assert over / 0.05 == pytest.approx(np.exp(-np.pi * zeta / np.sqrt(1 - zeta**2)), abs=1e-6)
    err = np.abs(x(t) - 1)
    last = np.flatnonzero(err > 0.02)[-1]
    t_exact = brentq(lambda s: abs(x(s) - 1) - 0.02, t[last], t[last + 1])
    assert abs(settle - t_exact) <= 1e-4
    still = np.zeros((10, 3))
    assert step_metrics(np.arange(10.0), still) == (0.0, 0.0)


def test_fig9_settling_time_is_the_critically_damped_closed_form(cluster, tmp_path, capsys):
    """Fig. 9 (φ = 0): x(t) = −0.05[1 − (1 + 10t)e^{−10t}] (docs/paper.md §6.1) — monotone, so no
    overshoot, and |x − x_f| ≤ 2 % of 0.05 m from the root of (1 + 10t)e^{−10t} = 0.02 on."""
    cl, _ = cluster
    out = tmp_path / "fig9"
    assert main(["sweep", str(FIG9), "--grid", "controller.spheres[0].rotation_deg=0", "--out", str(out),
                 "--scheduler", cl.scheduler_address, "--quiet"]) == 0
    (row,) = results(out)["rows"]
    t_star = brentq(lambda t: (1 + 10 * t) * np.exp(-10 * t) - 0.02, 0.1, 2.0)
    assert row["status"] == "ok"
    assert row["overshoot"] <= 1e-12
    assert abs(row["settling_time"] - t_star) <= 1e-3 + 1e-9  # within one control tick
    assert row["saturation"] == 0.0


# --- the sweep on the cluster ----------------------------------------------------------------
def test_grid_2x3_equals_six_serial_runs_on_an_embedded_cluster(tmp_path, capsys):
    out = tmp_path / "sweep"
    argv = ["sweep", str(FIG5), "--grid", f"{KO}=100,300", "--grid", f"{BO}=10,50,90", "--duration", SHORT,
            "--out", str(out), "--workers", "2", "--sort", "max_ee_deviation", "--quiet"]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    doc = results(out)
    rows = doc["rows"]
    assert len(rows) == 6 and doc["parameters"] == [KO, BO]
    assert len({r["worker"] for r in rows}) == 2  # both worker processes ran some
    for r in rows:
        s = serial_summary(FIG5, [f"{KO}={r[KO]}", f"{BO}={r[BO]}", f"loop.duration={SHORT}"])
        assert_same_run(r, s)
    # the printed table is sorted by the metric
    table = [ln.split()[0] for ln in printed.splitlines()[2:8]]
    assert table == [r["run"] for r in sorted(rows, key=lambda r: r["max_ee_deviation"])]
    # the CSV has one line per run and the selected columns
    lines = (out / "results.csv").read_text().splitlines()
    assert len(lines) == 7 and lines[0].startswith(f"run,{KO},{BO},max_ee_deviation,")
    # and the plot: a PNG of the metric against Ko, one curve per Bo
    assert main(["sweep", "plot", str(out), "--x", KO, "--y", "max_ee_deviation", "--hue", BO]) == 0
    png = next(out.glob("max_ee_deviation_vs_*.png"))
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_resume_skips_finished_runs(cluster, tmp_path, capsys):
    cl, _ = cluster
    out = tmp_path / "resume"
    base = ["sweep", str(FIG5), "--duration", SHORT, "--out", str(out), "--quiet"]
    assert main([*base, "--grid", f"{KO}=100,200", "--scheduler", cl.scheduler_address]) == 0
    stored = {p.name: p.stat().st_mtime_ns for p in (out / "runs").glob("*.json")}
    first = {r["run"]: r for r in results(out)["rows"]}
    assert len(stored) == 2
    capsys.readouterr()
    # the same points plus one: only the new one runs; the stored rows are untouched
    assert main([*base, "--grid", f"{KO}=100,200,300", "--scheduler", cl.scheduler_address]) == 0
    err = capsys.readouterr().err
    assert "2 already in" in err and "1 to run" in err
    for name, mtime in stored.items():
        assert (out / "runs" / name).stat().st_mtime_ns == mtime
    rows = results(out)["rows"]
    assert len(rows) == 3 and all(r["status"] == "ok" for r in rows)
    for r in rows:
        if r["run"] in first:
            assert r == {**first[r["run"]], "command": r["command"]}
    # a finished sweep runs nothing: it does not even connect to a (here non-existent) scheduler
    assert main([*base, "--grid", f"{KO}=100,200,300", "--scheduler", "tcp://127.0.0.1:9"]) == 0


def test_bad_grid_key_or_value_exits_2_before_any_run(tmp_path, capsys):
    out = tmp_path / "bad"
    for grid, name in (("controller.spheres[0].Kx=50,100", "controller.spheres[0].Kx"),
                       (f"{KO}=100,-5", KO),  # not positive semi-definite
                       (f"{KO}=[1,2,3]", KO),  # 3 elements for a planar (2-D) task space
                       ("controller.spheres[4].Ko=1", "controller.spheres[4].Ko")):
        # a scheduler that does not exist: exit 2 proves nothing tried to run
        rc = main(["sweep", str(FIG5), "--grid", grid, "--out", str(out), "--scheduler", "tcp://127.0.0.1:9"])
        err = capsys.readouterr().err
        assert rc == 2, grid
        assert err.count("\n") == 1 and name in err, err
        assert not out.exists()


@pytest.mark.slow
def test_killed_worker_run_is_retried_once_in_the_table(cluster, tmp_path):
    """SIGKILL the worker process running a sweep's task: the scheduler reruns it on another
    worker; the table has every run exactly once, the killed one with the serial run's numbers."""
    cl, client = cluster
    out = tmp_path / "killed"
    # long enough that the kill, 0.05 s after the task is seen executing, lands mid-run: a sweep
    # task (the per-tick observer on) runs this contact scenario at ~0.75 s of wall time per s of
    # it on a quiet machine, so 1.5 s of it is > 1 s wall, and longer on a loaded one
    dur = "1.5"
    argv = [sys.executable, "-m", "ncic", "sweep", str(FIG5), "--grid", f"{KO}=100,150,200",
            "--duration", dur, "--out", str(out), "--scheduler", cl.scheduler_address, "--quiet"]
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        victim = key = None
        deadline = time.monotonic() + 120
        while victim is None and time.monotonic() < deadline:
            running = client.run(lambda dask_worker: [str(ts.key) for ts in dask_worker.state.executing])
            for addr, keys in running.items():
                if keys:
                    victim, key = addr, keys[0]
                    break
            time.sleep(0.05)
        assert victim is not None, "no task started"
        time.sleep(0.05)
        pid = client.run(os.getpid, workers=[victim])[victim]
        run = key.split("-")[2]
        assert not (out / "runs" / f"{run}.json").exists()  # not finished when killed
        os.kill(pid, signal.SIGKILL)
        stdout, stderr = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stderr
    rows = results(out)["rows"]
    assert sorted(r["run"] for r in rows) == sorted({r["run"] for r in rows}) and len(rows) == 3
    assert all(r["status"] == "ok" for r in rows)
    csv_runs = [ln.split(",")[0] for ln in (out / "results.csv").read_text().splitlines()[1:]]
    assert sorted(csv_runs) == sorted(r["run"] for r in rows)
    (again,) = [r for r in rows if r["run"] == run]
    assert again["worker"] != victim
    assert_same_run(again, serial_summary(FIG5, [f"{KO}={again[KO]}", f"loop.duration={dur}"]))


@pytest.mark.slow
def test_ctrl_c_cancels_and_keeps_what_is_done(cluster, tmp_path):
    """SIGINT after the first run finished: exit 130, the finished runs in the table and stored,
    the others ``pending``, and the runs that were running stopped (not left to finish on the
    cluster); the re-run plans only the unfinished ones, and a second SIGINT keeps the first's.

    Two short runs (0.3 s of the scenario) and two long ones (60 s: ≥ 20 s of wall time), so
    the SIGINT, sent when the first result is stored, always lands while the long ones run;
    Dask cannot interrupt a running task, the sweep's cancellation event stops them (without it
    the cluster would stay busy for those 20 s: the idle check allows 10)."""
    cl, client = cluster
    out = tmp_path / "interrupted"
    argv = [sys.executable, "-m", "ncic", "sweep", str(FIG5), "--grid", f"{KO}=100,150,200,250",
            "--grid", "loop.duration=0.3,0.3,60.0,60.0", "--zip", "--out", str(out),
            "--scheduler", cl.scheduler_address, "--quiet"]

    def running() -> int:
        """Tasks a worker thread still executes: a cancelled one the scheduler has forgotten
        (``client.processing()`` is empty at once) stays here until its function returns."""
        return sum(client.run(lambda dask_worker: len(dask_worker.state.executing)).values())

    def cluster_idle_within(seconds: float) -> bool:
        deadline = time.monotonic() + seconds
        while running() and time.monotonic() < deadline:
            time.sleep(0.05)
        return not running()

    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not list((out / "runs").glob("*.json")) and time.monotonic() < deadline:
            time.sleep(0.05)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stderr
    assert "interrupted" in stderr and "Traceback" not in stderr
    rows = results(out)["rows"]
    done = {r["run"] for r in rows if r["status"] == "ok"}
    assert len(rows) == 4 and 1 <= len(done) < 4
    assert {r["status"] for r in rows} == {"ok", "pending"}
    assert done == {p.stem for p in (out / "runs").glob("*.json")}
    assert cluster_idle_within(10.0)  # nothing of the cancelled sweep is left running
    # the re-run plans only the unfinished runs; interrupted again once it said so (running the two
    # long ones to the end would check nothing test_resume_skips_finished_runs does not)
    rerun = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(rerun.stderr), daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 120
        while not any("to run" in ln for ln in lines) and rerun.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        rerun.send_signal(signal.SIGINT)
        rerun.wait(timeout=120)
        reader.join(10)
    finally:
        if rerun.poll() is None:
            rerun.kill()
    err = "".join(lines)
    assert f"{len(done)} already in" in err and f"{4 - len(done)} to run" in err, err
    assert rerun.returncode == 130, err
    again = results(out)["rows"]
    assert {r["run"] for r in again if r["status"] == "ok"} >= done  # what was finished stays finished
    assert cluster_idle_within(10.0)


def test_a_run_stopped_by_its_sweeps_cancellation_is_not_a_finished_run(monkeypatch):
    """The cancellation event seen at once: the run stops as on a first SIGINT (the safe stop,
    exit 0), and its row says ``cancelled`` — not ``ok``, so a resumed sweep runs it again."""
    import ncic.sweep.task as task

    monkeypatch.setattr(task, "_Cancelled", lambda name: (lambda: True))
    (p,) = build_points(FIG5, [f"{KO}=100"], duration=1.0, validate=False)
    row = {"run": p.key, "status": "error", "error": ""}
    task._run(p, None, row, cancel="ncic-sweep-cancel-test")
    assert row["status"] == "cancelled" and row["status"] not in task.FINISHED
    assert row["exit_code"] == 0 and row["sim_time"] < 1.0
