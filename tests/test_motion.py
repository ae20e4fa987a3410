"""The compiled object motions (hal.sim.motion) are the closed forms of hal.sim.environment's docs.

Each kind at many times against its formula written out in numpy, with the operations in the
same order (so the bits agree: no fused multiply-add in the compiled code), the waypoints' ends
and knots, the cosine's rest after ``until``, and the ``[appear, disappear)`` window.
"""

from __future__ import annotations

import numpy as np

from hal.sim.environment import Motion, Observer, PointObject

T = np.concatenate([np.linspace(-0.5, 6.0, 1301), [0.0, 1.0, 2.5, 3.0, 4.0]])


def test_linear_and_static_are_p0_plus_vt():
    p0, v = np.array([1.0, 0.4, 0.0]), np.array([-0.35, 0.02, 0.0])
    lin, st = Motion("linear", p0, velocity=v), Motion("static", p0)
    for t in T:
        x, xd, xdd = lin(t)
        assert np.array_equal(x, p0 + v * t) and np.array_equal(xd, v) and not xdd.any()
        x, xd, xdd = st(t)
        assert np.array_equal(x, p0) and not xd.any() and not xdd.any()


def test_cosine_and_its_rest_after_until():
    c, A, T_, phi, until = np.array([0.5, 0.3, 0.0]), np.array([0.1, 0.05, 0.0]), 2.0, 0.3, 4.0
    m = Motion("cosine", c, amplitude=A, period=T_, phase=phi, until=until)
    w = 2.0 * np.pi / T_
    for t in T:
        x, xd, xdd = m(t)
        tt = min(t, until)
        arg = w * tt + phi
        assert np.array_equal(x, c + A * np.cos(arg))
        if t <= until:
            assert np.array_equal(xd, -A * w * np.sin(arg)) and np.array_equal(xdd, -A * w * w * np.cos(arg))
        else:
            assert not xd.any() and not xdd.any()


def test_waypoints_piecewise_linear_held_at_the_ends():
    pts, ts = np.array([[0.0, 0, 0], [1.0, 0, 0], [1.0, 1.0, 0]]), np.array([0.0, 1.0, 3.0])
    m = Motion("waypoints", pts[0], points=pts, times=ts)
    for t in T:
        x, xd, _ = m(t)
        if t <= ts[0]:
            assert np.array_equal(x, pts[0]) and not xd.any()
        elif t >= ts[-1]:
            assert np.array_equal(x, pts[-1]) and not xd.any()
        else:
            k = int(np.searchsorted(ts, t, side="right") - 1)
            v = (pts[k + 1] - pts[k]) / (ts[k + 1] - ts[k])
            assert np.array_equal(x, pts[k] + v * (t - ts[k])) and np.array_equal(xd, v)


def test_the_camera_sees_every_point_in_its_window():
    pts = [PointObject("a", Motion("static", np.array([0.1, 0.0, 0.0]))),
           PointObject("b", Motion("linear", np.zeros(3), velocity=np.array([0.0, 1.0, 0.0])), appear=1.0,
                       disappear=2.0)]
    see = Observer(pts, [])
    for t in T:
        r = see(t)
        assert r.stamp == t and r.positions.shape == (2, 3)
        assert list(r.valid) == [0.0 <= t, 1.0 <= t < 2.0]  # (appear defaults to 0)
        assert np.array_equal(r.positions[1], np.array([0.0, t, 0.0]))
