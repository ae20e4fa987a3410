"""The daemon's runtime contract (issue 4, items 4, 7, 8): faults injected through the real
run loop (``ncic.cli.main`` / :meth:`ncic.runner.Session.run`), safe stop, watchdog, overruns,
signals, status output. Reactions are read back from the MCAP ``/events`` topic.

The injecting backend wraps the real simulated arm (:class:`hal.sim.backend.SimBackend`) and
records every torque it is sent, so "no torque computed from NaN reaches the drives" is
asserted on what the backend actually received.
"""

from __future__ import annotations

import dataclasses
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from hal.base import Backend, JointState, ObjectReading, TorqueCommand
from hal.registry import BACKENDS, BackendContext
from hal.sim.backend import _make_sim
from hal.sim.config import SimCfg
from ncic.cli import main
from ncic.config import load_config
from ncic.controller import Controller
from ncic.logs.reader import scan
from ncic.runner import Session

GOOD = Path(__file__).resolve().parent / "bad_configs" / "assets" / "good.yaml"


# --- a fault-injecting backend around the real simulator ------------------------------------
class InjectingBackend(Backend):
    """Delegates to a SimBackend; optionally puts NaN into ``q[joint]`` from write ``nan_at``
    on; logs every command, every read state and the lifecycle calls."""

    def __init__(self, inner, nan_at: int | None = None, joint: int = 1) -> None:
        super().__init__()
        self.inner, self.nan_at, self.joint = inner, nan_at, joint
        self.cfg = inner.cfg
        self.joint_names = inner.joint_names
        self.writes: list[np.ndarray] = []
        self.states: list[JointState] = []
        self.calls: list[tuple[str, int]] = []

    def _on_configure(self) -> None:
        self.inner._on_configure()

    def _on_activate(self) -> None:
        self.calls.append(("activate", len(self.writes)))
        self.inner._on_activate()

    def _on_read(self) -> JointState:
        s = self.inner._on_read()
        if self.nan_at is not None and len(self.writes) >= self.nan_at:
            s.q[self.joint] = np.nan
        self.states.append(s)
        return s

    def _on_read_objects(self) -> ObjectReading:
        return self.inner._on_read_objects()

    def _on_write(self, cmd: TorqueCommand) -> None:
        self.writes.append(np.array(cmd.tau, dtype=float))
        self.inner._on_write(cmd)

    def _on_deactivate(self) -> None:
        self.calls.append(("deactivate", len(self.writes)))
        self.inner._on_deactivate()

    def _on_emergency_stop(self) -> None:
        self.calls.append(("emergency_stop", len(self.writes)))
        self.inner._on_deactivate()

    def contact_force(self):
        return self.inner.contact_force()


@pytest.fixture
def inject(monkeypatch):
    """Register ``backend: {kind: test-inject}``; set ``params`` before the run, read
    ``made[0]`` (the backend) after it."""
    params: dict = {}
    made: list[InjectingBackend] = []

    def factory(ctx: BackendContext) -> Backend:
        sim_section = SimCfg.model_validate(params.get("sim", {}))  # the wrapped simulator's own section
        be = InjectingBackend(_make_sim(dataclasses.replace(ctx, section=sim_section)),
                              params.get("nan_at"), params.get("joint", 1))
        made.append(be)
        return be

    monkeypatch.setitem(BACKENDS.entries, "test-inject", factory)
    return params, made


def _events(path: Path) -> list[dict]:
    return [m for _, _, m in scan(path).decoded("/events")]


def _topic(path: Path, topic: str) -> list[dict]:
    return [m for _, _, m in scan(path).decoded(topic)]


def _session(tmp_path: Path, *sets: str, fast: bool = True, duration: float | None = None, observer=None):
    cfg, _ = load_config(GOOD, list(sets))
    return Session(cfg, out=tmp_path / "run.mcap", fast=fast, duration=duration, progress=False,
                   base_dir=GOOD.parent, observer=observer)


def _step_patch(monkeypatch, fn):
    """Wrap Controller.step: ``fn(n, result) -> result`` with n the call count (0-based)."""
    real = Controller.step
    count = {"n": 0}

    def step(self, state, objects, fade=1.0):  # the fade is an input of each step (issue 10)
        n = count["n"]
        count["n"] += 1
        return fn(n, real(self, state, objects, fade))

    monkeypatch.setattr(Controller, "step", step)
    return count


