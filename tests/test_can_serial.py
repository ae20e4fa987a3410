"""Serial paths over ptys: python-can slcan to a simulated Lawicel adapter, ODrive ASCII; and the
drives' own watchdog when the controller process is killed."""

from __future__ import annotations

import itertools
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hal.base import HalError, TorqueCommand
from hal.can.backend import build_can_backend
from hal.can.config import CanBackendConfig
from hal.can.simdrive import SimArm, SimDriveEngine
from hal.can.slcan_sim import SimSlcanAdapter
from hal.can.testarm import planar_chain
from hal.can.units import JointUnits
from hal.sim.plant import ArmPlant

NAMES = ("joint1", "joint2", "joint3")
Q0 = np.array([0.3, -0.4, 0.5])
DT = 0.001
CPR = 2**16 / (2 * np.pi)
ROOT = Path(__file__).resolve().parents[1]
_chan = itertools.count()


def _drives():
    return [{"joint": j, "node_id": i + 1, "counts_per_rad": CPR, "rated_torque": 2.0} for i, j in enumerate(NAMES)]


def _sim_cluster(channel: str, watchdog_cfg: dict):
    """Simulated CiA 402 drives on a virtual channel, separately from any master."""
    cfg = CanBackendConfig.model_validate({"profile": "cia402", "buses": [
        {"interface": "virtual", "channel": channel, "drives": _drives()}], **watchdog_cfg})
    arm = SimArm(ArmPlant(planar_chain(3), Q0), DT, NAMES)
    eng = SimDriveEngine(arm, canopen=True)
    link = eng.add_bus(channel)
    for d in cfg.buses[0].drives:
        eng.add_cia402(link, d.joint, d.node_id, JointUnits.from_drive(d))
    return arm, eng.start()


def _slcan_cfg(device: str, timing: dict | None = None) -> dict:
    return {"profile": "cia402", "timing": {"reply_timeout": 0.1, **(timing or {})}, "buses": [
        {"name": "slcan0", "interface": "slcan", "channel": device, "bitrate": 1_000_000,
         "options": {"sleep_after_open": 0.0}, "drives": _drives()}]}


def test_slcan_over_pty_closed_loop():
    ch = f"slc{next(_chan)}"
    arm, eng = _sim_cluster(ch, {})
    ad = SimSlcanAdapter(ch)
    be = build_can_backend(_slcan_cfg(ad.device), NAMES, DT)
    try:
        be.configure()
        st = be.activate()
        assert ad.bitrate == 1_000_000 and ad.is_open and "S8" in ad.log and "O" in ad.log
        np.testing.assert_allclose(st.q, Q0, atol=0.5 / CPR)
        direct = ArmPlant(planar_chain(3), Q0)
        for _ in range(30):
            st = be.read()
            assert np.all(np.abs(st.q - direct.q) <= 0.5 / CPR + 1e-12)
            tau = np.array([0.4, -0.2, 0.1])  # multiples of the 2 mN·m torque step: exact
            be.write(TorqueCommand(tau))
            direct.step(tau, DT)
        assert np.max(np.abs(direct.q - Q0)) > 1e-3
        assert ad.frames_in > 30 * 4
    finally:
        be.close()
        eng.stop()
        ad.stop()
    assert "C" in ad.log  # python-can closed the channel on shutdown


def _odrive(timing=None):
    cfg = {"profile": "odrive", "simulate": True, "timing": {"reply_timeout": 0.2, **(timing or {})},
           "serial": [{"port": "sim", "drives": [{"joint": j, "node_id": i, "gear_ratio": 2.0}
                                                  for i, j in enumerate(NAMES)]}]}
    return build_can_backend(cfg, NAMES, DT, lambda: ArmPlant(planar_chain(3), Q0))


def test_odrive_over_pty_closed_loop():
    be = _odrive()
    try:
        be.configure()
        st = be.activate()
        assert all(ax.state == 8 and ax.watchdog_enabled for ax in be.sim[0].axes.values())
        direct = ArmPlant(planar_chain(3), Q0)
        tol = 2 * np.pi * 0.5e-9 / 2.0 + 1e-12  # 9 decimals of a motor turn, through 2:1
        for _ in range(50):
            st = be.read()
            assert np.all(np.abs(st.q - direct.q) <= tol)
            tau = 10.0 * (Q0 + 0.1 - st.q) - 0.5 * st.dq
            be.write(TorqueCommand(tau))
            # `c` carries the motor torque with 6 significant digits
            applied = np.array([float(f"{t / 2.0:.6g}") * 2.0 for t in tau])
            direct.step(applied, DT)
        assert np.max(np.abs(direct.q - Q0)) > 1e-3
    finally:
        be.close()


def test_odrive_refuses_closed_loop_and_watchdog():
    be = _odrive({"enable_timeout": 0.1})
    try:
        be.configure()
        be.sim[0].axes[1].refuse_closed_loop = True
        with pytest.raises(HalError, match=r"axis1 \(joint2\) did not enter closed loop"):
            be.activate()
    finally:
        be.close()
    be = _odrive({"watchdog": 0.05, "status_every": 1})
    try:
        be.configure()
        be.activate()
        be.read()
        be.write(TorqueCommand(np.ones(3)))
        time.sleep(0.15)
        assert all(ax.joint_torque() == 0.0 for ax in be.sim[0].axes.values())
        with pytest.raises(HalError, match=r"left closed loop.*watchdog expired"):
            be.read()
    finally:
        be.close()


_MASTER = r"""
import sys, time, json
import numpy as np
from hal.can.backend import build_can_backend
from hal.base import TorqueCommand
cfg = json.loads(sys.argv[1])
be = build_can_backend(cfg, ("joint1", "joint2", "joint3"), 0.001)
be.configure(); be.activate()
k = 0
while True:
    be.read(); be.write(TorqueCommand(np.array([0.5, 0.5, 0.5])))
    k += 1
    if k == 50:
        print("RUNNING", flush=True)
    time.sleep(0.002)
"""


def test_drive_watchdog_when_controller_process_dies():
    """Master in a subprocess over slcan/pty; SIGKILL it; every drive drops torque within its timeout."""
    import json

    watchdog, tolerance = 0.1, 0.1
    ch = f"kill{next(_chan)}"
    arm, eng = _sim_cluster(ch, {})
    ad = SimSlcanAdapter(ch)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-c", _MASTER, json.dumps(_slcan_cfg(ad.device, {"watchdog": watchdog}))],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)
    try:
        line = proc.stdout.readline()
        assert line.strip() == "RUNNING", proc.stderr.read() if proc.poll() is not None else line
        assert all(abs(d.joint_torque() - 0.5) < 2e-3 for d in arm.drives)
        proc.send_signal(signal.SIGKILL)
        t_kill = time.monotonic()
        proc.wait(5)
        while any(d.joint_torque() != 0.0 for d in arm.drives) and time.monotonic() - t_kill < 2.0:
            time.sleep(0.001)
        elapsed = time.monotonic() - t_kill
        assert all(d.joint_torque() == 0.0 for d in arm.drives)
        assert all(d.state == "FAULT" and d.error_code == 0x8250 for d in arm.drives)
        assert elapsed <= watchdog + tolerance, elapsed
    finally:
        if proc.poll() is None:
            proc.kill()
        eng.stop()
        ad.stop()
