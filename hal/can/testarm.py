"""A planar n-link revolute chain (Pinocchio), for the simulated-drive tests and the CAN benchmark.

Link k: length ``length``, mass ``mass`` at mid-link, inertia of a thin rod about its CoM,
revolute about z; gravity along −y is left to the caller (``model.gravity``).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin


def planar_chain(n: int, length: float = 0.25, mass: float = 1.0, gravity: bool = False) -> pin.Model:
    model = pin.Model()
    parent = 0
    for k in range(n):
        placement = pin.SE3(np.eye(3), np.array([length if k else 0.0, 0.0, 0.0]))
        parent = model.addJoint(parent, pin.JointModelRZ(), placement, f"joint{k + 1}")
        inertia = pin.Inertia(mass, np.array([length / 2, 0.0, 0.0]),
                              np.diag([1e-4, mass * length**2 / 12, mass * length**2 / 12]))
        model.appendBodyToJoint(parent, inertia, pin.SE3.Identity())
    model.gravity = pin.Motion(np.array([0.0, -9.81, 0.0, 0, 0, 0])) if gravity else pin.Motion.Zero()
    return model
