"""ncic.robots: shipped URDFs against the paper, Pinocchio FK against an independent parser (yourdfpy)."""

from __future__ import annotations

import hashlib
import math
from functools import cache
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from ncic.robots import NAMED_ROBOTS, RobotLoadError, load_robot, shipped_urdf_dir

ROBOTS = ["planar4", "dd3", *sorted(NAMED_ROBOTS)]


@cache
def robot(name: str):
    return load_robot(name=name)


def ydf(path: Path) -> yourdfpy.URDF:  # noqa: F821
    import yourdfpy  # here: with trimesh, 0.33 s of every worker's collection

    return yourdfpy.URDF.load(
        str(path), load_meshes=False, build_collision_scene_graph=False, load_collision_meshes=False
    )


def random_configurations(r, n: int, seed: int = 0) -> np.ndarray:
    """Uniform within the limits; unbounded joints over ±2π (beyond one turn on purpose)."""
    rng = np.random.default_rng(seed)
    lo = np.where(np.isfinite(r.lower), r.lower, -2 * math.pi)
    hi = np.where(np.isfinite(r.upper), r.upper, 2 * math.pi)
    return rng.uniform(lo, hi, size=(n, r.nv))


def fk_errors(r, qs: np.ndarray) -> tuple[float, float, int]:
    """Max position [m] and rotation [rad] difference, Pinocchio vs yourdfpy, over every link frame."""
    u = ydf(r.urdf_path)
    data = r.model.createData()
    links = [f.name for f in r.model.frames if f.type == pin.FrameType.BODY]
    assert set(links) == set(u.link_map), "Pinocchio body frames must be exactly the URDF links"
    actuated = {}
    for jn, val in zip(r.locked_joints, r.lock_values):
        actuated[jn] = val
    dp = dr = 0.0
    for q in qs:
        cfg = dict(actuated)
        cfg.update(zip(r.joint_names, q))
        u.update_cfg({k: v for k, v in cfg.items() if k in u.actuated_joint_names})
        pin.framesForwardKinematics(r.model, data, q)
        for link in links:
            T = u.get_transform(link, u.base_link)
            oMf = data.oMf[r.model.getFrameId(link, pin.FrameType.BODY)]
            dp = max(dp, float(np.linalg.norm(oMf.translation - T[:3, 3])))
            dr = max(dr, float(np.linalg.norm(pin.log3(T[:3, :3].T @ oMf.rotation))))
    return dp, dr, len(links)


@pytest.mark.parametrize("name", ROBOTS)
def test_fk_matches_yourdfpy_on_every_link(name):
    r = robot(name)
    qs = random_configurations(r, 25, seed=len(name))
    assert np.all(qs >= r.lower) and np.all(qs <= r.upper)
    dp, dr, nlinks = fk_errors(r, qs)
    assert nlinks >= r.nv + 1
    assert dp < 1e-9 and dr < 1e-9, (dp, dr)


@pytest.mark.parametrize("name", ROBOTS)
def test_loaded_robot_fields_are_consistent(name):
    r = robot(name)
    m = r.model
    assert m.nq == m.nv == r.nv == len(r.joint_names)
    assert r.joint_names == tuple(m.names[1:])
    assert not set(r.locked_joints) & set(r.joint_names)
    for arr in (r.damping, r.effort_limit, r.velocity_limit, r.lower, r.upper, r.q_neutral):
        assert arr.shape == (m.nv,)
    assert np.all(r.lower < r.upper)
    assert np.all(r.q_neutral >= r.lower) and np.all(r.q_neutral <= r.upper)
    assert m.existFrame(r.end_effector)
    assert r.urdf_sha256 == hashlib.sha256(r.urdf_path.read_bytes()).hexdigest()
    # Viscous friction: Pinocchio's parse agrees with yourdfpy's reading of <dynamics damping>.
    u = ydf(r.urdf_path)
    joints = {j.name: j for j in u.robot.joints}
    ref = [float(joints[jn].dynamics.damping or 0.0) if joints[jn].dynamics else 0.0 for jn in r.joint_names]
    np.testing.assert_array_equal(r.damping, ref)
    eff = [float(joints[jn].limit.effort) for jn in r.joint_names]
    np.testing.assert_array_equal(r.effort_limit, eff)


