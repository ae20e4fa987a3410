"""The world around the simulated arm of ``backend: {kind: can, simulate: true}``.

Drives only measure joints; the run config's ``objects:`` are seen here by an *ideal camera*
(exact positions, velocities and accelerations at the tick's time, as the sim backend's ideal
camera gives them), and contact surfaces push on the end-effector as an ideal wrist
force/torque sensor would measure it. Contact follows eq. (16) in its unilateral form
(docs/paper.md I9) without the surface inertia (Mw = 0, refused otherwise: the drives' plant
integrates a held torque, it cannot solve the Mw algebraic loop):

    F_ext = n · max(0, Kw δ − Bw nᵀẊ),   δ = −nᵀ(X − p),   τ_ext = Jᵀ F_ext

applied inside the plant's RK4 (``SimArm.external``), so contact is as exact as the sim
backend's in measured mode.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from hal.base import ObjectReading
from hal.sim.environment import Observer, Plane, PointObject

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


class SimWorld:
    """Exact object readings and end-effector contact for one simulated arm."""

    def __init__(self, model: pin.Model, ee_frame: str, points: list[PointObject], planes: list[Plane]) -> None:
        self.model = model
        self.ee = model.getFrameId(ee_frame)
        self.points, self.planes = points, planes
        self.contact_planes = [p for p in planes if p.contact]
        self._observe = Observer(points, planes)
        # one Data per thread: the drive engine integrates, the master reads the sensor
        self._data_plant, self._data_sensor = model.createData(), model.createData()

    def objects(self, t: float) -> ObjectReading:
        """What an ideal camera sees at time ``t`` (same as the sim backend's ideal camera)."""
        return self._observe(t)

    def _force(self, data: pin.Data, q: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        if not self.contact_planes:
            return np.zeros(3), None
        m = self.model
        pin.forwardKinematics(m, data, q, v)
        pin.computeJointJacobians(m, data, q)
        pin.updateFramePlacements(m, data)
        J = pin.getFrameJacobian(m, data, self.ee, _LWA)[:3]
        X, Xdot = data.oMf[self.ee].translation, J @ v
        f = np.zeros(3)
        for pl in self.contact_planes:
            terms = pl.contact_terms(X, Xdot, np.zeros(3))  # Mw = 0: Fn0 = Kw δ − Bw nᵀẊ
            if terms is not None:
                f += pl.normal * max(0.0, terms[0])
        return f, J

    def contact_force(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """F_ext on the end-effector [N] (world frame) at the arm state (q, v)."""
        return self._force(self._data_sensor, q, v)[0]

    def external_torque(self, t: float, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """τ_ext = Jᵀ F_ext, for the plant's integrator (called from the drive engine thread)."""
        f, J = self._force(self._data_plant, q, v)
        return np.zeros(self.model.nv) if J is None else J.T @ f
