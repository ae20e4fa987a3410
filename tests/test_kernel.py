"""The compiled tick (ncic.kernel) equals the per-equation numpy functions (the oracle) to 1e-12.

Every task space (planar_xy, translation, pose), every sphere kind (point object, plane,
end-effector sphere, design rule (26)–(28), exact direction), each also with the boundary layer
(docs/paper.md §1.3b), α ∈ {0, 0.5, 1}, ideal mode (τ and
the sensitivities T = ∂τ/∂θ̈, S = ∂τ/∂F_ext, :meth:`Controller.policy`) and measured mode, both
laws (NCIC eq. 15 and robust eqs. 48–51), through :meth:`Controller.step` against
:meth:`Controller.step_reference` on random states; the estimators' compiled updates against
their numpy updates; the small linear algebra against numpy / Pinocchio.
"""

from __future__ import annotations

import copy
import zlib

import numpy as np
import pinocchio as pin
import pytest

from hal.base import JointState, ObjectReading
from ncic import kernel as K
from ncic.config import parse
from ncic.controller import Controller
from ncic.impedance import eigenvalue_floor, manipulability
from ncic.runner import load_robot_for

TOL = 1e-12


def close(a, b, tol: float = TOL) -> None:
    """|a − b| ≤ tol · max(1, max|b|) elementwise (1e-12 relative to the quantity's scale)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    assert a.shape == b.shape, (a.shape, b.shape)
    scale = max(1.0, float(np.max(np.abs(b)))) if b.size else 1.0
    err = float(np.max(np.abs(a - b))) if b.size else 0.0
    assert err <= tol * scale, f"max error {err:.3e} > {tol:g} x scale {scale:.3e}"


# --------------------------------------------------------------------------------------------
# configs
# --------------------------------------------------------------------------------------------
PLANAR4_Q0 = [1.5707963267948966, -0.7853981633974483, -0.7853981633974483, -0.7853981633974483]
PLANAR_SPHERES = [
    {"name": "link1_mid", "at": {"link": "link1", "fraction": 0.5}, "radius": 0.12, "Mo": 2, "Bo": 40, "Ko": 200},
    {"name": "link2_mid", "at": {"link": "link2", "fraction": 0.5}, "radius": 0.12,
     "Mo": [[2, 0.3], [0.3, 1]], "Bo": 40, "Ko": 200, "rotation_deg": 30},
    {"name": "joint3", "at": {"frame": "j3"}, "radius": 0.12, "Mo": 2, "Bo": 40, "Ko": 200},
    {"name": "joint4", "at": {"frame": "j4"}, "radius": 0.12,
     "design": {"zeta": 1.0, "omega": 10.0, "M_max": [1.0, 0.5]}},
    {"name": "ee", "at": "end_effector", "radius": 0.12, "Mo": 1, "Bo": 20, "Ko": 100},
]
PANDA_SPHERES = [
    {"name": "elbow", "at": {"frame": "panda_joint4"}, "radius": 0.15, "Mo": 1.0, "Bo": 20, "Ko": 300},
    {"name": "forearm", "at": {"link": "panda_link4", "fraction": 0.5}, "radius": 0.15, "Mo": 1.0, "Bo": 20,
     "Ko": 300},
    {"name": "wrist", "at": {"frame": "panda_link6"}, "radius": 0.12, "Mo": 1.0, "Bo": 20, "Ko": 300},
    {"name": "hand", "at": {"frame": "panda_hand", "offset": [0.0, 0.02, 0.05]}, "radius": 0.1,
     "design": {"zeta": 0.8, "omega": 12.0, "M_max": 0.5}},
    {"name": "ee", "at": "end_effector", "radius": 0.08, "Mo": 1.0, "Bo": 20, "Ko": 300},
]


def planar_raw(alpha=1.0, direction="held", kind="ncic", accel="ideal", estimator=None, traj=None,
               joint=True, compensation="auto", gravity=None):
    raw = {"robot": {"name": "planar4", "task_space": "planar_xy", "q0": PLANAR4_Q0},
           "controller": {"kind": kind, "acceleration": accel, "Me": [1, 1.5], "Be": [20, 30], "Ke": [100, 150],
                          "alpha": alpha, "direction": direction, "compensation": compensation,
                          "joint": {"Mj": 0.01, "Bj": 0.2, "Kj": 1.0, "enabled": joint},
                          "spheres": copy.deepcopy(PLANAR_SPHERES)}}
    if gravity is not None:
        raw["robot"]["gravity"] = gravity
    if estimator:
        raw["controller"]["estimator"] = estimator
    if traj:
        raw["controller"]["trajectory"] = traj
    return raw


def dd3_raw(alpha=0.5, enabled=True, rate_hz=384.61538461538464, estimator=None, accel="measured"):
    raw = {"robot": {"name": "dd3", "task_space": "planar_xy", "q0": [-0.56, 1.45, -1.43],
                     "model_error": {"mass_scale": 0.85, "inertia_scale": 0.85, "friction": "unmodelled"}},
           "controller": {"kind": "robust", "acceleration": accel, "rate_hz": rate_hz, "Me": [25, 25],
                          "Be": [200, 200], "Ke": [400, 400], "alpha": alpha,
                          "joint": {"Mj": 0.02, "Bj": 0.9, "Kj": 2.0},
                          "robust": {"poles": [-6, -6, -6], "enabled": enabled},
                          "spheres": [{"name": "joint2", "at": {"frame": "j2"}, "radius": 0.3, "Mo": 4, "Bo": 80,
                                       "Ko": 400},
                                      {"name": "ee", "at": "end_effector", "radius": 0.25, "Mo": 4, "Bo": 80,
                                       "Ko": 400}]}}
    if estimator:
        raw["controller"]["estimator"] = estimator
    return raw


def panda_raw(task="translation", alpha=1.0, direction="held", accel="ideal", kind="ncic", estimator=None,
              traj=None):
    raw = {"robot": {"name": "panda", "task_space": task},
           "controller": {"kind": kind, "acceleration": accel, "compensation": "auto", "Me": 2.0, "Be": 40.0,
                          "Ke": 200.0, "alpha": alpha, "direction": direction,
                          "joint": {"Mj": 0.05, "Bj": 2.0, "Kj": 10.0}, "spheres": copy.deepcopy(PANDA_SPHERES)}}
    if estimator:
        raw["controller"]["estimator"] = estimator
    if traj:
        raw["controller"]["trajectory"] = traj
    return raw


def blended(raw, fractions=(1.0, 0.9, 0.6)):
    """``raw`` with a boundary layer (docs/paper.md §1.3b) on every sphere, of width
    fraction × radius (cycling through ``fractions``): objects_near puts the objects 0.3 r to
    0.86 r deep, so most pairs are inside a layer (weight < 1) and some beyond it."""
    raw = copy.deepcopy(raw)
    for i, sp in enumerate(raw["controller"]["spheres"]):
        sp["boundary"] = {"width": fractions[i % len(fractions)] * sp["radius"]}
    return raw


def build(raw) -> Controller:
    cfg = parse(raw)
    return Controller(cfg, load_robot_for(cfg))


def q0_of(ctrl: Controller) -> np.ndarray:
    q0 = ctrl.cfg.robot.q0
    if q0 is not None:
        return np.asarray(q0, dtype=float)
    return np.array([0.0, -0.4, 0.0, -2.0, 0.0, 1.6, 0.8])


def objects_near(ctrl: Controller, q, v, rng, n_obj=3, planes=(), spread=0.7, exact=True) -> ObjectReading:
    """Object points inside random spheres at state (q, v) (several spheres active, EE included)."""
    kin = ctrl.model.update(q, v)
    C3 = kin.C3.copy()
    r = ctrl.spheres.radius
    k = C3.shape[0]
    lp = ctrl.lp
    idx = list(rng.permutation(k)[: n_obj - 1]) + [k - 1]  # the last sphere is the end-effector's
    pos = np.zeros((n_obj, 3))
    for j, i in enumerate(idx):
        d = rng.standard_normal(3)
        d[lp:] = 0.0
        pos[j] = C3[i] + spread * r[i] * rng.uniform(0.2, 1.0) * d / np.linalg.norm(d)
        if lp == 2:
            pos[j, 2] = 0.0
    vel = rng.standard_normal((n_obj, 3)) * 0.3
    acc = rng.standard_normal((n_obj, 3)) * 2.0
    if lp == 2:
        vel[:, 2] = acc[:, 2] = 0.0
    valid = np.ones(n_obj, dtype=bool)
    if n_obj > 2:
        valid[1] = rng.uniform() < 0.7
    if not exact:
        return ObjectReading(0.0, pos, valid, None, None, tuple(planes))
    return ObjectReading(0.0, pos, valid, vel, acc, tuple(planes))


def plane_near(ctrl: Controller, q, rng):
    """A plane cutting the sphere of a random arm point."""
    kin = ctrl.model.update(q, np.zeros(ctrl.m))
    i = int(rng.integers(0, kin.C3.shape[0] - 1))
    n = rng.standard_normal(3)
    if ctrl.lp == 2:
        n[2] = 0.0
    n /= np.linalg.norm(n)
    point = kin.C3[i] - 0.5 * ctrl.spheres.radius[i] * n
    return (point, 3.0 * n)  # not unit: the controller normalises


def started(raw, rng=None):
    ctrl = build(raw)
    q0 = q0_of(ctrl)
    obj = ObjectReading(0.0, np.zeros((3, 3)), np.zeros(3, dtype=bool))
    ctrl.start(JointState(0.0, q0, np.zeros(ctrl.m), None, np.zeros(3)), obj)
    return ctrl, q0


# --------------------------------------------------------------------------------------------
# ideal mode: Controller.policy (τ, T, S) against the reference
# --------------------------------------------------------------------------------------------
POLICY_CASES = {
    "planar_a1": planar_raw(alpha=1.0),
    "planar_a0": planar_raw(alpha=0.0),
    "planar_a05_exact": planar_raw(alpha=0.5, direction="exact"),
    "planar_a05_nojoint_quintic": planar_raw(alpha=0.5, joint=False, traj={"kind": "quintic", "goal": [0.3, 0.5],
                                                                         "duration": 1.0, "t0": 0.2}),
    "planar_a05_full_gravity": planar_raw(alpha=0.5, compensation="full", gravity=[0, -9.81, 0]),
    "panda_translation_a1": panda_raw("translation", 1.0),
    "panda_translation_a05_exact": panda_raw("translation", 0.5, "exact"),
    "panda_pose_a0": panda_raw("pose", 0.0),
    "panda_pose_a05": panda_raw("pose", 0.5),
    "panda_pose_a1_exact": panda_raw("pose", 1.0, "exact"),
    # the boundary layer on every sphere kind (point objects, planes, EE sphere, design rule)
    "planar_a05_blend": blended(planar_raw(alpha=0.5)),
    "planar_a1_exact_blend": blended(planar_raw(alpha=1.0, direction="exact")),
    "panda_translation_a05_exact_blend": blended(panda_raw("translation", 0.5, "exact")),
    "panda_pose_a05_blend": blended(panda_raw("pose", 0.5)),
}


@pytest.mark.parametrize("case", list(POLICY_CASES))
def test_policy_equals_reference(case):
    rng = np.random.default_rng(zlib.crc32(case.encode()))  # (hash() of a str changes per process)
    ctrl, q0 = started(POLICY_CASES[case])
    active_seen = set()
    for trial in range(9):
        q = q0 + 0.25 * rng.standard_normal(ctrl.m)
        v = rng.standard_normal(ctrl.m)
        planes = [plane_near(ctrl, q, rng)] if trial % 3 == 0 else []
        obj = objects_near(ctrl, q, v, rng, planes=planes)
        f3 = rng.standard_normal(3) * (trial % 2) * 5.0
        if ctrl.lp == 2:
            f3[2] = 0.0
        t = float(rng.uniform(0.0, 1.5))
        fade = float(rng.choice([1.0, rng.uniform(0.1, 1.0)]))
        a = ctrl.policy(t, q, v, obj, f3, fade)
        b = ctrl.policy_reference(t, q, v, obj, f3, fade)
        close(a.tau, b.tau)
        close(a.d_tau_d_qdd, b.d_tau_d_qdd)
        close(a.d_tau_d_fext, b.d_tau_d_fext)
        close(a.f_used, b.f_used)
        assert a.t == b.t == t
        kin = ctrl.model.update(q, v)
        d = np.linalg.norm(obj.positions[:, None, : ctrl.lp] - kin.C3[None, :, : ctrl.lp], axis=2)
        active_seen |= set(np.flatnonzero((d < ctrl.spheres.radius[None, :]).any(axis=0)).tolist())
    # every sphere kind took part (the design-rule sphere, the EE sphere, the plain ones)
    assert len(active_seen) >= 4


@pytest.mark.parametrize("case", ["planar_a05_exact", "panda_translation_a1", "panda_pose_a05"])
def test_policy_regularised_equals_reference(case):
    """Inside the near-singular region w < w_min (safety.manipulability_min): the eigenvalues of
    J M⁻¹Jᵀ floored at ε(w) and Γ = I − AA⁺, kernel == oracle to 1e-12, at depths w/w_min from
    0.9 (ε tiny) to 0.02, and at a singular posture (w = 0 up to round-off). Outside the region
    (w ≥ w_min) the compiled law is bit for bit the law without a threshold."""
    rng = np.random.default_rng(7)
    ctrl, q0 = started(POLICY_CASES[case])
    floored = 0
    singular = np.zeros(ctrl.m)  # planar4 stretched along x; the Panda upright: J loses rank
    for depth in (0.9, 0.5, 0.2, 0.02, 0.0):
        q = q0 + 0.2 * rng.standard_normal(ctrl.m) if depth else singular
        v = rng.standard_normal(ctrl.m)
        kin = ctrl.model.update(q, v)
        w = manipulability(kin.J)
        lam_inv = kin.J @ np.linalg.solve(kin.M, kin.J.T)
        ctrl.manipulability_min = w_min = w / depth if depth else 0.05
        floored += int(np.linalg.eigvalsh(lam_inv)[0] < eigenvalue_floor(w, w_min, lam_inv))
        obj = objects_near(ctrl, q, v, rng)
        a = ctrl.policy(0.3, q, v, obj, np.zeros(3))
        b = ctrl.policy_reference(0.3, q, v, obj, np.zeros(3))
        close(a.tau, b.tau)
        close(a.d_tau_d_qdd, b.d_tau_d_qdd)
        close(a.d_tau_d_fext, b.d_tau_d_fext)
        # the kernel's w (Cholesky of J Jᵀ) is the oracle's √det(J Jᵀ)
        assert ctrl._pk.views["flags"][K.F_W] == pytest.approx(w, rel=1e-10, abs=1e-7)
        if depth:  # the same state just outside the region: bit for bit the unregularised law
            ctrl.manipulability_min = 0.0
            plain = [np.array(x, copy=True) for x in _affine(ctrl.policy(0.3, q, v, obj, np.zeros(3)))]
            ctrl.manipulability_min = w * 0.999
            outside = _affine(ctrl.policy(0.3, q, v, obj, np.zeros(3)))
            for x, y in zip(outside, plain):
                np.testing.assert_array_equal(x, y)
    assert floored >= 2  # the floor engaged (deep inside; near the border ε is below every eigenvalue)


def _affine(a):
    return a.tau, a.d_tau_d_qdd, a.d_tau_d_fext


def test_policy_is_pure():
    """policy leaves the last step's results (row, out, command) untouched."""
    rng = np.random.default_rng(3)
    ctrl, q0 = started(POLICY_CASES["planar_a05_exact"])
    q, v = q0 + 0.1, np.full(ctrl.m, 0.2)
    obj = objects_near(ctrl, q, v, rng)
    cmd = ctrl.step(JointState(0.01, q, v, None, np.zeros(3)), obj)
    row = ctrl.row.copy()
    tau = cmd.tau.copy()
    ctrl.policy(0.02, q + 0.05, -v, obj, np.ones(3))
    np.testing.assert_array_equal(ctrl.row, row)
    np.testing.assert_array_equal(cmd.tau, tau)


