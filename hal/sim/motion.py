"""The simulated world's object motions as compiled arithmetic on a table, one row per point.

:class:`hal.sim.environment.Motion` describes a motion; :func:`motion_table` packs a list of
points into a float64 table (and the waypoints into a second one), and :func:`motion_eval`
evaluates every point at time ``t``: position, velocity, acceleration and whether it is present
(``appear ≤ t < disappear``). The sim backend's camera (:class:`hal.sim.environment.Observer`) and
the lean simulated tick (:mod:`ncic.sim_kernel`, from inside its compiled calls) both use it, so
the two see the same bits.

* ``static``: X = p0;
* ``cosine``: X = p0 + A cos(ωt + φ), Ẋ = −A ω sin(ωt + φ), Ẍ = −A ω² cos(ωt + φ), ω = 2π/T,
  held at rest at its position of t = ``until`` after it;
* ``linear``: X = p0 + v t, Ẋ = v;
* ``waypoints``: piecewise linear through (tᵢ, pᵢ), held at the ends.
"""

from __future__ import annotations

import numpy as np
from numba import njit

KINDS = {"static": 0, "linear": 1, "cosine": 2, "waypoints": 3}
K_STATIC, K_LINEAR, K_COSINE, K_WAYPOINTS = 0, 1, 2, 3
# columns of the motion table
(M_KIND, M_P0, M_AMP, M_PERIOD, M_PHASE, M_VEL, M_UNTIL, M_APPEAR, M_DISAPPEAR, M_WP0, M_WPN) = (
    0, 1, 4, 7, 8, 9, 12, 13, 14, 15, 16)
M_WIDTH = 17


def motion_table(points) -> tuple[np.ndarray, np.ndarray]:
    """(MT (n, M_WIDTH), WP (w, 4): rows (t, x, y, z) of every waypoint motion) for a list of
    :class:`hal.sim.environment.PointObject` (or of motions: ``appear`` 0, ``disappear`` ∞)."""
    n = len(points)
    MT = np.zeros((n, M_WIDTH))
    wps: list[np.ndarray] = []
    w = 0
    for i, o in enumerate(points):
        mo = getattr(o, "motion", o)
        if mo.kind not in KINDS:
            raise ValueError(f"unknown motion {mo.kind!r}")
        row = MT[i]
        row[M_KIND] = KINDS[mo.kind]
        row[M_P0:M_P0 + 3] = mo.p0
        if mo.amplitude is not None:
            row[M_AMP:M_AMP + 3] = mo.amplitude
        row[M_PERIOD], row[M_PHASE], row[M_UNTIL] = mo.period, mo.phase, mo.until
        if mo.velocity is not None:
            row[M_VEL:M_VEL + 3] = mo.velocity
        row[M_APPEAR] = getattr(o, "appear", 0.0)
        row[M_DISAPPEAR] = getattr(o, "disappear", np.inf)
        if mo.kind == "waypoints":
            ts, ps = np.asarray(mo.times, dtype=float), np.asarray(mo.points, dtype=float).reshape(-1, 3)
            wps.append(np.column_stack([ts, ps]))
            row[M_WP0], row[M_WPN] = w, ts.size
            w += ts.size
    WP = np.concatenate(wps) if wps else np.zeros((0, 4))
    return MT, np.ascontiguousarray(WP)


@njit(cache=True)
def motion_eval(t, MT, WP, pos, vel, acc, valid):
    """Every point of the table at time ``t`` into ``pos``, ``vel``, ``acc`` (n, 3) and ``valid``
    (n,) (module docstring; the operations in the order of the formulas, no fused multiply-add)."""
    for i in range(MT.shape[0]):
        for a in range(3):
            vel[i, a] = 0.0
            acc[i, a] = 0.0
        kind = MT[i, M_KIND]
        if kind == K_STATIC:
            for a in range(3):
                pos[i, a] = MT[i, M_P0 + a]
        elif kind == K_LINEAR:
            for a in range(3):
                v = MT[i, M_VEL + a]
                pos[i, a] = MT[i, M_P0 + a] + v * t
                vel[i, a] = v
        elif kind == K_COSINE:
            moving = t <= MT[i, M_UNTIL]
            tt = t if moving else MT[i, M_UNTIL]
            w = 2.0 * np.pi / MT[i, M_PERIOD]
            arg = w * tt + MT[i, M_PHASE]
            c, s = np.cos(arg), np.sin(arg)
            for a in range(3):
                A = MT[i, M_AMP + a]
                pos[i, a] = MT[i, M_P0 + a] + A * c
                if moving:
                    vel[i, a] = -A * w * s
                    acc[i, a] = -A * w * w * c
        else:  # waypoints
            w0, nw = int(MT[i, M_WP0]), int(MT[i, M_WPN])
            if t <= WP[w0, 0]:
                for a in range(3):
                    pos[i, a] = WP[w0, 1 + a]
            elif t >= WP[w0 + nw - 1, 0]:
                for a in range(3):
                    pos[i, a] = WP[w0 + nw - 1, 1 + a]
            else:
                k = w0
                while WP[k + 1, 0] <= t:  # the segment [t_k, t_k+1) holding t
                    k += 1
                dt = WP[k + 1, 0] - WP[k, 0]
                for a in range(3):
                    v = (WP[k + 1, 1 + a] - WP[k, 1 + a]) / dt
                    pos[i, a] = WP[k, 1 + a] + v * (t - WP[k, 0])
                    vel[i, a] = v
        valid[i] = MT[i, M_APPEAR] <= t and t < MT[i, M_DISAPPEAR]


def compile_motion() -> None:
    """Load (or, once, compile) :func:`motion_eval` for its one signature."""
    from numba import typeof, types

    if not motion_eval.signatures:
        a2 = typeof(np.zeros((1, 3)))
        motion_eval.compile((types.float64, a2, typeof(np.zeros((1, 4))), a2, a2, a2, typeof(np.zeros(1, dtype=bool))))
