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
from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    PlainValidator,
    Tag,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from hal.config import BackendSection
from hal.errors import ConfigError, format_loc, validation_to_config_error
from hal.sim.config import SimCfg

__all__ = ["ConfigError", "RunConfig", "format_loc", "validation_to_config_error"]

# --- physically sensible ranges (SI; config/README.md "Ranges") -----------------------------
# Non-finite numbers are refused everywhere (``allow_inf_nan=False`` on every section); these
# bounds refuse the absurd finite ones (a typo such as 1e30, not a robot) before they overflow
# a period, a filter length or a matrix inverse somewhere downstream.
LENGTH_MAX = 1e3  # m: any position, offset, amplitude or radius
SPEED_MAX = 1e2  # m/s: object velocities
GAIN_MAX = 1e9  # any entry of an impedance matrix (kg, N s/m, N/m; kg m², N m s/rad, N m/rad)
RATE_MIN, RATE_MAX = 1.0, 1e5  # Hz: loop, control, camera and estimator rates
TIME_MAX = 1e7  # s (~116 days): durations and times of day of a run
PERIOD_MIN = 1e-3  # s: the shortest motion period / trajectory duration
ANGLE_MAX = 1e3  # rad: joint angles and limits (~160 turns)
DEG_MAX = 3600.0  # deg: rotations and phases
TAU_MAX = 1e6  # N m: torque limits
DQ_MAX = 1e4  # rad/s: velocity limits
NAME_MAX = 100  # characters of a name


def _finite_vec(v: list[float], bound: float, what: str = "elements") -> list[float]:
    if not all(math.isfinite(x) for x in v):
        raise ValueError("must be finite")
    if any(abs(x) > bound for x in v):
        raise ValueError(f"{what} must be within ±{bound:g}")
    return v


def _len_2_or_3(v: list[float]) -> list[float]:
    if len(v) not in (2, 3):
        raise ValueError(f"expected 2 (x, y) or 3 (x, y, z) elements, got {len(v)}")
    return _finite_vec(v, LENGTH_MAX)


def _len_3(v: list[float]) -> list[float]:
    if len(v) != 3:
        raise ValueError(f"expected 3 elements, got {len(v)}")
    return _finite_vec(v, LENGTH_MAX)


def _speed_2_or_3(v: list[float]) -> list[float]:
    if len(v) not in (2, 3):
        raise ValueError(f"expected 2 (x, y) or 3 (x, y, z) elements, got {len(v)}")
    return _finite_vec(v, SPEED_MAX)


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _numeric(x: Any) -> Any:
    if isinstance(x, str):
        try:
            return float(x.strip())
        except ValueError:
            return x
    return x


def _matrix(v: Any) -> float | list[float] | list[list[float]]:
    """An impedance matrix: a number s, a list of numbers, or a rectangular nested list, every
    entry finite and within ±GAIN_MAX. One clear message instead of a union's three. Numbers
    written as YAML strings (PyYAML reads ``1e3`` without a dot as a string) are accepted, as
    pydantic accepts them for plain float keys."""
    v = _numeric(v)
    if isinstance(v, list):
        v = [[_numeric(x) for x in r] if isinstance(r, list) else _numeric(r) for r in v]
    if _is_number(v):
        flat: list[Any] = [v]
    elif isinstance(v, list) and v and all(_is_number(x) for x in v):
        flat = v
    elif isinstance(v, list) and v and all(isinstance(r, list) and r and all(_is_number(x) for x in r) for r in v):
        widths = sorted({len(r) for r in v})
        if len(widths) != 1:
            raise ValueError(f"ragged matrix: rows of lengths {widths}")
        flat = [x for r in v for x in r]
    else:
        raise ValueError("expected a number, a list of numbers (diagonal) or a rectangular nested list (matrix)")
    for x in flat:
        if isinstance(x, float) and not math.isfinite(x):
            raise ValueError("must be finite")
        if abs(x) > GAIN_MAX:
            raise ValueError(f"entries must be within ±{GAIN_MAX:g}")
    if _is_number(v):
        return float(v)
    return [float(x) for x in v] if _is_number(v[0]) else [[float(x) for x in r] for r in v]


def _odd(x: int) -> int:
    if x % 2 != 1:
        raise ValueError(f"must be odd (a centred moving-average window), got {x}")
    return x


def _not_nan(x: float) -> float:
    if math.isnan(x):
        raise ValueError("must be a number (not NaN)")
    return x


