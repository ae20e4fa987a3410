"""One resolve stage: the validated YAML config and the loaded robot ⇒ the runtime objects.

``resolve(cfg, robot)`` is the only place a config key becomes a runtime value: the loop
settings, the safety limits and the safe stop, the gains of eqs. (2) and (7), the sphere set
of eqs. (10)–(13) and (26)–(28), the estimator, recorder and object-source settings; the
backend's own section is carried through as given (its schema belongs to the backend, ``hal/``).
The defaults are the schema's (:mod:`ncic.config`, documented in ``config/README.md``); the
runtime dataclasses here and in :mod:`ncic.loop` and :mod:`ncic.safety` take required values,
so no second default can drift from the documented one.

Everything that needs the robot is checked here as well (vector and matrix shapes, joint
limits, frames and links), each error a :class:`ncic.config.ConfigError` naming the key path,
before anything moves. ``tests/test_resolve.py`` proves that every documented key reaches the
object this returns (or, for the few that act elsewhere, the place where they act).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ncic.config import ConfigError, RunConfig, SphereCfg, as_matrix, as_vector
from ncic.design import DesignError, common_modes, rotation
from ncic.law import Gains
from ncic.loop import STATS_CAPACITY, LoopConfig
from ncic.model import POINT_ROWS, TASK_ROWS, ModelError, PointSpec, RobotModel
from ncic.robots import LoadedRobot
from ncic.safety import SafetyLimits
from ncic.virtual import SphereSet

#: a URDF limit that is unknown (0 or ∞) is replaced by these wide values, never a user value
UNKNOWN_TAU_MAX, UNKNOWN_DQ_MAX, UNKNOWN_Q_LIMIT = 1e6, 1e3, 1e9


# --- the resolved settings -------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class RobotSettings:
    """The arm as the controller and the simulated plant use it (``robot.*``)."""

    end_effector: str  #: frame of X (eq. 1): ``robot.end_effector`` or the robot's default
    task_space: str
    #: rows of X (l), of a sphere centre (lp) and the number of joints (m)
    l: int  # noqa: E741 - the paper's symbol
    lp: int
    m: int
    joint_names: tuple[str, ...]
    q0: np.ndarray  #: start posture of the simulated arm [rad] (``robot.q0`` or the neutral one)
    gravity: np.ndarray | None  #: gravity of plant and controller model [m/s²] (None: the model's)
    mass_scale: float  #: controller model masses × this
    inertia_scale: float  #: controller model rotational inertias × this
    damping: np.ndarray  #: the viscous friction the controller's h includes [N m s/rad] (0 if unmodelled)


@dataclass(frozen=True, kw_only=True)
class TrajectorySettings:
    """X_d(t) (docs/paper.md §1.5): ``hold`` or a ``quintic`` from ``start`` (None: measured X(0))."""

    kind: str
    start: np.ndarray | None
    goal: np.ndarray | None
    t0: float
    duration: float


@dataclass(frozen=True, kw_only=True)
class RobustSettings:
    """Kuo–Wang feedback, eqs. (44)–(47): desired poles per axis [1/s] and the term on/off."""

    poles: tuple[float, ...]
    enabled: bool


@dataclass(frozen=True, kw_only=True)
class ControllerSettings:
    """The law and how it is run (``controller.*`` other than gains, spheres and estimator)."""

    kind: str  #: ``ncic`` (eq. 15) or ``robust`` (eqs. 48–51)
    acceleration: str  #: ``ideal`` or ``measured`` (§7.1)
    compensation: str  #: τ_comp of eq. (5): ``auto``, ``task`` or ``full``
    control_period: float  #: [s]: ``controller.rate_hz`` or the loop period
    allow_unstable: bool
    trajectory: TrajectorySettings
    robust: RobustSettings
    #: threshold on √det(J Jᵀ) (``safety.manipulability_min``), for the regularised operational space
    manipulability_min: float


@dataclass(frozen=True, kw_only=True)
class EstimatorSettings:
    """Velocity/acceleration estimation (docs/paper.md §3)."""

    joints: str  #: ``exact`` or ``fir``
    objects: str  #: ``exact``, ``fir`` or ``kalman``
    n: int  #: ₙfₘ orders
    m: int
    #: object estimator sample period [s] when given (``rate_hz``); None: the camera's frame period
    object_period: float | None
    kalman_jerk_psd: float
    kalman_noise_std: float


@dataclass(frozen=True, kw_only=True)
class SphereSettings:
    """The virtual spheres: names, where their centres sit, and their impedances (SphereSet)."""

    names: tuple[str, ...]
    points: tuple[PointSpec, ...]
    ee_index: int | None  #: the sphere at the end-effector (sphere n of eq. 15), if any
    set: SphereSet


@dataclass(frozen=True, kw_only=True)
class LoopSettings:
    """The fixed-rate loop (``loop.*``); :meth:`loop_config` is the loop's own configuration."""

    rate_hz: float
    period: float  #: [s]
    duration: float  #: controller time to run [s] (``--duration`` overrides)
    fast: bool
    spin_ns: int
    max_consecutive_overruns: int
    sched_fifo_priority: int | None
    cpu_affinity: tuple[int, ...] | None
    mlockall: bool
    gc: str
    watchdog_periods: int

    def loop_config(self, fast: bool, duration: float) -> LoopConfig:
        """The loop's configuration for a run of ``duration`` s; ``fast`` (lockstep simulation)
        neither counts overruns nor asks for a real-time priority."""
        return LoopConfig(rate_hz=self.rate_hz, spin_ns=self.spin_ns,
                          max_consecutive_overruns=None if fast else self.max_consecutive_overruns,
                          sched_fifo_priority=None if fast else self.sched_fifo_priority,
                          cpu_affinity=None if self.cpu_affinity is None else list(self.cpu_affinity),
                          mlockall=self.mlockall, gc=self.gc,
                          stats_capacity=max(1, min(STATS_CAPACITY, int(duration * self.rate_hz) + 10)))


