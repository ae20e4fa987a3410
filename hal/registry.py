"""Parts chosen by a string in config (after python-can's table of interfaces): backends, drive
profiles, object sources.

A :class:`Registry` maps a name to an entry (a factory, a profile). A module registers its
entry when it is imported::

    @BACKENDS.register("sim")
    def _make(ctx: BackendContext) -> Backend: ...

and ``BACKENDS.get("sim")`` returns it. The built-in names are imported lazily (the registry
knows which module registers each), so a run that never uses CAN never imports python-can, and
adding a part is its own module plus one line in the built-in table.

The backends' registry is this module's :data:`BACKENDS`; :func:`create_backend` builds the
configured one from a :class:`BackendContext` that carries only the backend's own validated
section (:data:`hal.config.BackendSection`) and what the run has resolved about the arm.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Generic, Protocol, TypeVar

import numpy as np

from hal.base import Backend

if TYPE_CHECKING:
    import pinocchio as pin
    from pydantic import BaseModel

Entry = TypeVar("Entry")


class Registry(Generic[Entry]):
    """Named entries of one kind of part; ``builtin`` maps a name to the module registering it."""

    def __init__(self, what: str, builtin: dict[str, str]) -> None:
        self.what = what
        self.builtin = dict(builtin)
        #: name -> entry, filled as modules register (tests may add their own)
        self.entries: dict[str, Entry] = {}

    def register(self, name: str) -> Callable[[Entry], Entry]:
        """Decorator: ``@registry.register("name")`` on a factory, a class or an instance."""

        def deco(entry: Entry) -> Entry:
            self.entries[name] = entry
            return entry

        return deco

    def add(self, name: str, entry: Entry) -> Entry:
        self.entries[name] = entry
        return entry

    def names(self) -> list[str]:
        return sorted(set(self.builtin) | set(self.entries))

    def __contains__(self, name: object) -> bool:
        return name in self.builtin or name in self.entries

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())

    def get(self, name: str) -> Entry:
        """The entry registered under ``name``, importing its built-in module on first use;
        :class:`ValueError` naming the available ones otherwise."""
        if name not in self.entries and name in self.builtin:
            importlib.import_module(self.builtin[name])
        try:
            return self.entries[name]
        except KeyError:
            raise ValueError(f"unknown {self.what} {name!r}; available: {', '.join(self.names())}") from None


class RobotDescription(Protocol):
    """What a backend needs of the loaded robot (the application's robot type satisfies it;
    hal names no application type): the true arm's Pinocchio model, its joints in q order,
    viscous friction per joint and a default posture and end-effector frame."""

    name: str
    model: pin.Model
    joint_names: tuple[str, ...]
    damping: np.ndarray
    q_neutral: np.ndarray
    end_effector: str


@dataclass
class BackendContext:
    """What a backend factory gets: its own validated config section and the resolved arm.

    ``section`` is the backend's model (:class:`hal.sim.config.SimCfg`,
    :class:`hal.can.config.CanBackendConfig`, :class:`hal.replay.ReplayCfg`, or
    :class:`hal.config.RegisteredBackendCfg` for a backend registered at run time); ``robot``
    the loaded robot (Pinocchio model of the *true* arm, ``joint_names``, ``damping``,
    ``end_effector``); ``period`` the loop period [s]. For the simulators: ``q0`` the initial
    posture [rad], ``gravity`` the world gravity [m/s²] (``None``: the model's), ``end_effector``
    the frame the force sensor and contact act on, ``seed`` of the sensors' noise, ``world`` the
    simulated objects and surfaces (``objects:`` / ``objects.world``), ``sensor_objects`` True
    when a live sensor (``objects.source``) sees the objects instead of a simulated camera, and
    ``read_recording`` the application's reader of a recording's ``/objects``
    (path -> :class:`hal.replay.RecordedObjects`, for ``kind: replay``).
    """

    section: BaseModel
    robot: RobotDescription
    period: float
    q0: np.ndarray | None = None
    gravity: np.ndarray | None = None
    end_effector: str = ""
    seed: int = 0
    world: list = field(default_factory=list)
    sensor_objects: bool = False
    read_recording: Callable[[str], Any] | None = None  # path -> hal.replay.RecordedObjects

    @property
    def kind(self) -> str:
        return str(self.section.kind)


BackendFactory = Callable[[BackendContext], Backend]

#: every backend: name -> factory (python-can's BACKENDS table, for the HAL)
BACKENDS: Registry[BackendFactory] = Registry(
    "backend", {"sim": "hal.sim.backend", "can": "hal.can.backend", "serial": "hal.can.backend",
                "replay": "hal.replay"})


def register_backend(name: str) -> Callable[[BackendFactory], BackendFactory]:
    return BACKENDS.register(name)


def available_backends() -> list[str]:
    return BACKENDS.names()


def create_backend(ctx: BackendContext) -> Backend:
    """The backend ``ctx.section.kind`` names, built by its registered factory."""
    return BACKENDS.get(ctx.kind)(ctx)
