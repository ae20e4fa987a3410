"""The run configuration: one YAML schema, validated before anything moves.

Structure is checked by pydantic (unknown keys refused, types, ranges); shapes and
positive-definiteness need the robot, so :func:`resolve` checks them against the loaded
model. Every error is a :class:`ConfigError` whose message starts with the key path, e.g.
``controller.spheres[2].radius: must be > 0``. ``config/README.md`` documents every key.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import yaml
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError, model_validator

Vec = list[float]
Mat = float | list[float] | list[list[float]]


def _len_2_or_3(v: list[float]) -> list[float]:
    if len(v) not in (2, 3):
        raise ValueError(f"expected 2 (x, y) or 3 (x, y, z) elements, got {len(v)}")
    if not all(math.isfinite(x) for x in v):
        raise ValueError("must be finite")
    return v


def _len_3(v: list[float]) -> list[float]:
    if len(v) != 3:
        raise ValueError(f"expected 3 elements, got {len(v)}")
    if not all(math.isfinite(x) for x in v):
        raise ValueError("must be finite")
    return v


#: a point or vector in the world: [x, y] (z = 0) or [x, y, z] [m, m/s]
Vec23 = Annotated[list[float], AfterValidator(_len_2_or_3)]
Vec3 = Annotated[list[float], AfterValidator(_len_3)]


class ConfigError(ValueError):
    """Bad input: the message names the key path (or the file)."""


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


# --- robot ----------------------------------------------------------------------------------
class ModelErrorCfg(Strict):
    """Parameter errors of the controller's model against the true (simulated) arm."""

    mass_scale: float = Field(1.0, gt=0)
    inertia_scale: float = Field(1.0, gt=0)
    friction: Literal["known", "unmodelled"] = "known"


class RobotCfg(Strict):
    name: str | None = None
    urdf: str | None = None
    end_effector: str | None = None
    task_space: Literal["planar_xy", "translation", "pose"] = "planar_xy"
    locked_joints: list[str] = []
    q0: Vec | None = None
    gravity: Vec3 | None = None
    model_error: ModelErrorCfg = ModelErrorCfg()

    @model_validator(mode="after")
    def _one_source(self) -> RobotCfg:
        if (self.name is None) == (self.urdf is None):
            raise ValueError("give exactly one of 'name' or 'urdf'")
        return self


# --- controller -----------------------------------------------------------------------------
class FrameAt(Strict):
    frame: str
    offset: Vec = [0.0, 0.0, 0.0]


class LinkAt(Strict):
    link: str
    fraction: float = Field(0.5, ge=0.0, le=1.0)
    to: str | None = None


class DesignCfg(Strict):
    """Eqs. (26)–(28): per-mode damping ratio, natural frequency and maximum virtual inertia."""

    zeta: float | Vec = 1.0
    omega: float | Vec = 10.0
    M_max: float | Vec = 1.0


class SphereCfg(Strict):
    name: str
    at: Literal["end_effector"] | FrameAt | LinkAt
    radius: float = Field(gt=0)
    Mo: Mat = 0.0
    Bo: Mat = 0.0
    Ko: Mat = 0.0
    rotation_deg: float = 0.0
    design: DesignCfg | None = None


class JointImpedanceCfg(Strict):
    enabled: bool = True
    Mj: Mat = 0.0
    Bj: Mat = 0.0
    Kj: Mat = 0.0


class TrajectoryCfg(Strict):
    """X_d(t): ``hold`` the initial end-effector position, or a ``quintic`` (PAPER_NOTES §1.5)."""

    kind: Literal["hold", "quintic"] = "hold"
    start: Vec | None = None
    goal: Vec | None = None
    t0: float = Field(0.0, ge=0)
    duration: float = Field(2.0, gt=0)

    @model_validator(mode="after")
    def _goal(self) -> TrajectoryCfg:
        if self.kind == "quintic" and self.goal is None:
            raise ValueError("goal: required for a quintic trajectory")
        return self


class RobustCfg(Strict):
    """Kuo–Wang feedback (44)–(47): desired closed-loop poles per axis (s-plane, < 0)."""

    poles: Vec = [-6.0, -6.0, -6.0]
    enabled: bool = True


class EstimatorCfg(Strict):
    """Velocity/acceleration estimation (PAPER_NOTES §3): Usui–Amidror ₙfₘ or a Kalman tracker."""

    joints: Literal["exact", "fir"] = "exact"
    objects: Literal["exact", "fir", "kalman"] = "exact"
    n: int = Field(3, ge=1)
    m: int = Field(3, ge=1)
    rate_hz: float | None = Field(None, gt=0)  # object estimator rate; None: the camera's frame rate
    kalman_jerk_psd: float = Field(50.0, gt=0)
    kalman_noise_std: float = Field(0.002, gt=0)