@dataclass(frozen=True, kw_only=True)
class StopSettings:
    """The safe stop (:class:`ncic.safety.SafeStop`): τ = −b θ̇ for ``duration_s``, then disable."""

    damping: float  #: b [N m s/rad]
    duration_s: float


@dataclass(frozen=True, kw_only=True)
class RecordSettings:
    """The MCAP log (``record.*``); ``--out`` / ``--no-record`` override ``path`` / ``enabled``."""

    enabled: bool
    path: str  #: ``record.path`` or ``runs/<name>.mcap``
    mode: str
    decimate: int


@dataclass(frozen=True, kw_only=True)
class ObjectSettings:
    """Where the object points come from (the source's typed config, ``hal/objects/config.py``)
    and the simulated world (points and planes)."""

    source: Any
    world: tuple[Any, ...]


@dataclass(frozen=True, kw_only=True)
class ResolvedRun:
    """Every runtime object a run is built from (see the module docstring)."""

    name: str
    description: str
    seed: int
    robot: RobotSettings
    controller: ControllerSettings
    gains: Gains
    spheres: SphereSettings
    estimator: EstimatorSettings
    safety: SafetyLimits
    stop: StopSettings
    loop: LoopSettings
    record: RecordSettings
    objects: ObjectSettings
    #: the backend's own section, as given (its schema and defaults are the backend's)
    backend: Any
    backend_kind: str

    def lines(self) -> list[str]:
        """The resolved run as text (``ncic check``): one ``key  value`` line per setting."""
        out: list[str] = []
        for section in ("robot", "controller", "gains", "estimator", "loop", "stop", "record", "objects"):
            out.append(f"  {section}")
            out += [f"    {k:<26}{_text(v)}" for k, v in _fields(getattr(self, section))]
        out.append("  spheres")
        for i, name in enumerate(self.spheres.names):
            s = self.spheres.set
            out.append(f"    {name:<26}at {_text(self.spheres.points[i])}, radius {s.radius[i]:g} m"
                       + (", designed (eqs. 26-28)" if s.design[i] else ""))
        return out


def _fields(obj: Any) -> list[tuple[str, Any]]:
    if hasattr(obj, "__dataclass_fields__"):
        return [(k, getattr(obj, k)) for k in obj.__dataclass_fields__]
    return list(vars(obj).items())


def _text(v: Any) -> str:
    if isinstance(v, np.ndarray):
        return str(np.round(v, 6).tolist())
    if hasattr(v, "model_dump"):
        return str(v.model_dump(mode="json"))
    if hasattr(v, "__dataclass_fields__") and not isinstance(v, PointSpec):
        return "{" + ", ".join(f"{k}: {_text(x)}" for k, x in _fields(v)) + "}"
    if isinstance(v, tuple) and v and hasattr(v[0], "model_dump"):
        return str([x.model_dump(mode="json") for x in v])
    return str(v)