def _no_nul(x: str | None) -> str | None:
    if x is not None and "\x00" in x:
        raise ValueError("must not contain a NUL character")
    return x


Gain = Annotated[float, Field(ge=-GAIN_MAX, le=GAIN_MAX)]
Length = Annotated[float, Field(ge=-LENGTH_MAX, le=LENGTH_MAX)]
Angle = Annotated[float, Field(ge=-ANGLE_MAX, le=ANGLE_MAX)]
Time = Annotated[float, Field(ge=-TIME_MAX, le=TIME_MAX)]
#: a time that may be +∞ ("never"): the one place a non-finite number is allowed
TimeOrInf = Annotated[float, Field(ge=-TIME_MAX, allow_inf_nan=True), AfterValidator(_not_nan)]
Rate = Annotated[float, Field(ge=RATE_MIN, le=RATE_MAX)]
Name = Annotated[str, Field(min_length=1, max_length=NAME_MAX), AfterValidator(_no_nul)]
Text = Annotated[str, AfterValidator(_no_nul)]

Vec = list[float]
AngleVec = list[Angle]
#: an impedance matrix: s (⇒ s·I), a diagonal list, or a full nested list; entries within ±GAIN_MAX
Mat = Annotated[Any, PlainValidator(_matrix)]

#: a point or vector in the world: [x, y] (z = 0) or [x, y, z] [m, m/s]
Vec23 = Annotated[list[float], AfterValidator(_len_2_or_3)]
Vec3 = Annotated[list[float], AfterValidator(_len_3)]
Vel23 = Annotated[list[float], AfterValidator(_speed_2_or_3)]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


# --- robot ----------------------------------------------------------------------------------
class ModelErrorCfg(Strict):
    """Parameter errors of the controller's model against the true (simulated) arm."""

    mass_scale: float = Field(1.0, gt=0, le=100)
    inertia_scale: float = Field(1.0, gt=0, le=100)
    friction: Literal["known", "unmodelled"] = "known"


class RobotCfg(Strict):
    name: Name | None = None
    urdf: Text | None = None
    end_effector: Name | None = None
    task_space: Literal["planar_xy", "translation", "pose"] = "planar_xy"
    locked_joints: list[Name] = []
    q0: AngleVec | None = None
    gravity: Vec3 | None = None
    model_error: ModelErrorCfg = ModelErrorCfg()

    @model_validator(mode="after")
    def _one_source(self) -> RobotCfg:
        if (self.name is None) == (self.urdf is None):
            raise ValueError("give exactly one of 'name' or 'urdf'")
        return self


# --- controller -----------------------------------------------------------------------------
class FrameAt(Strict):
    frame: Name
    offset: Vec3 = [0.0, 0.0, 0.0]


class LinkAt(Strict):
    link: Name
    fraction: float = Field(0.5, ge=0.0, le=1.0)
    to: Name | None = None


class DesignCfg(Strict):
    """Eqs. (26)–(28): per-mode damping ratio, natural frequency and maximum virtual inertia."""

    zeta: Annotated[float, Field(gt=0, le=100)] | list[Annotated[float, Field(gt=0, le=100)]] = 1.0
    omega: Annotated[float, Field(gt=0, le=1e4)] | list[Annotated[float, Field(gt=0, le=1e4)]] = 10.0
    M_max: Annotated[float, Field(ge=0, le=GAIN_MAX)] | list[Annotated[float, Field(ge=0, le=GAIN_MAX)]] = 1.0


class BoundaryCfg(Strict):
    """Opt-in boundary layer of a sphere (docs/paper.md §1.3b): the virtual force is blended in
    over the outer ``width`` [m] of the sphere with a C¹ weight (no force step at the surface)."""

    width: float = Field(gt=0, le=LENGTH_MAX)


class SphereCfg(Strict):
    name: Name
    at: Literal["end_effector"] | FrameAt | LinkAt
    radius: float = Field(gt=0, le=LENGTH_MAX)
    Mo: Mat = 0.0
    Bo: Mat = 0.0
    Ko: Mat = 0.0
    rotation_deg: float = Field(0.0, ge=-DEG_MAX, le=DEG_MAX)
    design: DesignCfg | None = None
    boundary: BoundaryCfg | None = None  # None: the paper's law (a force step at the surface)

    @field_validator("boundary")
    @classmethod
    def _boundary_in_sphere(cls, b: BoundaryCfg | None, info: ValidationInfo) -> BoundaryCfg | None:
        r = info.data.get("radius")  # absent when the radius itself was refused
        if b is not None and r is not None and b.width > r:
            raise ValueError(f"width: must be <= the sphere's radius ({r:g} m), got {b.width:g} m")
        return b