class ControllerCfg(Strict):
    kind: Literal["ncic", "robust"] = "ncic"
    acceleration: Literal["ideal", "measured"] = "ideal"
    Me: Mat = 1.0
    Be: Mat = 20.0
    Ke: Mat = 100.0
    alpha: float = Field(1.0, ge=0.0, le=1.0)
    compensation: Literal["auto", "task", "full"] = "auto"
    direction: Literal["held", "exact"] = "held"
    joint: JointImpedanceCfg = JointImpedanceCfg()
    spheres: list[SphereCfg] = []
    trajectory: TrajectoryCfg = TrajectoryCfg()
    robust: RobustCfg = RobustCfg()
    estimator: EstimatorCfg = EstimatorCfg()
    rate_hz: float | None = Field(None, gt=0)
    allow_unstable: bool = False

    @model_validator(mode="after")
    def _one_ee_sphere(self) -> ControllerCfg:
        ee = [i for i, s in enumerate(self.spheres) if s.at == "end_effector"]
        if len(ee) > 1:
            raise ValueError(f"spheres: at most one sphere at the end_effector (found {len(ee)})")
        names = [s.name for s in self.spheres]
        if len(set(names)) != len(names):
            raise ValueError("spheres: names must be unique")
        return self


# --- environment ----------------------------------------------------------------------------
class CosineMotion(Strict):
    kind: Literal["cosine"]
    center: Vec23
    amplitude: Vec23
    period: float = Field(gt=0)
    phase_deg: float = 0.0
    until: float = math.inf  # the object stops (holds its position) from this time on


class LinearMotion(Strict):
    kind: Literal["linear"]
    start: Vec23
    velocity: Vec23


class WaypointMotion(Strict):
    kind: Literal["waypoints"]
    points: list[Vec23]
    times: Vec

    @model_validator(mode="after")
    def _shape(self) -> WaypointMotion:
        if len(self.points) != len(self.times) or len(self.points) < 2:
            raise ValueError("points and times: same length, at least 2")
        if any(b <= a for a, b in zip(self.times, self.times[1:])):
            raise ValueError("times: must increase")
        return self


class PointObjectCfg(Strict):
    kind: Literal["point"]
    name: str = "object"
    position: Vec23 | None = None
    motion: Annotated[CosineMotion | LinearMotion | WaypointMotion, Field(discriminator="kind")] | None = None
    appear: float = 0.0
    disappear: float = math.inf

    @model_validator(mode="after")
    def _where(self) -> PointObjectCfg:
        if (self.position is None) == (self.motion is None):
            raise ValueError("give exactly one of 'position' or 'motion'")
        return self


class PlaneObjectCfg(Strict):
    """A surface: signed-distance virtual force (I10) and, when ``contact``, the one-sided
    environment of eq. (16) in its physically consistent form (PAPER_NOTES I9)."""

    kind: Literal["plane"]
    name: str = "surface"
    point: Vec3
    normal: Vec3
    contact: bool = True
    Mw: float = Field(0.0, ge=0)
    Bw: float = Field(0.0, ge=0)
    Kw: float = Field(1.0e4, ge=0)

    @model_validator(mode="after")
    def _normal(self) -> PlaneObjectCfg:
        if math.hypot(*self.normal) < 1e-9:
            raise ValueError("normal: must be a non-zero vector")
        return self


ObjectCfg = Annotated[PointObjectCfg | PlaneObjectCfg, Field(discriminator="kind")]


# --- loop, recording ------------------------------------------------------------------------
class LoopCfg(Strict):
    rate_hz: float = Field(1000.0, gt=0)
    duration: float = Field(5.0, gt=0)
    fast: bool = False
    spin_us: float = Field(200.0, ge=0)
    max_consecutive_overruns: int = Field(50, ge=1)
    sched_fifo_priority: int | None = Field(None, ge=1, le=99)
    cpu_affinity: list[int] | None = None
    mlockall: bool = False
    gc: Literal["default", "disable", "freeze"] = "freeze"
    watchdog_periods: int = Field(100, ge=2)


class RecordCfg(Strict):
    enabled: bool = True
    path: str | None = None
    mode: Literal["process", "thread", "inline"] = "process"
    decimate: int = Field(1, ge=1)


