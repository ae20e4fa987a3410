"""Every documented key does what it says: the docs and the schema agree, and each key reaches the run.

``config/README.md``'s key tables are parsed into key paths and compared with the schema's model
tree (``ncic/config.py``, the object sources' ``hal/objects/config.py``, the sim backend's
``SimCfg``): a documented key the schema does not have, or a schema key the docs do not
mention, fails. Then, for every documented key, the config is changed from its default and
resolved (:func:`ncic.resolve.resolve`): the resolved runtime object must change. The few keys
that act before the resolve stage (which robot is loaded) or inside the backend (its own
section, carried through as given) are followed to where they act.
"""

from __future__ import annotations

import copy
import dataclasses
import re
import types
import typing
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pydantic import BaseModel

from hal.objects.config import CameraSourceCfg, SimulatedSourceCfg, SourceCfg, TrackerCfg, UdpSourceCfg
from hal.replay import ReplayCfg
from hal.sim.backend import SimCfg
from ncic.config import ObjectsCfg, RunConfig, parse
from ncic.resolve import ResolvedRun, resolve
from ncic.runner import load_robot_for

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "config" / "README.md"


# --- the documented keys ---------------------------------------------------------------------
#: the line that opens each part of config/README.md holding a key table, and the key path
#: prefix of its rows; ``(kind)`` marks one branch of a union tagged by ``kind``. A heading
#: not listed here that is followed by a table fails the parse (a new table is not skipped).
_CONTEXTS: list[tuple[str, str | None]] = [
    (r"## Ranges$", None),  # bounds of values, not keys
    (r"## Top level$", ""),
    (r"## robot$", "robot"),
    (r"## controller$", "controller"),
    (r"## objects$", "objects"),
    (r"Each item of the world", "objects.world[i]"),
    (r"### objects\.source$", "objects.source"),
    (r"\*\*`kind: simulated`\*\*", "objects.source(simulated)"),
    (r"\*\*`kind: udp`\*\*", "objects.source(udp)"),
    (r"\*\*`kind: camera`\*\*", "objects.source(camera)"),
    (r"`tracker: \{kind: led_plane\}`", "objects.source(camera).tracker(led_plane)"),
    (r"`tracker: \{kind: aruco\}`", "objects.source(camera).tracker(aruco)"),
    (r"## backend$", "backend"),
    (r"### `kind: sim`", "backend(sim)"),
    (r"### `kind: can` / `serial`", None),  # documented in hal/can/README.md
    (r"### `kind: replay`", "backend(replay)"),
    (r"## loop$", "loop"),
    (r"## record$", "record"),
    (r"## safety$", "safety"),
]
_UNKNOWN = "?"


def _keys_of_cell(cell: str) -> list[str]:
    """``joint.Mj` / `Bj` / `Kj``: the keys of one table cell, the first one's parent path shared."""
    names = re.findall(r"`([^`]+)`", cell)
    if not names:
        return []
    parent = names[0].rsplit(".", 1)[0] + "." if "." in names[0] else ""
    return [names[0]] + [n if "." in n else parent + n for n in names[1:]]


@cache
def documented() -> dict[str, tuple[str, str]]:
    """Key path ⇒ (the row's text, its default cell) of every row of every key table."""
    keys: dict[str, tuple[str, str]] = {}
    prefix: str | None = _UNKNOWN
    header: list[str] = []
    for line in README.read_text().splitlines():
        for pattern, p in _CONTEXTS:
            if re.match(pattern, line):
                prefix = p
                break
        else:
            if line.startswith("#"):
                prefix = _UNKNOWN
        if not line.startswith("|"):
            header = [] if not line.strip() else header
            continue
        cells = [c.strip() for c in re.split(r"(?<!\\)\|", line.strip().strip("|"))]  # `a` \| `b`: one cell
        if set(cells[0]) <= set("-: "):
            continue
        if not header:
            header = cells
            continue
        if prefix is None:
            continue
        assert prefix != _UNKNOWN, f"config/README.md: a key table under an unknown heading: {line}"
        default = cells[header.index("default")] if "default" in header else ""
        variant = re.match(r"^(point|plane): ", cells[0])
        for key in _keys_of_cell(cells[0]):
            if prefix == "objects.world[i]":  # one table for both kinds of world item
                kinds = [variant.group(1)] if variant else ([] if key == "kind" else ["point", "plane"])
                paths = [f"{prefix}({k}).{key}" for k in kinds] or [f"{prefix}.{key}"]
            else:
                paths = [f"{prefix}.{key}" if prefix else key]
            for path in paths:
                assert path not in keys, f"config/README.md documents {path} twice"
                keys[path] = (line, default)
    return keys


