"""Safety layer: faults, torque filtering, object fade, singular inverse, safe stop, recorder."""

from __future__ import annotations

import numpy as np
import pytest

from ncic.safety import (
    Fault,
    FaultError,
    FlightRecorder,
    ObjectFade,
    SafeStop,
    SafetyLayer,
    SafetyLimits,
    manipulability,
    regularised_inverse,
)

DT = 1e-3


def limits(**kw) -> SafetyLimits:
    # every limit is given (SafetyLimits has no defaults; a run's come from safety.* via ncic.resolve):
    # no slew or acceleration limit, no soft band, the config's documented object fade
    base = dict(tau_max=[10.0, 20.0, 5.0], q_lower=[-2.0, -2.0, -2.30], q_upper=[2.0, 2.0, 2.30],
                dq_max=[3.0, 3.0, 3.0], tau_rate_max=None, ddq_max=None, soft_zone=0.0, soft_damping=0.0,
                object_timeout_s=0.2, fade_s=0.2, manipulability_min=0.0)
    base.update(kw)
    return SafetyLimits(**base)


# ---------------------------------------------------------------------------------------------
# state checks
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("which", ["q", "dq", "ddq"])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_state_is_a_nan_fault_naming_the_joint(which, bad):
    layer = SafetyLayer(limits(), DT)
    x = {"q": np.zeros(3), "dq": np.zeros(3), "ddq": np.zeros(3)}
    x[which][1] = bad
    f = layer.check_state(x["q"], x["dq"], x["ddq"], t=1.5)
    assert isinstance(f, Fault) and f.kind == "nan" and f.joint == 1 and f.t == 1.5
    assert f.reason.startswith(f"joint j2 {which} is")


def test_hard_limit_fault_names_joint_and_values():
    layer = SafetyLayer(limits(), DT)
    assert layer.check_state(np.array([2.0, -2.0, 2.30]), np.zeros(3)) is None  # on the limit: ok
    f = layer.check_state(np.array([0.0, 0.0, 2.31]), np.zeros(3), t=0.25)
    assert f == Fault("joint_limit", "joint j3 position 2.3100 rad beyond hard limit 2.3000", 0.25, 2)
    f = layer.check_state(np.array([-2.05, 0.0, 0.0]), np.zeros(3))
    assert f.kind == "joint_limit" and f.reason == "joint j1 position -2.0500 rad beyond hard limit -2.0000"
    named = SafetyLayer(limits(), DT, joint_names=["shoulder", "elbow", "wrist"])
    assert "joint elbow" in named.check_state(np.array([0.0, 2.5, 0.0]), np.zeros(3)).reason


def test_velocity_limit_fault():
    layer = SafetyLayer(limits(), DT)
    assert layer.check_state(np.zeros(3), np.array([3.0, -3.0, 0.0])) is None
    f = layer.check_state(np.zeros(3), np.array([0.0, -3.01, 0.0]))
    assert f.kind == "velocity_limit" and f.joint == 1 and "-3.01 rad/s" in f.reason


@pytest.mark.parametrize("which", ["q", "dq", "ddq"])
def test_sensor_shape_mismatch_is_a_sensor_fault(which):
    """A reading of the wrong length (a drive missing from a frame, a mis-sized estimator) is a
    "sensor" fault naming the signal, never a numpy broadcast error or a silent pass."""
    layer = SafetyLayer(limits(), DT)
    x = {"q": np.zeros(3), "dq": np.zeros(3), "ddq": np.zeros(3)}
    x[which] = np.zeros(2)
    f = layer.check_state(x["q"], x["dq"], x["ddq"], t=0.7)
    assert f == Fault("sensor", f"{which} has shape (2,), expected (3,)", 0.7)
    # one element: broadcasts in numpy, must still be refused
    x[which] = np.zeros(1)
    assert layer.check_state(x["q"], x["dq"], x["ddq"]).kind == "sensor"


@pytest.mark.parametrize("which", ["tau", "q", "dq"])
def test_filter_torque_shape_mismatch_raises_a_sensor_fault(which):
    layer = SafetyLayer(limits(), DT)
    x = {"tau": np.zeros(3), "q": np.zeros(3), "dq": np.zeros(3)}
    x[which] = np.zeros(4)
    with pytest.raises(FaultError) as e:
        layer.filter_torque(x["tau"], x["q"], x["dq"], t=1.25)
    assert e.value.fault == Fault("sensor", f"{which} has shape (4,), expected (3,)", 1.25)