# --------------------------------------------------------------------------------------------
# Controller.step against Controller.step_reference over a trajectory of states
# --------------------------------------------------------------------------------------------
STEP_CASES = {
    "planar_ideal_a05": (planar_raw(alpha=0.5), True),
    "planar_ideal_exact_planes": (planar_raw(alpha=1.0, direction="exact"), True),
    "planar_measured_a0": (planar_raw(alpha=0.0, accel="measured"), True),
    "planar_measured_fir": (planar_raw(alpha=0.5, accel="measured",
                                       estimator={"joints": "fir", "objects": "fir"}), False),
    "planar_measured_kalman": (planar_raw(alpha=1.0, accel="measured", estimator={"objects": "kalman"}), False),
    "dd3_robust_fir": (dd3_raw(alpha=0.5, estimator={"joints": "fir", "objects": "fir"}), False),
    "dd3_robust_a1_exact_objects": (dd3_raw(alpha=1.0), True),
    "dd3_robust_a0_disabled": (dd3_raw(alpha=0.0, enabled=False, rate_hz=1000.0), True),
    "panda_translation_measured": (panda_raw("translation", 0.5, accel="measured"), True),
    "panda_translation_robust": (panda_raw("translation", 1.0, accel="measured", kind="robust",
                                           estimator={"joints": "fir", "objects": "fir"}), False),
    "panda_pose_ideal": (panda_raw("pose", 0.5, traj={"kind": "quintic", "goal": [0.3, 0.1, 0.5],
                                                      "duration": 0.05}), True),
    "panda_pose_measured_exact": (panda_raw("pose", 1.0, "exact", accel="measured"), True),
    # inside the near-singular region on every tick (w < 1 m² for these arms): the floored Mx
    "planar_measured_regularised": (dict(planar_raw(alpha=0.5, accel="measured"),
                                         safety={"manipulability_min": 1.0}), True),
    "dd3_robust_regularised": (dict(dd3_raw(alpha=1.0), safety={"manipulability_min": 1.0}), True),
    "planar_ideal_exact_planes_blend": (blended(planar_raw(alpha=1.0, direction="exact")), True),
    "planar_measured_fir_blend": (blended(planar_raw(alpha=0.5, accel="measured",
                                                     estimator={"joints": "fir", "objects": "fir"})), False),
    "dd3_robust_blend": (blended(dd3_raw(alpha=0.5)), True),
    "panda_pose_measured_exact_blend": (blended(panda_raw("pose", 1.0, "exact", accel="measured")), True),
}