# --- the schema's keys -----------------------------------------------------------------------
@dataclasses.dataclass
class Node:
    path: str
    field: Any  # pydantic FieldInfo (None for a union's tag)
    children: list[Node]
    #: a union tagged by ``kind``: its tag child needs no row when the parent's row names ``kind``
    tagged: bool = False


def _strip(annotation: Any) -> Any:
    while typing.get_origin(annotation) is typing.Annotated:
        annotation = typing.get_args(annotation)[0]
    return annotation


def _alternatives(annotation: Any) -> list[Any]:
    annotation = _strip(annotation)
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        return [a for x in typing.get_args(annotation) for a in _alternatives(x) if a is not type(None)]
    return [annotation]


def _is_model(annotation: Any) -> bool:
    return isinstance(annotation, type) and issubclass(annotation, BaseModel)


def _kind_of(model: type[BaseModel]) -> str | None:
    f = model.model_fields.get("kind")
    if f is None or typing.get_origin(_strip(f.annotation)) is not typing.Literal:
        return None
    return typing.get_args(_strip(f.annotation))[0]


#: where the schema keeps a section as an open mapping that another schema validates
_SUBSTITUTE: dict[tuple[type, str], Any] = {
    (RunConfig, "objects"): ObjectsCfg,  # the list form is `world` alone
    (ObjectsCfg, "source"): SourceCfg,  # hal/objects/config.py
    (CameraSourceCfg, "tracker"): TrackerCfg,
    (RunConfig, "backend"): SimCfg,  # config/README.md documents the sim backend (CAN: hal/can/README.md)
}


def _nodes_of_type(annotation: Any, path: str, field: Any) -> Node:
    alts = _alternatives(annotation)
    if len(alts) == 1 and typing.get_origin(alts[0]) is list:
        elem = _nodes_of_type(typing.get_args(alts[0])[0], f"{path}[i]", field)
        return Node(path, field, elem.children, elem.tagged)
    models = [a for a in alts if _is_model(a)]
    if not models:
        return Node(path, field, [])
    if len(models) == 1 and len(alts) == 1:
        return Node(path, field, model_nodes(models[0], path))
    kinds = [_kind_of(m) for m in models]
    if len(models) == len(alts) and all(kinds):  # a union tagged by kind: one tag, one branch per kind
        children = [Node(f"{path}.kind", None, [])]
        for m, k in zip(models, kinds, strict=True):
            children += [n for n in model_nodes(m, f"{path}({k})") if not n.path.endswith(").kind")]
        return Node(path, field, children, tagged=True)
    # a union of plain values and mappings (a sphere's `at`): its mappings' keys
    return Node(path, field, [n for m in models for n in model_nodes(m, f"{path}({m.__name__})")])


def model_nodes(model: type[BaseModel], prefix: str = "") -> list[Node]:
    out = []
    for name, f in model.model_fields.items():
        path = f"{prefix}.{name}" if prefix else name
        annotation = _SUBSTITUTE.get((model, name), f.annotation)
        if model is RunConfig and name == "backend":  # only the sim branch is documented here
            node = Node(path, f, [n for n in model_nodes(SimCfg, "backend(sim)") if n.path != "backend(sim).kind"])
            for n in model_nodes(ReplayCfg, "backend(replay)"):  # its `sim` is the sim section (one row)
                if n.path != "backend(replay).kind":
                    node.children.append(Node(n.path, n.field, []))
            node.children.insert(0, Node("backend.kind", None, []))
            node.tagged = True
        else:
            node = _nodes_of_type(annotation, path, f)
        out.append(node)
    return out


