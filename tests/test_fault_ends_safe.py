"""Every fault path ends with the arm at zero torque, read from the simulated drives themselves.

The simulated drives (hal/can/simdrive.py, hal/can/odrive.py) are the "hardware": what ncic prints
is not evidence that torque is off, the drives' own state is. A drive is safe when it applies zero
torque and is not enabled (CiA 402: not OPERATION ENABLED; MIT: out of motor mode; ODrive: IDLE).

Where the master can still reach the drives the runner's emergency stop disables them at once
(target torque 0, shutdown). Where the bus is gone (bus-off) nothing can be sent: each drive then
zeroes its torque by its own command watchdog, at most ``timing.watchdog`` after the last command
it received (+ 0.1 s allowed for the engine thread to notice, which polls every ~1 ms). To see
that, the simulated drives are kept running after the backend closes (real drives outlive their
master); the test stops them itself.
"""

from __future__ import annotations

import itertools
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from hal.can.odrive import AXIS_STATE_IDLE
from hal.can.simdrive import SimCia402Drive, SimMitMotor
from ncic.config import load_config, parse
from ncic.controller import Controller
from ncic.logs.reader import scan
from ncic.runner import Session

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "config" / "demo_can.yaml"
MIT = ROOT / "config" / "hardware" / "mit_dd3.yaml"
_chan = itertools.count()


def drive_safe(d) -> bool:
    """Zero applied torque and not enabled, from the simulated drive's own state."""
    if isinstance(d, SimCia402Drive):
        return d.joint_torque() == 0.0 and d.state != "OPERATION ENABLED"
    if isinstance(d, SimMitMotor):
        return d.joint_torque() == 0.0 and not d.motor_mode
    return d.joint_torque() == 0.0 and d.state == AXIS_STATE_IDLE  # ODrive axis


def keep_drives_alive(be) -> list:
    """Let the simulated drives outlive the backend's close() (as real drives outlive their
    master): returns a list that holds the drive engine(s) once the backend has closed."""
    kept: list = []
    real = be._on_close

    def close() -> None:
        sims, be.sim = be.sim, None
        real()
        kept.append(sims)

    be._on_close = close
    return kept


def stop_kept(kept: list) -> None:
    for sims in kept:
        for s in sims if isinstance(sims, list) else [sims]:
            if s is not None:
                s.stop()


def wait_safe(drives, timeout: float) -> float:
    """Seconds until every drive is safe (polling), or raise after ``timeout``."""
    t0 = time.monotonic()
    while not all(drive_safe(d) for d in drives):
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"drives not safe after {timeout} s: "
                                 + ", ".join(f"{d.joint}: tau {d.joint_torque()}" for d in drives))
        time.sleep(0.001)
    return time.monotonic() - t0


def _session(config: Path, sets: list[str], tmp_path: Path | None = None, fast: bool = True,
             duration: float = 0.5) -> Session:
    cfg, _ = load_config(config, sets)
    out = None if tmp_path is None else tmp_path / "run.mcap"
    return Session(cfg, base_dir=config.parent, out=out, record=out is not None, fast=fast,
                   duration=duration, progress=False)


def _demo_sets(*extra: str) -> list[str]:
    return [f"backend.buses[0].channel=safe{next(_chan)}", *extra]


# (fault, extra sets, what the drives must show; "watchdog" = the bus is gone)
CIA_FAULTS = [
    ("{kind: mute, joint: j2, at: 0.05}", [], "disabled"),
    ("{kind: fault, joint: j1, at: 0.05, code: 0x2310}", [], "disabled"),
    ("{kind: bus_error, at: 0.05}", [], "disabled"),
    ("{kind: bus_off, at: 0.05}", ["backend.timing.watchdog=0.1"], "watchdog"),
    ("{kind: refuse_enable, joint: j3}", ["backend.timing.enable_timeout=0.2"], "disabled"),
    ("{kind: heartbeat_lost, joint: j2, at: 0.02}",
     ["backend.timing.heartbeat_period=0.01", "backend.timing.heartbeat_timeout=0.05"], "disabled"),
]