@pytest.mark.parametrize("case", list(STEP_CASES))
def test_step_equals_reference(case):
    raw, exact_objects = STEP_CASES[case]
    rng = np.random.default_rng(zlib.crc32(case.encode()))  # (hash() of a str changes per process)
    a, q0 = started(raw)
    b, _ = started(raw)
    dt = a.dt
    m = a.m
    q, v = q0.copy(), np.zeros(m)
    obj0 = objects_near(a, q0 + 0.05, np.zeros(m), rng, n_obj=3, spread=0.9)
    planes = (plane_near(a, q0, rng),) if "planes" in case else ()
    recomputed = 0
    active = 0
    for i in range(60):
        qdd = 3.0 * np.sin(0.1 * i + np.arange(m))
        v = v + dt * qdd
        q = q + dt * v
        t = (i + 1) * dt
        drift = 0.02 * np.sin(0.05 * i) * np.ones(3)
        if a.lp == 2:
            drift[2] = 0.0
        pos = obj0.positions + drift
        valid = obj0.valid.copy()
        if i in (30, 31, 32):
            valid[0] = False  # an object lost for a few frames
        obj = ObjectReading(t, pos, valid, obj0.velocities if exact_objects else None,
                            obj0.accelerations if exact_objects else None, planes)
        f3 = np.array([1.0, -2.0, 0.5]) * np.sin(0.07 * i)
        if a.lp == 2:
            f3[2] = 0.0
        fade = 1.0 if i < 50 else 0.6
        meas_v = None if "fir" in case else v.copy()
        st = JointState(t, q.copy(), meas_v, None, f3)
        ca = a.step(st, obj, fade)
        cb = b.step_reference(st, obj, fade)
        close(ca.tau, cb.tau)
        if b.affine is not None:  # ideal mode: the torque affine in θ̈ and F_ext
            aa, ab = a.affine, b.affine
            close(aa.tau, ab.tau)
            close(aa.d_tau_d_qdd, ab.d_tau_d_qdd)
            close(aa.d_tau_d_fext, ab.d_tau_d_fext)
            close(aa.f_used, ab.f_used)
            assert aa.t == ab.t
        else:
            assert a.affine is None
        oa, ob = a.out, b.out_reference
        if oa.t == t:
            recomputed += 1
            assert ob.t == t
            for name in ("X3", "Xd3", "Xdot3", "centres3", "forces3", "distance", "qdd", "tau", "f_ext3"):
                close(getattr(oa, name), getattr(ob, name))
            np.testing.assert_array_equal(oa.active, ob.active)
            assert oa.regularised == ob.regularised == ("regularised" in case)
            act = ob.active
            close(oa.Mo_eff[act], ob.Mo_eff[act])
            active += int(act.sum())
            if b.robust_state is not None:
                ra, rb = a.robust_state, b.robust_state
                for name in ("Xv", "e", "E_V", "xi", "xi_dot", "integral"):
                    close(getattr(ra, name), getattr(rb, name))
                assert ra.calls == rb.calls
                v_row = a.layout.views(a.row)
                close(v_row["Xv"][: a.l], rb.Xv)
                close(v_row["e"][: a.l], rb.e)
                close(v_row["EV"][: a.l], rb.E_V)
    assert recomputed >= 15
    assert active > 0