def _walk(nodes: list[Node]):
    for n in nodes:
        yield n
        yield from _walk(n.children)


def _documented_below(path: str, doc: dict) -> bool:
    return any(k.startswith((f"{path}.", f"{path}[", f"{path}(")) for k in doc)


def _undocumented(nodes: list[Node], doc: dict, parent_row: str = "") -> list[str]:
    """Schema keys without a row: a row with no rows below it must name its keys inline."""
    missing = []
    for n in nodes:
        if n.field is None and parent_row and re.search(r"\bkind\b", parent_row):
            continue  # a tag named in its union's row ("`kind` selects ...", "`{kind: sim}`")
        row = doc.get(n.path, ("", ""))[0]
        if n.path in doc and n.children and not _documented_below(n.path, doc):
            names = {re.split(r"[.)]", c.path)[-1] for c in n.children}
            missing += [f"{n.path}.{x} (not named in its row)" for x in sorted(names)
                        if not re.search(rf"\b{re.escape(x)}\b", row)]
        elif n.children:
            missing += _undocumented(n.children, doc, row if n.tagged else "")
        elif n.path not in doc:
            missing.append(n.path)
    return missing


SCHEMA = model_nodes(RunConfig)


def test_every_schema_key_is_documented():
    assert _undocumented(SCHEMA, documented()) == []


def test_every_documented_key_is_in_the_schema():
    paths = {n.path for n in _walk(SCHEMA)}
    assert sorted(k for k in documented() if k not in paths) == []


def _doc_default(cell: str) -> Any:
    """A default cell that is one plain value (``50``, `` `freeze` ``, ``[]``, ``true``), else a
    sentinel: "URDF effort", "robot's default" and the like are explained, not values."""
    text = cell.strip().strip("`")
    import yaml

    if not text or " " in text or "/" in text or text in ("—", "required", "none", "off", "on"):
        return _NO_VALUE
    try:
        return float(text) if "." in text or "e" in text.lower() else int(text)  # YAML 1.1 reads 1e-4 as text
    except ValueError:
        pass
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError:
        return _NO_VALUE
    return value if isinstance(value, (bool, int, float, str, list)) else _NO_VALUE


_NO_VALUE = object()


def test_documented_defaults_are_the_schema_defaults():
    """A default that is one plain value in the docs is the schema's (one place for each default)."""
    doc, compared, wrong = documented(), 0, []
    for n in _walk(SCHEMA):
        if n.path not in doc or n.field is None or n.children:
            continue
        want = _doc_default(doc[n.path][1])
        if want is _NO_VALUE or n.field.is_required():
            continue
        have = n.field.get_default(call_default_factory=True)
        if isinstance(want, str) and not isinstance(have, str):
            continue  # a reference such as `capture.fps` ("the capture's rate"), not a value
        compared += 1
        if isinstance(have, float) and isinstance(want, (int, float)) and not isinstance(want, bool):
            ok = have == pytest.approx(float(want))
        else:
            ok = have == want
        if not ok:
            wrong.append(f"{n.path}: docs {want!r}, schema {have!r}")
    assert wrong == []
    assert compared > 60  # the plain-valued defaults of the tables were compared, not skipped


# --- every key reaches the resolved run ------------------------------------------------------
BASE: dict[str, Any] = {
    "name": "base",
    "robot": {"name": "planar4"},
    "controller": {
        "Me": 1.0, "Be": 20.0, "Ke": 100.0,  # diagonal: common modes exist (the design rule)
        "spheres": [
            # [0] designed (eqs. 26-28) at a link; [1] at the end-effector, impedances given
            {"name": "mid", "at": {"link": "link2", "fraction": 0.5}, "radius": 0.1, "design": {}},
            {"name": "ee", "at": "end_effector", "radius": 0.1, "Mo": 2.0, "Bo": 40.0, "Ko": 200.0},
        ],
    },
    "objects": {"source": {"kind": "simulated"}, "world": [
        {"kind": "point", "position": [0.5, 0.3]},
        {"kind": "plane", "point": [0.0, 0.0, 0.0], "normal": [0.0, 1.0, 0.0]},
    ]},
}
_PLANE_ONLY = [{"kind": "plane", "point": [0.0, 0.0, 0.0], "normal": [0.0, 1.0, 0.0]}]
_UDP = {"kind": "udp", "points": ["led"]}
_LED_PLANE = {"kind": "led_plane", "correspondences": [
    {"pixel": [0, 0], "world": [0.0, 0.0]}, {"pixel": [100, 0], "world": [1.0, 0.0]},
    {"pixel": [100, 100], "world": [1.0, 1.0]}, {"pixel": [0, 100], "world": [0.0, 1.0]}]}
