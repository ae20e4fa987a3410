"""Robot models: load a URDF (shipped, any file, or an example-robot-data arm) into Pinocchio.

The controller works on fixed-base serial arms whose joints are all revolute or prismatic, so
that configuration and velocity have the same size (nq == nv) and q is a plain vector of joint
coordinates. What the loader does, in order:

1. find the URDF (``name`` of a shipped robot, a path, or a name from :data:`NAMED_ROBOTS`);
2. parse it with Python's XML parser first, so that a bad file gives one clear line instead
   of urdfdom's C++ messages on stderr;
3. convert ``continuous`` joints to ``revolute`` joints with unbounded limits (±inf). Pinocchio
   models a continuous joint as a unit circle (nq = 2, nv = 1); the controller needs nq = nv.
   The angle is then an unwrapped real number, which is what a drive with an absolute encoder
   and turn counting reports. The joints converted are listed in
   :attr:`LoadedRobot.continuous_joints`;
4. refuse any other joint with nq != nv (floating, planar, spherical);
5. lock the requested joints (e.g. the Panda's fingers) at their neutral value, clipped to their
   limits, with ``pin.buildReducedModel``.

Joint friction is viscous, ``tau_f = -D dq`` with D from ``<dynamics damping>`` (Pinocchio fills
``model.damping`` from the URDF; docs/paper.md §5: neither ``rnea`` nor ``aba`` applies it, the
controller and the plant add it themselves).
"""

from __future__ import annotations

import hashlib
import math
import sys
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pinocchio as pin

__all__ = [
    "NAMED_ROBOTS",
    "SHIPPED_ROBOTS",
    "LoadedRobot",
    "NamedRobot",
    "RobotLoadError",
    "load_robot",
    "shipped_urdf_dir",
]


class RobotLoadError(ValueError):
    """A robot could not be loaded; the message is one line naming the file or robot name."""


@dataclass
class LoadedRobot:
    """A Pinocchio model ready for the controller, with the URDF it came from."""

    name: str  # "planar4", "dd3", "panda", ... or the URDF file stem
    model: pin.Model  # reduced model (locked joints removed), all joints with nq == nv == 1
    urdf_path: Path
    urdf_text: str  # the URDF XML as read from disk (for MCAP attachment and hashing)
    urdf_sha256: str  # hex digest of urdf_text encoded as UTF-8
    joint_names: tuple[str, ...]  # joints of the reduced model, in controller (q) order
    damping: np.ndarray  # (nv,) viscous friction D [N m s/rad or N s/m] from <dynamics damping>
    effort_limit: np.ndarray  # (nv,) [N m or N]
    velocity_limit: np.ndarray  # (nv,) [rad/s or m/s]
    lower: np.ndarray  # (nv,) position limits, -inf where unbounded
    upper: np.ndarray  # (nv,) +inf where unbounded
    end_effector: str  # default EE frame name
    q_neutral: np.ndarray  # (nv,) a sensible default configuration, within the limits
    locked_joints: tuple[str, ...] = ()  # joints removed from the model, fixed at lock_values
    lock_values: np.ndarray = field(default_factory=lambda: np.zeros(0))
    continuous_joints: tuple[str, ...] = ()  # joints converted continuous -> unbounded revolute

    @property
    def nv(self) -> int:
        return int(self.model.nv)

    def frame_id(self, frame: str) -> int:
        """Index of a frame of ``model``; RobotLoadError if there is none of that name."""
        if not self.model.existFrame(frame):
            raise RobotLoadError(f"robot {self.name!r} has no frame {frame!r}")
        return int(self.model.getFrameId(frame))


@dataclass(frozen=True)
class NamedRobot:
    """A robot loadable by name from example-robot-data (``example_robot_data.load(erd_name)``)."""

    erd_name: str
    locked_joints: tuple[str, ...] = ()  # locked by default (grippers)
    end_effector: tuple[str, ...] = ()  # EE frame candidates, first existing one wins
    description: str = ""