# --- safe stop after a fault: NaN in the state -------------------------------------------
def test_nan_in_state_safe_stop_through_the_cli(tmp_path, inject, capsys):
    """NaN in q[j2] from tick 30: fault naming j2, zero task torque + joint damping −b·q̇ for
    safety.safe_stop_s, then the drives are disabled; the reason is printed and on /events with
    the flight recorder; exit code 1."""
    params, made = inject
    params["nan_at"] = 30
    out = tmp_path / "nan.mcap"
    b, T, rate = 3.0, 0.05, 1000.0
    rc = main(["run", str(GOOD), "--fast", "--quiet", "--duration", "0.3", "--out", str(out),
               "--set", "backend={kind: test-inject}", "--set", "controller.estimator.objects=exact",
               "--set", f"safety.safe_stop_s={T}", "--set", f"safety.safe_stop_damping={b}"])
    cap = capsys.readouterr()
    assert rc == 1
    assert re.search(r"FAULT \(nan\) at t=0\.0300 s: joint j2 q is nan", cap.err)
    assert "safe stop after fault — FAULT: nan: joint j2" in cap.out
    be = made[0]
    W = np.array(be.writes)
    assert np.isfinite(W).all(), "a non-finite torque reached the backend"
    # ticks 0..29 are control; from 30 on the safe stop: tau = clip(-b dq) of that tick's state
    stop_writes = W[30:]
    dq = np.array([s.dq for s in be.states[31:31 + len(stop_writes)]])  # states[0]: activate()'s read
    np.testing.assert_allclose(stop_writes, -b * dq, rtol=0, atol=1e-12)
    assert np.abs(dq).max() > 1e-3  # the arm was moving: the damping torque is not trivially 0
    n_stop = len(stop_writes)
    assert n_stop in (int(T * rate) + 1, int(T * rate) + 2)  # t_trigger .. t_trigger + safe_stop_s
    assert be.calls[-1] == ("deactivate", len(W)) and be.calls.count(("deactivate", len(W))) == 1
    ev = _events(out)
    kinds = [e["kind"] for e in ev]
    assert kinds == ["start", "fault", "disabled", "stop"]
    fault = ev[1]
    assert fault["kind"] == "fault" and fault["data"]["kind"] == "nan"
    assert fault["t"] == pytest.approx(0.030) and "j2" in fault["reason"]
    fr = fault["data"]["flight_recorder"]
    assert len(fr["t"]) == 30 and fr["t"][-1] == pytest.approx(0.029)  # the ticks before the fault
    np.testing.assert_allclose(np.array(fr["tau"]), W[:30], atol=1e-12)
    assert ev[2]["t"] == pytest.approx(0.030 + (n_stop - 1) / rate)
    assert ev[2]["t"] - fault["t"] >= T - 1e-9
    assert ev[3]["reason"] == "safe stop after fault" and ev[3]["data"]["fault"].startswith("nan: joint j2")
    js = _topic(out, "/joint_state")
    assert len(js) == len(W)  # every tick, the stopping ones included
    np.testing.assert_allclose([m["torque"] for m in js], W, atol=1e-12)


# --- NaN out of the law ---------------------------------------------------------------------
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_law_output_never_reaches_the_backend(tmp_path, inject, monkeypatch, bad):
    params, made = inject

    def poison(n, cmd):
        return TorqueCommand(np.full_like(cmd.tau, bad)) if n == 40 else cmd

    _step_patch(monkeypatch, poison)
    s = _session(tmp_path, "backend={kind: test-inject}", "safety.safe_stop_s=0.02", duration=0.2)
    summary = s.run()
    W = np.array(made[0].writes)
    assert np.isfinite(W).all()
    assert summary.exit_code == 1 and summary.fault.startswith("nan: joint j1 tau is")
    assert np.abs(W[:40]).max() > 0.1  # the law was commanding torque before the fault
    np.testing.assert_allclose(W[40], -2.0 * made[0].states[41].dq, atol=1e-12)  # the stop torque
    ev = _events(tmp_path / "run.mcap")
    assert [e["data"]["kind"] for e in ev if e["kind"] == "fault"] == ["nan"]


