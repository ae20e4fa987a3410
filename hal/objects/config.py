"""The schema of ``objects.source``: which sensor delivers the object points, and how.

``objects:`` in a run config is either the list of simulated objects (seen by the backend's
simulated camera, as before) or a mapping::

    objects:
      source: {kind: udp, port: 9870, points: [led], ...}   # simulated | udp | camera
      world: [...]                                          # the simulated world (planes, points)

The source section is validated here, in two stages so that every error names its key path
(``objects.source.tracker.correspondences: ...``): the ``kind`` picks the model, and a camera's
``tracker.kind`` picks the tracker's. Numbers are finite and ranged; unknown keys are refused.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

SOURCE_KINDS = ("simulated", "udp", "camera")
TRACKER_KINDS = ("led_plane", "aruco")


def _finite(v: float) -> float:
    if not math.isfinite(v):
        raise ValueError("must be finite")
    return v


def _vec(n: tuple[int, ...]):
    def check(v: list[float]) -> list[float]:
        if len(v) not in n:
            raise ValueError(f"expected {' or '.join(map(str, n))} elements, got {len(v)}")
        if not all(math.isfinite(x) for x in v):
            raise ValueError("must be finite")
        return v

    return check


def _matrix(rows: int, cols: int):
    def check(v: list[list[float]]) -> list[list[float]]:
        if len(v) != rows or any(len(r) != cols for r in v):
            raise ValueError(f"expected a {rows}x{cols} matrix")
        if not all(math.isfinite(x) for r in v for x in r):
            raise ValueError("must be finite")
        return v

    return check


Finite = Annotated[float, AfterValidator(_finite)]
Vec2 = Annotated[list[float], AfterValidator(_vec((2,)))]
Vec3 = Annotated[list[float], AfterValidator(_vec((3,)))]
Vec23 = Annotated[list[float], AfterValidator(_vec((2, 3)))]
Mat3 = Annotated[list[list[float]], AfterValidator(_matrix(3, 3))]
Mat4 = Annotated[list[list[float]], AfterValidator(_matrix(4, 4))]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class TransformCfg(Strict):
    """A rigid transform ``x_world = R x_sender + t``: ``matrix`` (4×4 homogeneous), or
    ``rotation`` (3×3) / ``rpy_deg`` (roll, pitch, yaw about the fixed x, y, z axes: R = Rz Ry Rx)
    plus ``translation``. Identity by default."""

    matrix: Mat4 | None = None
    rotation: Mat3 | None = None
    rpy_deg: Vec3 | None = None
    translation: Vec3 = [0.0, 0.0, 0.0]

    @model_validator(mode="after")
    def _one(self) -> TransformCfg:
        given = [k for k in ("matrix", "rotation", "rpy_deg") if getattr(self, k) is not None]
        if len(given) > 1:
            raise ValueError(f"give one of matrix, rotation or rpy_deg (got {', '.join(given)})")
        if self.matrix is not None:
            if self.translation != [0.0, 0.0, 0.0]:
                raise ValueError("translation: part of matrix (its last column); give one or the other")
            last = self.matrix[3]
            if any(abs(a - b) > 1e-9 for a, b in zip(last, (0.0, 0.0, 0.0, 1.0))):
                raise ValueError("matrix: last row must be [0, 0, 0, 1]")
        R = self.as_matrix()[:3, :3]
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            key = "matrix" if self.matrix is not None else "rotation"
            raise ValueError(f"{key}: the rotation must be orthonormal with det +1")
        return self

    def as_matrix(self) -> np.ndarray:
        """The 4×4 homogeneous transform."""
        if self.matrix is not None:
            return np.asarray(self.matrix, dtype=float)
        T = np.eye(4)
        if self.rotation is not None:
            T[:3, :3] = np.asarray(self.rotation, dtype=float)
        elif self.rpy_deg is not None:
            r, p, y = np.deg2rad(self.rpy_deg)
            cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
            Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
            Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
            Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
            T[:3, :3] = Rz @ Ry @ Rx
        T[:3, 3] = self.translation
        return T


# --- simulated ------------------------------------------------------------------------------
class SimulatedSourceCfg(Strict):
    """The backend's simulated camera sees ``objects.world`` (``backend.camera`` for the sim backend)."""

    kind: Literal["simulated"] = "simulated"