#: Fixed-base arms from example-robot-data that load with nq == nv (after continuous conversion).
#: Any other example-robot-data robot can be asked for as ``"erd:<name>"``.
NAMED_ROBOTS: dict[str, NamedRobot] = {
    "panda": NamedRobot(
        "panda",
        ("panda_finger_joint1", "panda_finger_joint2"),
        ("panda_hand_tcp", "panda_link8"),
        "Franka Emika Panda, 7 DoF, fingers locked",
    ),
    "ur5": NamedRobot("ur5", (), ("tool0",), "Universal Robots UR5, 6 DoF"),
    "ur10": NamedRobot("ur10", (), ("tool0",), "Universal Robots UR10, 6 DoF"),
    "xarm7": NamedRobot("xarm7", (), ("link_eef",), "UFactory xArm7, 7 DoF"),
    "kinova": NamedRobot(
        "kinova",
        (),
        ("j2s6s200_end_effector",),
        "Kinova Jaco2 6 DoF (3 continuous joints converted to unbounded revolute)",
    ),
    "z1": NamedRobot("z1", ("jointGripper",), ("gripperStator",), "Unitree Z1, 6 DoF, gripper locked"),
}

#: Default configurations of the shipped URDFs: the paper's initial postures.
SHIPPED_ROBOTS: dict[str, np.ndarray] = {
    # Section IV simulations: theta(0) = [pi/2, -pi/4, -pi/4, -pi/4] (docs/paper.md I1, §6)
    "planar4": np.array([math.pi / 2, -math.pi / 4, -math.pi / 4, -math.pi / 4]),
    # Section V experiments: theta(0) = [-0.56, 1.45, -1.43] rad (docs/paper.md I15)
    "dd3": np.array([-0.56, 1.45, -1.43]),
}

_ERD_PREFIX = "erd:"
# urdfdom needs finite numbers in <limit>; these are replaced by ±inf in the model after parsing.
_UNBOUNDED = 1.0e9


def shipped_urdf_dir() -> Path:
    """The shipped ``urdf/`` folder: the repository's (``ncic/../urdf``, source checkouts and
    editable installs) or the copy a wheel installs under ``<prefix>/share/ncic/urdf``."""
    repo = (Path(__file__).resolve().parent.parent / "urdf").resolve()
    if repo.is_dir():
        return repo
    for prefix in (sys.prefix, sys.base_prefix):
        installed = Path(prefix) / "share" / "ncic" / "urdf"
        if installed.is_dir():
            return installed
    return repo


def _repo_root() -> Path:
    return shipped_urdf_dir().parent


def _known_names() -> str:
    shipped = sorted(p.stem for p in shipped_urdf_dir().glob("*.urdf"))
    return ", ".join(shipped + sorted(NAMED_ROBOTS)) + f", or {_ERD_PREFIX}<example-robot-data name>"


def _resolve_path(urdf: str | Path, search_dirs: Sequence[Path]) -> Path:
    """Absolute paths as they are; relative ones against cwd, then search_dirs, then the repo root."""
    p = Path(urdf).expanduser()
    if p.is_absolute():
        candidates = [p]
    else:
        candidates = [Path.cwd() / p] + [Path(d) / p for d in search_dirs] + [_repo_root() / p]
    for c in candidates:
        if c.is_file():
            return c.resolve()
    raise RobotLoadError(
        f"URDF file not found: {urdf} (looked in {', '.join(str(c.parent) for c in candidates)})"
    )