def test_acceleration_limit_faults_only_when_configured():
    """ddq_max bounds |θ̈| (kind velocity_limit, "acceleration" in the reason); without it only
    NaN/inf in ddq_est is a fault — a huge finite acceleration passes."""
    on = SafetyLayer(limits(ddq_max=[50.0, 50.0, 50.0]), DT)
    assert on.check_state(np.zeros(3), np.zeros(3), np.array([50.0, -50.0, 0.0])) is None  # on the bound
    f = on.check_state(np.zeros(3), np.zeros(3), np.array([0.0, 0.0, -50.5]), t=0.3)
    assert f == Fault("velocity_limit", "joint j3 acceleration -50.5 rad/s^2 beyond limit 50.0", 0.3, 2)
    off = SafetyLayer(limits(), DT)
    assert off.check_state(np.zeros(3), np.zeros(3), np.array([1e300, 0.0, 0.0])) is None
    with pytest.raises(ValueError, match="ddq_max"):
        limits(ddq_max=[1.0, 0.0, 1.0])


# ---------------------------------------------------------------------------------------------
# torque filter
# ---------------------------------------------------------------------------------------------
def test_nan_torque_is_never_returned():
    layer = SafetyLayer(limits(tau_rate_max=[1e3] * 3), DT)
    good = layer.filter_torque(np.array([0.5, 0.5, 0.5]), np.zeros(3), np.zeros(3)).copy()
    for bad in (np.array([np.nan, 0, 0]), np.array([0, np.inf, 0])):
        with pytest.raises(FaultError) as e:
            layer.filter_torque(bad, np.zeros(3), np.zeros(3), t=2.0)
        assert e.value.fault.kind == "nan" and "torque refused" in e.value.fault.reason
    with pytest.raises(FaultError):  # NaN velocity would make the damping NaN
        layer.filter_torque(np.zeros(3), np.zeros(3), np.array([0, 0, np.nan]))
    # the rate limiter still continues from the last good command (0.5), not from garbage
    out = layer.filter_torque(np.array([5.0, 5.0, 5.0]), np.zeros(3), np.zeros(3))
    np.testing.assert_allclose(out, good + 1.0, atol=1e-12)


def test_saturation_to_exact_limits_and_counting():
    layer = SafetyLayer(limits(), DT)
    for _ in range(5):
        out = layer.filter_torque(np.array([100.0, -100.0, 3.0]), np.zeros(3), np.zeros(3))
    np.testing.assert_array_equal(out, [10.0, -20.0, 3.0])
    np.testing.assert_array_equal(layer.saturated, [True, True, False])
    np.testing.assert_array_equal(layer.saturation_ticks, [5, 5, 0])


def test_huge_finite_torque_is_saturated_not_refused():
    layer = SafetyLayer(limits(), DT)
    out = layer.filter_torque(np.array([1e200, -1e200, 0.0]), np.zeros(3), np.zeros(3))
    np.testing.assert_array_equal(out, [10.0, -20.0, 0.0])


def test_rate_limit_is_exact_one_newton_metre_per_tick():
    # step of 100 N m with 1000 N m/s at dt = 1 ms => +1 N m per tick until reached
    layer = SafetyLayer(limits(tau_max=[200.0] * 3, tau_rate_max=[1000.0] * 3), DT)
    z = np.zeros(3)
    outs = np.array([layer.filter_torque(np.array([100.0, -100.0, 0.5]), z, z).copy() for _ in range(120)])
    k = np.arange(1, 121)
    np.testing.assert_allclose(outs[:, 0], np.minimum(k, 100.0), atol=1e-9)
    np.testing.assert_allclose(outs[:, 1], -np.minimum(k, 100.0), atol=1e-9)
    np.testing.assert_allclose(outs[:, 2], 0.5, atol=1e-12)  # inside the band from the first tick
    assert np.max(np.abs(np.diff(outs, axis=0))) <= 1.0 + 1e-9
    # the step back down is rate limited too
    down = layer.filter_torque(np.zeros(3), z, z)
    np.testing.assert_allclose(down[:2], [99.0, -99.0], atol=1e-9)