# --- udp ------------------------------------------------------------------------------------
class PointCfg(Strict):
    """One tracked point: its ``name`` in ncic and the ``id`` the sender gives it (default: its
    index in ``points``). A JSON datagram's object is matched by ``id`` if it has one, else by name."""

    name: str
    id: int | None = Field(None, ge=0, le=2**32 - 1)


def _points(v: Any) -> Any:
    if isinstance(v, list):
        return [{"name": p} if isinstance(p, str) else p for p in v]
    return v


class StreamCfg(Strict):
    """What every live source shares."""

    points: list[PointCfg] = Field(min_length=1)
    rate_hz: float | None = Field(None, gt=0, le=1e5)
    stale_s: float = Field(0.2, gt=0, le=60)

    _points = field_validator("points", mode="before")(_points)

    @model_validator(mode="after")
    def _unique(self):
        names = [p.name for p in self.points]
        if len(set(names)) != len(names):
            raise ValueError("points: names must be unique")
        ids = self.ids()
        if len(set(ids)) != len(ids):
            raise ValueError("points: ids must be unique")
        return self

    def ids(self) -> list[int]:
        return [i if p.id is None else p.id for i, p in enumerate(self.points)]


class UdpSourceCfg(StreamCfg):
    """Datagrams of ``hal/objects/udp_datagram.md`` on ``host:port``."""

    kind: Literal["udp"]
    host: str = "127.0.0.1"
    port: int = Field(9870, ge=1, le=65535)
    format: Literal["auto", "json", "binary"] = "auto"
    frame: str | None = Field(None, max_length=8)  # expected frame id; others are dropped
    transform: TransformCfg = TransformCfg()
    clock_offset_s: Finite = 0.0  # receiver clock − sender clock [s]
    restart_s: float = Field(1.0, gt=0, le=3600)  # silence after which a lower sequence number is a new stream


