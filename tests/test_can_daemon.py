"""The CAN backend end to end through the daemon (``ncic run`` / ``ncic check``), simulated drives.

* a full run config with ``backend: {kind: can, profile: cia402, simulate: true}`` runs --fast and paced;
* bad backend keys are exit 2 with the ``backend.`` key path; ``ncic check`` prints each bus's load
  and refuses a bus over the limit; the hardware templates validate;
* the Fig. 17-style DD-robot demo gives the same trajectory on ``backend: can`` and ``backend: sim``
  within the drives' quantisation (torque per mille, encoder counts);
* drive / bus faults injected through ``backend.simulation.faults`` end the run with exit 1, the
  reason on stderr and an ``/events`` fault record in the MCAP.
"""

from __future__ import annotations

import itertools
import time
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
import yaml

from ncic.cli import main
from ncic.logs.reader import scan
from ncic.trace import simulate

ROOT = Path(__file__).resolve().parents[1]
DEMO = str(ROOT / "config" / "demo_can.yaml")
CIA = str(ROOT / "config" / "hardware" / "cia402_arm.yaml")
MIT = str(ROOT / "config" / "hardware" / "mit_dd3.yaml")
_chan = itertools.count()


def _channel() -> list[str]:
    """A fresh virtual channel per run (python-can's virtual channels are process-wide)."""
    return ["--set", f"backend.buses[0].channel=daemon{next(_chan)}"]


def _events(path: Path) -> list[dict]:
    return [m for _, _, m in scan(path).decoded("/events")]


def test_demo_runs_fast_and_paced(tmp_path, capsys):
    out = tmp_path / "demo.mcap"
    assert main(["run", DEMO, "--fast", "--quiet", "--duration", "0.3", "--out", str(out), *_channel()]) == 0
    text = capsys.readouterr().out
    assert "0.300 s controller time, 300 ticks" in text
    # the LED is 0.2 m from the EE, inside the 0.3 m sphere: F_o = Ko (r - d) = 400 * 0.1 = 40 N at t = 0
    assert "peak |F_o| [N]   ee 40.00" in text
    kinds = [e["kind"] for e in _events(out)]
    assert kinds[0] == "start" and kinds[-1] == "stop" and "fault" not in kinds
    # paced: wall clock >= controller time (250 Hz so that the in-process simulated drives keep up)
    t0 = time.monotonic()
    rc = main(["run", DEMO, "--quiet", "--no-record", "--duration", "0.25", "--set", "loop.rate_hz=250",
               "--set", "loop.max_consecutive_overruns=1000", *_channel()])
    wall = time.monotonic() - t0
    assert rc == 0 and "ncic run: duration" in capsys.readouterr().out
    assert wall >= 0.95 * 0.25  # paced by the wall clock, unlike --fast


