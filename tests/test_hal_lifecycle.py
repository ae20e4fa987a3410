"""The HAL lifecycle contract (issue 4, item 2; issue 15, item 3) on every backend.

configure → activate (returns the measured state) → read/write → deactivate → close, enforced
by :class:`hal.base.Backend`; an emergency stop from any thread latches and refuses every later
write; the controller starts bumpless from the state ``activate`` returns.

:func:`test_contract_on_every_backend` runs the same contract, through the backend registry, on
the simulator, on simulated CiA 402 and MIT drives (python-can's ``virtual`` bus), on simulated
ODrive boards (a pty) and on the replay backend: double activation and writes before activation
are refused, a non-finite torque is refused before it reaches a drive, and an emergency stop
leaves every simulated drive applying zero torque.
"""

from __future__ import annotations

import itertools
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from hal.base import Backend, HalError, JointState, Lifecycle, LifecycleError, ObjectReading, TorqueCommand
from hal.can.config import CanBackendConfig
from hal.can.testarm import planar_chain
from hal.registry import BackendContext, create_backend
from hal.replay import RecordedObjects, ReplayCfg
from hal.sim.config import SimCfg
from ncic.config import load_config
from ncic.controller import Controller, controller_model
from ncic.runner import backend_context, load_robot_for

GOOD = Path(__file__).resolve().parent / "bad_configs" / "assets" / "good.yaml"
Q0 = np.array([np.pi / 2, -np.pi / 4, -np.pi / 4, -np.pi / 4])


def _setup(*sets: str, objects: bool = False):
    extra = [] if objects else ["objects=[]"]
    cfg, _ = load_config(GOOD, [*extra, *sets])
    robot = load_robot_for(cfg, GOOD.parent)
    be = create_backend(backend_context(cfg, robot, 1.0 / cfg.loop.rate_hz))
    return cfg, robot, be


def test_write_or_read_before_the_lifecycle_allows_it_raises():
    _, _, be = _setup()
    assert be.lifecycle is Lifecycle.UNCONFIGURED
    with pytest.raises(LifecycleError):
        be.read()
    with pytest.raises(LifecycleError):
        be.write(TorqueCommand(np.zeros(4)))
    with pytest.raises(LifecycleError):
        be.activate()  # activate needs configure first
    be.configure()
    with pytest.raises(LifecycleError):
        be.configure()  # twice
    with pytest.raises(LifecycleError, match="activate first"):
        be.write(TorqueCommand(np.zeros(4)))  # configured but not active: nothing may move
    q_before = be.plant.q.copy()
    be.activate()
    be.write(TorqueCommand(np.zeros(4)))
    be.deactivate()
    with pytest.raises(LifecycleError):
        be.write(TorqueCommand(np.ones(4)))
    assert be.plant.t == pytest.approx(1e-3)  # exactly one accepted write = one period
    np.testing.assert_allclose(be.plant.q, q_before, atol=1e-12)  # zero torque at rest: still
    be.close()


def test_activate_returns_the_measured_state():
    _, _, be = _setup()
    be.configure()
    s = be.activate()
    assert be.lifecycle is Lifecycle.ACTIVE
    assert s.t == 0.0
    np.testing.assert_allclose(s.q, Q0, atol=1e-15)
    np.testing.assert_array_equal(s.dq, np.zeros(4))
    np.testing.assert_array_equal(s.tau, np.zeros(4))
    be.close()


def _first_command(*sets: str):
    cfg, robot, be = _setup(*sets)
    ctrl = Controller(cfg, robot)
    be.configure()
    first = be.activate()
    ctrl.start(first, be.read_objects())
    cmd = ctrl.step(be.read(), be.read_objects())
    be.close()
    return cfg, robot, ctrl, first, cmd


def test_bumpless_start_at_rest_without_objects_commands_zero():
    """Planar arm (gravity along −z: no joint torque), at rest, X = X_d(0), θ = θ_d:
    every term of eq. (15) vanishes, so the first command is 0."""
    _, _, ctrl, first, cmd = _first_command()
    np.testing.assert_allclose(cmd.tau, 0.0, atol=1e-9)
    np.testing.assert_array_equal(ctrl.ref.theta_d, first.q)  # θ_d = measured posture
    np.testing.assert_allclose(ctrl.out.Xd3, ctrl.out.X3, atol=1e-15)  # X_d(0) = measured X
    assert not ctrl.out.active.any()


def test_bumpless_start_under_gravity_commands_the_static_torque():
    """With in-plane gravity the static torque is g(θ): at rest and on the reference the first
    command is exactly the gravity torque of the model (full compensation, eq. 15)."""
    cfg, robot, ctrl, first, cmd = _first_command("robot.gravity=[0, -9.81, 0]")
    model = controller_model(robot, ctrl.run.robot)
    g = pin.computeGeneralizedGravity(model, model.createData(), first.q)
    assert np.max(np.abs(g)) > 1.0  # a real load, not a trivially zero check
    np.testing.assert_allclose(cmd.tau, g, rtol=1e-9, atol=1e-9)


