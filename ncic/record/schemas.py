"""JSON Schemas of the recorded topics and builders for the two Foxglove topics.

Every ncic message carries ``t`` [s] (controller time; the MCAP log time is round(t*1e9) ns).
Positions and forces are 3-D world vectors (z = 0 for planar arms), SI units.
The schemas are JSON Schema (draft 2020-12), the form Foxglove reads for
``message_encoding="json"`` / schema encoding ``"jsonschema"``; they use only the keywords
that :mod:`ncic.logs.validate` checks (type, properties, required, items, minItems, maxItems,
minimum, maximum, enum/const).

``/tf`` and ``/scene`` follow the official ``foxglove.FrameTransforms`` and
``foxglove.SceneUpdate`` schemas (foxglove-sdk ``schemas/jsonschema``); the schema *name*
(the title) is what makes Foxglove's 3-D panel recognise them.
"""

from __future__ import annotations

from collections.abc import Sequence

_NUM = {"type": "number"}
_BOOL = {"type": "boolean"}
_STR = {"type": "string"}


def _vec(n: int | None = None) -> dict:
    """An array of numbers, of fixed length n when given."""
    s: dict = {"type": "array", "items": _NUM}
    if n is not None:
        s["minItems"] = n
        s["maxItems"] = n
    return s


def _obj(title: str, props: dict, required: Sequence[str] | None = None) -> dict:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "type": "object",
        "properties": props,
        "required": list(props) if required is None else list(required),
    }


_T = {"type": "number", "description": "controller time [s]"}

TOPIC_SCHEMAS: dict[str, dict] = {
    "/joint_state": _obj(
        "ncic.JointState",
        {
            "t": _T,
            "position": _vec(),
            "velocity": _vec(),
            "acceleration": _vec(),
            "torque": _vec(),
            # optional: per-joint flag that the commanded torque hit its limit
            "saturated": {"type": "array", "items": _BOOL},
        },
        ["t", "position", "velocity", "acceleration", "torque"],
    ),
    "/end_effector": _obj(
        "ncic.EndEffector", {"t": _T, "position": _vec(3), "desired": _vec(3), "velocity": _vec(3)}
    ),
    "/objects": _obj(
        "ncic.Objects",
        {
            "t": _T,
            "positions": {"type": "array", "items": _vec(3)},
            "valid": {"type": "array", "items": _BOOL},
            # optional: the time the reading refers to (camera latency makes it older than t);
            # ncic replay feeds it back to the object estimator (t when absent)
            "stamp": {"type": "number"},
            # optional (logs from before have neither): the object source's kind
            # (objects.source.kind; "" unknown) and the frame's latency receive - capture [s]
            # (unknown - no frame yet, no source - is null in JSON and NaN in the CDR topic; the
            # simulated camera: its modelled latency, 0 for the ideal camera)
            "source": {"type": "string", "description": "objects.source.kind"},
            "latency": {"type": ["number", "null"], "description": "frame latency, receive - capture [s]"},
        },
        ["t", "positions", "valid"],
    ),
    "/virtual_spheres": _obj(
        "ncic.VirtualSpheres",
        {
            "t": _T,
            "spheres": {
                "type": "array",
                "items": {
                    "type": "object",
                    "properties": {
                        "name": _STR,
                        "center": _vec(3),
                        "radius": {"type": "number", "minimum": 0},
                        "force": _vec(3),
                        "active": _BOOL,
                    },
                    "required": ["name", "center", "radius", "force", "active"],
                },
            },
        },
    ),
    "/contact": _obj("ncic.Contact", {"t": _T, "force": _vec(3)}),
    # robust law only (eqs. 29-47): the impedance filter's ideal trajectory X_v, the tracking error
    # e = X - X_v and the Kuo-Wang correction E_V, as 3-D world vectors
    "/robust": _obj("ncic.Robust", {"t": _T, "ideal": _vec(3), "error": _vec(3), "correction": _vec(3)}),
    "/loop": _obj(
        "ncic.Loop",
        {
            "t": _T,
            "period": {"type": "number", "description": "measured period [s]"},
            "compute": {"type": "number", "description": "compute time of the tick [s]"},
            "overrun": _BOOL,
        },
    ),
    "/events": _obj(
        "ncic.Event",
        {"t": _T, "kind": _STR, "reason": _STR, "data": {"type": "object"}},
        ["t", "kind", "reason"],
    ),
}