class JointImpedanceCfg(Strict):
    enabled: bool = True
    Mj: Mat = 0.0
    Bj: Mat = 0.0
    Kj: Mat = 0.0


class TrajectoryCfg(Strict):
    """X_d(t): ``hold`` the initial end-effector position, or a ``quintic`` (docs/paper.md §1.5)."""

    kind: Literal["hold", "quintic"] = "hold"
    start: list[Length] | None = None
    goal: list[Length] | None = None
    t0: float = Field(0.0, ge=0, le=TIME_MAX)
    duration: float = Field(2.0, ge=PERIOD_MIN, le=TIME_MAX)

    @model_validator(mode="after")
    def _goal(self) -> TrajectoryCfg:
        if self.kind == "quintic" and self.goal is None:
            raise ValueError("goal: required for a quintic trajectory")
        return self


class RobustCfg(Strict):
    """Kuo–Wang feedback (44)–(47): desired closed-loop poles per axis (s-plane, < 0)."""

    poles: list[Annotated[float, Field(ge=-1e4, le=1e4)]] = [-6.0, -6.0, -6.0]
    enabled: bool = True


class EstimatorCfg(Strict):
    """Velocity/acceleration estimation (docs/paper.md §3): Usui–Amidror ₙfₘ or a Kalman tracker."""

    joints: Literal["exact", "fir"] = "exact"
    objects: Literal["exact", "fir", "kalman"] = "exact"
    n: int = Field(3, ge=1, le=100)
    m: Annotated[int, Field(ge=1, le=101), AfterValidator(_odd)] = 3
    rate_hz: Rate | None = None  # object estimator rate; None: the camera's frame rate
    kalman_jerk_psd: float = Field(50.0, gt=0, le=1e12)
    kalman_noise_std: float = Field(0.002, gt=0, le=LENGTH_MAX)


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
    rate_hz: Rate | None = None
    allow_unstable: bool = False

    @model_validator(mode="after")
    def _one_ee_sphere(self) -> ControllerCfg:
        ee_spheres = [i for i, s in enumerate(self.spheres) if s.at == "end_effector"]
        if len(ee_spheres) > 1:
            raise ValueError(f"spheres: at most one sphere at the end_effector (found {len(ee_spheres)})")
        names = [s.name for s in self.spheres]
        if len(set(names)) != len(names):
            raise ValueError("spheres: names must be unique")
        return self


# --- environment ----------------------------------------------------------------------------
class CosineMotion(Strict):
    kind: Literal["cosine"]
    center: Vec23
    amplitude: Vec23
    period: float = Field(ge=PERIOD_MIN, le=TIME_MAX)
    phase_deg: float = Field(0.0, ge=-DEG_MAX, le=DEG_MAX)
    until: TimeOrInf = math.inf  # the object stops (holds its position) from this time on


class LinearMotion(Strict):
    kind: Literal["linear"]
    start: Vec23
    velocity: Vel23


class WaypointMotion(Strict):
    kind: Literal["waypoints"]
    points: list[Vec23]
    times: list[Time]

    @model_validator(mode="after")
    def _shape(self) -> WaypointMotion:
        if len(self.points) != len(self.times) or len(self.points) < 2:
            raise ValueError("points and times: same length, at least 2")
        if any(b <= a for a, b in zip(self.times, self.times[1:])):
            raise ValueError("times: must increase")
        return self


class PointObjectCfg(Strict):
    kind: Literal["point"]
    name: Name = "object"
    position: Vec23 | None = None
    motion: Annotated[CosineMotion | LinearMotion | WaypointMotion, Field(discriminator="kind")] | None = None
    appear: Time = 0.0
    disappear: TimeOrInf = math.inf

    @model_validator(mode="after")
    def _where(self) -> PointObjectCfg:
        if (self.position is None) == (self.motion is None):
            raise ValueError("give exactly one of 'position' or 'motion'")
        return self


