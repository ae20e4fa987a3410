"""NCIC in 3-D on the Franka Panda (example-robot-data, fingers locked), gravity acting."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ncic.trace import simulate

DEMO = Path(__file__).resolve().parents[1] / "config" / "panda_demo.yaml"


@pytest.fixture(scope="module")
def avoidance():
    return simulate(DEMO, duration=3.0)


def test_panda_alpha_one_avoidance_keeps_hand_still(avoidance):
    """α = 1: the elbow sphere pushes the arm through its 4-D null space; the EE obeys (14) with
    F_o⁽ⁿ⁾ = 0, i.e. stays at X_d (ideal mode, full gravity compensation)."""
    tr, summary, session = avoidance
    names = tr.sphere_names
    assert tr.active[:, names.index("elbow")].any()
    assert not tr.active[:, names.index("ee")].any()
    assert np.max(tr.ee_deviation) < 1e-5
    assert np.max(np.abs(tr.q - tr.q[0])) > 0.05  # the arm made way
    assert session.controller.gains.full_compensation  # auto -> full under gravity


def test_panda_alpha_zero_moves_hand(avoidance):
    tr0, _, _ = simulate(DEMO, ["controller.alpha=0"], duration=3.0)
    tr1 = avoidance[0]
    assert np.max(tr0.ee_deviation) > 1e-4
    assert np.max(tr0.ee_deviation) > 100 * np.max(tr1.ee_deviation)


def test_panda_gravity_task_compensation_sags_null_space():
    """Eq. (5) cancels only Jᵀ J̄ᵀ ĥ: the rest of the gravity torque drives the self-motion while the
    hand stays put (docs/paper.md §1.1, gravity compensation); full compensation holds the posture exactly."""
    far = ["objects[0].motion.start=[2.0, 2.0, 2.0]"]
    sag, _, _ = simulate(DEMO, far + ["controller.compensation=task"], duration=1.0)
    held, _, _ = simulate(DEMO, far + ["controller.compensation=full"], duration=1.0)
    assert np.max(sag.ee_deviation) < 1e-6 and np.max(held.ee_deviation) < 1e-9
    assert np.max(np.abs(sag.q[-1] - sag.q[0])) > 0.01
    assert np.max(np.abs(held.q - held.q[0])) < 1e-9


def test_panda_pose_task_identities_and_avoidance():
    """task_space pose (l = 6, one redundant DoF): J J̄ = I₆, Γ of rank 1, and with α = 1 the elbow
    sphere moves the arm through that null space while the hand's position *and* orientation hold."""
    import pinocchio as pin

    from ncic.impedance import operational_space

    tr, summary, session = simulate(DEMO, ["robot.task_space=pose"], duration=2.0)
    model = session.controller.model
    kin = model.update(tr.q[-1], tr.dq[-1])
    os = operational_space(kin.M, kin.J)
    assert kin.J.shape == (6, 7)
    np.testing.assert_allclose(kin.J @ os.Jbar, np.eye(6), atol=1e-9)
    assert np.linalg.matrix_rank(os.Gamma, tol=1e-8) == 1
    assert tr.active[:, tr.sphere_names.index("elbow")].any()
    assert np.max(np.abs(tr.q - tr.q[0])) > 0.01
    m, d = model.model, model.model.createData()
    fid = model.ee_frame
    pin.framesForwardKinematics(m, d, tr.q[0])
    M0 = d.oMf[fid].copy()
    worst_p = worst_R = 0.0
    for q in tr.q[::50]:
        pin.framesForwardKinematics(m, d, q)
        worst_p = max(worst_p, float(np.linalg.norm(d.oMf[fid].translation - M0.translation)))
        worst_R = max(worst_R, float(np.linalg.norm(pin.log3(d.oMf[fid].rotation @ M0.rotation.T))))
    assert worst_p < 1e-5 and worst_R < 1e-5