def test_close_is_safe_twice_and_from_any_state():
    _, _, be = _setup()
    be.close()  # never configured
    be.close()
    assert be.lifecycle is Lifecycle.FINALIZED
    with pytest.raises(LifecycleError):
        be.read()
    _, _, be2 = _setup()
    be2.configure()
    be2.activate()
    be2.close()
    be2.close()
    assert be2.lifecycle is Lifecycle.FINALIZED
    with pytest.raises(LifecycleError):
        be2.write(TorqueCommand(np.zeros(4)))
    _, _, be3 = _setup()
    with be3:
        be3.configure()
        be3.activate()
    assert be3.lifecycle is Lifecycle.FINALIZED


def test_emergency_stop_from_another_thread_refuses_the_next_write():
    _, _, be = _setup()
    be.configure()
    be.activate()
    be.write(TorqueCommand(np.full(4, 0.5)))
    assert np.any(be.read().tau != 0.0)
    t = threading.Thread(target=be.emergency_stop, args=("watchdog test",))
    t.start()
    t.join(5.0)
    assert not t.is_alive()
    np.testing.assert_array_equal(be.read().tau, np.zeros(4))  # torque off at once
    t_stop = be.read().t
    with pytest.raises(HalError, match="emergency stop: watchdog test") as e:
        be.write(TorqueCommand(np.zeros(4)))
    assert not isinstance(e.value, LifecycleError)
    assert be.read().t == t_stop  # the refused write did not advance the plant
    be.deactivate()
    be.activate()  # re-enabling does not clear the latch
    with pytest.raises(HalError, match="emergency stop"):
        be.write(TorqueCommand(np.zeros(4)))
    be.close()
    be.close()


def test_non_finite_torque_is_refused_by_the_sim():
    _, _, be = _setup()
    be.configure()
    be.activate()
    with pytest.raises(HalError, match="finite"):
        be.write(TorqueCommand(np.array([0.0, np.nan, 0.0, 0.0])))
    assert be.read().t == 0.0
    be.close()


def test_objects_readable_once_configured():
    _, _, be = _setup(objects=True)
    be.configure()
    r = be.read_objects()
    assert isinstance(r, ObjectReading) and r.positions.shape == (1, 3) and r.valid.all()
    be.close()


# --- the same contract on every backend ----------------------------------------------------
PERIOD = 1e-3
ARM_Q0 = np.array([0.3, -0.4, 0.5])
ARM_JOINTS = ("joint1", "joint2", "joint3")
_channel = itertools.count()


@dataclass
class _Arm:
    """The loaded robot a backend factory reads: the true model and its joints."""

    model: pin.Model
    joint_names: tuple[str, ...]
    damping: np.ndarray
    q_neutral: np.ndarray
    end_effector: str = ""


def _drives(profile: str) -> list[dict]:
    units = {"cia402": {"counts_per_rad": 2**16 / (2 * np.pi), "rated_torque": 2.0}}.get(profile, {})
    return [{"joint": j, "node_id": k + (profile != "odrive"), **units} for k, j in enumerate(ARM_JOINTS)]


def _section(kind: str):
    if kind == "sim":
        return SimCfg()
    if kind == "replay":
        return ReplayCfg(source="recorded.mcap")
    # replies may be late on a loaded CI machine: generous timeouts, the contract is not timing
    timing = {"reply_timeout": 0.2, "sdo_timeout": 2.0, "enable_timeout": 5.0, "heartbeat_timeout": 5.0,
              "watchdog": 2.0}
    if kind == "odrive":
        return CanBackendConfig(kind="serial", profile="odrive", simulate=True, timing=timing,
                                serial=[{"port": "sim", "drives": _drives("odrive")}])
    # three drives on one 1 Mbit/s bus at 1 kHz: CiA 402 on CAN FD (5 Mbit/s data) is 38 % loaded,
    # three MIT actuators (classic CAN only) 75 %, within a limit of 80 %
    bus = {"name": "can0", "interface": "virtual", "channel": f"life{next(_channel)}", "drives": _drives(kind)}
    if kind == "cia402":
        bus.update(fd=True, data_bitrate=5_000_000)
    return CanBackendConfig(kind="can", profile=kind, simulate=True, timing=timing, bus_load_limit=0.8,
                            buses=[bus])


#: what the replay backend is given as the decoded recording: one object at rest, then moved
RECORDED = RecordedObjects.from_messages([(0, {"t": 0.0, "positions": [[0.5, 0.2, 0.0]], "valid": [True]}),
                                          (1_500_000, {"t": 0.0015, "positions": [[0.5, 0.3, 0.0]]})])


def _backend(kind: str):
    arm = planar_chain(3, gravity=True)
    tip = pin.SE3(np.eye(3), np.array([0.25, 0.0, 0.0]))  # the end of the last 0.25 m link
    arm.addFrame(pin.Frame("tip", 3, 0, tip, pin.FrameType.OP_FRAME))
    robot = _Arm(arm, ARM_JOINTS, np.array([0.2, 0.1, 0.05]), np.zeros(3), "tip")
    ctx = BackendContext(section=_section(kind), robot=robot, period=PERIOD, q0=ARM_Q0.copy(),
                         read_recording=lambda path: RECORDED)
    return create_backend(ctx)