class PlaneObjectCfg(Strict):
    """A surface: signed-distance virtual force (I10) and, when ``contact``, the one-sided
    environment of eq. (16) in its physically consistent form (docs/paper.md I9)."""

    kind: Literal["plane"]
    name: Name = "surface"
    point: Vec3
    normal: Vec3
    contact: bool = True
    Mw: float = Field(0.0, ge=0, le=GAIN_MAX)
    Bw: float = Field(0.0, ge=0, le=GAIN_MAX)
    Kw: float = Field(1.0e4, ge=0, le=GAIN_MAX)

    @model_validator(mode="after")
    def _normal(self) -> PlaneObjectCfg:
        if math.hypot(*self.normal) < 1e-9:
            raise ValueError("normal: must be a non-zero vector")
        return self


ObjectCfg = Annotated[PointObjectCfg | PlaneObjectCfg, Field(discriminator="kind")]


class ObjectsCfg(Strict):
    """``objects:`` as a mapping: where the object points come from (``source``, validated by
    ``hal/objects/config.py``) and the simulated ``world``. The list form is the world alone."""

    source: dict[str, Any] = {"kind": "simulated"}
    world: list[ObjectCfg] = []


def _objects_form(v: Any) -> str:
    return "mapping" if isinstance(v, (dict, ObjectsCfg)) else "list"


# --- loop, recording ------------------------------------------------------------------------
class LoopCfg(Strict):
    rate_hz: Rate = 1000.0
    duration: float = Field(5.0, gt=0, le=TIME_MAX)
    fast: bool = False
    spin_us: float = Field(200.0, ge=0, le=1e6)
    max_consecutive_overruns: int = Field(50, ge=1, le=10**9)
    sched_fifo_priority: int | None = Field(None, ge=1, le=99)
    cpu_affinity: list[Annotated[int, Field(ge=0, le=65535)]] | None = None
    mlockall: bool = False
    gc: Literal["default", "disable", "freeze"] = "freeze"
    watchdog_periods: int = Field(100, ge=2, le=10**6)


class RecordCfg(Strict):
    enabled: bool = True
    path: Text | None = None
    mode: Literal["process", "thread", "inline"] = "process"
    decimate: int = Field(1, ge=1, le=10**6)


class SafetyCfg(Strict):
    tau_max: list[Annotated[float, Field(le=TAU_MAX)]] | None = None
    tau_rate_max: Annotated[float, Field(le=1e9)] | list[Annotated[float, Field(le=1e9)]] | None = None
    soft_zone: float = Field(0.1, ge=0, le=ANGLE_MAX)
    soft_damping: float = Field(5.0, ge=0, le=GAIN_MAX)
    dq_max: list[Annotated[float, Field(le=DQ_MAX)]] | None = None
    #: joint acceleration bound [rad/s²] (off by default), see config/README.md
    ddq_max: list[Annotated[float, Field(gt=0, le=1e7)]] | None = None
    q_lower: AngleVec | None = None  # overrides the URDF's lower joint limits [rad]
    q_upper: AngleVec | None = None  # overrides the URDF's upper joint limits [rad]
    object_timeout_s: float = Field(0.2, gt=0, le=TIME_MAX)
    fade_s: float = Field(0.2, gt=0, le=TIME_MAX)
    manipulability_min: float = Field(1e-4, ge=0, le=1e3)
    safe_stop_s: float = Field(0.5, ge=0, le=60)
    safe_stop_damping: float = Field(2.0, ge=0, le=GAIN_MAX)


class RunConfig(Strict):
    name: Annotated[str, Field(pattern=r"^\w[\w .+-]*$", max_length=NAME_MAX)] = "run"
    description: Text = ""
    seed: int = Field(0, ge=0, lt=2**63)
    robot: RobotCfg
    controller: ControllerCfg = ControllerCfg()
    objects: Annotated[Annotated[list[ObjectCfg], Tag("list")] | Annotated[ObjectsCfg, Tag("mapping")],
                       Discriminator(_objects_form)] = []
    backend: BackendSection = SimCfg()
    loop: LoopCfg = LoopCfg()
    record: RecordCfg = RecordCfg()
    safety: SafetyCfg = SafetyCfg()


# --- loading --------------------------------------------------------------------------------
_SET_RE = re.compile(r"^([A-Za-z_][\w]*(?:\[\d+\])*(?:\.[A-Za-z_][\w]*(?:\[\d+\])*)*)=(.*)$", re.S)
_PART_RE = re.compile(r"([A-Za-z_]\w*)((?:\[\d+\])*)")


