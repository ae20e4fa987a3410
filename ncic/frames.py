"""The body frames' world poses for ``/tf``, compiled from the joint placements of a model pass.

A body frame f on joint j has the world pose ᵒMf = ᵒMj · ʲMf (Pinocchio's
``updateFramePlacements``): R = Rj Rf, p = Rj pf + pj. :func:`body_poses` computes them for
every body frame at once from the joint placements the tick's Pinocchio pass left in
``data.oMi`` (read by address, :class:`ncic.kernel.TickKernel`), with each rotation as a unit
quaternion (x, y, z, w) by the method Eigen's ``Quaternion(Matrix3)`` uses (the trace, or the
largest diagonal element) — what :meth:`ncic.model.RobotModel.link_frames` returns, without a
Pinocchio call and a Python object per frame.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
from numba import njit

from ncic.kernel import _mem


@njit(cache=True)
def body_poses(aomi, nj, joints, placements, out):
    """``out[f]`` = (p, quaternion xyzw) of body frame f on joint ``joints[f]`` with placement
    ``placements[f]`` (R column-major (9), p (3)); ``aomi``: the address of ``data.oMi``
    (``nj`` blocks of 12 doubles: R column-major, p)."""
    oMi = _mem(aomi, 12 * nj)
    R = np.empty((3, 3))
    for f in range(joints.shape[0]):
        b = 12 * joints[f]
        P = placements[f]
        for r in range(3):
            s = oMi[b + 9 + r]
            for a in range(3):
                s += oMi[b + 3 * a + r] * P[9 + a]
            out[f, r] = s
            for c in range(3):
                x = 0.0
                for a in range(3):
                    x += oMi[b + 3 * a + r] * P[3 * c + a]
                R[r, c] = x
        t = R[0, 0] + R[1, 1] + R[2, 2]
        if t > 0.0:
            t = np.sqrt(t + 1.0)
            out[f, 6] = 0.5 * t
            t = 0.5 / t
            out[f, 3] = (R[2, 1] - R[1, 2]) * t
            out[f, 4] = (R[0, 2] - R[2, 0]) * t
            out[f, 5] = (R[1, 0] - R[0, 1]) * t
        else:
            i = 0
            if R[1, 1] > R[0, 0]:
                i = 1
            if R[2, 2] > R[i, i]:
                i = 2
            j = (i + 1) % 3
            k = (j + 1) % 3
            t = np.sqrt(R[i, i] - R[j, j] - R[k, k] + 1.0)
            out[f, 3 + i] = 0.5 * t
            t = 0.5 / t
            out[f, 6] = (R[k, j] - R[j, k]) * t
            out[f, 3 + j] = (R[j, i] + R[i, j]) * t
            out[f, 3 + k] = (R[k, i] + R[i, k]) * t


class BodyPoses:
    """The ``/tf`` frames of a model's body frames from a kernel's Pinocchio pass: a call returns
    ``[("world", name, p (3,), quaternion xyzw (4,)), ...]`` (views of one buffer, valid until
    the next call), as ``RobotModel.link_frames`` lists them."""

    def __init__(self, model: pin.Model, omi_address: int) -> None:
        bodies = [(i, fr) for i, fr in enumerate(model.frames) if fr.type == pin.FrameType.BODY]
        self.names = [fr.name for _, fr in bodies]
        self.joints = np.array([fr.parentJoint for _, fr in bodies], dtype=np.int64)
        self.placements = np.zeros((len(bodies), 12))
        for row, (_, fr) in zip(self.placements, bodies):
            row[:9] = fr.placement.rotation.flatten(order="F")
            row[9:] = fr.placement.translation
        self.aomi, self.nj = int(omi_address), int(model.njoints)
        self.out = np.zeros((len(bodies), 7))
        self.frames = [("world", name, self.out[f, :3], self.out[f, 3:]) for f, name in enumerate(self.names)]
        body_poses(self.aomi, self.nj, self.joints, self.placements, self.out)  # (loads or compiles it now)

    def __call__(self) -> list[tuple[str, str, np.ndarray, np.ndarray]]:
        body_poses(self.aomi, self.nj, self.joints, self.placements, self.out)
        return self.frames