def test_law_exception_is_a_fault_not_a_traceback(tmp_path, inject, monkeypatch):
    params, made = inject

    def boom(n, cmd):
        if n == 10:
            raise np.linalg.LinAlgError("Singular matrix")
        return cmd

    _step_patch(monkeypatch, boom)
    summary = _session(tmp_path, "backend={kind: test-inject}", "safety.safe_stop_s=0.01", duration=0.1).run()
    assert summary.exit_code == 1 and summary.fault == "law: control law failed: Singular matrix"
    assert len(made[0].writes) >= 11


# --- stall: the watchdog ---------------------------------------------------------------------
def test_stalled_loop_fires_the_watchdog_and_estops_the_hal(tmp_path, inject, monkeypatch):
    """A tick that blocks 0.4 s (80 periods at 200 Hz) with loop.watchdog_periods = 10: the
    watchdog emergency-stops the HAL during the stall; the next write is refused; exit 1."""
    params, made = inject

    def stall(n, cmd):
        if n == 20:
            time.sleep(0.4)
        return cmd

    _step_patch(monkeypatch, stall)
    s = _session(tmp_path, "backend={kind: test-inject}", "loop.rate_hz=200", "loop.watchdog_periods=10",
                 fast=False, duration=2.0)
    t0 = time.monotonic()
    summary = s.run()
    assert time.monotonic() - t0 < 1.9  # the run ended at the stall, not at the duration
    be = made[0]
    assert summary.exit_code == 1
    assert summary.fault.startswith("stall: watchdog: no loop tick for")
    assert summary.stop_reason == "watchdog"
    assert ("emergency_stop", 20) in be.calls  # during the blocked tick 20, before its write
    assert len(be.writes) == 20  # the write after the stall was refused
    assert be.estop_reason.startswith("watchdog: no loop tick")
    ms = float(re.search(r"no loop tick for ([\d.]+) ms", summary.fault).group(1))
    assert 50.0 <= ms < 400.0  # limit 10 periods = 50 ms; detected before the stall ended
    ev = _events(tmp_path / "run.mcap")
    faults = [e for e in ev if e["kind"] == "fault"]
    assert len(faults) == 1 and faults[0]["data"]["kind"] == "stall"
    assert len(faults[0]["data"]["flight_recorder"]["t"]) == 20


# --- overrun storm ---------------------------------------------------------------------------
def test_overrun_storm_stops_safely(tmp_path, inject, monkeypatch):
    """Every tick from 10 on takes 8 ms at a 5 ms period: after loop.max_consecutive_overruns
    = 5 the run stops with an overrun fault and still runs the safe stop (damping), then
    disables; exit 1."""
    params, made = inject

    def slow(n, cmd):
        if n >= 10:
            time.sleep(0.008)
        return cmd

    count = _step_patch(monkeypatch, slow)
    # the watchdog at 50 periods (250 ms): the safe stop's loop pass must not begin with a full gc
    # pass over the process's heap (FixedRateLoop.run(collect=False)); in an xdist worker that heap
    # is the whole suite's, and the pass took 285-294 ms on a loaded 2-core machine — the watchdog
    # then e-stopped the safe stop (the failure this test showed before the fix)
    s = _session(tmp_path, "backend={kind: test-inject}", "loop.rate_hz=200", "loop.max_consecutive_overruns=5",
                 "safety.safe_stop_s=0.1", "loop.watchdog_periods=50", fast=False, duration=5.0)
    summary = s.run()
    be = made[0]
    assert summary.exit_code == 1 and summary.fault.startswith("overrun: 5 consecutive overruns")
    assert count["n"] == 15  # 10 on time + 5 overrunning ticks, then no more control law
    W = np.array(be.writes)
    n_stop = len(W) - 15
    assert n_stop in (21, 22)  # safe_stop_s 0.1 s at 200 Hz
    dq = np.array([st.dq for st in be.states[16:]])
    np.testing.assert_allclose(W[15:], -2.0 * dq, atol=1e-12)
    assert be.calls[-1] == ("deactivate", len(W))
    kinds = [e["kind"] for e in _events(tmp_path / "run.mcap")]
    assert kinds == ["start", "fault", "disabled", "stop"]