# ---------------------------------------------------------------- Foxglove well-known schemas
_TIME = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
    },
}
_DURATION = {
    "type": "object",
    "title": "duration",
    "properties": {
        "sec": {"type": "integer"},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
    },
}


def _xyz(title: str, keys: str) -> dict:
    return {
        "title": title,
        "type": "object",
        "properties": {k: {"type": "number"} for k in keys},
        "required": list(keys),
    }


_VECTOR3 = _xyz("foxglove.Vector3", "xyz")
_QUAT = _xyz("foxglove.Quaternion", "xyzw")
_COLOR = _xyz("foxglove.Color", "rgba")
_POSE = {
    "title": "foxglove.Pose",
    "type": "object",
    "properties": {"position": _VECTOR3, "orientation": _QUAT},
    "required": ["position", "orientation"],
}
_ARROW = {
    "title": "foxglove.ArrowPrimitive",
    "type": "object",
    "properties": {
        "pose": _POSE,
        "shaft_length": _NUM,
        "shaft_diameter": _NUM,
        "head_length": _NUM,
        "head_diameter": _NUM,
        "color": _COLOR,
    },
    "required": ["pose", "shaft_length", "shaft_diameter", "head_length", "head_diameter", "color"],
}


def _sized(title: str) -> dict:
    return {
        "title": title,
        "type": "object",
        "properties": {"pose": _POSE, "size": _VECTOR3, "color": _COLOR},
        "required": ["pose", "size", "color"],
    }


_TEXT = {
    "title": "foxglove.TextPrimitive",
    "type": "object",
    "properties": {
        "pose": _POSE,
        "billboard": _BOOL,
        "font_size": _NUM,
        "scale_invariant": _BOOL,
        "color": _COLOR,
        "text": _STR,
    },
    "required": ["pose", "billboard", "font_size", "scale_invariant", "color", "text"],
}
_ENTITY = {
    "title": "foxglove.SceneEntity",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "frame_id": _STR,
        "id": _STR,
        "lifetime": _DURATION,
        "frame_locked": _BOOL,
        "metadata": {
            "type": "array",
            "items": {
                "title": "foxglove.KeyValuePair",
                "type": "object",
                "properties": {"key": _STR, "value": _STR},
                "required": ["key", "value"],
            },
        },
        "arrows": {"type": "array", "items": _ARROW},
        "cubes": {"type": "array", "items": _sized("foxglove.CubePrimitive")},
        "spheres": {"type": "array", "items": _sized("foxglove.SpherePrimitive")},
        # the remaining primitive kinds are not produced by ncic: kept open (any array)
        "cylinders": {"type": "array"},
        "lines": {"type": "array"},
        "triangles": {"type": "array"},
        "texts": {"type": "array", "items": _TEXT},
        "models": {"type": "array"},
    },
    "required": [
        "timestamp", "frame_id", "id", "lifetime", "frame_locked", "metadata",
        "arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models",
    ],
}

TOPIC_SCHEMAS["/tf"] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "foxglove.FrameTransforms",
    "type": "object",
    "properties": {
        "transforms": {
            "type": "array",
            "items": {
                "title": "foxglove.FrameTransform",
                "type": "object",
                "properties": {
                    "timestamp": _TIME,
                    "parent_frame_id": _STR,
                    "child_frame_id": _STR,
                    "translation": _VECTOR3,
                    "rotation": _QUAT,
                },
                "required": ["timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"],
            },
        }
    },
    "required": ["transforms"],
}
TOPIC_SCHEMAS["/scene"] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "foxglove.SceneUpdate",
    "type": "object",
    "properties": {
        "deletions": {
            "type": "array",
            "items": {
                "title": "foxglove.SceneEntityDeletion",
                "type": "object",
                "properties": {"timestamp": _TIME, "type": {"type": "integer", "enum": [0, 1]}, "id": _STR},
                "required": ["timestamp", "type", "id"],
            },
        },
        "entities": {"type": "array", "items": _ENTITY},
    },
    "required": ["deletions", "entities"],
}


