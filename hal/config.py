"""The run config's ``backend:`` section: a union of every backend's own model, keyed on ``kind``.

Each backend module owns the model of its section: ``sim`` :class:`hal.sim.config.SimCfg`,
``can`` / ``serial`` :class:`hal.can.config.CanBackendConfig`, ``replay``
:class:`hal.replay.ReplayCfg`. A backend registered at run time under another name (a plugin,
a test's injecting backend) gets a :class:`RegisteredBackendCfg` (its keys kept as given); a
``kind`` that no backend is registered under is refused with the available names. A section
without ``kind`` is the simulator's. The factory of the chosen backend receives only this
section (:class:`hal.registry.BackendContext`).
"""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Discriminator, Tag, model_validator

from hal.can.config import CanBackendConfig
from hal.registry import BACKENDS
from hal.replay import ReplayCfg
from hal.sim.config import SimCfg

#: the kinds whose section has its own model here (the others are ``registered``)
_MODELS = ("sim", "can", "serial", "replay")


class RegisteredBackendCfg(BaseModel):
    """The section of a backend registered at run time: ``kind`` and its own keys, unvalidated
    (its factory validates them)."""

    model_config = ConfigDict(extra="allow", allow_inf_nan=False)
    kind: str

    @model_validator(mode="after")
    def _known(self) -> RegisteredBackendCfg:
        if self.kind not in BACKENDS:
            raise ValueError(f"kind: unknown backend {self.kind!r}; available: {', '.join(BACKENDS.names())}")
        return self

    @property
    def options(self) -> dict[str, Any]:
        """The section's keys other than ``kind``."""
        return dict(self.model_extra or {})


def _kind(section: Any) -> str:
    kind = section.get("kind", "sim") if isinstance(section, dict) else getattr(section, "kind", "sim")
    return kind if kind in _MODELS else "registered"


BackendSection = Annotated[
    Annotated[SimCfg, Tag("sim")] | Annotated[CanBackendConfig, Tag("can")]
    | Annotated[CanBackendConfig, Tag("serial")] | Annotated[ReplayCfg, Tag("replay")]
    | Annotated[RegisteredBackendCfg, Tag("registered")],
    Discriminator(_kind),
]