def test_planar4_paper_initial_posture_puts_ee_at_xd0():
    """docs/paper.md I1: θ(0) = [π/2, −π/4, −π/4, −π/4] and l = 0.2 give X_d(0) = ((1+√2)/5, 0.2)."""
    r = robot("planar4")
    q0 = np.array([math.pi / 2, -math.pi / 4, -math.pi / 4, -math.pi / 4])
    np.testing.assert_array_equal(r.q_neutral, q0)
    data = r.model.createData()
    pin.framesForwardKinematics(r.model, data, q0)
    X = data.oMf[r.model.getFrameId("ee")].translation
    assert abs(X[0] - (1 + math.sqrt(2)) / 5) < 1e-12
    assert abs(X[1] - 0.2) < 1e-12
    assert abs(X[2]) < 1e-12


def test_planar4_link_parameters():
    """Sec. IV arm: l = 0.2 (I1), m = 3.75, COM mid-link, I = 0.8 about the COM (I1b), z axes."""
    r = robot("planar4")
    m = r.model
    assert r.joint_names == ("j1", "j2", "j3", "j4")
    for k in range(1, 5):
        I = m.inertias[k]
        assert I.mass == 3.75
        np.testing.assert_array_equal(I.lever, [0.1, 0.0, 0.0])
        np.testing.assert_array_equal(I.inertia, 0.8 * np.eye(3))
        np.testing.assert_array_equal(m.jointPlacements[k].translation, [0.0 if k == 1 else 0.2, 0, 0])
    np.testing.assert_array_equal(m.frames[m.getFrameId("ee")].placement.translation, [0.2, 0, 0])
    # Fully stretched along x: the tip is at 4 l = 0.8 m; folded (+l, -l, -l, +l) it is back at 0.
    data = m.createData()
    pin.framesForwardKinematics(m, data, np.zeros(4))
    np.testing.assert_allclose(data.oMf[m.getFrameId("ee")].translation, [0.8, 0, 0], atol=1e-15)
    pin.framesForwardKinematics(m, data, np.array([0.3, math.pi, 0, math.pi]))
    np.testing.assert_allclose(data.oMf[m.getFrameId("ee")].translation, [0, 0, 0], atol=1e-15)
    np.testing.assert_array_equal(r.damping, np.zeros(4))
    assert pin.computeTotalMass(m) == pytest.approx(15.0, abs=1e-12)


def test_dd3_matches_table_one():
    """Paper Table I (docs/paper.md I16): mass, COM from proximal joint, Izz about the COM, friction."""
    r = robot("dd3")
    m = r.model
    assert r.joint_names == ("j1", "j2", "j3")
    masses = [20.8, 13.2, 8.84]
    coms = [0.064, 0.065, 0.031]
    izz = [0.334, 0.196, 0.0851]
    lengths = [0.25, 0.25, 0.125]
    for k in range(3):
        I = m.inertias[k + 1]
        assert I.mass == masses[k]
        np.testing.assert_array_equal(I.lever, [coms[k], 0.0, 0.0])
        assert I.inertia[2, 2] == izz[k]
        assert I.inertia[0, 1] == I.inertia[0, 2] == I.inertia[1, 2] == 0.0
    np.testing.assert_array_equal([m.jointPlacements[k].translation[0] for k in (2, 3)], lengths[:2])
    np.testing.assert_array_equal(m.frames[m.getFrameId("ee")].placement.translation, [lengths[2], 0, 0])
    np.testing.assert_array_equal(r.damping, [2.69, 1.88, 0.0634])
    np.testing.assert_array_equal(m.damping, [2.69, 1.88, 0.0634])
    np.testing.assert_array_equal(r.effort_limit, [200.0, 100.0, 30.0])


def test_dd3_experiment_posture():
    """docs/paper.md I15: θ(0) = [−0.56, 1.45, −1.43] → joint 2 at (0.212, −0.133), EE at (0.476, −0.003)."""
    r = robot("dd3")
    q0 = np.array([-0.56, 1.45, -1.43])
    np.testing.assert_array_equal(r.q_neutral, q0)
    data = r.model.createData()
    pin.framesForwardKinematics(r.model, data, q0)
    j2 = data.oMi[r.model.getJointId("j2")].translation
    ee = data.oMf[r.model.getFrameId("ee")].translation
    assert np.linalg.norm(j2[:2] - [0.212, -0.133]) < 1e-3
    assert np.linalg.norm(ee[:2] - [0.476, -0.003]) < 1e-3
    # Closed form with relative angles: the same points from sums of link vectors.
    phi = np.cumsum(q0)
    L = np.array([0.25, 0.25, 0.125])
    np.testing.assert_allclose(j2[:2], L[0] * np.array([math.cos(phi[0]), math.sin(phi[0])]), atol=1e-15)
    np.testing.assert_allclose(ee[:2], [L @ np.cos(phi), L @ np.sin(phi)], atol=1e-15)