def test_row_fields_are_the_tick():
    """The row (ncic.record.layout) holds t, qdd, τ, X, X_d, Ẋ, centres, forces, active, distance,
    fade, regularised of the last control tick."""
    rng = np.random.default_rng(11)
    ctrl, q0 = started(planar_raw(alpha=0.5))
    q, v = q0 + 0.05, np.full(ctrl.m, 0.1)
    obj = objects_near(ctrl, q, v, rng)
    cmd = ctrl.step(JointState(0.004, q, v, None, np.zeros(3)), obj, 0.75)
    vw = ctrl.layout.views(ctrl.row)
    out = ctrl.out
    assert vw["t"][0] == 0.004 == out.t
    np.testing.assert_array_equal(vw["tau"], cmd.tau)
    assert vw["fade"][0] == 0.75
    np.testing.assert_array_equal(vw["active"] != 0, out.active)
    assert out.active.any()
    np.testing.assert_array_equal(vw["forces"][:, 2], 0.0)  # planar: z = 0
    assert vw["regularised"][0] == 0.0


# --------------------------------------------------------------------------------------------
# estimators and small linear algebra
# --------------------------------------------------------------------------------------------
def test_joint_estimator_compiled_equals_numpy():
    from ncic.filters import JointEstimator

    rng = np.random.default_rng(5)
    a, b = JointEstimator(7, dt=1e-3), JointEstimator(7, dt=1e-3)
    q0 = rng.standard_normal(7)
    a.reset(q0)
    b.reset(q0)
    q = q0.copy()
    for _ in range(60):
        q = q + 1e-3 * rng.standard_normal(7)
        dq1, ddq1 = a.update_buffers(q)
        dq2, ddq2 = b.update(q)
        close(dq1, dq2)
        close(ddq1, ddq2)
    # no reset: the first sample warm-starts (output exactly 0)
    c = JointEstimator(3)
    y1, y2 = c.update_buffers(np.ones(3))
    np.testing.assert_array_equal(y1, 0.0)
    np.testing.assert_array_equal(y2, 0.0)