_ARUCO = {"kind": "aruco", "marker_size": 0.05, "markers": [{"id": 1, "name": "m1"}],
          "intrinsics": {"fx": 600.0, "fy": 600.0, "cx": 320.0, "cy": 240.0}}


def _camera(tracker: dict) -> dict:
    return {"kind": "camera", "capture": {"images": "frames", "fps": 30.0}, "tracker": tracker}


#: the non-default value of each key whose change cannot be derived from its type and default
#: (``None`` defaults, required keys, vectors, keys that need a companion key); a list of
#: (path, value) assignments, paths as ``--set`` takes them
CHANGES: dict[str, list[tuple[str, Any]]] = {
    "name": [("name", "other")],
    "description": [("description", "a run")],
    "robot.end_effector": [("robot.end_effector", "j4")],
    "robot.q0": [("robot.q0", [0.1, 0.2, 0.3, 0.4])],
    "robot.gravity": [("robot.gravity", [0.0, -9.81, 0.0])],
    "controller.Me": [("controller.Me", 2.0)],
    "controller.Be": [("controller.Be", 30.0)],
    "controller.Ke": [("controller.Ke", 50.0)],
    "controller.joint.Mj": [("controller.joint.Mj", 0.1)],
    "controller.joint.Bj": [("controller.joint.Bj", 0.1)],
    "controller.joint.Kj": [("controller.joint.Kj", 0.1)],
    "controller.spheres": [("controller.spheres", [])],
    "controller.spheres[i].name": [("controller.spheres[1].name", "tip")],
    "controller.spheres[i].at": [("controller.spheres[1].at", {"frame": "j3"})],
    "controller.spheres[i].radius": [("controller.spheres[1].radius", 0.2)],
    "controller.spheres[i].Mo": [("controller.spheres[1].Mo", 1.0)],
    "controller.spheres[i].Bo": [("controller.spheres[1].Bo", 1.0)],
    "controller.spheres[i].Ko": [("controller.spheres[1].Ko", 1.0)],
    "controller.spheres[i].rotation_deg": [("controller.spheres[1].rotation_deg", 30.0)],
    "controller.spheres[i].boundary": [("controller.spheres[1].boundary", {"width": 0.01})],
    "controller.spheres[i].boundary.width": [("controller.spheres[1].boundary", {"width": 0.02})],
    "controller.spheres[i].design": [("controller.spheres[1].design", {})],
    "controller.spheres[i].design.zeta": [("controller.spheres[0].design.zeta", 0.7)],
    "controller.spheres[i].design.omega": [("controller.spheres[0].design.omega", 5.0)],
    "controller.spheres[i].design.M_max": [("controller.spheres[0].design.M_max", 0.5)],
    "controller.trajectory.kind": [("controller.trajectory.kind", "quintic"), ("controller.trajectory.goal", [0.3, 0.3])],
    "controller.trajectory.start": [("controller.trajectory.start", [0.3, 0.3])],
    "controller.trajectory.goal": [("controller.trajectory.goal", [0.3, 0.3])],
    "controller.robust.poles": [("controller.robust.poles", [-5.0, -6.0, -7.0])],
    "controller.estimator.rate_hz": [("controller.estimator.rate_hz", 100.0)],
    "controller.rate_hz": [("controller.rate_hz", 400.0)],
    "objects.source": [("objects", {"source": _UDP, "world": _PLANE_ONLY})],
    "objects.world": [("objects.world", _PLANE_ONLY)],
    "objects.source.kind": [("objects", {"source": _UDP, "world": _PLANE_ONLY})],
    "objects.world[i].kind": [("objects.world[0]", {"kind": "plane", "point": [0.0, 0.5, 0.0], "normal": [0, 1, 0]})],
    "objects.world[i](point).name": [("objects.world[0].name", "ball")],
    "objects.world[i](point).position": [("objects.world[0].position", [0.4, 0.3])],
    "objects.world[i](point).motion": [("objects.world[0].position", None),
                                       ("objects.world[0].motion", {"kind": "linear", "start": [0.5, 0.3],
                                                                    "velocity": [-0.1, 0.0]})],
    "objects.world[i](point).appear": [("objects.world[0].appear", 1.0)],
    "objects.world[i](point).disappear": [("objects.world[0].disappear", 2.0)],
    "objects.world[i](plane).name": [("objects.world[1].name", "table")],
    "objects.world[i](plane).point": [("objects.world[1].point", [0.0, -0.1, 0.0])],
    "objects.world[i](plane).normal": [("objects.world[1].normal", [0.0, 1.0, 1.0])],
    "objects.source(udp).points": [("objects.source.points", ["a", "b"])],
    "objects.source(udp).host": [("objects.source.host", "0.0.0.0")],
    "objects.source(udp).frame": [("objects.source.frame", "cam")],
    "objects.source(udp).transform": [("objects.source.transform", {"translation": [0.1, 0.0, 0.0]})],
    "objects.source(udp).clock_offset_s": [("objects.source.clock_offset_s", 0.01)],
    "objects.source(udp).rate_hz": [("objects.source.rate_hz", 100.0)],
    "objects.source(camera).capture.device": [("objects.source.capture", {"device": 0})],
    "objects.source(camera).capture.video": [("objects.source.capture.images", None),
                                             ("objects.source.capture.video", "run.mp4")],
    "objects.source(camera).capture.images": [("objects.source.capture.images", "other")],
    "objects.source(camera).capture.fps": [("objects.source.capture.fps", 60.0)],
    "objects.source(camera).capture.wait_s": [("objects.source.capture.pace", "controller"),
                                              ("objects.source.capture.wait_s", 0.1)],
    "objects.source(camera).capture.width": [("objects.source.capture", {"device": 0, "width": 640})],
    "objects.source(camera).capture.height": [("objects.source.capture", {"device": 0, "height": 480})],
    "objects.source(camera).tracker": [("objects.source.tracker", _ARUCO)],
    "objects.source(camera).rate_hz": [("objects.source.rate_hz", 30.0)],
    "objects.source(camera).name": [("objects.source.name", "lamp")],
    "objects.source(camera).tracker(led_plane).correspondences": [
        ("objects.source.tracker.correspondences[0].world", [0.1, 0.0])],
    "objects.source(camera).tracker(led_plane).max_area_px": [("objects.source.tracker.max_area_px", 500)],
    "objects.source(camera).tracker(led_plane).plane_z": [("objects.source.tracker.plane_z", 0.1)],
    "objects.source(camera).tracker(aruco).dictionary": [("objects.source.tracker.dictionary", "DICT_5X5_100")],
    "objects.source(camera).tracker(aruco).markers": [("objects.source.tracker.markers[0].id", 2)],
    "objects.source(camera).tracker(aruco).intrinsics": [("objects.source.tracker.intrinsics.fx", 500.0)],
    "objects.source(camera).tracker(aruco).distortion": [("objects.source.tracker.distortion", [0.1, 0, 0, 0])],
    "objects.source(camera).tracker(aruco).extrinsics": [("objects.source.tracker.extrinsics",
                                                           {"translation": [0.0, 0.0, 1.0]})],
    "backend": [("backend", {"kind": "sim", "substeps": 2})],
    "backend(sim).encoder_cpr": [("backend.encoder_cpr", 4096)],
    "backend(replay).source": [("backend.source", "another.mcap")],
    "backend(replay).sim": [("backend.sim", {"kind": "sim", "substeps": 2})],
    "backend(sim).torque_limit": [("backend.torque_limit", 50.0)],
    "backend(sim).camera.rate_hz": [("backend.camera.rate_hz", 100.0)],
    "backend(sim).camera.dropouts": [("backend.camera.dropouts", [[1.0, 2.0]])],
    "loop": [("loop", {"rate_hz": 500.0})],
    "record": [("record", {"decimate": 2})],
    "safety": [("safety", {"fade_s": 0.5})],
    "robot": [("robot", {"name": "dd3"})],
    "controller": [("controller", {"alpha": 0.5})],
    "objects": [("objects", _PLANE_ONLY)],
    "record.path": [("record.path", "runs/elsewhere.mcap")],
    "loop.sched_fifo_priority": [("loop.sched_fifo_priority", 10)],
    "loop.cpu_affinity": [("loop.cpu_affinity", [0])],
    "safety.tau_max": [("safety.tau_max", [5.0, 5.0, 5.0, 5.0])],
    "safety.tau_rate_max": [("safety.tau_rate_max", 1000.0)],
    "safety.dq_max": [("safety.dq_max", [5.0, 5.0, 5.0, 5.0])],
    "safety.ddq_max": [("safety.ddq_max", [50.0, 50.0, 50.0, 50.0])],
    "safety.q_lower": [("safety.q_lower", [-2.0, -2.0, -2.0, -2.0])],
    "safety.q_upper": [("safety.q_upper", [2.0, 2.0, 2.0, 2.0])],
}

