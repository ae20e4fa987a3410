"""``backend: {kind: replay, source: FILE.mcap, sim: {...}}``: the simulated arm fed the object
readings of a recording (``ncic replay --objects recorded``).

The arm is the simulated plant (:class:`hal.sim.backend.SimBackend`, built from ``sim``, the sim
backend's own section); each tick the object reading is the recorded ``/objects`` message at or
before the tick's time. The reading's ``stamp`` is the recorded one when the log has it, else the
message time. Recorded readings carry no velocities, so an ``exact`` object estimator sees zero
object velocity.

The HAL does not read MCAP itself: the recording is decoded by the application's log reader,
given to the factory as ``BackendContext.read_recording`` (path -> :class:`RecordedObjects`),
or :class:`ReplayBackend` is built directly from decoded :class:`RecordedObjects`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from hal.base import Backend, JointState, ObjectReading, TorqueCommand
from hal.errors import ConfigError
from hal.registry import BackendContext, create_backend, register_backend
from hal.sim.config import SimCfg


class ReplayCfg(BaseModel):
    """The ``backend:`` section of ``kind: replay``."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    kind: Literal["replay"] = "replay"
    source: str = Field(min_length=1, description="the recording (.mcap) whose /objects are replayed")
    sim: SimCfg = SimCfg()


@dataclass
class RecordedObjects:
    """The ``/objects`` stream of a log: times t [s], positions (p, 3), validity, stamps."""

    t: np.ndarray
    positions: list[np.ndarray]
    valid: list[np.ndarray]
    stamps: np.ndarray

    @staticmethod
    def from_messages(messages: Iterable[tuple[int, dict[str, Any]]]) -> RecordedObjects:
        """From decoded ``/objects`` messages as (log time [ns], message), in any order."""
        times, positions, valid, stamps = [], [], [], []
        for log_ns, msg in messages:
            t = float(msg.get("t", log_ns / 1e9))
            pos = np.asarray(msg.get("positions", []), dtype=float).reshape(-1, 3)
            ok = np.asarray(msg.get("valid", [True] * len(pos)), dtype=bool).reshape(-1)
            times.append(t)
            positions.append(pos)
            valid.append(ok if len(ok) == len(pos) else np.ones(len(pos), dtype=bool))
            stamps.append(float(msg.get("stamp", t)))
        order = np.argsort(np.asarray(times), kind="stable")
        return RecordedObjects(np.asarray(times)[order], [positions[i] for i in order],
                               [valid[i] for i in order], np.asarray(stamps)[order])

    @staticmethod
    def from_scan(log: Any) -> RecordedObjects:
        """From a scanned log: anything whose ``decoded("/objects")`` yields (topic, log time
        [ns], message), e.g. the application's :func:`ncic.logs.reader.scan`."""
        return RecordedObjects.from_messages((log_ns, msg) for _topic, log_ns, msg in log.decoded("/objects"))

    def at(self, t: float, planes: tuple = ()) -> ObjectReading:
        """The latest recorded reading at or before t (the first one before the recording starts)."""
        if not len(self.t):
            return ObjectReading(t, np.zeros((0, 3)), np.zeros(0, dtype=bool), planes=planes)
        k = max(0, int(np.searchsorted(self.t, t + 1e-9, side="right")) - 1)
        return ObjectReading(float(self.stamps[k]), self.positions[k].copy(), self.valid[k].copy(), None, None,
                             planes)


class ReplayBackend(Backend):
    """The simulated plant of the recorded robot, fed the recorded object readings.

    Everything but the objects is the wrapped :class:`hal.sim.backend.SimBackend` (plant, contact
    planes, torque limits, lockstep time). In ``ideal`` acceleration mode the policy evaluated
    at every integrator stage (:meth:`sim_world`) sees the recorded objects too.
    """

    #: /objects of a replay name the recording as their source
    objects_origin = "recorded"

    def __init__(self, inner: Backend, objects: RecordedObjects) -> None:
        super().__init__()
        self.inner = inner
        self.recorded = objects
        self.joint_names = inner.joint_names
        #: the sim options (the Session looks at ``cfg.camera``); replayed readings are exact copies
        self.cfg = getattr(inner, "cfg", None)
        self._planes = tuple((plane.point, plane.normal) for plane in getattr(inner, "planes", ()))

    def _now(self) -> float:
        return float(self.inner.read().t)

    def _on_configure(self) -> None:
        self.inner.configure()

    def _on_activate(self) -> None:
        self.inner.activate()

    def _on_read(self) -> JointState:
        return self.inner.read()

    def _on_read_objects(self) -> ObjectReading:
        return self.recorded.at(self._now(), self._planes)

    def _on_write(self, cmd: TorqueCommand) -> None:
        self.inner.write(cmd)

    def _on_deactivate(self) -> None:
        self.inner.deactivate()

    def _on_emergency_stop(self) -> None:
        self.inner.emergency_stop(self.estop_reason or "emergency stop")

    def _on_close(self) -> None:
        self.inner.close()

    @property
    def supports_ideal_mode(self) -> bool:
        return self.inner.supports_ideal_mode

    def sim_world(self):
        """The wrapped simulator's plant, with the recorded object readings for the policy."""
        planes = self._planes
        return dataclasses.replace(self.inner.sim_world(), objects_at=lambda t: self.recorded.at(t, planes))

    def contact_force(self) -> np.ndarray | None:
        return self.inner.contact_force()


@register_backend("replay")
def _make_replay(ctx: BackendContext) -> ReplayBackend:
    cfg: ReplayCfg = ctx.section
    if ctx.read_recording is None:
        raise ConfigError("backend.source: this application gives the replay backend no recording reader")
    objects = ctx.read_recording(cfg.source)  # ConfigError naming backend.source when unreadable
    inner = create_backend(dataclasses.replace(ctx, section=cfg.sim))
    return ReplayBackend(inner, objects)