def apply_set(raw: dict[str, Any], assignment: str) -> None:
    """``--set controller.spheres[0].Ko=[200,200]``: YAML-parsed value at a key path."""
    m = _SET_RE.match(assignment.strip())
    if not m:
        raise ConfigError(f"--set {assignment!r}: expected KEY.PATH[INDEX]=VALUE")
    path, text = m.group(1), m.group(2)
    try:
        value = safe_load_text(text, f"--set {path}") if text.strip() else None
    except ConfigError as e:
        raise ConfigError(str(e).replace(": not valid YAML", ": value is not valid YAML", 1)) from None
    steps: list[str | int] = []
    for part in path.split("."):
        part_match = _PART_RE.fullmatch(part)
        assert part_match is not None
        steps.append(part_match.group(1))
        steps.extend(int(i) for i in re.findall(r"\[(\d+)\]", part_match.group(2)))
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


#: a config is a few kB; anything this large is the wrong file (and would be slow to parse)
CONFIG_MAX_BYTES = 1 << 20
#: YAML nodes after alias expansion / nesting depth: refuses "billion laughs" alias bombs and
#: pathological nesting before anything walks the document
YAML_MAX_NODES = 20_000
YAML_MAX_DEPTH = 64

_Loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def _check_node_graph(root: yaml.Node, where: str) -> None:
    """Expanded size and depth of a composed YAML document (aliases count every time they are
    used), computed on the node graph without expanding it."""
    too_large = ConfigError(f"{where}: YAML document too large (more than {YAML_MAX_NODES} values "
                            "after expanding aliases)")
    too_deep = ConfigError(f"{where}: YAML nested deeper than {YAML_MAX_DEPTH} levels")
    # pass 1: distinct nodes and depth (cheap; stops a huge flat file early); sharing = aliases
    seen, todo, shared = {id(root)}, [(root, 1)], False
    while todo:
        node, d = todo.pop()
        if d > YAML_MAX_DEPTH:
            raise too_deep
        for k in _children(node):
            if id(k) in seen:
                shared = True
            else:
                seen.add(id(k))
                todo.append((k, d + 1))
        if len(seen) > YAML_MAX_NODES:
            raise too_large
    if not shared:
        return
    # pass 2 (aliases only): expanded size and depth by a post-order walk of the DAG
    size: dict[int, int] = {}
    depth: dict[int, int] = {}
    stack: list[tuple[yaml.Node, bool]] = [(root, False)]
    on_path: set[int] = set()
    while stack:
        node, done = stack.pop()
        key = id(node)
        if done:
            on_path.discard(key)
            kids = _children(node)
            size[key] = 1 + sum(size[id(k)] for k in kids)
            depth[key] = 1 + max((depth[id(k)] for k in kids), default=0)
            if size[key] > YAML_MAX_NODES:
                raise too_large
            if depth[key] > YAML_MAX_DEPTH:
                raise too_deep
            continue
        if key in size:
            continue
        if key in on_path:
            raise ConfigError(f"{where}: recursive YAML alias")
        on_path.add(key)
        stack.append((node, True))
        stack.extend((k, False) for k in _children(node) if id(k) not in size)


def _children(node: yaml.Node) -> list[yaml.Node]:
    if isinstance(node, yaml.SequenceNode):
        return list(node.value)
    if isinstance(node, yaml.MappingNode):
        return [x for pair in node.value for x in pair]
    return []


def safe_load_text(text: str, where: str) -> Any:
    """``yaml.safe_load`` (libyaml when available) with the document's size and depth bounded
    first; errors are a one-line :class:`ConfigError` naming ``where``."""
    loader = _Loader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        _check_node_graph(node, where)
        return loader.construct_document(node)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        raise ConfigError(f"{where}: not valid YAML{at} ({getattr(e, 'problem', None) or e})") from None
    except RecursionError:
        raise ConfigError(f"{where}: YAML nested too deeply") from None
    finally:
        loader.dispose()