# --- sensor dropout --------------------------------------------------------------------------
def test_camera_dropout_fades_the_virtual_force(tmp_path):
    """The camera loses the object at t = 0.1 s for good: the force is held for
    safety.object_timeout_s, then ramps to 0 over safety.fade_s (ObjectFade) — no jump."""
    rows = []
    timeout, fade_s, dt = 0.05, 0.1, 1e-3

    def obs(state, objects, out):
        rows.append((state.t, s.controller.fade, float(np.linalg.norm(out.forces3[0])), objects.stamp))

    s = _session(tmp_path, "backend={kind: sim, camera: {dropouts: [[0.1, 10.0]]}}",
                 "controller.estimator.objects=fir", f"safety.object_timeout_s={timeout}",
                 f"safety.fade_s={fade_s}", duration=0.4, observer=obs)
    summary = s.run()
    assert summary.exit_code == 0
    t, fade, F, stamp = (np.array(c) for c in zip(*rows))
    before = t < 0.1
    assert np.all(fade[before] == 1.0)
    F0 = F[before][-1]
    assert F0 > 1.0  # a real force to fade
    last_stamp = stamp[before][-1]
    assert np.all(stamp[~before] == last_stamp)  # the last frame is held
    expected = np.clip(1.0 - (t - last_stamp - timeout) / fade_s, 0.0, 1.0)
    np.testing.assert_allclose(fade, expected, atol=1e-9)
    assert np.max(np.abs(np.diff(fade))) <= dt / fade_s + 1e-9
    # the force follows the fade: never a step larger than the ramp allows (plus the slow motion)
    late = t[1:] > 0.09  # (the FIR estimator's start-up transient is before)
    assert np.max(np.abs(np.diff(F))[late]) <= 1.5 * F0 * dt / fade_s
    assert np.all(F[t >= last_stamp + timeout + fade_s + 1e-9] == 0.0)
    assert F[(t > 0.1) & (t < last_stamp + timeout)].min() > 0.5 * F0  # held while fresh enough


# --- torque saturation -----------------------------------------------------------------------
def test_low_tau_max_saturates_and_is_flagged(tmp_path, inject):
    params, made = inject
    summary = _session(tmp_path, "backend={kind: test-inject}", duration=0.15).run()
    free_peak = np.abs(np.array(made[0].writes)).max()
    lim = 0.25 * free_peak
    assert free_peak > 1.0
    out2 = tmp_path / "sat"
    out2.mkdir()
    s = _session(out2, "backend={kind: test-inject}", f"safety.tau_max=[{lim}, {lim}, {lim}, {lim}]",
                 duration=0.15)
    summary = s.run()
    assert summary.exit_code == 0
    W = np.array(made[1].writes)
    assert np.abs(W).max() <= lim * (1 + 1e-12)
    assert np.isclose(np.abs(W).max(), lim)
    js = _topic(out2 / "run.mcap", "/joint_state")
    sat = np.array([m["saturated"] for m in js])
    tau = np.array([m["torque"] for m in js])
    assert sat.any()
    np.testing.assert_array_equal(sat, np.isclose(np.abs(tau), lim, rtol=0, atol=1e-12))


# --- joint limit ---------------------------------------------------------------------------
def test_joint_limit_violation_faults_naming_the_joint(tmp_path, inject, capsys):
    """safety.q_lower/q_upper override the URDF: a band of ±0.005 rad around j3's start; the
    virtual force moves the arm out of it ⇒ a joint_limit fault naming j3, safe stop, exit 1."""
    params, made = inject
    q3 = -np.pi / 4
    s = _session(tmp_path, "backend={kind: test-inject}", "safety.soft_zone=0",
                 f"safety.q_lower=[-6, -6, {q3 - 0.005}, -6]", f"safety.q_upper=[6, 6, {q3 + 0.005}, 6]",
                 "safety.safe_stop_s=0.02", duration=0.5)
    np.testing.assert_allclose(s.limits.q_lower[2], q3 - 0.005)
    summary = s.run()
    assert summary.exit_code == 1
    assert re.match(r"joint_limit: joint j3 position -0\.79\d\d rad beyond hard limit -0\.79\d\d", summary.fault)
    be = made[0]
    k = next(i for i, st in enumerate(be.states) if abs(st.q[2] - q3) > 0.005)
    ev = [e for e in _events(tmp_path / "run.mcap") if e["kind"] == "fault"]
    assert len(ev) == 1 and ev[0]["t"] == pytest.approx(be.states[k].t)
    assert "FAULT (joint_limit)" in capsys.readouterr().err