def schema_name(topic: str, schema: dict) -> str:
    """MCAP schema name: the schema's title (Foxglove keys on ``foxglove.*``), else the topic."""
    return str(schema.get("title") or topic.strip("/").replace("/", ".") or "message")


# ---------------------------------------------------------------- builders
def _stamp(t: float) -> dict:
    ns = int(round(t * 1e9))
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _v3(p: Sequence[float]) -> dict:
    return {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}


def _rgba(r: float, g: float, b: float, a: float) -> dict:
    return {"r": r, "g": g, "b": b, "a": a}


_IDENTITY = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}


def frame_transforms(t: float, frames: Sequence[tuple]) -> dict:
    """``foxglove.FrameTransforms`` from (parent, child, translation[3], quaternion xyzw[4]) tuples."""
    stamp = _stamp(t)
    return {
        "transforms": [
            {
                "timestamp": stamp,
                "parent_frame_id": str(parent),
                "child_frame_id": str(child),
                "translation": _v3(translation),
                "rotation": {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])},
            }
            for parent, child, translation, q in frames
        ]
    }


def _quat_x_to(v: Sequence[float]) -> dict:
    """Unit quaternion (xyzw) rotating +x onto the direction of v (Foxglove arrows point along +x).

    q = normalise(1 + x·u, x × u) — the half-way construction; the antiparallel case rotates
    by π about z.
    """
    n = (v[0] ** 2 + v[1] ** 2 + v[2] ** 2) ** 0.5
    if n == 0.0:
        return dict(_IDENTITY)
    ux, uy, uz = v[0] / n, v[1] / n, v[2] / n
    w = 1.0 + ux
    if w < 1e-12:
        return {"x": 0.0, "y": 0.0, "z": 1.0, "w": 0.0}
    x, y, z = 0.0, -uz, uy  # (1,0,0) × u
    m = (w * w + x * x + y * y + z * z) ** 0.5
    return {"x": x / m, "y": y / m, "z": z / m, "w": w / m}


ACTIVE_COLOR = _rgba(0.90, 0.25, 0.20, 0.45)  # sphere touched by an object: red
IDLE_COLOR = _rgba(0.20, 0.55, 0.90, 0.25)  # sphere with no object inside: blue
OBJECT_COLOR = _rgba(0.95, 0.75, 0.10, 1.0)
FORCE_COLOR = _rgba(0.10, 0.80, 0.30, 1.0)


def scene_update(
    t: float,
    spheres: Sequence[tuple],
    objects: Sequence[Sequence[float]],
    forces: Sequence[tuple],
    frame_id: str = "world",
    force_scale: float = 0.01,
    object_size: float = 0.02,
) -> dict:
    """``foxglove.SceneUpdate`` with three entities: virtual spheres (coloured by activity),
    object points, and virtual forces as arrows (length = force_scale [m/N] × |F|).

    spheres: (name, center[3], radius, active); objects: centers[3]; forces: (origin[3], vector[3]).
    """
    stamp = _stamp(t)

    def entity(eid: str, **prims: list) -> dict:
        e = {
            "timestamp": stamp, "frame_id": frame_id, "id": eid, "lifetime": {"sec": 0, "nsec": 0},
            "frame_locked": False, "metadata": [], "arrows": [], "cubes": [], "spheres": [],
            "cylinders": [], "lines": [], "triangles": [], "texts": [], "models": [],
        }
        e.update(prims)
        return e

    sph = [
        {
            "pose": {"position": _v3(c), "orientation": dict(_IDENTITY)},
            "size": {"x": 2.0 * float(r), "y": 2.0 * float(r), "z": 2.0 * float(r)},
            "color": dict(ACTIVE_COLOR if active else IDLE_COLOR),
        }
        for _name, c, r, active in spheres
    ]
    obj = [
        {
            "pose": {"position": _v3(c), "orientation": dict(_IDENTITY)},
            "size": {"x": object_size, "y": object_size, "z": object_size},
            "color": dict(OBJECT_COLOR),
        }
        for c in objects
    ]
    arrows = []
    for origin, vec in forces:
        f = [float(vec[0]), float(vec[1]), float(vec[2])]
        length = force_scale * (f[0] ** 2 + f[1] ** 2 + f[2] ** 2) ** 0.5
        if length <= 0.0:
            continue
        head = min(0.3 * length, 0.03)
        arrows.append(
            {
                "pose": {"position": _v3(origin), "orientation": _quat_x_to(f)},
                "shaft_length": max(length - head, 0.0),
                "shaft_diameter": 0.005,
                "head_length": head,
                "head_diameter": 0.015,
                "color": dict(FORCE_COLOR),
            }
        )
    return {
        "deletions": [],
        "entities": [
            entity("virtual_spheres", spheres=sph),
            entity("objects", spheres=obj),
            entity("virtual_forces", arrows=arrows),
        ],
    }