@pytest.mark.parametrize("fault, sets, how", CIA_FAULTS, ids=[f[0].split(",")[0][7:] for f in CIA_FAULTS])
def test_cia402_fault_ends_with_every_drive_at_zero_torque(tmp_path, capsys, fault, sets, how):
    s = _session(DEMO, _demo_sets(f"backend.simulation.faults=[{fault}]", *sets), tmp_path)
    kept = keep_drives_alive(s.backend)
    try:
        summary = s.run()
        t_end = time.monotonic()
        drives = s.backend.arm.drives
        assert summary.exit_code == 1 and summary.fault.startswith("hal: ")
        err = capsys.readouterr().err
        ev = [m for _, _, m in scan(tmp_path / "run.mcap").decoded("/events") if m["kind"] == "fault"]
        if how == "disabled":
            # the emergency stop reached every drive: safe at once, torque demand zeroed
            assert all(drive_safe(d) for d in drives), [(d.joint, d.state, d.target) for d in drives]
            assert all(d.target == 0 or d.state == "FAULT" for d in drives)
            done = ("activation failed; the drives it had enabled are disabled again"
                    if "refuse_enable" in fault else "drives disabled")
            assert f"emergency stop: {done}" in err
            assert ev[0]["data"]["emergency_stop"] == done
        else:
            # nothing can be sent: the runner says so, and the drives' watchdogs zero the torque
            assert "emergency stop: disable failed: " in err and "own watchdog" in err
            assert ev[0]["data"]["emergency_stop"].startswith("disable failed")
            watchdog = s.cfg.backend.timing.watchdog
            last_rx = max(d.last_rx for d in drives)
            wait_safe(drives, timeout=watchdog + 0.1 - (t_end - last_rx))
            assert all(d.state == "FAULT" and d.error_code == 0x8250 for d in drives)  # RPDO timeout
    finally:
        stop_kept(kept)


MIT_FAULTS = [
    ("{kind: mute, joint: j3, at: 0.05}", "disabled"),
    ("{kind: refuse_enable, joint: j1}", "disabled"),
    ("{kind: bus_error, bus: can1, at: 0.05}", "disabled"),
    ("{kind: bus_off, bus: can0, at: 0.05}", "watchdog"),
]


@pytest.mark.parametrize("fault, how", MIT_FAULTS, ids=[f[0].split(",")[0][7:] for f in MIT_FAULTS])
def test_mit_fault_ends_with_every_motor_out_of_motor_mode(capsys, fault, how):
    k = next(_chan)
    sets = ["backend.simulate=true", "backend.timing.reply_timeout=0.05", "backend.timing.enable_timeout=0.2",
            "backend.timing.watchdog=0.1", f"backend.simulation.faults=[{fault}]"]
    for b in (0, 1):
        sets += [f"backend.buses[{b}].interface=virtual", f"backend.buses[{b}].channel=safe_mit{k}_{b}"]
    s = _session(MIT, sets, duration=0.3)
    kept = keep_drives_alive(s.backend)
    try:
        summary = s.run()
        t_end = time.monotonic()
        assert summary.exit_code == 1
        motors = s.backend.arm.drives
        err = capsys.readouterr().err
        if how == "disabled":
            # MIT frames are fire-and-forget (no SDO round trip): the zero command and "exit motor
            # mode" may still be in flight on the virtual bus when run() returns — a few ms at most
            wait_safe(motors, timeout=0.05)
            # the last feed-forward torque received is 0 within half a 12-bit step of ±t_max
            assert all(abs(m.cmd[4]) <= m.lim.t_max / 4095 + 1e-12 for m in motors)
        else:  # can0 gone: its motors by their watchdog, can1's disabled by the master
            assert "disable failed" in err
            wait_safe(motors, timeout=0.1 + 0.1 - (t_end - max(m.last_rx for m in motors)))
    finally:
        stop_kept(kept)


