"""Recorder failure mid-run is a defined event (README "Recorder failure").

Policy: the arm's motion never depends on the log, so control continues unchanged to the end;
ncic says so on stderr at once (``RECORDER FAILED at t=…``), the summary names it, and the exit
code is 1 (an unrecorded run is not a success). The file keeps the chunks closed before the
failure; ``ncic log recover`` makes it readable.

Two real failures of the writer process: SIGKILL, and a full disk — a file-size limit
``RLIMIT_FSIZE`` set on the running writer with ``prlimit`` (CPython ignores SIGXFSZ, so the
write fails with EFBIG as on a full disk; no root mount of a tiny tmpfs needed).
"""

from __future__ import annotations

import os
import resource
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from ncic.config import load_config
from ncic.logs import check, recover
from ncic.logs.reader import scan
from ncic.runner import Session

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "config" / "demo.yaml"
CHEAP = ["controller.acceleration=measured",
         "controller.spheres=[{name: joint4, at: {frame: j4}, radius: 0.1, Mo: 0.5, Bo: 40, Ko: 200},"
         " {name: joint3, at: {frame: j3}, radius: 0.1, Mo: 0.5, Bo: 40, Ko: 200}]"]


def _run(out: Path | None, duration: float, kill_at: float | None = None):
    cfg, _ = load_config(DEMO, CHEAP)
    s = Session(cfg, base_dir=DEMO.parent, out=out, record=out is not None, fast=True, duration=duration,
                progress=False)
    recs: list = []
    if out is not None:
        real_open = s._open_recorder

        def open_and_keep():
            rec = real_open()
            recs.append(rec)
            return rec
        s._open_recorder = open_and_keep
    qs: list = []

    def observe(state, _objects, _out):
        qs.append(np.array(state.q))
        if kill_at is not None and abs(state.t - kill_at) < 1e-9:
            os.kill(recs[0]._proc.pid, signal.SIGKILL)
            recs[0]._proc.join(5.0)  # gone before the next tick: detection is deterministic
    s.observer = observe
    t0 = time.monotonic()
    summary = s.run()
    return summary, np.array(qs), time.monotonic() - t0


def test_killed_writer_control_continues_and_the_run_says_so(tmp_path, capsys):
    out = tmp_path / "run.mcap"
    summary, q, wall = _run(out, duration=1.5, kill_at=0.5)
    err = capsys.readouterr().err
    # detected at the next poll (every 0.1 s of ticks: t = 0.6 s), reported once
    assert err.count("RECORDER FAILED") == 1
    assert "ncic: RECORDER FAILED at t=0.6000 s: writer process exited with code -9 — control continues" in err
    assert summary.recorder_error == "at t=0.6000 s: writer process exited with code -9"
    assert any("recorder         FAILED at t=0.6000 s" in line for line in summary.lines())
    assert summary.exit_code == 1 and summary.fault is None and summary.stop_reason == "duration"
    # control continued to the end, unchanged: the same trajectory as an unrecorded run
    assert summary.ticks == 1500
    _, q_ref, _ = _run(None, duration=1.5)
    np.testing.assert_array_equal(q, q_ref)
    assert wall < 20.0  # close() did not wait its 30 s timeout for a dead writer
    # the file: truncated at the kill, its closed chunks readable. (How much is lost is the paced
    # SIGKILL tests' subject, test_log_roundtrip.py: a --fast run outruns its writer, so what was
    # written by the kill lags the control by a load-dependent amount.)
    r = check(out)
    assert r.truncated and r.last_t is not None and 0.0 < r.last_t <= 0.5
    rep = recover(out, tmp_path / "recovered.mcap")
    assert rep.messages == r.messages and check(tmp_path / "recovered.mcap").ok


@pytest.mark.skipif(not hasattr(resource, "prlimit"), reason="needs Linux prlimit")
def test_full_disk_control_continues_and_the_run_says_so(tmp_path, capsys):
    """A 200 kB file-size limit on the writer process only (``prlimit`` on its pid once it has
    started: the control process's shared-memory ring is itself a file the limit would refuse):
    the header, the attachment and the first chunks fit, then a chunk write fails with EFBIG."""
    out = tmp_path / "full.mcap"
    limit = 200_000
    cfg, _ = load_config(DEMO, CHEAP)
    s = Session(cfg, base_dir=DEMO.parent, out=out, fast=True, duration=3.0, progress=False)
    real_open = s._open_recorder

    def open_limited():
        rec = real_open()
        resource.prlimit(rec._proc.pid, resource.RLIMIT_FSIZE, (limit, limit))
        return rec
    s._open_recorder = open_limited
    summary = s.run()
    err = capsys.readouterr().err
    assert summary.exit_code == 1 and summary.fault is None and summary.ticks == 3000
    assert err.count("RECORDER FAILED") == 1 and "File too large" in err and "control continues" in err
    assert "File too large" in summary.recorder_error
    t_fail = float(summary.recorder_error.split("at t=")[1].split(" s")[0])
    assert 0.0 < t_fail < 3.0  # mid-run
    assert out.stat().st_size <= limit
    r = check(out)
    assert r.truncated and r.last_t is not None and r.last_t < t_fail
    rep = recover(out, tmp_path / "recovered.mcap")
    assert rep.messages > 0 and check(tmp_path / "recovered.mcap").ok
    assert max(m["t"] for _, _, m in scan(tmp_path / "recovered.mcap").decoded("/joint_state")) == r.last_t


@pytest.mark.parametrize("mode", ["thread", "inline"])
def test_write_failure_in_thread_and_inline_modes_is_reported(tmp_path, mode):
    """The same policy when the writer runs in this process: a write that raises OSError."""
    from ncic.record.recorder import Recorder

    rec = Recorder(tmp_path / f"{mode}.mcap", mode=mode)
    h = rec.add_topic("/joint_state", {"type": "object"})
    rec.push(h, 0.0, {"t": 0.0})
    if mode == "thread":
        time.sleep(0.05)
    assert rec.failure() is None

    def boom(*_a, **_k):
        raise OSError(28, "No space left on device")
    rec._sink.write = boom
    rec.push(h, 0.001, {"t": 0.001})
    deadline = time.monotonic() + 2.0
    while rec.failure() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert "No space left on device" in rec.failure()
    rec.push(h, 0.002, {"t": 0.002})  # a no-op now, never an exception on the hot path
    stats = rec.close()
    assert "No space left on device" in stats.error