# --- camera ---------------------------------------------------------------------------------
class CaptureCfg(Strict):
    """Exactly one of ``device`` (index), ``video`` (file) or ``images`` (folder, files sorted)."""

    device: int | None = Field(None, ge=0)
    video: str | None = None
    images: str | None = None
    fps: float | None = Field(None, gt=0, le=1e4)
    pace: Literal["realtime", "controller"] = "realtime"
    loop: bool = False
    wait_s: float = Field(0.0, ge=0, le=10)  # pace controller: a tick waits up to this for its frame
    width: int | None = Field(None, ge=1)
    height: int | None = Field(None, ge=1)

    @model_validator(mode="after")
    def _one(self) -> CaptureCfg:
        given = [k for k in ("device", "video", "images") if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError("give exactly one of device, video or images")
        if self.device is not None and self.pace == "controller":
            raise ValueError("pace: 'controller' replays a file or folder; a device runs in real time")
        if self.wait_s > 0 and self.pace != "controller":
            raise ValueError("wait_s: only with pace 'controller' (a live or real-time source never blocks the tick)")
        if self.images is not None and self.fps is None:
            raise ValueError("fps: required for an image folder (the frames' capture rate)")
        return self


class Correspondence(Strict):
    pixel: Vec2
    world: Vec23


class LedPlaneCfg(Strict):
    """The brightest blob (threshold + intensity moments) mapped to the task plane z = ``plane_z``
    by the homography of ``correspondences`` (pixel ↔ world, at least 4)."""

    kind: Literal["led_plane"]
    threshold: int = Field(200, ge=1, le=254)  # grey level: pixels above it belong to a blob
    min_area_px: int = Field(3, ge=1)
    max_area_px: int | None = Field(None, ge=1)
    correspondences: list[Correspondence]
    plane_z: Finite = 0.0


class MarkerCfg(Strict):
    id: int = Field(ge=0)
    name: str


class IntrinsicsCfg(Strict):
    fx: float = Field(gt=0)
    fy: float = Field(gt=0)
    cx: Finite
    cy: Finite


class ArucoCfg(Strict):
    """Markers of ``dictionary`` (side ``marker_size`` [m]); the marker centre in the camera frame
    by ``cv2.solvePnP`` (IPPE square) from the intrinsics and distortion, then ``extrinsics``
    (camera → world)."""

    kind: Literal["aruco"]
    dictionary: str = "DICT_4X4_50"
    marker_size: float = Field(gt=0, le=10)
    markers: list[MarkerCfg] = Field(min_length=1)
    intrinsics: IntrinsicsCfg
    distortion: list[Finite] = []
    extrinsics: TransformCfg = TransformCfg()

    @field_validator("distortion")
    @classmethod
    def _dist(cls, v: list[float]) -> list[float]:
        if len(v) not in (0, 4, 5, 8, 12, 14):
            raise ValueError(f"expected 0, 4, 5, 8, 12 or 14 coefficients (OpenCV's model), got {len(v)}")
        return v

    @model_validator(mode="after")
    def _unique(self) -> ArucoCfg:
        if len({m.id for m in self.markers}) != len(self.markers):
            raise ValueError("markers: ids must be unique")
        if len({m.name for m in self.markers}) != len(self.markers):
            raise ValueError("markers: names must be unique")
        return self

    def camera_matrix(self) -> np.ndarray:
        i = self.intrinsics
        return np.array([[i.fx, 0.0, i.cx], [0.0, i.fy, i.cy], [0.0, 0.0, 1.0]])


class CameraSourceCfg(Strict):
    """An OpenCV capture and a tracker (``tracker.kind``: led_plane | aruco), in its own thread."""

    kind: Literal["camera"]
    capture: CaptureCfg
    tracker: dict[str, Any]
    latency_s: float = Field(0.0, ge=0, le=10)  # known capture delay (exposure, transfer) before the stamp
    rate_hz: float | None = Field(None, gt=0, le=1e5)
    stale_s: float = Field(0.2, gt=0, le=60)
    name: str = "led"  # led_plane: the point's name


SourceCfg = SimulatedSourceCfg | UdpSourceCfg | CameraSourceCfg
TrackerCfg = LedPlaneCfg | ArucoCfg

_SOURCE_MODELS = {"simulated": SimulatedSourceCfg, "udp": UdpSourceCfg, "camera": CameraSourceCfg}
_TRACKER_MODELS = {"led_plane": LedPlaneCfg, "aruco": ArucoCfg}


def _pick(raw: Any, models: dict[str, type[BaseModel]], prefix: str) -> BaseModel:
    from hal.errors import ConfigError, validation_to_config_error

    if not isinstance(raw, dict):
        raise ConfigError(f"{prefix}: expected a mapping")
    kind = raw.get("kind")
    if kind not in models:
        raise ConfigError(f"{prefix}.kind: unknown kind {kind!r}; expected one of {', '.join(models)}")
    try:
        return models[kind].model_validate(raw)
    except ValidationError as e:
        raise validation_to_config_error(e, prefix=prefix) from None


def parse_source(raw: Any, prefix: str = "objects.source") -> SourceCfg:
    """The validated source section; a camera's tracker is validated as ``<prefix>.tracker``."""
    cfg = _pick(raw, _SOURCE_MODELS, prefix)
    if isinstance(cfg, CameraSourceCfg):
        parse_tracker(cfg.tracker, f"{prefix}.tracker")
    return cfg  # type: ignore[return-value]


def parse_tracker(raw: Any, prefix: str = "objects.source.tracker") -> TrackerCfg:
    return _pick(raw, _TRACKER_MODELS, prefix)  # type: ignore[return-value]


def world_objects(cfg: Any) -> list:
    """The simulated world of a run config: the ``objects:`` list, or ``objects.world``."""
    o = getattr(cfg, "objects", None) or []
    return list(getattr(o, "world", o))


def source_config(cfg: Any) -> SourceCfg:
    """The run config's ``objects.source`` (``simulated`` for the list form), validated; a live
    source cannot share the world with simulated points (the points are the sensor's)."""
    from hal.errors import ConfigError

    o = getattr(cfg, "objects", None)
    raw = getattr(o, "source", None)
    if raw is None:
        return SimulatedSourceCfg()
    src = parse_source(raw)
    if src.kind != "simulated":
        for i, w in enumerate(world_objects(cfg)):
            if w.kind == "point":
                raise ConfigError(f"objects.world[{i}]: a point object is simulated; with objects.source.kind "
                                  f"{src.kind!r} the points come from the sensor (only planes belong in world)")
    return src
