"""Does the desired trajectory stay within the arm's reach, and how close to a singularity does
it take the arm? (``ncic check`` and the run's validation; docs/paper.md §8.)

Reach, without inverse kinematics. Every joint of the end-effector's chain is a rotation about
its own origin (revolute or spherical), so a link's vector from one joint origin to the next
keeps its length whatever the posture; by the triangle inequality the end-effector stays
within the ball of radius R = Σ ‖link vectors‖ (the last one: the end-effector frame's offset
from its joint) around the origin of the chain's first moving joint, which no joint moves.
A point outside that ball is unreachable in *every* posture: the refusal never rejects a
reachable goal. For a planar arm whose links lie in the plane of motion (planar4, dd3) R is
the arm's exact reach (the stretched posture); joint limits and link offsets out of the plane
can only make the true workspace smaller, so a point inside the ball may still be out of
reach — then the law tracks it as far as it can, and the manipulability warning below usually
fires. A numerical IK search could tell more, but it cannot prove a point unreachable (a
local solver that fails may just have started badly), which is what a refusal needs. A chain
with a prismatic or free joint has no such bound: the check is skipped for it.

Manipulability along the path. The controller realises the task motion with the inertia-
weighted generalised inverse J̄ = M̂⁻¹Jᵀ(J M̂⁻¹Jᵀ)⁻¹ (eq. 8) and keeps the null-space posture
near θ_d by the joint impedance (7), so the posture it takes along a slow path is predicted by
following the sampled X_d with Newton steps Δθ = J̄ (X_d − X(θ)) from the start posture
(damped near a singularity, so that the prediction itself cannot blow up): no null-space
motion, the posture that the joint impedance holds when no object acts. Yoshikawa's
w = √det(J Jᵀ) at each predicted posture is compared with ``safety.manipulability_min``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from ncic.impedance import manipulability
from ncic.model import TASK_ROWS, RobotModel
from ncic.trajectory import Quintic

#: samples of a path (its ends included)
N_SAMPLES = 201
#: a point this far beyond the bound still counts as reachable (round-off in FK and YAML)
REACH_SLACK = 1e-9


@dataclass(frozen=True)
class ReachBound:
    """The ball that contains every end-effector position: ``centre`` (lp,) in task
    coordinates (the first moving joint's origin), ``radius`` [m] the sum of the link lengths."""

    centre: np.ndarray
    radius: float

    def excess(self, X: np.ndarray) -> float:
        """How far [m] the point X (lp,) lies outside the ball (≤ 0: inside)."""
        return float(np.linalg.norm(np.asarray(X, dtype=float) - self.centre)) - self.radius


@dataclass(frozen=True)
class PathManipulability:
    """The least manipulability along the predicted motion: ``w`` at time ``t`` [s], at X_d ``X``."""

    w: float
    t: float
    X: np.ndarray


def _rotational(shortname: str) -> bool:
    return shortname.startswith("JointModelR") or shortname.startswith("JointModelSpherical")


def reach_bound(rm: RobotModel) -> ReachBound | None:
    """The IK-free reach bound of the end-effector chain (module docstring), or ``None`` when a
    joint of the chain is not a rotation about its origin (prismatic, planar, free)."""
    model = rm.model
    frame = model.frames[rm.ee_frame]
    chain = [j for j in model.supports[frame.parentJoint] if j > 0 and model.joints[j].nv > 0]
    if not chain or not all(_rotational(model.joints[j].shortname()) for j in chain):
        return None
    data = model.createData()
    pin.forwardKinematics(model, data, pin.neutral(model))
    centre = data.oMi[chain[0]].translation[: rm.lp].copy()  # no joint of the chain moves it
    radius = sum(float(np.linalg.norm(model.jointPlacements[j].translation)) for j in chain[1:])
    radius += float(np.linalg.norm(frame.placement.translation))
    return ReachBound(centre, radius)


def path_samples(trajectory, n: int = N_SAMPLES) -> tuple[np.ndarray, np.ndarray]:
    """(t (n,), X_d (n, lp)) sampled over the trajectory's motion (its start and end included)."""
    if isinstance(trajectory, Quintic):
        t = trajectory.t0 + np.linspace(0.0, trajectory.T, n)
    else:  # Hold: one point
        t = np.zeros(1)
    return t, np.array([np.array(trajectory(float(ti))[0], dtype=float) for ti in t])


def unreachable_sample(bound: ReachBound, X: np.ndarray) -> int | None:
    """Index of the first sample of X (n, lp) outside the reach ball, or ``None``."""
    for i, x in enumerate(X):
        if bound.excess(x) > REACH_SLACK:
            return i
    return None


def _posture_terms(rm: RobotModel, data: pin.Data, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(X (lp,), J (l, m), M⁻¹ (m, m)) at the posture q: forward kinematics, the end-effector's
    frame Jacobian and Pinocchio's inverse joint inertia — the only terms a Newton step needs
    (no velocity term, so not the control tick's full :meth:`RobotModel.update`)."""
    model, fid = rm.model, rm.ee_frame
    r0, r1 = TASK_ROWS[rm.task_space]
    pin.computeJointJacobians(model, data, q)
    pin.updateFramePlacement(model, data, fid)
    J = pin.getFrameJacobian(model, data, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[r0:r1]
    Minv = pin.computeMinverse(model, data, q)  # the binding returns it whole (symmetric)
    return data.oMf[fid].translation[: rm.lp], J, Minv


def follow_path(rm: RobotModel, q_start: np.ndarray, t: np.ndarray, X: np.ndarray,
                iterations: int = 20, tol: float = 1e-10) -> PathManipulability:
    """The least manipulability along the posture the controller is predicted to take (module
    docstring): damped Newton steps Δθ = M̂⁻¹Jᵀ(J M̂⁻¹Jᵀ + μ I)⁻¹ (X_d − X) per sample, from the
    previous sample's posture; μ = 1e-6 tr(J M̂⁻¹Jᵀ)/l keeps the step bounded at a singularity."""
    q = np.array(q_start, dtype=float)
    lp = rm.lp
    data = rm.model.createData()  # its own: the controller's data is left as it was
    eye = np.eye(lp)
    best = PathManipulability(np.inf, float(t[0]), X[0].copy())
    for time, target in zip(t, X):
        for _ in range(iterations):
            Xq, J, Minv = _posture_terms(rm, data, q)
            err = target - Xq
            if float(np.linalg.norm(err)) < tol:
                break
            Jp = J[:lp]  # position rows (pose: the orientation is left free)
            A = Minv @ Jp.T
            lam_inv = Jp @ A
            mu = 1e-6 * float(np.trace(lam_inv)) / lp
            q = q + A @ np.linalg.solve(lam_inv + mu * eye, err)
            if not np.all(np.isfinite(q)):
                raise FloatingPointError("follow_path: the predicted posture is not finite")
        else:  # the iterations ran out: J at the last step's posture
            Xq, J, Minv = _posture_terms(rm, data, q)
        w = manipulability(J)
        if w < best.w:
            best = PathManipulability(w, float(time), target.copy())
    return best


def _trajectory(ctrl, q_start: np.ndarray | None):
    """The run's X_d(t) as the controller will build it at start (X(0) the start posture's
    end-effector unless ``trajectory.start`` is given); ``None`` when the start is not known."""
    from ncic.config import as_vector
    from ncic.trajectory import Hold

    traj_cfg = ctrl.cfg.controller.trajectory
    lp = ctrl.lp
    if traj_cfg.start is not None:
        X0 = as_vector(traj_cfg.start, lp, "controller.trajectory.start")
    elif q_start is not None:
        X0 = ctrl.model.update(np.asarray(q_start, dtype=float), np.zeros(ctrl.m), rates=False).X.copy()
    else:
        return None
    if traj_cfg.kind == "hold":
        return Hold(X0)
    return Quintic(X0, as_vector(traj_cfg.goal, lp, "controller.trajectory.goal"), traj_cfg.duration, traj_cfg.t0)


def check_reach(ctrl, q_start: np.ndarray | None) -> None:
    """Refuse (:class:`ncic.config.ConfigError`, with the key path) a trajectory whose goal, start
    or sampled path leaves the reach ball of :func:`reach_bound`. ``q_start``: the posture the
    run starts from, if known (the simulator's ``robot.q0``); without it the path's ends are
    checked (the ball is convex: a straight path between two points inside stays inside)."""
    from ncic.config import ConfigError, as_vector

    bound = reach_bound(ctrl.model)
    traj_cfg = ctrl.cfg.controller.trajectory
    if bound is None:
        return
    lp = ctrl.lp

    def refuse(key: str, X: np.ndarray, where: str = "") -> None:
        d = bound.excess(X) + bound.radius
        point = "[" + ", ".join(f"{x:.6g}" for x in X) + "]"
        raise ConfigError(f"{key}: {point}{where} is out of the arm's reach: {d:.6g} m from the base (the "
                          f"first joint), the links reach {bound.radius:.6g} m at most")

    goal = traj_cfg.goal if traj_cfg.kind == "quintic" else None  # (a hold ignores a goal)
    for key, value in (("controller.trajectory.start", traj_cfg.start), ("controller.trajectory.goal", goal)):
        if value is not None:
            X = as_vector(value, lp, key)
            if bound.excess(X) > REACH_SLACK:
                refuse(key, X)
    traj = _trajectory(ctrl, q_start)
    if traj is not None:
        t, X = path_samples(traj)
        i = unreachable_sample(bound, X)
        if i is not None:
            refuse("controller.trajectory", X[i], f" (the path at t = {t[i]:.3g} s)")


def manipulability_warning(ctrl, q_start: np.ndarray | None) -> str | None:
    """One line when the least manipulability along the predicted motion (:func:`follow_path`)
    is below ``safety.manipulability_min`` (the law regularises there), else ``None``."""
    w_min = ctrl.manipulability_min
    traj = _trajectory(ctrl, q_start) if q_start is not None else None
    if not w_min > 0.0 or traj is None:
        return None
    t, X = path_samples(traj)
    try:
        least = follow_path(ctrl.model, np.asarray(q_start, dtype=float), t, X)
    except (np.linalg.LinAlgError, FloatingPointError, ValueError):
        return None  # a prediction that fails says nothing (the reach check has passed)
    if not least.w < w_min:
        return None
    return (f"controller.trajectory: the motion passes near a singularity: manipulability {least.w:.3g} < "
            f"safety.manipulability_min {w_min:.3g} at t = {least.t:.3g} s (X_d = {np.round(least.X, 4).tolist()}); "
            "the operational-space inertia is regularised there and the impedance is not exact")