def test_rate_limited_flag_marks_exactly_the_clipped_joints():
    """``rate_limited[i]`` is True on the ticks where joint i's step |τ − τ_prev| exceeded
    tau_rate_max·dt (here 2 N m per tick) and was clipped, False otherwise."""
    layer = SafetyLayer(limits(tau_max=[100.0] * 3, tau_rate_max=[2000.0] * 3), DT)
    z = np.zeros(3)
    layer.filter_torque(np.array([5.0, 1.5, -2.0]), z, z)  # steps 5, 1.5, 2 (on the bound: not clipped)
    np.testing.assert_array_equal(layer.rate_limited, [True, False, False])
    out = layer.filter_torque(np.array([5.0, 1.5, -2.0]), z, z)  # joint 1 still 3 N m short
    np.testing.assert_array_equal(layer.rate_limited, [True, False, False])
    np.testing.assert_allclose(out, [4.0, 1.5, -2.0], atol=1e-12)
    layer.filter_torque(np.array([5.0, 1.5, -2.0]), z, z)
    np.testing.assert_array_equal(layer.rate_limited, [False, False, False])  # the last 1 N m: free
    layer.filter_torque(np.array([5.0, 1.5, 10.0]), z, z)
    np.testing.assert_array_equal(layer.rate_limited, [False, False, True])


def test_reset_from_measured_torque_is_bumpless():
    """At activation the rate limiter starts from the drives' measured torque (``reset(tau)``):
    the first command moves at most tau_rate_max·dt away from it, not from zero; a measured
    torque beyond tau_max is clipped first (the limiter never starts outside the saturation)."""
    layer = SafetyLayer(limits(tau_max=[10.0, 20.0, 5.0], tau_rate_max=[1000.0] * 3), DT)  # 1 N m/tick
    measured = np.array([8.0, -15.0, 7.0])  # joint 3 above its 5 N m limit
    layer.reset(measured)
    z = np.zeros(3)
    out = layer.filter_torque(np.array([8.2, 0.0, 5.0]), z, z).copy()
    np.testing.assert_allclose(out, [8.2, -14.0, 5.0], atol=1e-12)  # from 8, -15, clip(7) = 5
    np.testing.assert_array_equal(layer.rate_limited, [False, True, False])
    fresh = SafetyLayer(limits(tau_max=[10.0, 20.0, 5.0], tau_rate_max=[1000.0] * 3), DT)
    np.testing.assert_allclose(fresh.filter_torque(np.array([8.2, 0.0, 5.0]), z, z), [1.0, 0.0, 1.0])
    layer.reset()  # back to zero
    np.testing.assert_allclose(layer.filter_torque(np.array([8.2, 0.0, 5.0]), z, z), [1.0, 0.0, 1.0])


def test_soft_zone_damps_only_when_moving_towards_the_limit():
    # upper limit 2.0, zone 0.2 => band [1.8, 2.0]; b = 5 N m s/rad; ramp rho = depth / zone
    lim = limits(q_lower=[-2.0] * 3, q_upper=[2.0] * 3, soft_zone=0.2, soft_damping=5.0,
                 tau_max=[100.0] * 3)
    layer = SafetyLayer(lim, DT)
    q = np.array([1.9, 1.9, 1.7])  # rho = 0.5, 0.5, outside the band
    out = layer.filter_torque(np.zeros(3), q, np.array([1.0, -1.0, 1.0]))
    np.testing.assert_allclose(out, [-5.0 * 1.0 * 0.5, 0.0, 0.0], atol=1e-12)
    np.testing.assert_array_equal(layer.soft_damping_active, [True, False, False])
    # lower side: q = -1.95 => rho = 0.75, moving down at 2 rad/s => +7.5 N m
    out = layer.filter_torque(np.array([1.0, 1.0, 1.0]), np.array([-1.95, -1.95, 0.0]),
                              np.array([-2.0, 2.0, -2.0]))
    np.testing.assert_allclose(out, [1.0 + 7.5, 1.0, 1.0], atol=1e-12)
    # continuity: no jump entering the band (rho = 0 at its inner edge), full b at the limit
    edge = layer.filter_torque(np.zeros(3), np.array([1.8, 2.0, 0.0]), np.array([1.0, 1.0, 1.0]))
    np.testing.assert_allclose(edge, [0.0, -5.0, 0.0], atol=1e-12)


