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

from dataclasses import dataclass

import numpy as np

from hal.base import ObjectReading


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

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(position, velocity, acceleration) at time ``t``."""
        out = np.zeros((3, 3))
        self.into(t, out)
        return out[0], out[1], out[2]

    def into(self, t: float, out: np.ndarray) -> None:
        """Position, velocity, acceleration at time ``t`` into the rows of ``out`` (3, 3), which
        holds zeros (what a static point's velocity and acceleration are)."""
        if self.kind == "static":
            out[0] = self.p0
            return
        if self.kind == "cosine":
            if t > self.until:
                self.into(self.until, out)
                out[1:] = 0.0
                return
            w = 2.0 * np.pi / self.period
            arg = w * t + self.phase
            A = self.amplitude
            out[0] = self.p0 + A * np.cos(arg)
            out[1] = -A * w * np.sin(arg)
            out[2] = -A * w * w * np.cos(arg)
            return
        if self.kind == "linear":
            out[0] = self.p0 + self.velocity * t
            out[1] = self.velocity
            return
        if self.kind == "waypoints":
            ts, ps = self.times, self.points
            if t <= ts[0]:
                out[0] = ps[0]
                return
            if t >= ts[-1]:
                out[0] = ps[-1]
                return
            k = int(np.searchsorted(ts, t, side="right") - 1)
            v = (ps[k + 1] - ps[k]) / (ts[k + 1] - ts[k])
            out[0] = ps[k] + v * (t - ts[k])
            out[1] = v
            return
        raise ValueError(f"unknown motion {self.kind!r}")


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


def observe(points: list[PointObject], planes: list[Plane], t: float) -> ObjectReading:
    """What an ideal camera sees at time ``t``: exact positions, velocities and accelerations."""
    # called twice per simulated RK4 step (the tick's camera and the end stage share a reading,
    # the midpoint stages another): one zeroed (3, n, 3) block for the three fields, each motion
    # writing its column in place, keeps it cheap
    n = len(points)
    pva = np.zeros((3, n, 3))
    valid = np.zeros(n, dtype=bool)
    for i, o in enumerate(points):
        o.motion.into(t, pva[:, i])
        valid[i] = o.appear <= t < o.disappear  # = o.present(t)
    return ObjectReading(t, pva[0], valid, pva[1], pva[2],
                         tuple([(pl.point, pl.normal) for pl in planes]) if planes else ())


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