def _convert_continuous(text: str, source: str) -> tuple[str, tuple[str, ...]]:
    """Parse the XML; rewrite continuous joints as revolute with huge limits. Returns (xml, names)."""
    try:
        root = ET.fromstring(text)
    except ET.ParseError as e:
        raise RobotLoadError(f"{source}: not well-formed XML ({e})") from None
    if root.tag != "robot":
        raise RobotLoadError(f"{source}: not a URDF (root element <{root.tag}>, expected <robot>)")
    converted = []
    for j in root.iter("joint"):
        if j.get("type") != "continuous":
            continue
        j.set("type", "revolute")
        lim = j.find("limit")
        if lim is None:
            lim = ET.SubElement(j, "limit", {"effort": "0", "velocity": "0"})
        lim.set("lower", repr(-_UNBOUNDED))
        lim.set("upper", repr(_UNBOUNDED))
        converted.append(j.get("name", "?"))
    if not converted:
        return text, ()
    return ET.tostring(root, encoding="unicode"), tuple(converted)


def _build(xml: str, source: str) -> pin.Model:
    try:
        return pin.buildModelFromXML(xml)
    except Exception as e:  # urdfdom / Pinocchio raise ValueError or RuntimeError
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise RobotLoadError(f"{source}: Pinocchio could not build a model ({msg})") from None


def _check_joints(model: pin.Model, source: str) -> None:
    """Only 1-DoF revolute/prismatic joints (nq == nv == 1) are supported."""
    bad = [
        f"{model.names[j]} ({model.joints[j].shortname()})"
        for j in range(1, model.njoints)
        if model.joints[j].nq != 1 or model.joints[j].nv != 1
    ]
    if bad:
        raise RobotLoadError(
            f"{source}: unsupported joints {', '.join(bad)}: only revolute/prismatic joints "
            "(nq == nv) on a fixed base are supported"
        )


def _reduce(
    model: pin.Model, locked: Sequence[str], source: str
) -> tuple[pin.Model, tuple[str, ...], np.ndarray]:
    """Lock joints at their neutral value (clipped to the limits) with pin.buildReducedModel."""
    locked = tuple(dict.fromkeys(locked))  # unique, order kept
    ids, values = [], []
    q_ref = np.clip(pin.neutral(model), model.lowerPositionLimit, model.upperPositionLimit)
    for name in locked:
        if not model.existJointName(name) or name == "universe":
            movable = ", ".join(model.names[1:])
            raise RobotLoadError(f"{source}: cannot lock joint {name!r}: no such joint (joints: {movable})")
        jid = model.getJointId(name)
        ids.append(jid)
        values.append(float(q_ref[model.joints[jid].idx_q]))
    if not ids:
        return model, (), np.zeros(0)
    reduced = pin.buildReducedModel(model, ids, q_ref)
    return reduced, locked, np.array(values)


def _default_ee(model: pin.Model, candidates: Sequence[str]) -> str:
    for c in (*candidates, "ee"):
        if model.existFrame(c):
            return c
    bodies = [f.name for f in model.frames if f.type == pin.FrameType.BODY]
    return bodies[-1] if bodies else model.frames[-1].name


def _finish(
    name: str,
    full: pin.Model,
    path: Path,
    text: str,
    locked: Sequence[str],
    continuous: tuple[str, ...],
    q_pref: np.ndarray | None,
    ee_candidates: Sequence[str] = (),
) -> LoadedRobot:
    """Checks, unbounded limits for converted joints, reduction and the LoadedRobot record."""
    source = f"robot {name!r} ({path})"
    _check_joints(full, source)
    for joint_name in continuous:  # after _check_joints every joint has one coordinate
        idx_q = full.joints[full.getJointId(joint_name)].idx_q
        full.lowerPositionLimit[idx_q] = -np.inf
        full.upperPositionLimit[idx_q] = np.inf
    model, locked_t, lock_values = _reduce(full, locked, source)
    if model.nv == 0:
        raise RobotLoadError(f"{source}: no movable joints left")
    joint_names = tuple(model.names[1:])
    lower = np.array(model.lowerPositionLimit, dtype=float)
    upper = np.array(model.upperPositionLimit, dtype=float)
    if q_pref is None:
        q_pref = np.zeros(model.nq)
    q_neutral = np.clip(np.asarray(q_pref, dtype=float), lower, upper)
    return LoadedRobot(
        name=name,
        model=model,
        urdf_path=path,
        urdf_text=text,
        urdf_sha256=hashlib.sha256(text.encode("utf-8")).hexdigest(),
        joint_names=joint_names,
        damping=np.array(model.damping, dtype=float),
        effort_limit=np.array(model.effortLimit, dtype=float),
        velocity_limit=np.array(model.velocityLimit, dtype=float),
        lower=lower,
        upper=upper,
        end_effector=_default_ee(model, ee_candidates),
        q_neutral=q_neutral,
        locked_joints=locked_t,
        lock_values=lock_values,
        continuous_joints=continuous,
    )