@pytest.mark.parametrize("sets, message", [
    (["backend.buses[0].bitrate=-5"], "backend.buses[0].bitrate: must be > 0"),
    (["backend.buses[0].baud=1"], "backend.buses[0].baud: unknown key"),
    (["backend.bogus=1"], "backend.bogus: unknown key"),
    (["backend.buses[0].drives[1].rated_torque=null"], "backend.buses[0].drives[1].rated_torque: required"),
    (["backend.buses[0].drives[2].joint=elbow"], "backend.buses: the drives' joints"),
    (["backend.kind=serial"], "backend.kind: profile cia402 runs with kind 'can'"),
    (["backend.buses[0].interface=socketcan"], "backend.buses[0].interface: simulate: true needs"),
    (["backend.simulation.faults=[{kind: mute, joint: j9}]"], "backend.simulation.faults[0].joint: no drive"),
    (["controller.acceleration=ideal"], "controller.acceleration: 'ideal' needs a simulated backend"),
])
def test_bad_backend_keys_exit_2(capsys, sets, message):
    args = [a for s in sets for a in ("--set", s)]
    assert main(["check", DEMO, *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err


def test_check_prints_bus_load_and_refuses_over_limit(capsys):
    """Classic CAN, worst-case stuffing (hal/can/busload.py): SYNC 55 bits, RPDO 4 B 95, TPDO 8 B 135,
    TPDO 4 B 95; heartbeats (1 B, 65 bits) per drive per 50 ms. 3 drives at 1 Mbit/s:
    1000 Hz: 55 + 3 (95 + 135 + 95) + 3·65/50 = 1033.9 µs per 1 ms cycle = 103.4 % -> refused;
    500 Hz: (1030 + 3·65/25) µs / 2 ms = 1037.8 / 2000 = 51.9 % -> ok."""
    assert main(["check", DEMO, "--set", "backend.buses[0].fd=false"]) == 2
    err = capsys.readouterr().err
    assert "backend.buses[0]: bus can0 would be 103.4 % loaded at 1000 Hz" in err
    assert main(["check", DEMO, "--set", "backend.buses[0].fd=false", "--set", "loop.rate_hz=500"]) == 0
    out = capsys.readouterr().out
    assert "bus can0: 3 drives, 10 frames, 1038 µs/cycle, load 51.9 % (limit 70 %): ok at 500 Hz" in out
    # per-drive quanta: 2^20 counts/rev -> 2π/2^20 rad; torque step rated/1000
    assert "j1: id 1, gear 1, direction +1; encoder 166886 counts/rad -> 5.99e-06 rad" in out
    assert "torque step 0.05 N m (rated 50 N m" in out


@pytest.mark.parametrize("path, loads", [(CIA, ["bus can0: 2 drives", "bus can1: 2 drives"]),
                                         (MIT, ["load 50.0 %", "load 25.0 %"])])
def test_hardware_templates_validate(capsys, path, loads):
    assert main(["check", path]) == 0
    out = capsys.readouterr().out
    assert "hardware" in out and all(s in out for s in loads)


def _demo_raw(**backend) -> dict:
    raw = yaml.safe_load(Path(DEMO).read_text())
    raw["record"] = {"enabled": False}
    raw["backend"]["buses"][0]["channel"] = f"daemon{next(_chan)}"
    raw["backend"].update(backend)
    return raw


@pytest.mark.parametrize("fine", [False, True])
def test_same_result_on_can_and_sim(fine):
    """Item 6: the dd3 demo (measured accelerations, exact drive velocities) on simulated CiA 402
    drives vs the sim backend. Both integrate the same plant with RK4 in lockstep; the difference
    is the drives' quantisation. Rounding each joint torque to the per-mille step s_i gives
    |δτ| ≤ ½‖s‖; against the end-effector stiffness Ke (the sphere's Ko only adds to it) that is
    |δX| ≤ ½‖s‖ / (σ_min(J) Ke) in task space and |δq| ≤ ½‖s‖ / Kj in the null space (the joint
    impedance is the only spring there). Encoder steps (6e-6 rad) are two orders below.
    With 10x finer torque steps the error must fall ~10x (it is the quantisation, nothing else)."""
    duration = 1.5
    raw = _demo_raw()
    if fine:
        for d in raw["backend"]["buses"][0]["drives"]:
            d["rated_torque"] /= 10.0
    tc, sc, sess = simulate(raw, duration=duration)
    sim = _demo_raw()
    sim["backend"] = {"kind": "sim"}
    ts, ss, _ = simulate(sim, duration=duration)
    assert sc.exit_code == ss.exit_code == 0 and tc.t.shape == ts.t.shape
    np.testing.assert_allclose(tc.t, ts.t, atol=1e-12)
    # the scenario itself: the EE backs off along -y to the closed-form rest 0.1 Ko/(Ke + Ko) = 0.05 m
    for tr in (tc, ts):
        assert abs((tr.X[-1, 1] - tr.X[0, 1]) + 0.05) < 1e-3
    steps = np.array([d["rated_torque"] for d in raw["backend"]["buses"][0]["drives"]]) / 1000.0
    m = sess.robot.model
    data = m.createData()
    pin.computeJointJacobians(m, data, tc.q[0])
    pin.updateFramePlacements(m, data)
    J = pin.getFrameJacobian(m, data, m.getFrameId("ee"), pin.LOCAL_WORLD_ALIGNED)[:2]
    half = 0.5 * np.linalg.norm(steps)
    bound_X = half / (np.linalg.svd(J)[1].min() * 400.0)  # Ke = 400 N/m
    bound_q = half / 2.0  # Kj = 2 N m/rad
    err_X = float(np.max(np.linalg.norm(tc.X - ts.X, axis=1)))
    err_q = float(np.max(np.abs(tc.q - ts.q)))
    assert err_X < bound_X and err_q < bound_q, (err_X, bound_X, err_q, bound_q)
    if fine:
        assert err_X < 2e-5 and err_q < 2e-4  # measured 5e-6 m, 5e-5 rad (coarse: 1.1e-4 m, 1.2e-3 rad)
    else:
        assert err_X < 5e-4 and err_q < 5e-3
        assert err_X > 1e-6  # the drives do quantise: not the sim backend in disguise


# (kind, extra --set, stderr pattern, fault time in the MCAP: exact lockstep time or None)
FAULTS = [
    ("{kind: mute, joint: j2, at: 0.05}", [], "drive j2 (node 2): no TPDO for 3 cycles", 0.052),
    ("{kind: fault, joint: j1, at: 0.05, code: 0x2310}", [], "drive j1 (node 1): EMCY 0x2310", 0.05),
    ("{kind: bus_error, at: 0.05}", [], "bus can0: error frame received", 0.05),
    ("{kind: bus_off, at: 0.05}", [], "bus can0: send of 0x80 failed", 0.05),
    ("{kind: refuse_enable, joint: j3}", ["backend.timing.enable_timeout=0.2"],
     "drive j3 (node 3) did not reach OPERATION ENABLED within 0.2 s", 0.0),
    ("{kind: heartbeat_lost, joint: j2, at: 0.02}",
     ["backend.timing.heartbeat_period=0.01", "backend.timing.heartbeat_timeout=0.05"],
     "drive j2 (node 2): heartbeat lost", None),
]


@pytest.mark.parametrize("fault, sets, reason, t_fault", FAULTS, ids=[f[0].split(",")[0][7:] for f in FAULTS])
def test_faults_through_the_daemon(tmp_path, capsys, fault, sets, reason, t_fault):
    out = tmp_path / "fault.mcap"
    args = ["run", DEMO, "--fast", "--quiet", "--duration", "0.5", "--out", str(out), *_channel(),
            "--set", f"backend.simulation.faults=[{fault}]"]
    args += [a for s in sets for a in ("--set", s)]
    assert main(args) == 1
    cap = capsys.readouterr()
    assert f"FAULT (hal): {reason}" in cap.err and "FAULT: hal: " + reason in cap.out
    ev = _events(out)
    faults = [e for e in ev if e["kind"] == "fault"]
    assert len(faults) == 1 and reason in faults[0]["reason"]
    assert ev[-1]["kind"] == "stop" and ev[-1]["reason"] == "hardware fault"
    if t_fault is not None:
        assert faults[0]["t"] == pytest.approx(t_fault, abs=1e-9)
    else:  # heartbeat: wall-clock timeout, so only bounds: after the fault, long before the end
        assert 0.02 < faults[0]["t"] < 0.5


@pytest.mark.parametrize("fault, reason", [
    ("{kind: mute, joint: j3, at: 0.05}", "motor j3 (id 3): no reply for 3 cycles"),
    ("{kind: refuse_enable, joint: j1}", "motor j1 (id 1): no answer to enter-motor-mode"),
    ("{kind: bus_error, bus: can1, at: 0.05}", "bus can1: error frame received"),
])
def test_mit_faults_through_the_daemon(capsys, fault, reason):
    k = next(_chan)
    args = ["run", MIT, "--fast", "--quiet", "--no-record", "--duration", "0.3",
            "--set", "backend.simulate=true", "--set", "backend.timing.reply_timeout=0.05",
            "--set", "backend.timing.enable_timeout=0.2", "--set", "backend.timing.watchdog=0.5",
            "--set", f"backend.simulation.faults=[{fault}]"]
    for b in (0, 1):
        args += ["--set", f"backend.buses[{b}].interface=virtual", "--set", f"backend.buses[{b}].channel=mit{k}_{b}"]
    assert main(args) == 1
    assert f"FAULT (hal): {reason}" in capsys.readouterr().err


def test_nothing_moves_before_every_drive_is_enabled(tmp_path):
    """One drive refuses to enable: the run fails at activation, the arm never advanced (no SYNC
    cycle, no torque), nothing was recorded on /joint_state."""
    from ncic.config import parse
    from ncic.runner import Session

    raw = _demo_raw(simulation={"faults": [{"kind": "refuse_enable", "joint": "j2"}]})
    raw["backend"]["timing"]["enable_timeout"] = 0.2
    out = tmp_path / "refuse.mcap"
    s = Session(parse(raw), fast=True, duration=0.2, progress=False, record=True, out=out)
    summary = s.run()
    assert summary.exit_code == 1 and summary.ticks == 0 and "j2" in summary.fault
    arm = s.backend.arm
    assert arm.cycle == 0 and arm.plant.t == 0.0
    np.testing.assert_array_equal(arm.plant.q, raw["robot"]["q0"])
    np.testing.assert_array_equal(arm.plant.v, 0.0)
    assert all(d.joint_torque() == 0.0 for d in arm.drives)
    assert not list(scan(out).decoded("/joint_state"))


ODRIVE = {"robot": {"name": "dd3", "q0": [-0.56, 1.45, -1.43]},
          "controller": {"acceleration": "measured", "Me": 25, "Be": 200, "Ke": 400,
                         "joint": {"Mj": 0.02, "Bj": 0.9, "Kj": 2.0}},
          "backend": {"kind": "serial", "profile": "odrive", "simulate": True,
                      "timing": {"reply_timeout": 0.05, "watchdog": 0.5, "status_every": 5},
                      "serial": [{"port": "sim", "drives": [{"joint": "j1", "node_id": 0},
                                                            {"joint": "j2", "node_id": 1}]},
                                 {"port": "sim", "drives": [{"joint": "j3", "node_id": 0}]}]},
          "loop": {"rate_hz": 1000, "duration": 0.2}, "record": {"enabled": False}}


@pytest.mark.parametrize("fault, rc, reason", [
    (None, 0, None),
    ("{kind: fault, joint: j3, at: 0.05, code: 0x40}", 1, "odrive axis0 (j3) left closed loop: state 1, error 0x40"),
    ("{kind: mute, joint: j2, at: 0.05}", 1, "odrive axis1 (j2): serial sim: no reply to 'f 1'"),
])
def test_odrive_two_boards_through_the_daemon(tmp_path, capsys, fault, rc, reason):
    cfg = tmp_path / "odrive.yaml"
    cfg.write_text(yaml.safe_dump(ODRIVE))
    args = ["run", str(cfg), "--fast", "--quiet"]
    if fault:
        args += ["--set", f"backend.simulation.faults=[{fault}]"]
    assert main(args) == rc
    cap = capsys.readouterr()
    if reason:
        assert f"FAULT (hal): {reason}" in cap.err, cap.err
    else:
        assert "0.200 s controller time, 200 ticks" in cap.out