ODRIVE = {"robot": {"name": "dd3", "q0": [-0.56, 1.45, -1.43]},
          "controller": {"acceleration": "measured", "Me": 25, "Be": 200, "Ke": 400,
                         "joint": {"Mj": 0.02, "Bj": 0.9, "Kj": 2.0}},
          "backend": {"kind": "serial", "profile": "odrive", "simulate": True,
                      "timing": {"reply_timeout": 0.05, "watchdog": 0.5, "status_every": 5},
                      "serial": [{"port": "sim", "drives": [{"joint": "j1", "node_id": 0},
                                                            {"joint": "j2", "node_id": 1}]},
                                 {"port": "sim", "drives": [{"joint": "j3", "node_id": 0}]}]},
          "loop": {"rate_hz": 1000, "duration": 0.2}, "record": {"enabled": False}}


@pytest.mark.parametrize("fault", ["{kind: fault, joint: j3, at: 0.05, code: 0x40}",
                                   "{kind: mute, joint: j2, at: 0.05}"])
def test_odrive_fault_ends_with_every_axis_idle(tmp_path, fault):
    cfg = tmp_path / "odrive.yaml"
    cfg.write_text(yaml.safe_dump(ODRIVE))
    s = _session(cfg, [f"backend.simulation.faults=[{fault}]"], duration=0.2)
    kept = keep_drives_alive(s.backend)
    try:
        assert s.run().exit_code == 1
        axes = s.backend.arm.drives
        wait_safe(axes, timeout=0.05)  # "c <axis> 0" and the IDLE request are lines in flight on the pty
        assert all(a.torque == 0.0 for a in axes if not a.error)  # the master's "c <axis> 0" arrived
    finally:
        stop_kept(kept)


def _nan_at(monkeypatch, n_bad: int) -> None:
    """The control law returns NaN torque from its ``n_bad``-th call on."""
    real = Controller.step
    count = {"n": 0}

    def step(self, state, objects, fade=1.0):
        cmd = real(self, state, objects, fade)
        count["n"] += 1
        if count["n"] > n_bad:
            cmd.tau = np.full_like(cmd.tau, np.nan)
        return cmd

    monkeypatch.setattr(Controller, "step", step)


def test_nan_torque_safe_stop_ends_with_drives_disabled(tmp_path, monkeypatch, capsys):
    """NaN from the law: the safety layer refuses it, the safe stop (damping) runs for
    safe_stop_s, then the drives are disabled — no NaN ever reached a drive."""
    _nan_at(monkeypatch, 50)
    s = _session(DEMO, _demo_sets("safety.safe_stop_s=0.05"), tmp_path)
    targets: list = []
    kept = keep_drives_alive(s.backend)
    try:
        be = s.backend
        real_write = be._on_write
        be._on_write = lambda cmd: (targets.append(np.array(cmd.tau)), real_write(cmd))[1]
        summary = s.run()
        assert summary.exit_code == 1 and summary.fault.startswith("nan: ")
        assert np.isfinite(np.array(targets)).all()
        assert all(drive_safe(d) and d.target == 0 for d in be.arm.drives)
        kinds = [m["kind"] for _, _, m in scan(tmp_path / "run.mcap").decoded("/events")]
        assert kinds == ["start", "fault", "disabled", "stop"]
    finally:
        stop_kept(kept)