# --- daemon behaviour: signals, status ------------------------------------------------------
def _ncic() -> list[str]:
    exe = Path(sys.executable).with_name("ncic")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "ncic"]


def _start(tmp_path: Path, *extra: str) -> tuple[subprocess.Popen, list[str], threading.Event]:
    p = subprocess.Popen(_ncic() + ["run", str(GOOD), "--duration", "20", "--out", str(tmp_path / "sig.mcap"),
                                    "--set", "loop.rate_hz=200", *extra],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    err: list[str] = []
    status = threading.Event()

    def pump():
        for line in p.stderr:
            err.append(line)
            if re.match(r"t=\s*[\d.]+ s\s+rate\s+[\d.]+ Hz", line):
                status.set()

    threading.Thread(target=pump, daemon=True).start()
    return p, err, status


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_stops_cleanly_and_the_log_is_complete(tmp_path, sig):
    p, err, status = _start(tmp_path)
    try:
        assert status.wait(30), "no status line on stderr within 30 s: " + "".join(err)
        time.sleep(0.3)
        p.send_signal(sig)
        out, _ = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, "".join(err)
    name = signal.Signals(sig).name
    assert f"ncic run: stopped by {name}" in out
    ticks = int(re.search(r"controller time, (\d+) ticks", out).group(1))
    sim_t = float(re.search(r"duration\s+([\d.]+) s controller time", out).group(1))
    log = scan(tmp_path / "sig.mcap")
    assert log.footer and log.summary  # closed properly
    js = [m for _, _, m in log.decoded("/joint_state")]
    assert len(js) == ticks and ticks > 120  # every tick up to the stop: control + 100 safe-stop ticks
    np.testing.assert_allclose([m["t"] for m in js], np.arange(ticks) / 200.0, atol=1e-9)
    assert sim_t == pytest.approx(ticks / 200.0, abs=1e-3)
    ev = [m for _, _, m in log.decoded("/events")]
    stop = [e for e in ev if e["kind"] == "stop"]
    assert stop[0]["reason"] == f"stopped by {name}"
    assert [e["kind"] for e in ev] == ["start", "stop", "disabled", "stop"]
    # the safe stop after the signal lasted safety.safe_stop_s (default 0.5 s)
    assert ev[2]["t"] - ev[1]["t"] == pytest.approx(0.5, abs=0.011)
    assert sum(bool(re.match(r"t=\s*[\d.]+ s\s+rate", ln)) for ln in err) >= 1


def test_second_sigint_stops_at_once(tmp_path):
    """The second signal does not wait for the (here 10 s) safe stop: the HAL is
    emergency-stopped, the log still closes, exit code 130 = 128 + SIGINT."""
    p, err, status = _start(tmp_path, "--set", "safety.safe_stop_s=10")
    try:
        assert status.wait(30), "".join(err)
        p.send_signal(signal.SIGINT)
        time.sleep(0.3)
        t0 = time.monotonic()
        p.send_signal(signal.SIGINT)
        out, _ = p.communicate(timeout=30)
        took = time.monotonic() - t0
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, "".join(err)
    assert took < 5.0
    log = scan(tmp_path / "sig.mcap")
    assert log.footer
    ev = [m for _, _, m in log.decoded("/events")]
    assert ev[-1]["kind"] == "stop" and ev[-1]["reason"] == "immediate stop by a second SIGINT"
    assert "disabled" not in [e["kind"] for e in ev]


def test_fast_run_shows_a_progress_bar(capsys):
    rc = main(["run", str(GOOD), "--fast", "--no-record", "--duration", "0.1"])
    err = capsys.readouterr().err
    assert rc == 0
    bars = re.findall(r"\[([# ]{30})\]\s+([\d.]+)%", err)
    assert bars and bars[-1] == ("#" * 30, "100.0")


@pytest.mark.skipif(not hasattr(os, "kill"), reason="POSIX signals")
def test_quiet_run_prints_no_progress(capsys):
    rc = main(["run", str(GOOD), "--fast", "--no-record", "--quiet", "--duration", "0.05"])
    assert rc == 0 and capsys.readouterr().err == ""