#: keys that act before the resolve stage: they choose and shape the robot it is given
ROBOT_KEYS: dict[str, list[tuple[str, Any]]] = {
    "robot.name": [("robot.name", "dd3")],
    "robot.urdf": [("robot.name", None), ("robot.urdf", "urdf/dd3.urdf")],
    "robot.locked_joints": [("robot.locked_joints", ["j4"]), ("robot.end_effector", "j4")],
}


def _base_for(path: str) -> dict[str, Any]:
    raw = copy.deepcopy(BASE)
    if path == "robot.model_error.friction":  # an arm with viscous joint friction (planar4 has none)
        raw["robot"] = {"name": "dd3"}
        raw["controller"]["spheres"] = raw["controller"]["spheres"][1:]
    if path.startswith("backend(replay)"):  # the factory opens the file; resolve carries the section
        raw["backend"] = {"kind": "replay", "source": "recorded.mcap"}
    if path.startswith("objects.source(udp)"):
        raw["objects"] = {"source": copy.deepcopy(_UDP), "world": _PLANE_ONLY}
    elif path.startswith("objects.source(camera).tracker(aruco)"):
        raw["objects"] = {"source": _camera(copy.deepcopy(_ARUCO)), "world": _PLANE_ONLY}
    elif path.startswith("objects.source(camera)"):
        raw["objects"] = {"source": _camera(copy.deepcopy(_LED_PLANE)), "world": _PLANE_ONLY}
    return raw