class SafetyCfg(Strict):
    tau_max: Vec | None = None
    tau_rate_max: float | Vec | None = None
    soft_zone: float = Field(0.1, ge=0)
    soft_damping: float = Field(5.0, ge=0)
    dq_max: Vec | None = None
    ddq_max: Vec | None = None  # joint acceleration bound [rad/s²] (off by default), see config/README.md
    q_lower: Vec | None = None  # overrides the URDF's lower joint limits [rad]
    q_upper: Vec | None = None  # overrides the URDF's upper joint limits [rad]
    object_timeout_s: float = Field(0.2, gt=0)
    fade_s: float = Field(0.2, gt=0)
    manipulability_min: float = Field(1e-4, ge=0)
    safe_stop_s: float = Field(0.5, ge=0)
    safe_stop_damping: float = Field(2.0, ge=0)


class RunConfig(Strict):
    name: str = "run"
    description: str = ""
    seed: int = 0
    robot: RobotCfg
    controller: ControllerCfg = ControllerCfg()
    objects: list[ObjectCfg] = []
    backend: dict[str, Any] = {"kind": "sim"}
    loop: LoopCfg = LoopCfg()
    record: RecordCfg = RecordCfg()
    safety: SafetyCfg = SafetyCfg()


# --- loading --------------------------------------------------------------------------------
_OBJECT_TAGS = ("point", "plane")
_MOTION_TAGS = ("cosine", "linear", "waypoints")


def format_loc(loc: tuple[Any, ...]) -> str:
    """pydantic's error location as a key path, ``("objects", 0, "plane", "point")`` ⇒
    ``objects[0].point``: union branch tags are dropped (an object's tag only right after its
    index, a motion's only right after ``motion``: ``point`` is also a key of a plane)."""
    out = ""
    prev: Any = None
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif part in ("FrameAt", "LinkAt") or str(part).startswith(("literal[", "function-")) or \
                (part in _OBJECT_TAGS and isinstance(prev, int)) or (part in _MOTION_TAGS and prev == "motion"):
            pass  # union branch tags, not keys
        else:
            out += ("." if out else "") + str(part)
        prev = part
    return out or "<root>"


def _message(err: dict[str, Any]) -> str:
    t, msg = err["type"], err["msg"]
    if t == "extra_forbidden":
        return "unknown key"
    if t == "missing":
        return "required key missing"
    if t == "greater_than":
        return f"must be > {err['ctx']['gt']}"
    if t == "greater_than_equal":
        return f"must be >= {err['ctx']['ge']}"
    if t == "less_than_equal":
        return f"must be <= {err['ctx']['le']}"
    return msg.removeprefix("Value error, ")


_KEY_MSG_RE = re.compile(r"^([A-Za-z_]\w*): (.*)$", re.S)


def validation_to_config_error(e: ValidationError, prefix: str = "") -> ConfigError:
    """One-line :class:`ConfigError` naming the key path of the most specific pydantic error.

    A model validator's message ``"key: what"`` is folded into the path (``robot.gravity: ...``);
    an unknown tag of a tagged union names the tag key (``objects[0].kind: ...``).
    """
    errs = e.errors()

    # A union (a sphere's ``at``) reports every branch's errors: the branch with the fewest
    # errors is the one meant, and its most specific (longest path) error the useful one.
    def branch(err: dict[str, Any]) -> str | None:
        return next((str(p) for p in err["loc"] if p in ("FrameAt", "LinkAt") or str(p).startswith("literal[")),
                    None)

    count: dict[str | None, int] = {}
    for x in errs:
        count[branch(x)] = count.get(branch(x), 0) + 1
    best = max(errs, key=lambda x: (-count[branch(x)] if branch(x) else 0, len(format_loc(x["loc"]))))
    path = format_loc(best["loc"])
    if prefix:
        path = prefix if path == "<root>" else f"{prefix}.{path}"
    msg = _message(best)
    if best["type"] == "union_tag_invalid":
        tag = str(best.get("ctx", {}).get("discriminator", "kind")).strip("'")
        path = tag if path == "<root>" else f"{path}.{tag}"
    else:
        m = _KEY_MSG_RE.match(msg)
        if m:
            path = m.group(1) if path == "<root>" else f"{path}.{m.group(1)}"
            msg = m.group(2)
    return ConfigError(f"{path}: {' '.join(msg.split())}")


_SET_RE = re.compile(r"^([A-Za-z_][\w]*(?:\[\d+\])*(?:\.[A-Za-z_][\w]*(?:\[\d+\])*)*)=(.*)$", re.S)
_PART_RE = re.compile(r"([A-Za-z_]\w*)((?:\[\d+\])*)")