# ---------------------------------------------------------------- binary per-tick topics (ros2msg / CDR)
# The per-tick topics of a run recorded with a tick layout (Recorder.add_tick_layout) are CDR
# messages with these ros2msg schemas (ncic.record.cdr); the fields are the JSON topics' fields
# one for one, except /objects.positions, flattened to 3 numbers per object point. Booleans are
# CDR bools. The rosbag2 convention for dependent types: a line of 80 '=' and "MSG: pkg/Type".
_SPHERE_MSG = """string name
float64[3] center      # sphere centre, world frame [m]
float64 radius         # [m]
float64[3] force       # virtual force F_o on the sphere, world frame [N]
bool active            # an object is inside the sphere
"""

ROS2MSG: dict[str, tuple[str, str]] = {
    "/joint_state": ("ncic/msg/JointState", """float64 t              # controller time [s]
float64[] position     # q [rad or m]
float64[] velocity     # dq/dt
float64[] acceleration # d2q/dt2
float64[] torque       # commanded joint torque after the safety filter [N m or N]
bool[] saturated       # the torque of that joint hit its limit
"""),
    "/end_effector": ("ncic/msg/EndEffector", """float64 t              # controller time [s]
float64[3] position    # X, world frame [m]
float64[3] desired     # X_d
float64[3] velocity    # dX/dt [m/s]
"""),
    "/objects": ("ncic/msg/Objects", """float64 t              # controller time [s]
float64[] positions    # object points, world frame [m]: 3 numbers (x, y, z) per point
bool[] valid           # per point: the reading is valid
float64 stamp          # time the reading refers to [s] (camera latency: older than t)
float64 latency        # the frame's receive - capture [s] (NaN: no frame yet / unknown)
string source          # objects.source.kind: simulated, udp, camera; recorded in a replay ("" unknown)
"""),
    "/virtual_spheres": ("ncic/msg/VirtualSpheres", """float64 t              # controller time [s]
ncic/Sphere[] spheres
""" + "=" * 80 + "\nMSG: ncic/Sphere\n" + _SPHERE_MSG),
    "/contact": ("ncic/msg/Contact", """float64 t              # controller time [s]
float64[3] force       # measured contact force, world frame [N]
"""),
    "/loop": ("ncic/msg/Loop", """float64 t              # controller time [s]
float64 period         # measured period [s]
float64 compute        # compute time of the tick [s]
bool overrun
"""),
    # robust law only (eqs. 29-47)
    "/robust": ("ncic/msg/Robust", """float64 t              # controller time [s]
float64[3] ideal       # the impedance filter's ideal trajectory X_v, world frame [m]
float64[3] error       # tracking error e = X - X_v [m]
float64[3] correction  # Kuo-Wang correction E_V
"""),
}


def binary_json_schema(ros2msg_name: str) -> dict | None:
    """The JSON Schema that a decoded binary per-tick message satisfies (``ncic log check``):
    the JSON topic's schema, with /objects.positions flat (3 numbers per point)."""
    import copy

    topic = next((name_topic for name_topic, (name, _text) in ROS2MSG.items() if name == ros2msg_name), None)
    if topic is None:
        return None
    s = copy.deepcopy(TOPIC_SCHEMAS[topic])
    if topic == "/objects":
        s["properties"]["positions"] = {"type": "array", "items": {"type": "number"},
                                        "description": "3 numbers (x, y, z) per object point"}
    # a CDR message always has every field of its schema; those added later are optional, for
    # the logs recorded before them
    s["required"] = [p for p in s["properties"] if p not in _ADDED_LATER.get(topic, ())]
    return s


#: per-tick fields added after the first binary logs (absent from those logs' schemas)
_ADDED_LATER: dict[str, tuple[str, ...]] = {"/objects": ("latency", "source")}