def test_fir_object_estimator_compiled_equals_numpy():
    from ncic.filters import FirObjectEstimator

    rng = np.random.default_rng(6)
    a, b = FirObjectEstimator(3, 1e-3), FirObjectEstimator(3, 1e-3)
    pos = rng.standard_normal((3, 3))
    stamp = 0.0
    for i in range(80):
        stamp += 1e-3 if i != 40 else 3e-3  # a dropped frame: tracks restart
        pos = pos + 1e-3 * rng.standard_normal((3, 3))
        valid = np.array([True, i % 17 > 3, i > 10])
        p = pos.copy()
        if i == 25:
            p[2, 1] = np.nan  # a non-finite reading is a lost reading
        for _ in range(1 + (i % 3 == 0)):  # repeated stamps hold the estimate
            pa, va, aa = a.update_buffers(stamp, p, valid)
            pb, vb, ab = b.update(stamp, p, valid)
        np.testing.assert_array_equal(np.isnan(pa), np.isnan(pb))
        for x, y in ((pa, pb), (va, vb), (aa, ab)):
            close(np.nan_to_num(x), np.nan_to_num(y))
        np.testing.assert_array_equal(a._So[3 + 12 * 3:3 + 13 * 3] != 0, b.has_estimate)


def test_log3_equals_pinocchio():
    """Equal to pin.log3 for every angle the orientation error meets; at (and next to) π, where
    log is two-valued and ill-conditioned, a valid logarithm: exp₃(log₃ R) = R."""
    rng = np.random.default_rng(8)
    out = np.zeros(3)
    for ang in [0.0, 1e-9, 1e-5, 1e-3, 0.5, 2.0, 3.0]:
        for _ in range(5):
            axis = rng.standard_normal(3)
            axis /= np.linalg.norm(axis)
            R = pin.exp3(ang * axis)
            K.log3(R, out)
            close(out, pin.log3(R))
    for ang in [np.pi - 2e-2, np.pi - 1e-3, np.pi]:
        for _ in range(5):
            axis = rng.standard_normal(3)
            R = pin.exp3(ang * axis / np.linalg.norm(axis))
            K.log3(R, out)
            np.testing.assert_allclose(pin.exp3(out), R, atol=1e-9)