URDF_MAX_BYTES = 64 << 20  # a URDF is kB to a few MB; anything larger is the wrong file


def _load_file(path: Path, name: str, locked: Sequence[str]) -> LoadedRobot:
    try:
        if path.stat().st_size > URDF_MAX_BYTES:
            raise RobotLoadError(f"{path}: {path.stat().st_size} bytes is too large for a URDF")
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise RobotLoadError(f"cannot read URDF {path}: {e}") from None
    xml, continuous = _convert_continuous(text, str(path))
    full = _build(xml, str(path))
    shipped = path.parent == shipped_urdf_dir() and path.stem in SHIPPED_ROBOTS
    q_pref = SHIPPED_ROBOTS[path.stem].copy() if shipped else None
    if q_pref is not None and (locked or len(q_pref) != full.nq):
        q_pref = None  # the paper posture only applies to the unreduced shipped arm
    return _finish(name, full, path, text, locked, continuous, q_pref)


def _erd_model(erd_name: str) -> tuple[pin.Model, np.ndarray, str]:
    """example-robot-data's (model, reference posture q0, URDF path) of ``erd_name``.

    For a plain loader (a URDF, an optional SRDF, no ``__init__`` of its own, a fixed base) the
    model is built the way the loader builds it — ``buildModelFromUrdf`` of its file, then
    ``readParamsFromSrdf`` (rotor parameters, armature, reference posture) — without the visual
    and collision meshes ``example_robot_data.load`` also reads, which are 0.55 s of the Panda's
    0.58 s and nothing the controller uses. Any other loader goes through ``load`` itself.
    """
    import example_robot_data  # lazy: its import and the loaders are ~0.1 s
    from example_robot_data import robots_loader as rl

    cls = getattr(rl, "ROBOTS", {}).get(erd_name)
    base = getattr(rl, "RobotLoader", None)
    plain = (cls is not None and base is not None and cls.__init__ is base.__init__ and cls.urdf_filename
             and not cls.sdf_filename and not cls.free_flyer)
    if not plain:
        wrapper = example_robot_data.load(erd_name)
        return wrapper.model, np.asarray(wrapper.q0, dtype=float), str(wrapper.urdf)
    from os.path import join

    rel = join(cls.path, cls.urdf_subpath, cls.urdf_filename)
    root = cls.model_path or rl.getModelPath(rel)
    model = pin.buildModelFromUrdf(join(root, rel))
    q0 = pin.neutral(model)
    if cls.srdf_filename:
        srdf = join(root, cls.path, cls.srdf_subpath, cls.srdf_filename)
        q0 = rl.readParamsFromSrdf(model, srdf, False, cls.has_rotor_parameters, cls.ref_posture)
    return model, np.asarray(q0, dtype=float), join(rl.getModelPath(cls.path), cls.path, cls.urdf_subpath,
                                                     cls.urdf_filename)