# --- the stage -------------------------------------------------------------------------------
def resolve(cfg: RunConfig, robot: LoadedRobot) -> ResolvedRun:
    """The runtime objects of a validated config for the loaded robot (true arm), every
    robot-dependent check done (:class:`ConfigError` with the key path)."""
    from hal.objects.config import source_config, world_objects

    robot_s = _robot(cfg, robot)
    spheres_cfg = cfg.controller.spheres
    points = tuple(_point_spec(s) for s in spheres_cfg)
    for i, p in enumerate(points):  # each centre on its own: the error names the sphere
        try:
            RobotModel(robot.model, robot_s.end_effector, [p], robot_s.task_space)
        except ModelError as e:
            raise ConfigError(f"controller.spheres[{i}].at: {e}") from None
    loop = _loop(cfg)
    gains = _gains(cfg, robot_s)
    sphere_set = _sphere_set(spheres_cfg, gains, robot_s.lp, cfg.controller.direction == "exact")
    at_ee = [i for i, s in enumerate(spheres_cfg) if s.at == "end_effector"]
    spheres = SphereSettings(names=tuple(s.name for s in spheres_cfg), points=points,
                             ee_index=at_ee[0] if at_ee else None, set=sphere_set)
    safety = safety_limits(cfg, robot)
    controller = _controller(cfg, robot_s, loop)
    _check_after(cfg, robot_s, safety, controller, gains)
    e = cfg.controller.estimator
    estimator = EstimatorSettings(joints=e.joints, objects=e.objects, n=e.n, m=e.m,
                                  object_period=1.0 / e.rate_hz if e.rate_hz else None,
                                  kalman_jerk_psd=e.kalman_jerk_psd, kalman_noise_std=e.kalman_noise_std)
    r = cfg.record
    record = RecordSettings(enabled=r.enabled, path=r.path or f"runs/{cfg.name}.mcap", mode=r.mode,
                            decimate=r.decimate)
    objects = ObjectSettings(source=source_config(cfg), world=tuple(world_objects(cfg)))
    backend = cfg.backend
    kind = backend.get("kind", "sim") if isinstance(backend, dict) else getattr(backend, "kind", "sim")
    return ResolvedRun(name=cfg.name, description=cfg.description, seed=cfg.seed, robot=robot_s,
                       controller=controller, gains=gains, spheres=spheres, estimator=estimator, safety=safety,
                       stop=StopSettings(damping=cfg.safety.safe_stop_damping, duration_s=cfg.safety.safe_stop_s),
                       loop=loop, record=record, objects=objects, backend=backend, backend_kind=str(kind))


def _point_spec(s: SphereCfg) -> PointSpec:
    if s.at == "end_effector":
        return PointSpec("end_effector")
    if hasattr(s.at, "frame"):
        return PointSpec("frame", s.at.frame, offset=tuple(s.at.offset))
    return PointSpec("link", s.at.link, fraction=s.at.fraction, to=s.at.to)


def _robot(cfg: RunConfig, robot: LoadedRobot) -> RobotSettings:
    arm, m = cfg.robot, robot.model.nv
    ee_frame = arm.end_effector or robot.end_effector
    if not robot.model.existFrame(ee_frame):
        raise ConfigError(f"robot.end_effector: frame {ee_frame!r} not in the model of {robot.name!r}")
    first_row, end_row = TASK_ROWS[arm.task_space]
    if arm.q0 is not None:
        q0 = as_vector(arm.q0, m, "robot.q0")
    else:
        q0 = np.asarray(robot.q_neutral, dtype=float).copy()
    err = arm.model_error
    damping = np.asarray(robot.damping, dtype=float).copy() if err.friction == "known" else np.zeros(m)
    return RobotSettings(end_effector=ee_frame, task_space=arm.task_space, l=end_row - first_row,
                         lp=POINT_ROWS[arm.task_space], m=m, joint_names=tuple(robot.joint_names), q0=q0,
                         gravity=None if arm.gravity is None else np.asarray(arm.gravity, dtype=float),
                         mass_scale=err.mass_scale, inertia_scale=err.inertia_scale, damping=damping)


def _loop(cfg: RunConfig) -> LoopSettings:
    section = cfg.loop
    return LoopSettings(rate_hz=section.rate_hz, period=1.0 / section.rate_hz, duration=section.duration,
                        fast=section.fast, spin_ns=int(section.spin_us * 1e3),
                        max_consecutive_overruns=section.max_consecutive_overruns,
                        sched_fifo_priority=section.sched_fifo_priority,
                        cpu_affinity=None if section.cpu_affinity is None else tuple(section.cpu_affinity),
                        mlockall=section.mlockall, gc=section.gc, watchdog_periods=section.watchdog_periods)


