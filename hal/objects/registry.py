"""Object sources chosen by ``objects.source.kind`` (a :class:`hal.registry.Registry`, as the
backends and the drive profiles are).

A source module registers a factory::

    @register_source("udp")
    def _make(ctx: SourceContext) -> ObjectSource: ...

and :func:`create_source` builds the configured one. Modules are imported lazily: a run
without a camera never imports OpenCV.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from hal.objects.base import ObjectSource
from hal.registry import Registry


@dataclass
class SourceContext:
    """What a source factory gets: the validated source section (``cfg``), the run config,
    the backend (the simulated source reads its camera) and whether the run is lockstep."""

    cfg: Any
    run_config: Any
    backend: Any = None
    fast: bool = False
    base_dir: Any = None  # relative file paths (a video, an image folder) resolve here too


SourceFactory = Callable[[SourceContext], ObjectSource]

#: every object source: name -> factory
SOURCES: Registry[SourceFactory] = Registry(
    "object source", {"simulated": "hal.objects.simulated", "udp": "hal.objects.udp", "camera": "hal.objects.camera"})


def register_source(name: str) -> Callable[[SourceFactory], SourceFactory]:
    return SOURCES.register(name)


def available_sources() -> list[str]:
    return SOURCES.names()


def create_source(name: str, ctx: SourceContext) -> ObjectSource:
    return SOURCES.get(name)(ctx)


def world_planes(run_config: Any) -> tuple:
    """The (point, unit normal) surfaces of ``objects.world``: static geometry every source reports."""
    import numpy as np

    from hal.objects.config import world_objects

    out = []
    for o in world_objects(run_config):
        if o.kind == "plane":
            p, n = np.zeros(3), np.zeros(3)
            p[: len(o.point)], n[: len(o.normal)] = o.point, o.normal
            out.append((p, n / np.linalg.norm(n)))
    return tuple(out)


def open_source(run_config: Any, backend: Any = None, fast: bool = False, base_dir: Any = None,
                warn: Callable[[str], None] | None = None) -> ObjectSource:
    """The run's object source, configured (socket bound, device or file opened, calibration
    checked): every problem is a :class:`hal.errors.ConfigError` with its key path, before
    anything moves. Also checks what the source implies for the controller. ``warn`` receives
    advice that does not stop the run (the application's reporter; default: :func:`warnings.warn`)."""
    from hal.errors import ConfigError
    from hal.objects.config import source_config

    cfg = source_config(run_config)
    c = run_config.controller
    if cfg.kind != "simulated":
        if c.acceleration == "ideal":
            raise ConfigError(f"controller.acceleration: 'ideal' evaluates the law inside the simulator with "
                              f"the simulated world's objects; objects.source.kind {cfg.kind!r} needs 'measured'")
        if c.estimator.objects == "exact":
            raise ConfigError(f"controller.estimator.objects: 'exact' needs the simulator's exact derivatives; "
                              f"objects.source.kind {cfg.kind!r} measures positions only: use 'kalman' or 'fir'")
    src = create_source(cfg.kind, SourceContext(cfg, run_config, backend, fast, base_dir))
    try:
        src.configure()  # a video's frame rate is known from here on
        if cfg.kind != "simulated" and c.estimator.objects == "fir" and not src.rate_hz and not c.estimator.rate_hz:
            raise ConfigError("objects.source.rate_hz: the FIR object estimator needs the sensor's frame rate "
                              "(or use controller.estimator.objects: kalman)")
    except ConfigError:
        src.close()
        raise
    paced_file = cfg.kind == "camera" and cfg.capture.pace == "controller"
    if fast and cfg.kind != "simulated" and not paced_file:
        message = (f"objects.source.kind {cfg.kind!r} runs on the wall clock; under --fast the simulated arm "
                   "runs faster (frames are stamped by their real age)")
        if warn is not None:
            warn(message)
        else:
            import warnings

            warnings.warn(message, RuntimeWarning, stacklevel=2)
    return src