def test_soft_zone_damping_dissipates_energy_of_a_joint_coasting_into_the_limit():
    # 1-DoF, inertia 0.1 kg m^2, coasting at 1 rad/s into the band: the damping can only remove
    # kinetic energy (power -b rho dq^2 <= 0); it must slow the joint down before the hard limit.
    lim = limits(tau_max=[50.0], q_lower=[-1.0], q_upper=[1.0], dq_max=[10.0], soft_zone=0.3, soft_damping=2.0)
    layer = SafetyLayer(lim, DT)
    inertia, q, dq = 0.1, np.array([0.5]), np.array([1.0])
    e0, energies = 0.5 * inertia * dq[0] ** 2, []
    for _ in range(3000):
        tau = layer.filter_torque(np.zeros(1), q, dq)
        dq = dq + DT * tau / inertia
        q = q + DT * dq
        energies.append(0.5 * inertia * dq[0] ** 2)
    assert np.all(np.diff(energies) <= 1e-15) and energies[-1] < 0.01 * e0
    assert q[0] < 1.0  # never reached the hard limit


# ---------------------------------------------------------------------------------------------
# object fade
# ---------------------------------------------------------------------------------------------
def test_object_fade_is_continuous_and_reaches_zero_at_timeout_plus_fade():
    timeout, fade = 0.1, 0.2
    layer = SafetyLayer(limits(object_timeout_s=timeout, fade_s=fade), DT)
    t = np.arange(0, 1001) * DT  # 0 .. 1 s
    stamp = 0.0  # last valid reading at t = 0, object lost after
    vals = np.array([layer.object_fade(ti, stamp if ti < 0.5 else ti) for ti in t])  # back at 0.5 s
    assert np.all(vals[t <= timeout] == 1.0)
    np.testing.assert_allclose(vals[200], 0.5, atol=1e-9)  # halfway through the fade
    assert vals[300] == pytest.approx(0.0, abs=1e-12) and np.all(vals[301:500] == 0.0)
    assert np.max(np.abs(np.diff(vals))) <= DT / fade + 1e-12  # no jump, out or back in
    np.testing.assert_allclose(vals[700], 1.0, atol=1e-9)  # fades back in over fade_s
    assert vals[600] == pytest.approx(101 * DT / fade, abs=1e-9)  # ramp starts at the first fresh tick


def test_object_fade_without_any_valid_reading_is_zero():
    f = ObjectFade(0.1, 0.2)
    assert f(0.0, None) == 0.0 and f(0.001, float("nan")) == 0.0
    step = ObjectFade(0.1, 0.0)  # fade_s = 0: a step at the timeout
    assert step(0.1, 0.0) == 1.0 and step(0.1001, 0.0) == 0.0


# ---------------------------------------------------------------------------------------------
# singularities: planar 2-link (closed-form M and J)
# ---------------------------------------------------------------------------------------------
L1, L2, M1, M2, LC1, LC2, I1, I2 = 1.0, 0.8, 2.0, 1.5, 0.5, 0.4, 0.2, 0.1


def two_link(q1: float, q2: float) -> tuple[np.ndarray, np.ndarray]:
    c2 = np.cos(q2)
    m11 = M1 * LC1**2 + I1 + M2 * (L1**2 + LC2**2 + 2 * L1 * LC2 * c2) + I2
    m12 = M2 * (LC2**2 + L1 * LC2 * c2) + I2
    m22 = M2 * LC2**2 + I2
    M = np.array([[m11, m12], [m12, m22]])
    s1, c1, s12, c12 = np.sin(q1), np.cos(q1), np.sin(q1 + q2), np.cos(q1 + q2)
    J = np.array([[-L1 * s1 - L2 * s12, -L2 * s12], [L1 * c1 + L2 * c12, L2 * c12]])
    return M, J


def test_manipulability_closed_form():
    for q2 in (0.0, 0.3, 1.2, -2.0):
        _, J = two_link(0.7, q2)
        # sqrt of det(J J^T): at the singularity round-off in det (1e-16) shows as ~1e-8
        assert manipulability(J) == pytest.approx(L1 * L2 * abs(np.sin(q2)), abs=1e-7)


def test_regularised_inverse_exact_away_from_singularity():
    M, J = two_link(0.4, 1.2)
    A = J @ np.linalg.solve(M, J.T)
    Ainv, reg = regularised_inverse(A, 0.05)
    assert not reg
    np.testing.assert_allclose(Ainv, np.linalg.inv(A), rtol=1e-12, atol=1e-12)


