"""The HAL lifecycle contract (issue 4, item 2) on the simulated backend.

configure → activate (returns the measured state) → read/write → deactivate → close, enforced
by :class:`hal.base.Backend`; an emergency stop from any thread latches and refuses every later
write; the controller starts bumpless from the state ``activate`` returns.
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from hal.base import HalError, Lifecycle, LifecycleError, ObjectReading, TorqueCommand
from hal.registry import BackendContext, create_backend
from ncic.config import load_config
from ncic.controller import Controller, controller_model
from ncic.runner import load_robot_for

GOOD = Path(__file__).resolve().parent / "bad_configs" / "assets" / "good.yaml"
Q0 = np.array([np.pi / 2, -np.pi / 4, -np.pi / 4, -np.pi / 4])


def _setup(*sets: str, objects: bool = False):
    extra = [] if objects else ["objects=[]"]
    cfg, _ = load_config(GOOD, [*extra, *sets])
    robot = load_robot_for(cfg, GOOD.parent)
    be = create_backend("sim", BackendContext(cfg, robot, 1.0 / cfg.loop.rate_hz))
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