def test_small_linear_algebra():
    rng = np.random.default_rng(9)
    for n in (2, 3, 6, 7):
        B = rng.standard_normal((n, n))
        A = B @ B.T + n * np.eye(n)
        L = np.zeros((n + 1, n))
        assert K.chol(A, L, n)
        close(L[:n], np.linalg.cholesky(A))
        close(L[n], 1.0 / np.diag(np.linalg.cholesky(A)))
        b = rng.standard_normal(n)
        x = b.copy()
        K.chol_solve(L, x, n)
        close(x, np.linalg.solve(A, b))
        w, V, S = np.zeros(n), np.zeros((n, n)), np.zeros((n, n))
        K.jacobi_eig(A, n, w, V, S)
        close(w, np.linalg.eigvalsh(A))
        close(V @ np.diag(w) @ V.T, A)
        close(V.T @ V, np.eye(n))
    assert not K.chol(-np.eye(3), np.zeros((4, 3)), 3)


# --------------------------------------------------------------------------------------------
# the safety layer's compiled per-tick path
# --------------------------------------------------------------------------------------------
def _layers(rate=True, soft=True, m=4):
    from ncic.safety import SafetyLayer, SafetyLimits

    lim = SafetyLimits(tau_max=np.array([5.0, 4.0, 3.0, 2.0])[:m], q_lower=-1.0, q_upper=1.0, dq_max=3.0,
                       tau_rate_max=200.0 if rate else None, soft_zone=0.2 if soft else 0.0,
                       soft_damping=4.0 if soft else 0.0, ddq_max=50.0, object_timeout_s=0.2, fade_s=0.2,
                       manipulability_min=0.0)
    return SafetyLayer(lim, 1e-3), SafetyLayer(lim, 1e-3)