def _gains(cfg: RunConfig, r: RobotSettings) -> Gains:
    """Eq. (2)'s Me, Be, Ke (l×l) and eq. (7)'s Mj, Bj, Kj (m×m); τ_comp's form is decided at the
    start (``compensation: auto`` looks at the gravity load of the start posture)."""
    c, l, m = cfg.controller, r.l, r.m
    return Gains(Me=as_matrix(c.Me, l, "controller.Me", "spd"), Be=as_matrix(c.Be, l, "controller.Be", "psd"),
                 Ke=as_matrix(c.Ke, l, "controller.Ke", "psd"),
                 Mj=as_matrix(c.joint.Mj, m, "controller.joint.Mj", "psd"),
                 Bj=as_matrix(c.joint.Bj, m, "controller.joint.Bj", "psd"),
                 Kj=as_matrix(c.joint.Kj, m, "controller.joint.Kj", "psd"),
                 alpha=c.alpha, full_compensation=c.compensation == "full", joint_impedance=c.joint.enabled)


def _sphere_set(spheres: list[SphereCfg], gains: Gains, lp: int, exact_direction: bool) -> SphereSet:
    """Sphere impedances of eq. (12) in point coordinates (lp), each rotated by R(φ) (Fig. 9), or
    designed from modes (eqs. 26–28) of the end-effector impedance; in the ``pose`` task space
    the design uses the translational block of Me, Be, Ke."""
    k = len(spheres)
    Mo, Bo, Ko = np.zeros((k, lp, lp)), np.zeros((k, lp, lp)), np.zeros((k, lp, lp))
    design = np.zeros(k, dtype=bool)
    zeta, omega, M_max = np.zeros((k, lp)), np.zeros((k, lp)), np.zeros((k, lp))
    try:
        Me_m, Be_m, Ke_m, T = common_modes(gains.Me[:lp, :lp], gains.Be[:lp, :lp], gains.Ke[:lp, :lp])
    except DesignError:
        Me_m = Be_m = Ke_m = np.zeros(lp)
        T = np.eye(lp)
    for i, s in enumerate(spheres):
        p = f"controller.spheres[{i}]"
        R = rotation(np.deg2rad(s.rotation_deg), lp)
        Mo[i] = as_matrix(s.Mo, lp, f"{p}.Mo", "psd") @ R
        Bo[i] = as_matrix(s.Bo, lp, f"{p}.Bo", "psd") @ R
        Ko[i] = as_matrix(s.Ko, lp, f"{p}.Ko", "psd") @ R
        if s.design is not None:
            if not np.any(Me_m):
                raise ConfigError(f"{p}.design: Me, Be, Ke do not commute: no common modes (eqs. 20-25)")
            design[i] = True
            zeta[i] = as_vector(s.design.zeta, lp, f"{p}.design.zeta")
            omega[i] = as_vector(s.design.omega, lp, f"{p}.design.omega")
            M_max[i] = as_vector(s.design.M_max, lp, f"{p}.design.M_max")
            if np.any(M_max[i] < 0) or np.any(omega[i] <= 0) or np.any(zeta[i] <= 0):
                raise ConfigError(f"{p}.design: zeta, omega must be > 0 and M_max >= 0")
    return SphereSet(radius=np.array([s.radius for s in spheres], dtype=float), Mo=Mo, Bo=Bo, Ko=Ko,
                     design=design, zeta=zeta, omega=omega, M_max=M_max, Me_modes=Me_m, Be_modes=Be_m,
                     Ke_modes=Ke_m, T=T, exact_direction=exact_direction,
                     boundary=np.array([s.boundary.width if s.boundary else 0.0 for s in spheres], dtype=float))


def _controller(cfg: RunConfig, r: RobotSettings, loop: LoopSettings) -> ControllerSettings:
    c = cfg.controller
    if c.kind == "robust" and r.l != r.lp:
        raise ConfigError("controller.kind: the robust law supports the planar_xy and translation task spaces")
    traj_cfg = c.trajectory
    traj = TrajectorySettings(
        kind=traj_cfg.kind, t0=traj_cfg.t0, duration=traj_cfg.duration,
        start=None if traj_cfg.start is None else as_vector(traj_cfg.start, r.lp, "controller.trajectory.start"),
        goal=None if traj_cfg.goal is None else as_vector(traj_cfg.goal, r.lp, "controller.trajectory.goal"))
    return ControllerSettings(kind=c.kind, acceleration=c.acceleration, compensation=c.compensation,
                              control_period=1.0 / c.rate_hz if c.rate_hz else loop.period,
                              allow_unstable=c.allow_unstable, trajectory=traj,
                              robust=RobustSettings(poles=tuple(c.robust.poles), enabled=c.robust.enabled),
                              manipulability_min=cfg.safety.manipulability_min)