def _applied_torque(be) -> np.ndarray:
    """The joint torque the (simulated) actuators apply now: the drives' own state on the CAN and
    serial backends, the plant's held torque on the simulator (and the replay's simulator)."""
    arm = getattr(be, "arm", None)
    if arm is not None:
        return np.array([d.joint_torque() for d in arm.drives])
    return np.asarray(be.read().tau, dtype=float)


def _eventually_zero(be, timeout: float = 2.0) -> np.ndarray:
    """The drives act on their disable frames in their own thread: poll for zero torque."""
    deadline = time.monotonic() + timeout
    while np.any(tau := _applied_torque(be)) and time.monotonic() < deadline:
        time.sleep(0.005)
    return tau


@pytest.mark.parametrize("kind", ["sim", "cia402", "mit", "odrive", "replay"])
def test_contract_on_every_backend(kind):
    be = _backend(kind)
    try:
        assert be.lifecycle is Lifecycle.UNCONFIGURED and be.joint_names == ARM_JOINTS
        with pytest.raises(LifecycleError):
            be.write(TorqueCommand(np.zeros(3)))
        with pytest.raises(LifecycleError):
            be.activate()  # configure first
        be.configure()
        with pytest.raises(LifecycleError):
            be.configure()
        with pytest.raises(LifecycleError, match="activate first"):
            be.write(TorqueCommand(np.zeros(3)))
        first = be.activate()
        with pytest.raises(LifecycleError):
            be.activate()  # twice
        # the measured start: the plant's initial posture within the encoder step (CiA 402:
        # 2π/2¹⁶ rad; MIT: 25 rad / 65535 over its ±12.5 rad range; ODrive: 1e-9 turn)
        np.testing.assert_allclose(first.q, ARM_Q0, atol=4e-4)
        # lockstep: one accepted write is one period of the simulated arm
        be.write(TorqueCommand(np.full(3, 0.5)))
        after = be.read()
        assert after.t - first.t == pytest.approx(PERIOD, abs=1e-12)
        assert np.all(_applied_torque(be) != 0.0)  # the command reached every actuator
        # a non-finite or misshapen command never reaches a drive and does not advance time
        for bad in (np.array([0.0, np.nan, 0.0]), np.array([np.inf, 0.0, 0.0]), np.zeros(2)):
            with pytest.raises(HalError, match="torque command must be 3 finite values") as refused:
                be.write(TorqueCommand(bad))
            assert not isinstance(refused.value, LifecycleError)
        assert be.read().t == after.t
        if kind == "replay":  # the recorded reading at or before the tick's time
            np.testing.assert_array_equal(be.read_objects().positions, [[0.5, 0.2, 0.0]])
        # emergency stop from another thread: zero torque on every actuator, writes refused
        said: list[str] = []
        stopper = threading.Thread(target=lambda: said.append(be.emergency_stop("contract test")))
        stopper.start()
        stopper.join(10.0)
        assert said == ["drives disabled"]
        np.testing.assert_array_equal(_eventually_zero(be), np.zeros(3))
        with pytest.raises(HalError, match="emergency stop: contract test"):
            be.write(TorqueCommand(np.zeros(3)))
        be.deactivate()
        assert be.lifecycle is Lifecycle.INACTIVE
    finally:
        be.close()
        be.close()
    assert be.lifecycle is Lifecycle.FINALIZED
    with pytest.raises(LifecycleError):
        be.read()


class _Recorder(Backend):
    """The least backend: it keeps the commands that reach it (the HAL's own checks before it)."""

    joint_names = ("a", "b", "c")

    def __init__(self) -> None:
        super().__init__()
        self.sent: list[np.ndarray] = []

    def _on_configure(self) -> None:
        pass

    def _on_activate(self) -> None:
        pass

    def _on_read(self) -> JointState:
        return JointState(t=0.0, q=np.zeros(3))

    def _on_write(self, cmd: TorqueCommand) -> None:
        self.sent.append(np.array(cmd.tau))

    def _on_deactivate(self) -> None:
        pass


def test_write_refuses_exactly_the_non_finite_commands():
    """Backend.write refuses a command with any non-finite value and nothing else: huge finite
    values (whose squares overflow) pass, ±inf and NaN anywhere do not, and an int or list
    command reaches the backend as float64."""
    be = _Recorder()
    be.configure()
    be.activate()
    huge = np.array([1e200, -1e200, 1e200])  # (Σ τᵢ² = inf, yet every value is finite)
    be.write(TorqueCommand(huge))
    be.write(TorqueCommand([1, 2, 3]))
    for bad in ([np.inf, -np.inf, 0.0], [0.0, 0.0, -np.inf], [np.nan, 0.0, 0.0], [1e200, np.nan, 0.0]):
        with pytest.raises(HalError, match="torque command must be 3 finite values"):
            be.write(TorqueCommand(np.array(bad)))
    assert len(be.sent) == 2
    np.testing.assert_array_equal(be.sent[0], huge)
    assert be.sent[1].dtype == np.float64 and be.sent[1].tolist() == [1.0, 2.0, 3.0]