def _concrete(path: str) -> str:
    """A documented key path as ``--set`` takes it, in its base config."""
    path = re.sub(r"\(camera\)\.tracker\((led_plane|aruco)\)", ".tracker", path)
    path = re.sub(r"^objects\.source\((udp|camera|simulated)\)", "objects.source", path)
    path = path.replace("backend(sim)", "backend").replace("backend(replay)", "backend")
    path = path.replace("objects.world[i](point)", "objects.world[0]").replace("objects.world[i](plane)",
                                                                                 "objects.world[1]")
    path = path.replace("objects.world[i]", "objects.world[0]")
    return path.replace("spheres[i].design", "spheres[0].design").replace("spheres[i]", "spheres[1]")


def _derived_change(path: str, field: Any, raw: dict[str, Any]) -> list[tuple[str, Any]]:
    """From the key's type and default: the other bool, another choice, another number."""
    annotation = _strip(field.annotation)
    default = _get(raw, path) if field.is_required() else field.get_default(call_default_factory=True)
    if annotation is bool:
        return [(path, not default)]
    if typing.get_origin(annotation) is typing.Literal:
        return [(path, next(c for c in typing.get_args(annotation) if c != default))]
    if annotation in (int, float) and isinstance(default, (int, float)):
        for value in (default * 2, default + 1, default + 2, default * 0.5, default - 1):
            value = annotation(value)
            if value != default and _parses(_changed(raw, [(path, value)])):
                return [(path, value)]
    raise AssertionError(f"{path}: give its non-default value in CHANGES")