def _check_after(cfg: RunConfig, r: RobotSettings, limits: SafetyLimits, c: ControllerSettings,
                 gains: Gains) -> None:
    """The robust law's pole placement (eqs. 44–47) and the start posture inside the limits."""
    if c.kind == "robust":
        import re

        from ncic.robust import RobustLaw

        try:
            RobustLaw.from_config(c, gains, c.control_period)
        except ConfigError as e:
            match = re.match(r"^controller\.robust: ([A-Za-z_]\w*): (.*)$", str(e), re.S)
            raise (ConfigError(f"controller.robust.{match.group(1)}: {match.group(2)}") if match else e) from None
    if cfg.robot.q0 is not None:
        q0 = r.q0
        bad = (q0 < limits.q_lower) | (q0 > limits.q_upper)
        if bad.any():
            j = int(np.flatnonzero(bad)[0])
            raise ConfigError(f"robot.q0: joint {r.joint_names[j]} at {q0[j]:g} rad is outside its limits "
                              f"[{limits.q_lower[j]:g}, {limits.q_upper[j]:g}]")


def _positive(x: np.ndarray, path: str) -> np.ndarray:
    if np.any(x <= 0):
        j = int(np.flatnonzero(x <= 0)[0])
        raise ConfigError(f"{path}: must be > 0 (element [{j}] is {x[j]:g})")
    return x


def safety_limits(cfg: RunConfig, robot: LoadedRobot) -> SafetyLimits:
    """The limits in force: ``safety.*`` where given, else the URDF's (unknown URDF limits ⇒ wide).

    A user value is checked (length = the robot's joints, > 0, q_lower < q_upper) with its key
    path; only an *unknown* URDF limit (0 or inf) is replaced by a wide default.
    """
    s, m = cfg.safety, robot.model.nv
    if s.tau_max is not None:
        tau_max = _positive(as_vector(s.tau_max, m, "safety.tau_max"), "safety.tau_max")
    else:
        tau_max = robot.effort_limit.copy()
        tau_max = np.where(np.isfinite(tau_max) & (tau_max > 0), tau_max, UNKNOWN_TAU_MAX)
    if s.dq_max is not None:
        dq_max = _positive(as_vector(s.dq_max, m, "safety.dq_max"), "safety.dq_max")
    else:
        dq_max = robot.velocity_limit.copy()
        dq_max = np.where(np.isfinite(dq_max) & (dq_max > 0), dq_max, UNKNOWN_DQ_MAX)
    lower = np.where(np.isfinite(robot.lower), robot.lower, -UNKNOWN_Q_LIMIT)
    upper = np.where(np.isfinite(robot.upper), robot.upper, UNKNOWN_Q_LIMIT)
    if s.q_lower is not None:
        lower = as_vector(s.q_lower, m, "safety.q_lower")
    if s.q_upper is not None:
        upper = as_vector(s.q_upper, m, "safety.q_upper")
    if np.any(lower >= upper):
        j = int(np.flatnonzero(lower >= upper)[0])
        key = "safety.q_upper" if s.q_upper is not None else "safety.q_lower"
        raise ConfigError(f"{key}: joint {robot.joint_names[j]}: need q_lower < q_upper "
                          f"({lower[j]:g} >= {upper[j]:g})")
    ddq_max = None
    if s.ddq_max is not None:
        ddq_max = _positive(as_vector(s.ddq_max, m, "safety.ddq_max"), "safety.ddq_max")
    zone = np.minimum(s.soft_zone, 0.5 * (upper - lower))  # the band fits inside a narrow joint range
    rate = None
    if s.tau_rate_max is not None:
        rate = _positive(as_vector(s.tau_rate_max, m, "safety.tau_rate_max"), "safety.tau_rate_max")
    try:
        return SafetyLimits(tau_max=tau_max, q_lower=lower, q_upper=upper, dq_max=dq_max, ddq_max=ddq_max,
                            tau_rate_max=rate, soft_zone=zone, soft_damping=s.soft_damping,
                            object_timeout_s=s.object_timeout_s, fade_s=s.fade_s,
                            manipulability_min=s.manipulability_min)
    except ValueError as e:  # SafetyLimits' own checks: "name: what"
        raise ConfigError(f"safety.{e}") from None