def apply_set(raw: dict[str, Any], assignment: str) -> None:
    """``--set controller.spheres[0].Ko=[200,200]``: YAML-parsed value at a key path."""
    m = _SET_RE.match(assignment.strip())
    if not m:
        raise ConfigError(f"--set {assignment!r}: expected KEY.PATH[INDEX]=VALUE")
    path, text = m.group(1), m.group(2)
    try:
        value = yaml.safe_load(text) if text.strip() else None
    except yaml.YAMLError as e:
        raise ConfigError(f"--set {path}: value is not valid YAML ({e.problem})") from None
    steps: list[str | int] = []
    for part in path.split("."):
        pm = _PART_RE.fullmatch(part)
        assert pm is not None
        steps.append(pm.group(1))
        steps.extend(int(i) for i in re.findall(r"\[(\d+)\]", pm.group(2)))
    node: Any = raw
    for i, step in enumerate(steps[:-1]):
        nxt = steps[i + 1]
        if isinstance(step, int):
            if not isinstance(node, list) or step >= len(node):
                raise ConfigError(f"--set {path}: index [{step}] out of range")
            node = node[step]
        else:
            if not isinstance(node, dict):
                raise ConfigError(f"--set {path}: {step!r} is not inside a mapping")
            if step not in node or node[step] is None:
                node[step] = [] if isinstance(nxt, int) else {}
            node = node[step]
    last = steps[-1]
    if isinstance(last, int):
        if not isinstance(node, list) or last > len(node):
            raise ConfigError(f"--set {path}: index [{last}] out of range")
        if last == len(node):
            node.append(value)
        else:
            node[last] = value
    else:
        if not isinstance(node, dict):
            raise ConfigError(f"--set {path}: not a mapping")
        node[last] = value


def load_raw(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{p}: config file not found")
    try:
        raw = yaml.safe_load(p.read_text())
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        raise ConfigError(f"{p}: not valid YAML{where} ({getattr(e, 'problem', None) or e})") from None
    if not isinstance(raw, dict):
        raise ConfigError(f"{p}: the top level must be a mapping")
    raw.setdefault("_source", str(p.resolve()))
    return raw


def parse(raw: dict[str, Any]) -> RunConfig:
    raw = dict(raw)
    raw.pop("_source", None)
    try:
        return RunConfig.model_validate(raw)
    except ValidationError as e:
        raise validation_to_config_error(e) from None


def load_config(path: str | Path, sets: list[str] = ()) -> tuple[RunConfig, dict[str, Any]]:
    """Read, apply ``--set`` assignments, validate. Returns the config and the raw mapping."""
    raw = load_raw(path)
    for s in sets:
        apply_set(raw, s)
    return parse(raw), raw


def dump_yaml(cfg: RunConfig) -> str:
    return yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False)


# --- matrices -------------------------------------------------------------------------------
def as_vector(value: float | Vec, n: int, path: str) -> np.ndarray:
    a = np.asarray(value, dtype=float)
    if a.ndim == 0:
        return np.full(n, float(a))
    if a.shape != (n,):
        raise ConfigError(f"{path}: expected {n} elements, got {a.size}")
    if not np.all(np.isfinite(a)):
        raise ConfigError(f"{path}: must be finite")
    return a


def as_matrix(value: Mat, n: int, path: str, kind: Literal["spd", "psd", "any"] = "psd") -> np.ndarray:
    """Scalar ⇒ s·I, list of n ⇒ diag, n×n ⇒ full. ``spd``/``psd``: symmetric and (semi)definite."""
    a = np.asarray(value, dtype=float)
    if a.ndim == 0:
        A = np.where(np.eye(n, dtype=bool), float(a), 0.0)  # s·I without inf·0 = NaN off the diagonal
    elif a.ndim == 1:
        if a.shape != (n,):
            raise ConfigError(f"{path}: expected {n} diagonal elements or a {n}x{n} matrix, got {a.size}")
        A = np.diag(a)
    elif a.shape == (n, n):
        A = a
    else:
        raise ConfigError(f"{path}: expected a {n}x{n} matrix, got shape {list(a.shape)}")
    if not np.all(np.isfinite(A)):
        raise ConfigError(f"{path}: must be finite")
    if kind != "any":
        if not np.allclose(A, A.T, atol=1e-12, rtol=1e-9):
            raise ConfigError(f"{path}: must be symmetric")
        w = np.linalg.eigvalsh(A)
        if kind == "spd" and w[0] <= 0:
            raise ConfigError(f"{path}: must be positive definite (smallest eigenvalue {w[0]:.3g})")
        if kind == "psd" and w[0] < -1e-12 * max(1.0, abs(w[-1])):
            raise ConfigError(f"{path}: must be positive semi-definite (smallest eigenvalue {w[0]:.3g})")
    return A
