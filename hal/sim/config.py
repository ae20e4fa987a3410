"""``backend: {kind: sim}``: the simulated arm's own config section (:class:`SimCfg`).

Light on purpose (pydantic only): the run config's schema (:data:`hal.config.BackendSection`)
imports it without loading the simulator.
"""

from __future__ import annotations

from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from hal.errors import ConfigError


class CameraCfg(BaseModel):
    """Simulated camera for object points (the paper's PSD camera: error within ±3 mm)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)  # ranges: config/README.md
    rate_hz: float | None = Field(None, ge=1.0, le=1e5)
    latency_s: float = Field(0.0, ge=0, le=10.0)
    noise: float = Field(0.0, ge=0, le=1.0)
    noise_kind: Literal["uniform", "gaussian"] = "uniform"
    dropouts: list[tuple[Annotated[float, Field(ge=0, le=1e7)], Annotated[float, Field(ge=0, le=1e7)]]] = []

    @property
    def ideal(self) -> bool:
        return self.rate_hz is None and self.latency_s == 0.0 and self.noise == 0.0 and not self.dropouts


class SimCfg(BaseModel):
    """``backend: {kind: sim}``: integrator, encoders, actuator limits, the simulated camera."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    kind: Literal["sim"] = "sim"
    substeps: int = Field(1, ge=1, le=1000)
    encoder_cpr: int | None = Field(None, ge=4, le=2**32)
    measure_velocity: bool = True
    torque_limit: list[Annotated[float, Field(gt=0, le=1e6)]] | Annotated[float, Field(gt=0, le=1e6)] | None = None
    #: rk4 (default; closed forms exact), euler (semi-implicit) or ab2 (Adams–Bashforth 2): the
    #: last two evaluate the dynamics (and in ideal mode the law) once per step
    integrator: Literal["rk4", "euler", "ab2"] = "rk4"
    camera: CameraCfg = CameraCfg()



def torque_limits(cfg: SimCfg, joints: int) -> np.ndarray:
    """``torque_limit`` as one bound per joint [N m] (∞ where unset); :class:`ConfigError` naming
    ``backend.torque_limit`` when a list does not have one positive entry per joint."""
    if cfg.torque_limit is None:
        return np.full(joints, np.inf)
    limit = np.asarray(cfg.torque_limit, dtype=float)
    if limit.ndim == 1 and limit.size != joints:
        raise ConfigError(f"backend.torque_limit: expected {joints} elements, got {limit.size}")
    return np.broadcast_to(limit, (joints,)).copy()


__all__ = ["CameraCfg", "SimCfg", "torque_limits"]
