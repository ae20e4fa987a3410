"""Backends and drive profiles chosen by a string in config (after python-can's interfaces).

A backend module registers a factory under a name::

    @register_backend("sim")
    def _make(ctx: BackendContext) -> Backend: ...

and ``create_backend("sim", ctx)`` builds it. Built-in backends are imported lazily so
that a user without CAN hardware never imports python-can's optional parts.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from hal.base import Backend

#: name -> module that registers it on import (lazy: only the chosen one is imported)
_BUILTIN: dict[str, str] = {"sim": "hal.sim.backend", "can": "hal.can.backend", "serial": "hal.can.backend"}
_FACTORIES: dict[str, Callable[[BackendContext], Backend]] = {}


@dataclass
class BackendContext:
    """What a backend factory gets: the validated run config and the loaded robot.

    ``config`` is the validated :class:`ncic.config.RunConfig`; ``robot`` the loaded
    :class:`ncic.robots.LoadedRobot` (Pinocchio model of the *true* arm, URDF path);
    ``period`` the loop period [s]; ``objects`` the environment description (sim only).
    """

    config: Any
    robot: Any
    period: float


def register_backend(name: str) -> Callable[[Callable[[BackendContext], Backend]], Callable]:
    def deco(factory: Callable[[BackendContext], Backend]) -> Callable[[BackendContext], Backend]:
        _FACTORIES[name] = factory
        return factory

    return deco


def available_backends() -> list[str]:
    return sorted(set(_BUILTIN) | set(_FACTORIES))


def create_backend(name: str, ctx: BackendContext) -> Backend:
    if name not in _FACTORIES and name in _BUILTIN:
        importlib.import_module(_BUILTIN[name])
    try:
        factory = _FACTORIES[name]
    except KeyError:
        raise ValueError(f"unknown backend {name!r}; available: {', '.join(available_backends())}") from None
    return factory(ctx)