def test_safe_stop_that_fails_still_ends_at_zero_torque(tmp_path, monkeypatch, capsys):
    """NaN at t = 0.05 s starts a 0.3 s safe stop; the bus goes off at 0.1 s, in the middle of
    it: the stop cannot continue, the runner emergency-stops (and says it could not reach the
    drives), and every drive zeroes its torque by its own watchdog."""
    _nan_at(monkeypatch, 50)
    s = _session(DEMO, _demo_sets("safety.safe_stop_s=0.3", "backend.timing.watchdog=0.1",
                                  "backend.simulation.faults=[{kind: bus_off, at: 0.1}]"), tmp_path)
    kept = keep_drives_alive(s.backend)
    try:
        summary = s.run()
        t_end = time.monotonic()
        assert summary.exit_code == 1 and summary.fault.startswith("nan: ")
        err = capsys.readouterr().err
        assert "HAL fault during the safe stop: bus can0: send of 0x80 failed" in err
        assert "emergency stop: disable failed" in err
        drives = s.backend.arm.drives
        wait_safe(drives, timeout=0.1 + 0.1 - (t_end - max(d.last_rx for d in drives)))
        ev = [m for _, _, m in scan(tmp_path / "run.mcap").decoded("/events")]
        assert [e["kind"] for e in ev] == ["start", "fault", "emergency_stop", "stop"]
        assert ev[2]["t"] == pytest.approx(0.1, abs=2e-3)
    finally:
        stop_kept(kept)


def test_watchdog_on_a_stalled_loop_disables_the_can_drives(monkeypatch, capsys):
    """A paced run on simulated CiA 402 drives; the control law blocks 0.5 s at tick 30. The
    watchdog thread (loop.watchdog_periods = 20 → 80 ms at 250 Hz) disables the drives while the
    loop is stuck — before the drives' own 0.5 s watchdog could — and the run ends with a stall."""
    real = Controller.step
    count = {"n": 0, "stall_t0": None}

    def step(self, state, objects, fade=1.0):
        count["n"] += 1
        if count["n"] == 30:
            count["stall_t0"] = time.monotonic()
            time.sleep(0.5)
        return real(self, state, objects, fade)

    monkeypatch.setattr(Controller, "step", step)
    s = _session(DEMO, _demo_sets("loop.rate_hz=250", "loop.watchdog_periods=20",
                                  "loop.max_consecutive_overruns=1000"), fast=False, duration=1.0)
    kept = keep_drives_alive(s.backend)
    seen: dict = {}
    be = s.backend
    real_estop = be._on_emergency_stop

    def estop():  # the drives' state right after the watchdog's stop, while the loop still sleeps
        real_estop()
        if "t" not in seen:
            seen["t"] = time.monotonic() - count["stall_t0"]
            seen["safe"] = [drive_safe(d) and d.target == 0 for d in be.arm.drives]

    be._on_emergency_stop = estop
    try:
        summary = s.run()
        assert summary.exit_code == 1 and summary.fault.startswith("stall: watchdog")
        assert seen["safe"] == [True, True, True]
        assert 0.08 <= seen["t"] < 0.5  # limit 20 periods = 80 ms, inside the stall
        assert not any(d.state == "FAULT" for d in be.arm.drives)  # disabled by the master, not timed out
        assert all(drive_safe(d) for d in be.arm.drives)
    finally:
        stop_kept(kept)


def test_refused_activation_leaves_no_drive_enabled():
    """One drive of three refuses to enable: those enabled before it are disabled again by the
    failed activate() (hal.base.Backend.activate), not left enabled at zero torque."""
    raw = yaml.safe_load(DEMO.read_text())
    raw["record"] = {"enabled": False}
    raw["backend"]["buses"][0]["channel"] = f"safe{next(_chan)}"
    raw["backend"]["timing"]["enable_timeout"] = 0.2
    raw["backend"]["simulation"] = {"faults": [{"kind": "refuse_enable", "joint": "j3"}]}
    s = Session(parse(raw), fast=True, duration=0.1, progress=False, record=False)
    kept = keep_drives_alive(s.backend)
    try:
        assert s.run().exit_code == 1
        assert [d.state for d in s.backend.arm.drives] == ["READY TO SWITCH ON"] * 3
        assert all(drive_safe(d) for d in s.backend.arm.drives)
    finally:
        stop_kept(kept)
