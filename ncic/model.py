"""One Pinocchio pass per tick: everything the NCIC law needs, in task-space rows.

``RobotModel.update(q, v)`` returns a :class:`Kinematics` with

* ``M`` (m×m) joint inertia (CRBA), ``h`` (m,) = C(q, q̇)q̇ + g(q) + D q̇ (paper eq. 1's h;
  Pinocchio's RNEA ignores ``damping``, so the viscous friction D q̇ is added here),
  ``g`` (m,) the gravity part alone (the robust law's ĝ, eq. 50);
* the end-effector position ``X``, velocity ``Xdot = J q̇``, Jacobian ``J`` (l×m) and
  ``Jdv = J̇ q̇`` (the *classical* acceleration at q̈ = 0, docs/paper.md §5);
* for every virtual-sphere centre i its position ``C[i]``, velocity ``Cdot[i]``, Jacobian
  ``Jc[i]`` (l×m, zero columns for joints distal to it, eq. 13) and ``Jcdv[i]``.

Task spaces: ``planar_xy`` (l = 2: rows x, y of the world-aligned linear Jacobian; the arm
moves in the horizontal plane), ``translation`` (l = 3) and ``pose`` (l = 6: position and
orientation; ``J`` is the full world-aligned frame Jacobian [linear; angular], ``Xdot`` the
twist [v; ω], ``Jdv`` [classical linear; angular] acceleration at q̈ = 0, ``R`` the
end-effector rotation). Points (sphere centres) live in ``lp`` = 2 (planar) or 3 dimensions;
``X`` is always the end-effector *position* (lp,). 3-D world vectors for logging are ``X3``
and ``C3``.

The calls are ``computeAllTerms`` (M, nle, g, joint Jacobians), ``forwardKinematics(q, v, 0)``
(so classical accelerations equal J̇q̇), ``updateFramePlacements``, then one
``getFrameJacobian`` and one ``getFrameClassicalAcceleration`` per point.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

TASK_ROWS = {"planar_xy": (0, 2), "translation": (0, 3), "pose": (0, 6)}
POINT_ROWS = {"planar_xy": 2, "translation": 3, "pose": 3}
_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


class ModelError(ValueError):
    """A point or frame the model cannot place (names the offending item)."""


@dataclass(frozen=True)
class PointSpec:
    """Where a virtual-sphere centre sits on the arm.

    ``kind``: ``"end_effector"``; ``"frame"`` (any Pinocchio frame: a joint, a link, a
    fixed frame) plus an optional ``offset`` in that frame; ``"link"``: the point a
    ``fraction`` of the way from the link's origin to its child joint (or to ``to``).
    """

    kind: str
    name: str = ""
    fraction: float = 0.0
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    to: str | None = None


@dataclass
class Kinematics:
    """Per-tick model quantities (see module docstring). Arrays are owned by the model and
    overwritten by the next :meth:`RobotModel.update`; copy what you keep."""

    q: np.ndarray
    v: np.ndarray
    M: np.ndarray
    h: np.ndarray
    g: np.ndarray
    X: np.ndarray
    Xdot: np.ndarray
    J: np.ndarray
    Jdv: np.ndarray
    C: np.ndarray
    Cdot: np.ndarray
    Jc: np.ndarray
    Jcdv: np.ndarray
    X3: np.ndarray
    C3: np.ndarray
    R: np.ndarray


class RobotModel:
    """Pinocchio model + data with operational frames for the end-effector and sphere centres."""

    def __init__(
        self,
        model: pin.Model,
        end_effector: str,
        points: list[PointSpec],
        task_space: str = "planar_xy",
        damping: np.ndarray | None = None,
    ) -> None:
        if task_space not in TASK_ROWS:
            raise ModelError(f"task_space {task_space!r}: one of {sorted(TASK_ROWS)}")
        self.model = model.copy()
        self.task_space = task_space
        r0, r1 = TASK_ROWS[task_space]
        self._rows = slice(r0, r1)
        self.l = r1 - r0
        self.lp = POINT_ROWS[task_space]
        self._prows = slice(0, self.lp)
        self.pose = task_space == "pose"
        self.m = self.model.nv
        self.damping = np.zeros(self.m) if damping is None else np.asarray(damping, dtype=float).copy()
        if not self.model.existFrame(end_effector):
            raise ModelError(f"end-effector frame {end_effector!r} not in the model")
        self.ee_frame = self.model.getFrameId(end_effector)
        self.point_frames = [self._add_point(i, p) for i, p in enumerate(points)]
        # Re-create data after adding frames (docs/paper.md §7.3).
        self.data = self.model.createData()
        k, l, m, lp = len(points), self.l, self.m, self.lp
        self._zero_v = np.zeros(m)
        self._kin = Kinematics(
            q=np.zeros(m), v=np.zeros(m), M=np.zeros((m, m)), h=np.zeros(m), g=np.zeros(m),
            X=np.zeros(lp), Xdot=np.zeros(l), J=np.zeros((l, m)), Jdv=np.zeros(l),
            C=np.zeros((k, lp)), Cdot=np.zeros((k, lp)), Jc=np.zeros((k, lp, m)), Jcdv=np.zeros((k, lp)),
            X3=np.zeros(3), C3=np.zeros((k, 3)), R=np.eye(3),
        )

    @property
    def n_points(self) -> int:
        return len(self.point_frames)

    def _add_point(self, i: int, p: PointSpec) -> int:
        m = self.model
        if p.kind == "end_effector":
            return self.ee_frame
        if p.kind == "frame":
            if not m.existFrame(p.name):
                raise ModelError(f"frame {p.name!r} not in the model")
            if not any(p.offset):
                return m.getFrameId(p.name)
            base = m.frames[m.getFrameId(p.name)]
            placement = base.placement * pin.SE3(np.eye(3), np.asarray(p.offset, dtype=float))
            return m.addFrame(pin.Frame(f"ncic_point{i}", base.parentJoint, m.getFrameId(p.name),
                                        placement, pin.FrameType.OP_FRAME))
        if p.kind == "link":
            if not m.existFrame(p.name, pin.FrameType.BODY):
                raise ModelError(f"link {p.name!r} not in the model")
            fid = m.getFrameId(p.name, pin.FrameType.BODY)
            link = m.frames[fid]
            start = link.placement.translation
            end = self._link_end(link, p.to)
            pos = start + p.fraction * (end - start)
            return m.addFrame(pin.Frame(f"ncic_point{i}", link.parentJoint, fid,
                                        pin.SE3(np.eye(3), pos), pin.FrameType.OP_FRAME))
        raise ModelError(f"unknown point kind {p.kind!r}")

    def _link_end(self, link: pin.Frame, to: str | None) -> np.ndarray:
        """The far end of a link in its parent joint's frame: its child joint, or the frame ``to``,
        or the farthest fixed frame on the same joint (the tip of the last link)."""
        m, j = self.model, link.parentJoint
        if to is not None:
            if not m.existFrame(to):
                raise ModelError(f"frame {to!r} not in the model")
            f = m.frames[m.getFrameId(to)]
            if f.parentJoint == j:
                return f.placement.translation.copy()
            if m.parents[f.parentJoint] == j:
                return (m.jointPlacements[f.parentJoint] * f.placement).translation.copy()
            raise ModelError(f"frame {to!r} is not on link {link.name!r} or its child joint")
        children = [c for c in range(1, m.njoints) if m.parents[c] == j]
        if len(children) == 1:
            return m.jointPlacements[children[0]].translation.copy()
        if len(children) > 1:
            raise ModelError(f"link {link.name!r} has several child joints: give 'to'")
        tips = [f.placement.translation for f in m.frames if f.parentJoint == j]
        tip = max(tips, key=lambda t: float(np.linalg.norm(t)))
        if np.linalg.norm(tip) == 0.0:
            raise ModelError(f"link {link.name!r} has no child joint or tip frame: give 'to'")
        return tip.copy()

    def update(self, q: np.ndarray, v: np.ndarray, rates: bool = True) -> Kinematics:
        """One pass: M, h (+ friction), g, and position/Jacobian/J̇q̇ of EE and every centre.

        ``rates=False`` computes only the centres' positions; :meth:`point_rates` then fills
        ``Jc``, ``Jcdv`` and ``Cdot`` for the spheres that need them (those with an object
        inside), from the same pass — the control tick's way of not paying for idle spheres.
        """
        m, d, kin, rows, prows = self.model, self.data, self._kin, self._rows, self._prows
        kin.q[:] = q
        kin.v[:] = v
        pin.computeAllTerms(m, d, q, v)
        kin.M[:] = d.M
        np.multiply(self.damping, v, out=kin.h)
        kin.h += d.nle
        kin.g[:] = d.g
        pin.forwardKinematics(m, d, q, v, self._zero_v)
        pin.updateFramePlacements(m, d)
        fid = self.ee_frame
        kin.J[:] = pin.getFrameJacobian(m, d, fid, _LWA)[rows]
        oM = d.oMf[fid]
        kin.X3[:] = oM.translation
        kin.X[:] = kin.X3[prows]
        acc = pin.getFrameClassicalAcceleration(m, d, fid, _LWA)
        if self.pose:
            kin.R[:] = oM.rotation
            kin.Jdv[:3] = acc.linear
            kin.Jdv[3:] = acc.angular  # classical and spatial angular accelerations coincide
        else:
            kin.Jdv[:] = acc.linear[rows]
        np.dot(kin.J, v, out=kin.Xdot)
        frames = self.point_frames
        if frames:
            oMf = d.oMf
            kin.C3[:] = [oMf[f].translation for f in frames]
            kin.C[:] = kin.C3[:, prows]
            if rates:
                self.point_rates(range(len(frames)))
        return kin

    def point_rates(self, idx) -> None:
        """Fill ``Jc``, ``Jcdv``, ``Cdot`` of the centres ``idx`` from the last :meth:`update`."""
        m, d, kin, prows, fid = self.model, self.data, self._kin, self._prows, self.ee_frame
        for i in idx:
            f = self.point_frames[i]
            if f == fid:
                kin.Jc[i] = kin.J[prows]
                kin.Jcdv[i] = kin.Jdv[prows]
            else:
                kin.Jc[i] = pin.getFrameJacobian(m, d, f, _LWA)[prows]
                kin.Jcdv[i] = pin.getFrameClassicalAcceleration(m, d, f, _LWA).linear[prows]
            np.dot(kin.Jc[i], kin.v, out=kin.Cdot[i])

    def to_world(self, x: np.ndarray) -> np.ndarray:
        """Point vector(s) (lp,) -> 3-D world vector(s) (z = 0 in ``planar_xy``)."""
        x = np.asarray(x, dtype=float)[..., : self.lp]
        if self.lp == 3:
            return x
        out = np.zeros(x.shape[:-1] + (3,))
        out[..., : self.lp] = x
        return out

    def to_task(self, x3: np.ndarray) -> np.ndarray:
        """3-D world vector(s) -> point coordinates (lp,)."""
        return np.asarray(x3, dtype=float)[..., self._prows]

    def link_frames(self) -> list[tuple[str, np.ndarray, np.ndarray]]:
        """(name, translation, quaternion xyzw) of every body frame after the last update (or the
        compiled tick's Pinocchio pass, which leaves the frame placements to this call)."""
        model = self.model
        pin.updateFramePlacements(model, self.data)
        # the body frames' (index, name), listed once per model: iterating model.frames builds a
        # Python Frame per frame (~0.2 ms per call for a small arm, on every recorded scene)
        bodies = getattr(self, "_body_frames", None)
        if bodies is None or bodies[0] is not model:
            bodies = self._body_frames = (model, [(i, fr.name) for i, fr in enumerate(model.frames)
                                                  if fr.type == pin.FrameType.BODY])
        oMf = self.data.oMf
        out = []
        for i, name in bodies[1]:
            f = oMf[i]
            out.append((name, f.translation.copy(), pin.Quaternion(f.rotation).coeffs().copy()))
        return out