@pytest.mark.parametrize("rate,soft", [(True, True), (False, True), (True, False), (False, False)])
def test_safety_filter_compiled_equals_numpy(rate, soft):
    """Saturation, rate limit and soft-zone damping: the compiled filter equals the numpy one
    (outputs, flags, saturation counts) on random torques and states, inside and outside the bands."""
    a, b = _layers(rate, soft)
    rng = np.random.default_rng(12)
    a.reset(np.ones(4))
    b.reset(np.ones(4))
    seen = np.zeros(3, dtype=bool)
    for i in range(300):
        tau = rng.standard_normal(4) * 6.0
        if rate and i > 150:  # slow torques: the rate limit lets them through, saturation clips
            tau = np.full(4, 20.0)
        q = rng.uniform(-1.0, 1.0, 4)
        dq = rng.standard_normal(4)
        x = a.filter_torque(tau, q, dq).copy()
        y = b.filter_torque_reference(tau, q, dq).copy()
        np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(a.saturated, b.saturated)
        np.testing.assert_array_equal(a.rate_limited, b.rate_limited)
        np.testing.assert_array_equal(a.soft_damping_active, b.soft_damping_active)
        np.testing.assert_array_equal(a.saturation_ticks, b.saturation_ticks)
        seen |= [a.saturated.any(), a.rate_limited.any(), a.soft_damping_active.any()]
    assert seen[0] and seen[1] == rate and seen[2] == soft  # every stage that is on took part


def test_safety_filter_refuses_nan_and_check_state_compiled():
    from ncic.safety import FaultError

    a, b = _layers()
    q = np.zeros(4)
    with pytest.raises(FaultError) as e:
        a.filter_torque(np.array([0.0, np.nan, 0.0, 0.0]), q, q)
    assert e.value.fault.kind == "nan"
    rng = np.random.default_rng(13)
    for _ in range(300):
        q = rng.uniform(-1.2, 1.2, 4)
        dq = rng.standard_normal(4) * 2.5
        ddq = rng.standard_normal(4) * 40.0 if rng.uniform() < 0.5 else None
        if rng.uniform() < 0.05:
            q[1] = np.nan
        fa, fb = a.check_state(q, dq, ddq, 0.1), b.check_state_reference(q, dq, ddq, 0.1)
        assert fa == fb