def test_regularised_inverse_bounded_at_full_stretch_and_exact_in_the_good_direction():
    sigma_min = 0.05  # => task inertia capped at 20 kg
    M, J = two_link(0.4, 0.0)  # arm fully stretched: J has rank 1
    A = J @ np.linalg.solve(M, J.T)
    assert np.linalg.matrix_rank(A, tol=1e-10) == 1
    Ainv, reg = regularised_inverse(A, sigma_min)
    assert reg and np.all(np.isfinite(Ainv))
    assert np.linalg.norm(Ainv, 2) <= 1.0 / sigma_min + 1e-9
    np.testing.assert_allclose(Ainv, Ainv.T, atol=1e-12)
    s, U = np.linalg.eigh(A)
    u_good = U[:, 1]  # the tangential direction is still controllable: inverted exactly
    np.testing.assert_allclose(Ainv @ (A @ u_good), u_good, atol=1e-9)
    # continuous and bounded through the singularity (q2 from -0.2 to 0.2)
    norms = []
    for q2 in np.linspace(-0.2, 0.2, 401):
        M, J = two_link(0.4, q2)
        Ai, _ = regularised_inverse(J @ np.linalg.solve(M, J.T), sigma_min)
        norms.append(np.linalg.norm(Ai, 2))
    norms = np.array(norms)
    assert norms.max() <= 1.0 / sigma_min + 1e-9
    assert np.max(np.abs(np.diff(norms))) < 0.05 * norms.max()  # no jump
    # without regularisation the plain inverse blows up near the singularity
    M, J = two_link(0.4, 1e-4)
    assert np.linalg.norm(np.linalg.inv(J @ np.linalg.solve(M, J.T)), 2) > 1e3 / sigma_min
    # the layer's helper uses task_inertia_max = 1/sigma_min
    layer = SafetyLayer(limits(task_inertia_max=20.0), DT)
    Mx = layer.task_inertia(J @ np.linalg.solve(M, J.T))
    assert layer.regularised and np.linalg.norm(Mx, 2) <= 20.0 + 1e-9


# ---------------------------------------------------------------------------------------------
# safe stop
# ---------------------------------------------------------------------------------------------
def test_safe_stop_damps_velocity_exponentially_and_saturates():
    inertia, b, dt = 0.5, 2.0, 1e-4
    stop = SafeStop(damping=b, tau_max=100.0, duration_s=1.0, m=1)
    assert not stop.triggered and not stop.done(10.0)
    stop.trigger(0.0, "overrun")
    stop.trigger(0.5, "second")  # keeps the first
    assert stop.reason == "overrun" and stop.t_trigger == 0.0
    w, n = np.array([1.0]), 0
    while not stop.done(n * dt):
        w = w + dt * stop.torque(w) / inertia  # explicit Euler of I dw/dt = -b w
        n += 1
    assert abs(n - 10_000) <= 1
    assert w[0] == pytest.approx((1 - b * dt / inertia) ** n, rel=1e-12)  # exact discrete decay
    assert w[0] == pytest.approx(np.exp(-b * n * dt / inertia), rel=2e-3)  # exp(-4) = 0.0183
    sat = SafeStop(damping=[2.0, 2.0], tau_max=[5.0, 3.0], duration_s=0.1)
    np.testing.assert_array_equal(sat.torque(np.array([10.0, -10.0])), [-5.0, 3.0])
    np.testing.assert_array_equal(sat.torque(np.array([1.0, np.nan])), [-2.0, 0.0])


# ---------------------------------------------------------------------------------------------
# flight recorder
# ---------------------------------------------------------------------------------------------
def test_flight_recorder_order_and_wrap():
    fr = FlightRecorder(5, {"q": 2, "tau": 2})
    for i in range(3):
        fr.push(i * 0.001, q=np.array([i, 2 * i]), tau=np.array([-i, 0.0]))
    d = fr.dump()
    assert len(fr) == 3 and d["t"] == [0.0, 0.001, 0.002] and d["q"] == [[0, 0], [1, 2], [2, 4]]
    for i in range(3, 8):
        fr.push(i * 0.001, q=np.array([i, 2 * i]))  # tau not given: NaN, not a stale row
    d = fr.dump()
    assert len(fr) == 5
    assert d["t"] == pytest.approx([0.003, 0.004, 0.005, 0.006, 0.007])
    assert d["q"] == [[i, 2 * i] for i in range(3, 8)]
    assert all(np.isnan(v) for row in d["tau"] for v in row)
    with pytest.raises(KeyError):
        fr.push(0.0, qq=np.zeros(2))


def test_limits_validation():
    with pytest.raises(ValueError, match="q_lower"):
        limits(q_lower=[3.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="dq_max"):
        limits(dq_max=[1.0, 2.0])
    with pytest.raises(ValueError, match="soft_zone"):
        limits(soft_zone=3.0)
    lim = limits(soft_zone=0.1)
    assert lim.soft_zone.shape == (3,) and lim.m == 3
