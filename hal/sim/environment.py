"""The simulated world: object motions with exact derivatives, and one-sided surface contact.

Motions are closed-form so that the ``ideal`` mode gets exact Ẋ_o, Ẍ_o:

* ``static``: X_o = p.
* ``cosine``: X_o = c + A cos(2πt/T + φ) (the Fig. 8 object).
* ``linear``: X_o = p0 + v t (the Fig. 11 object passing the arm).
* ``waypoints``: piecewise linear, held at the ends.

Contact with a plane (point p, outward normal n) follows eq. (16) in its physically
consistent, unilateral form (docs/paper.md §1.5, I9): with penetration δ = −nᵀ(X − p) > 0,

    F_ext = n · max(0, Kw δ − Bw nᵀẊ − Mw nᵀẌ)

applied at the end-effector; the Mw term makes it depend on the arm's acceleration.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hal.base import ObjectReading
from hal.sim.motion import compile_motion, motion_eval, motion_table


@dataclass
class Motion:
    kind: str
    p0: np.ndarray
    amplitude: np.ndarray | None = None
    period: float = 1.0
    phase: float = 0.0
    velocity: np.ndarray | None = None
    points: np.ndarray | None = None
    times: np.ndarray | None = None
    until: float = np.inf
    #: this motion's row of the compiled motion table, built at the first call
    _table: tuple[np.ndarray, np.ndarray] | None = field(default=None, init=False, repr=False, compare=False)

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(position, velocity, acceleration) at time ``t`` (:func:`hal.sim.motion.motion_eval`)."""
        tab = self._table
        if tab is None:  # (the motion does not change after it is built)
            tab = self._table = motion_table([self])
        out = np.zeros((3, 1, 3))
        motion_eval(float(t), tab[0], tab[1], out[0], out[1], out[2], np.zeros(1, dtype=bool))
        return out[0, 0], out[1, 0], out[2, 0]


@dataclass
class PointObject:
    name: str
    motion: Motion
    appear: float = 0.0
    disappear: float = np.inf

    def present(self, t: float) -> bool:
        return self.appear <= t < self.disappear


@dataclass
class Plane:
    name: str
    point: np.ndarray
    normal: np.ndarray
    contact: bool
    Mw: float
    Bw: float
    Kw: float

    def contact_terms(self, X: np.ndarray, Xdot: np.ndarray, Jdv: np.ndarray) -> tuple[float, float] | None:
        """(Fn0, Mw) with F_n = Fn0 − Mw nᵀ J q̈ while penetrating (Fn0 holds −Mw nᵀ J̇q̇), else None."""
        if not self.contact:
            return None
        delta = -float(self.normal @ (X - self.point))
        if delta <= 0.0:
            return None
        vn = float(self.normal @ Xdot)
        return self.Kw * delta - self.Bw * vn - self.Mw * float(self.normal @ Jdv), self.Mw


class Observer:
    """What an ideal camera sees of one world at time ``t`` (exact positions, velocities and
    accelerations), from the compiled motion table (:mod:`hal.sim.motion`): the sim backend's
    camera, and the same bits the lean simulated tick computes from the same table."""

    def __init__(self, points: list[PointObject], planes: list[Plane]) -> None:
        self.points = points
        self.n = len(points)
        self.planes = tuple([(pl.point, pl.normal) for pl in planes]) if planes else ()
        self.table, self.waypoints = motion_table(points)
        compile_motion()

    def __call__(self, t: float) -> ObjectReading:
        n = self.n
        pva = np.empty((3, n, 3))
        valid = np.empty(n, dtype=bool)
        motion_eval(float(t), self.table, self.waypoints, pva[0], pva[1], pva[2], valid)
        return ObjectReading(t, pva[0], valid, pva[1], pva[2], self.planes)


def _vec3(v) -> np.ndarray:
    a = np.zeros(3)
    a[: len(v)] = v
    return a


def build_environment(objects_cfg) -> tuple[list[PointObject], list[Plane]]:
    """From the validated ``objects:`` list of the run config."""
    points, planes = [], []
    for o in objects_cfg:
        if o.kind == "plane":
            n = _vec3(o.normal)
            planes.append(Plane(o.name, _vec3(o.point), n / np.linalg.norm(n), o.contact, o.Mw, o.Bw, o.Kw))
            continue
        if o.motion is None:
            motion = Motion("static", _vec3(o.position))
        elif o.motion.kind == "cosine":
            motion = Motion("cosine", _vec3(o.motion.center), amplitude=_vec3(o.motion.amplitude),
                            period=o.motion.period, phase=np.deg2rad(o.motion.phase_deg), until=o.motion.until)
        elif o.motion.kind == "linear":
            motion = Motion("linear", _vec3(o.motion.start), velocity=_vec3(o.motion.velocity))
        else:
            motion = Motion("waypoints", _vec3(o.motion.points[0]),
                            points=np.array([_vec3(p) for p in o.motion.points]),
                            times=np.asarray(o.motion.times, dtype=float))
        points.append(PointObject(o.name, motion, o.appear, o.disappear))
    return points, planes