def _get(raw: dict[str, Any], path: str) -> Any:
    node: Any = raw
    for step in _steps(path):
        node = node[step]
    return node


def _parses(raw: dict[str, Any]) -> bool:
    try:
        parse(raw)
    except Exception:  # noqa: BLE001 - a candidate value the schema refuses
        return False
    return True


def _changed(raw: dict[str, Any], changes: list[tuple[str, Any]]) -> dict[str, Any]:
    raw = copy.deepcopy(raw)
    for path, value in changes:
        _set(raw, path, copy.deepcopy(value))
    return raw


def _steps(path: str) -> list[str | int]:
    """``a.b[1].c`` ⇒ ``["a", "b", 1, "c"]``."""
    steps: list[str | int] = []
    for part in path.split("."):
        name, *idx = re.split(r"\[(\d+)\]", part)
        steps.append(name)
        steps += [int(i) for i in idx if i]
    return steps


def _set(raw: dict[str, Any], path: str, value: Any) -> None:
    """``apply_set`` with a Python value (no YAML text round trip)."""
    steps = _steps(path)
    node: Any = raw
    for step, nxt in zip(steps, steps[1:]):
        if isinstance(step, str) and (step not in node or node[step] is None):
            node[step] = [] if isinstance(nxt, int) else {}
        node = node[step]
    node[steps[-1]] = value


@cache
def _robot(name: str | None, urdf: str | None, locked: tuple[str, ...]):
    cfg = parse({"robot": {"name": name, "urdf": urdf, "locked_joints": list(locked)}})
    return load_robot_for(cfg, ROOT)


def _resolve(raw: dict[str, Any]) -> tuple[RunConfig, ResolvedRun]:
    cfg = parse(raw)
    r = cfg.robot
    return cfg, resolve(cfg, _robot(r.name, r.urdf, tuple(r.locked_joints)))


def fingerprint(obj: Any, path: str = "") -> dict[str, Any]:
    """Every value inside a resolved object, by attribute path (arrays as nested lists)."""
    if isinstance(obj, BaseModel):
        obj = obj.model_dump(mode="json")
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        out: dict[str, Any] = {}
        for f in dataclasses.fields(obj):
            out |= fingerprint(getattr(obj, f.name), f"{path}.{f.name}")
        return out
    if isinstance(obj, dict):
        out = {f"{path}{{}}": sorted(map(str, obj))}
        for k, v in obj.items():
            out |= fingerprint(v, f"{path}[{k!r}]")
        return out
    if isinstance(obj, (list, tuple)):
        out = {f"{path}#": len(obj)}
        for i, v in enumerate(obj):
            out |= fingerprint(v, f"{path}[{i}]")
        return out
    if isinstance(obj, np.ndarray):
        return {path: (obj.shape, obj.tolist())}
    return {path: obj}


def _backend_section(run: ResolvedRun) -> BaseModel:
    """The sim backend's own config, as its factory parses the section it is given."""
    return run.backend if isinstance(run.backend, BaseModel) else SimCfg.model_validate(run.backend)


def _documented_keys() -> list[str]:
    return sorted(documented())


@pytest.mark.parametrize("key", _documented_keys())
def test_changing_a_key_changes_the_resolved_run(key):
    """Changed from its default, every documented key changes the resolved runtime object; the
    robot keys change the robot the stage is given, the backend's keys its parsed section."""
    fields = {n.path: n.field for n in _walk(SCHEMA)}
    base = _base_for(key)
    where = _concrete(key)
    if key in ROBOT_KEYS:
        cfg0, cfg1 = parse(base), parse(_changed(base, ROBOT_KEYS[key]))
        before = _robot(cfg0.robot.name, cfg0.robot.urdf, tuple(cfg0.robot.locked_joints))
        after = _robot(cfg1.robot.name, cfg1.robot.urdf, tuple(cfg1.robot.locked_joints))
        assert (before.urdf_sha256, before.model.nv) != (after.urdf_sha256, after.model.nv)
        _resolve(_changed(base, ROBOT_KEYS[key]))  # and the run resolves on it
        return
    changes = CHANGES.get(key) or _derived_change(where, fields[key], base)
    _, run0 = _resolve(base)
    _, run1 = _resolve(_changed(base, changes))
    if key.startswith(("backend(sim).", "backend(replay).")):  # carried through; it acts in the backend's own schema
        a, b = fingerprint(_backend_section(run0)), fingerprint(_backend_section(run1))
    else:
        a, b = fingerprint(run0), fingerprint(run1)
    assert a != b, f"{key}: changing it ({changes}) reaches nothing in the resolved run"