def test_panda_reduced_model_keeps_mass_and_locks_fingers():
    import example_robot_data

    full = example_robot_data.load("panda").model
    r = robot("panda")
    assert full.nv == 9 and r.nv == 7
    assert r.locked_joints == ("panda_finger_joint1", "panda_finger_joint2")
    assert r.end_effector == "panda_hand_tcp"
    assert pin.computeTotalMass(r.model) == pytest.approx(pin.computeTotalMass(full), rel=1e-14)
    # The reduced model's hand-TCP pose equals the full model's with fingers at their lock values.
    q = random_configurations(r, 1, seed=3)[0]
    qf = np.concatenate([q, r.lock_values])
    d, df = r.model.createData(), full.createData()
    pin.framesForwardKinematics(r.model, d, q)
    pin.framesForwardKinematics(full, df, qf)
    fid, ffid = r.model.getFrameId("panda_hand_tcp"), full.getFrameId("panda_hand_tcp")
    assert np.allclose(d.oMf[fid].homogeneous, df.oMf[ffid].homogeneous, atol=1e-12)
    # Same rigid-body dynamics on the arm joints: M of the reduced model = arm block of the full one.
    M = pin.crba(r.model, d, q)
    Mf = pin.crba(full, df, qf)
    np.testing.assert_allclose(M, Mf[:7, :7], atol=1e-12)


@pytest.mark.parametrize("name", sorted(NAMED_ROBOTS))
def test_named_robot_model_is_example_robot_datas_without_its_meshes(name):
    """The mesh-free load (ncic.robots._erd_model) builds the model example_robot_data.load builds:
    every joint placement, inertia, limit, armature and frame, the SRDF reference posture and the
    URDF path, bit for bit."""
    import example_robot_data

    from ncic.robots import _erd_model

    model, q0, urdf = _erd_model(NAMED_ROBOTS[name].erd_name)
    w = example_robot_data.load(NAMED_ROBOTS[name].erd_name)
    ref = w.model
    assert urdf == w.urdf and np.array_equal(q0, w.q0)
    assert (model.nq, model.nv, model.njoints, model.nframes) == (ref.nq, ref.nv, ref.njoints, ref.nframes)
    assert list(model.names) == list(ref.names) and [f.name for f in model.frames] == [f.name for f in ref.frames]
    for a, b in zip(model.jointPlacements, ref.jointPlacements):
        assert np.array_equal(a.homogeneous, b.homogeneous)
    for a, b in zip(model.inertias, ref.inertias):
        assert a.mass == b.mass and np.array_equal(a.lever, b.lever) and np.array_equal(a.inertia, b.inertia)
    for a, b in zip(model.frames, ref.frames):
        assert a.parentJoint == b.parentJoint and np.array_equal(a.placement.homogeneous, b.placement.homogeneous)
    for field in ("lowerPositionLimit", "upperPositionLimit", "velocityLimit", "effortLimit", "armature", "damping",
                  "friction", "rotorInertia", "rotorGearRatio"):
        assert np.array_equal(getattr(model, field), getattr(ref, field)), field
    assert np.array_equal(model.gravity.linear, ref.gravity.linear)


def test_kinova_continuous_joints_become_unbounded_revolute():
    r = robot("kinova")
    assert len(r.continuous_joints) == 3
    for jn in r.continuous_joints:
        i = r.joint_names.index(jn)
        assert r.lower[i] == -np.inf and r.upper[i] == np.inf
        assert r.model.joints[r.model.getJointId(jn)].shortname() == "JointModelRZ"


def test_locking_a_shipped_joint_equals_full_model_at_zero():
    full = robot("planar4")
    r = load_robot(name="planar4", locked_joints=["j4"])
    assert r.joint_names == ("j1", "j2", "j3") and r.locked_joints == ("j4",)
    np.testing.assert_array_equal(r.lock_values, [0.0])
    q = np.array([0.4, -0.9, 1.3])
    d, df = r.model.createData(), full.model.createData()
    pin.framesForwardKinematics(r.model, d, q)
    pin.framesForwardKinematics(full.model, df, np.append(q, 0.0))
    np.testing.assert_allclose(
        d.oMf[r.model.getFrameId("ee")].translation,
        df.oMf[full.model.getFrameId("ee")].translation,
        atol=1e-15,
    )
    assert pin.computeTotalMass(r.model) == pytest.approx(15.0, abs=1e-12)