def load_raw(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"{p}: is a directory, not a config file")
    if not p.is_file():
        raise ConfigError(f"{p}: config file not found")
    try:
        size = p.stat().st_size
        if size > CONFIG_MAX_BYTES:
            raise ConfigError(f"{p}: {size} bytes is too large for a config file (limit {CONFIG_MAX_BYTES} bytes)")
        data = p.read_bytes()
    except OSError as e:
        raise ConfigError(f"{p}: cannot read ({e.strerror or e})") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError(f"{p}: not a text file (invalid UTF-8 at byte {e.start})") from None
    if "\x00" in text:
        raise ConfigError(f"{p}: not a text file (contains NUL bytes)")
    raw = safe_load_text(text, str(p))
    if not isinstance(raw, dict):
        raise ConfigError(f"{p}: the top level must be a mapping")
    if not all(isinstance(k, str) for k in raw):
        bad = next(k for k in raw if not isinstance(k, str))
        raise ConfigError(f"{p}: top-level key {bad!r} is not a name")
    raw.setdefault("_source", str(p.resolve()))
    return raw


def parse(raw: dict[str, Any]) -> RunConfig:
    raw = dict(raw)
    raw.pop("_source", None)
    try:
        cfg = RunConfig.model_validate(raw)
    except ValidationError as e:
        raise validation_to_config_error(e) from None
    from hal.objects.config import source_config

    source_config(cfg)  # objects.source: its own schema (ConfigError with the key path)
    return cfg


def load_config(path: str | Path, sets: list[str] = ()) -> tuple[RunConfig, dict[str, Any]]:
    """Read, apply ``--set`` assignments, validate. Returns the config and the raw mapping."""
    raw = load_raw(path)
    for s in sets:
        apply_set(raw, s)
    return parse(raw), raw


_Dumper = getattr(yaml, "CSafeDumper", yaml.SafeDumper)


def dump_yaml(cfg: RunConfig) -> str:
    """The resolved config as YAML (libyaml's emitter when available: ~10x the pure-Python one,
    which made ``ncic check`` spend most of its time printing the config)."""
    return yaml.dump(cfg.model_dump(mode="json"), Dumper=_Dumper, sort_keys=False)


# --- matrices -------------------------------------------------------------------------------
def _array(value: Any, path: str) -> np.ndarray:
    """``np.asarray(value, float)`` with a ragged or non-numeric value as a :class:`ConfigError`."""
    try:
        return np.asarray(value, dtype=float)
    except (TypeError, ValueError, OverflowError):
        raise ConfigError(f"{path}: expected a number, a list of numbers or a rectangular nested list") from None


def as_vector(value: float | Vec, n: int, path: str) -> np.ndarray:
    a = _array(value, path)
    if a.ndim == 0:
        return np.full(n, float(a))
    if a.shape != (n,):
        raise ConfigError(f"{path}: expected {n} elements, got {a.size}")
    if not np.all(np.isfinite(a)):
        raise ConfigError(f"{path}: must be finite")
    return a


def as_matrix(value: Mat, n: int, path: str, kind: Literal["spd", "psd", "any"] = "psd") -> np.ndarray:
    """Scalar ⇒ s·I, list of n ⇒ diag, n×n ⇒ full. ``spd``/``psd``: symmetric and (semi)definite."""
    a = _array(value, path)
    if a.ndim == 0:
        mat = np.where(np.eye(n, dtype=bool), float(a), 0.0)  # s·I without inf·0 = NaN off the diagonal
    elif a.ndim == 1:
        if a.shape != (n,):
            raise ConfigError(f"{path}: expected {n} diagonal elements or a {n}x{n} matrix, got {a.size}")
        mat = np.diag(a)
    elif a.shape == (n, n):
        mat = a
    else:
        raise ConfigError(f"{path}: expected a {n}x{n} matrix, got shape {list(a.shape)}")
    if not np.all(np.isfinite(mat)):
        raise ConfigError(f"{path}: must be finite")
    if kind != "any":
        if a.ndim < 2:  # s·I or diag(v): symmetric, its eigenvalues its diagonal (most configs)
            w = np.sort(np.diagonal(mat))
        else:
            if not np.allclose(mat, mat.T, atol=1e-12, rtol=1e-9):
                raise ConfigError(f"{path}: must be symmetric")
            w = np.linalg.eigvalsh(mat)
        if kind == "spd" and w[0] <= 1e-12 * max(1.0, abs(w[-1])):  # 0 within rounding: not invertible
            raise ConfigError(f"{path}: must be positive definite (smallest eigenvalue {w[0]:.3g})")
        if kind == "psd" and w[0] < -1e-12 * max(1.0, abs(w[-1])):
            raise ConfigError(f"{path}: must be positive semi-definite (smallest eigenvalue {w[0]:.3g})")
    return mat