def test_the_base_configs_hold_the_defaults():
    """The base configs set only what a key under test needs: the keys being changed start at
    their defaults (the schema's), so "changed from its default" means exactly that."""
    cfg = parse(BASE)
    assert cfg.loop == RunConfig.model_fields["loop"].default
    assert cfg.safety == RunConfig.model_fields["safety"].default
    assert cfg.record == RunConfig.model_fields["record"].default
    assert cfg.backend == RunConfig.model_fields["backend"].default
    assert isinstance(parse(_base_for("objects.source(udp).port")).objects.source, dict)
    for key, cls in (("objects.source(udp).x", UdpSourceCfg), ("objects.source(camera).x", CameraSourceCfg),
                     ("loop.x", SimulatedSourceCfg)):
        cfg, run = _resolve(_base_for(key))
        assert isinstance(run.objects.source, cls)


def test_the_loop_config_comes_from_loop_keys():
    """The loop's own configuration is built from ``loop.*`` alone (no second set of defaults):
    the documented 50 overruns and gc ``freeze`` reach it; ``--fast`` turns off the overrun stop
    and the real-time priority only."""
    _, run = _resolve(_changed(BASE, [("loop.sched_fifo_priority", 20)]))
    paced = run.loop.loop_config(fast=False, duration=2.0)
    assert paced.max_consecutive_overruns == 50 and paced.gc == "freeze" and paced.spin_ns == 200_000
    assert paced.sched_fifo_priority == 20 and paced.stats_capacity == 2010
    fast = run.loop.loop_config(fast=True, duration=2.0)
    assert fast.max_consecutive_overruns is None and fast.sched_fifo_priority is None and fast.gc == "freeze"


def test_the_safety_limits_hold_the_documented_object_fade():
    """``object_timeout_s`` is 0.2 s in the config and nowhere else (SafetyLimits had 0.1)."""
    _, run = _resolve(BASE)
    assert run.safety.object_timeout_s == 0.2 and run.safety.fade_s == 0.2
    assert run.safety.manipulability_min == 1e-4 == run.controller.manipulability_min
    with pytest.raises(TypeError):
        type(run.safety)(tau_max=[1.0], q_lower=[-1.0], q_upper=[1.0], dq_max=[1.0])


def test_a_session_is_built_from_the_resolved_run():
    """The runner's Session, the controller and the safety stage use the resolved objects."""
    from ncic.runner import Session

    raw = _changed(BASE, [("loop.rate_hz", 500.0), ("safety.fade_s", 0.3), ("controller.rate_hz", 250.0),
                          ("record.decimate", 3)])
    s = Session(parse(raw), progress=False, record=False, fast=True, duration=0.01)
    run = s.run_settings
    assert s.limits is run.safety and s.limits.fade_s == 0.3
    assert s.period == run.loop.period == 1 / 500 and s.controller.dt == run.loop.period
    assert s.controller.control_period == pytest.approx(1 / 250)
    assert s.controller.spheres is run.spheres.set and s.controller.sphere_names == ["mid", "ee"]
    np.testing.assert_array_equal(s.controller.gains.Me, run.gains.Me)
    summary = s.run()
    assert summary.ticks == 5 and summary.exit_code == 0  # 0.01 s at 500 Hz
    assert s.pipeline.decimate == run.record.decimate == 3
    # the log path: record.path, else runs/<name>.mcap (where `name` and `record.path` act)
    assert run.record.path == "runs/base.mcap"
    named = Session(parse(_changed(BASE, [("name", "other"), ("record.enabled", False)])), progress=False,
                    record=True, fast=True)
    assert named.log_path == Path("runs/other.mcap")