def test_urdf_path_resolution(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # relative path falls back to the repo root
    r = load_robot(urdf="urdf/dd3.urdf")
    assert r.name == "dd3" and r.urdf_path == shipped_urdf_dir() / "dd3.urdf"
    r2 = load_robot(urdf=shipped_urdf_dir() / "planar4.urdf", name="arm")
    assert r2.name == "arm" and r2.nv == 4


CUSTOM = """<?xml version="1.0"?>
<robot name="custom">
  <link name="base"/>
  <link name="a"><inertial><origin xyz="0.1 0 0"/><mass value="1"/>
    <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial></link>
  <link name="b"><inertial><origin xyz="0 0 0.05"/><mass value="0.5"/>
    <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/></inertial></link>
  <link name="tip"/>
  <joint name="spin" type="continuous"><parent link="base"/><child link="a"/>
    <origin xyz="0 0 0.1" rpy="0.1 0.2 0.3"/><axis xyz="0 0 1"/><limit effort="5" velocity="2"/>
    <dynamics damping="0.25"/></joint>
  <joint name="slide" type="prismatic"><parent link="a"/><child link="b"/>
    <origin xyz="0.2 0 0"/><axis xyz="0 1 0"/><limit lower="-0.1" upper="0.3" effort="50" velocity="0.5"/></joint>
  <joint name="tip_joint" type="fixed"><parent link="b"/><child link="tip"/><origin xyz="0 0 0.1"/></joint>
</robot>
"""


def test_custom_urdf_by_name_in_search_dir_with_continuous_and_prismatic(tmp_path):
    (tmp_path / "custom.urdf").write_text(CUSTOM)
    r = load_robot(name="custom", search_dirs=[tmp_path])
    assert r.joint_names == ("spin", "slide") and r.continuous_joints == ("spin",)
    np.testing.assert_array_equal(r.lower, [-np.inf, -0.1])
    np.testing.assert_array_equal(r.upper, [np.inf, 0.3])
    np.testing.assert_array_equal(r.damping, [0.25, 0.0])
    np.testing.assert_array_equal(r.effort_limit, [5.0, 50.0])
    assert r.end_effector == "tip"
    assert r.urdf_text == CUSTOM  # the original text (not the converted one) is kept for hashing
    dp, dr, _ = fk_errors(r, random_configurations(r, 20, seed=7))
    assert dp < 1e-9 and dr < 1e-9
    # an unwrapped angle: one full extra turn lands on the same pose
    d = r.model.createData()
    pin.framesForwardKinematics(r.model, d, np.array([0.7, 0.1]))
    p1 = d.oMf[r.model.getFrameId("tip")].translation.copy()
    pin.framesForwardKinematics(r.model, d, np.array([0.7 + 2 * math.pi, 0.1]))
    np.testing.assert_allclose(d.oMf[r.model.getFrameId("tip")].translation, p1, atol=1e-14)


def _err(**kw) -> str:
    with pytest.raises(RobotLoadError) as ei:
        load_robot(**kw)
    msg = str(ei.value)
    assert "\n" not in msg
    assert isinstance(ei.value, ValueError)
    return msg


def test_errors_are_one_line_and_name_the_culprit(tmp_path):
    assert "no_such.urdf" in _err(urdf=tmp_path / "no_such.urdf")
    msg = _err(name="no_such_robot")
    assert "no_such_robot" in msg and "planar4" in msg and "dd3" in msg and "panda" in msg
    assert "'jX'" in _err(name="planar4", locked_joints=["jX"])
    assert "'universe'" in _err(name="dd3", locked_joints=["universe"])
    bad = tmp_path / "broken.urdf"
    bad.write_text("<robot name='x'><link name='a'>")
    assert "broken.urdf" in _err(urdf=bad)
    notu = tmp_path / "notu.urdf"
    notu.write_text("<html/>")
    assert "notu.urdf" in _err(urdf=notu)
    dangling = tmp_path / "dangling.urdf"
    dangling.write_text(
        "<robot name='d'><link name='a'/><joint name='j' type='revolute'><parent link='a'/>"
        "<child link='missing'/><limit lower='-1' upper='1' effort='1' velocity='1'/></joint></robot>"
    )
    assert "dangling.urdf" in _err(urdf=dangling)
    flo = tmp_path / "floating.urdf"
    flo.write_text(CUSTOM.replace('type="continuous"', 'type="floating"'))
    msg = _err(urdf=flo)
    assert "floating.urdf" in msg and "spin" in msg
    assert "no movable joints" in _err(name="planar4", locked_joints=["j1", "j2", "j3", "j4"])
