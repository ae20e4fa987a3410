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
        z = np.zeros(3)
        if self.kind == "static":
            return self.p0, z, z
        if self.kind == "cosine":
            if t > self.until:
                return self(self.until)[0], z, z
            w = 2.0 * np.pi / self.period
            arg = w * t + self.phase
            A = self.amplitude
            return self.p0 + A * np.cos(arg), -A * w * np.sin(arg), -A * w * w * np.cos(arg)
        if self.kind == "linear":
            return self.p0 + self.velocity * t, self.velocity, z
        if self.kind == "waypoints":
            ts, ps = self.times, self.points
            if t <= ts[0]:
                return ps[0], z, z
            if t >= ts[-1]:
                return ps[-1], z, z
            k = int(np.searchsorted(ts, t, side="right") - 1)
            v = (ps[k + 1] - ps[k]) / (ts[k + 1] - ts[k])
            return ps[k] + v * (t - ts[k]), v, z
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
    n = len(points)
    pos, vel, acc = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3))
    valid = np.zeros(n, dtype=bool)
    for i, o in enumerate(points):
        pos[i], vel[i], acc[i] = o.motion(t)
        valid[i] = o.present(t)
    return ObjectReading(t, pos, valid, vel, acc, tuple((pl.point, pl.normal) for pl in planes))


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