def _load_named(name: str, spec: NamedRobot, locked: Sequence[str] | None) -> LoadedRobot:
    try:
        erd_model, erd_q0, urdf = _erd_model(spec.erd_name)
    except Exception as e:
        raise RobotLoadError(f"example-robot-data could not load {spec.erd_name!r}: {e}") from None
    path = Path(urdf).resolve()
    text = path.read_text(encoding="utf-8")
    if erd_model.nq == erd_model.nv:
        full, continuous = erd_model, ()
    else:  # continuous joints: rebuild from the converted URDF, keep the loader's armature
        floating = [
            f"{erd_model.names[j]} ({erd_model.joints[j].shortname()})"
            for j in range(1, erd_model.njoints)
            if erd_model.joints[j].nq != erd_model.joints[j].nv and erd_model.joints[j].nv != 1
        ]
        if floating:  # e.g. a free-flyer root added by the loader: never silently fix the base
            raise RobotLoadError(
                f"robot {name!r} ({path}): unsupported joints {', '.join(floating)}: only "
                "revolute/prismatic joints (nq == nv) on a fixed base are supported"
            )
        xml, continuous = _convert_continuous(text, str(path))
        full = _build(xml, str(path))
        for j in range(1, full.njoints):
            joint_name = full.names[j]
            if erd_model.existJointName(joint_name) and full.joints[j].nv == 1:
                full.armature[full.joints[j].idx_v] = erd_model.armature[
                    erd_model.joints[erd_model.getJointId(joint_name)].idx_v
                ]
    _check_joints(full, f"robot {name!r} ({path})")
    # Reference posture (SRDF) mapped to full's coordinates: a unit-circle pair (cos, sin) -> angle.
    q_full = np.zeros(full.nq)
    for j in range(1, full.njoints):
        joint_name = full.names[j]
        if not erd_model.existJointName(joint_name):
            continue
        erd_joint = erd_model.joints[erd_model.getJointId(joint_name)]
        q_erd = erd_q0[erd_joint.idx_q : erd_joint.idx_q + erd_joint.nq]
        q_full[full.joints[j].idx_q] = math.atan2(q_erd[1], q_erd[0]) if erd_joint.nq == 2 else q_erd[0]
    lock = spec.locked_joints if locked is None else tuple(locked)
    keep = [full.joints[j].idx_q for j in range(1, full.njoints) if full.names[j] not in lock]
    return _finish(name, full, path, text, lock, continuous, q_full[keep], spec.end_effector)


def load_robot(
    urdf: str | Path | None = None,
    name: str | None = None,
    locked_joints: Sequence[str] | None = None,
    search_dirs: Sequence[Path] = (),
) -> LoadedRobot:
    """Load a robot for the controller.

    * ``load_robot(name="planar4")`` / ``"dd3"``: the shipped URDFs (``urdf/``), or
      ``<name>.urdf`` in one of ``search_dirs`` (searched first).
    * ``load_robot(urdf="path/to/arm.urdf")``: any URDF; relative paths are resolved against
      the cwd, then ``search_dirs``, then the repository root. ``name`` then only names it
      (default: the file stem).
    * ``load_robot(name="panda")``: a robot of :data:`NAMED_ROBOTS` via example-robot-data
      (``"erd:<name>"`` for any other one). Its default ``locked_joints`` (the Panda's fingers)
      apply when ``locked_joints`` is None; pass a sequence to replace them (``()``: none).

    Locked joints are fixed at their neutral value (0, clipped to the limits).
    Raises :class:`RobotLoadError` (a ValueError) with a one-line message.
    """
    dirs = [Path(d) for d in search_dirs]
    if urdf is not None:
        path = _resolve_path(urdf, dirs)
        return _load_file(path, name or path.stem, locked_joints or ())
    if not name:
        raise RobotLoadError(f"load_robot needs a URDF path or a robot name ({_known_names()})")
    for d in [*dirs, shipped_urdf_dir()]:
        p = d / f"{name}.urdf"
        if p.is_file():
            return _load_file(p.resolve(), name, locked_joints or ())
    if name in NAMED_ROBOTS:
        return _load_named(name, NAMED_ROBOTS[name], locked_joints)
    if name.startswith(_ERD_PREFIX) and len(name) > len(_ERD_PREFIX):
        erd_name = name[len(_ERD_PREFIX) :]
        return _load_named(erd_name, NamedRobot(erd_name), locked_joints)
    raise RobotLoadError(f"unknown robot name {name!r}; known: {_known_names()}")
