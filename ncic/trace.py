"""Time histories of a simulated run, for tests, the paper reproduction and tools.

``simulate(config, sets)`` runs a scenario exactly as ``ncic run --fast`` does (same
Session, same loop) and returns a :class:`Trace` of what the controller saw and did.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ncic.config import RunConfig, load_config, parse


@dataclass
class Trace:
    """Per-tick arrays: ``t`` (N,), ``q``/``dq``/``tau`` (N, m), ``X``/``Xd``/``Xdot`` (N, 3)
    end-effector, ``C``/``F`` (N, k, 3) sphere centres and virtual forces, ``active`` (N, k),
    ``f_ext`` (N, 3) the measured contact force, ``objects`` (N, p, 3), ``Mo`` (N, k, l, l) the
    virtual inertia in force (eq. 28 makes it vary)."""

    t: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    tau: np.ndarray
    X: np.ndarray
    Xd: np.ndarray
    Xdot: np.ndarray
    C: np.ndarray
    F: np.ndarray
    active: np.ndarray
    f_ext: np.ndarray
    objects: np.ndarray
    Mo: np.ndarray
    sphere_names: list[str] = field(default_factory=list)

    @property
    def ee_deviation(self) -> np.ndarray:
        return np.linalg.norm(self.X - self.Xd, axis=1)


class _Collector:
    def __init__(self, session) -> None:
        self.session = session
        self.rows: dict[str, list] = {k: [] for k in ("t", "q", "dq", "tau", "X", "Xd", "Xdot", "C", "F",
                                                      "active", "f_ext", "objects", "Mo")}

    def __call__(self, state, objects, out) -> None:
        self._append(state.t, state.q, state.dq, state.f_ext, objects.positions, out)

    def lean(self, t: float, q: np.ndarray, dq: np.ndarray, positions: np.ndarray, out) -> None:
        """The same row from the lean simulated tick (``ncic.sim_tick``: no frame; the plant's exact
        state, no contact surface, so the measured contact force is zero)."""
        self._append(t, q, dq, self._no_force, positions, out)

    _no_force = np.zeros(3)

    def _append(self, t: float, q, dq, f_ext, positions: np.ndarray, out) -> None:
        r = self.rows
        r["t"].append(t)
        r["q"].append(np.array(q, dtype=float))
        r["dq"].append(np.zeros_like(r["q"][-1]) if dq is None else np.array(dq, dtype=float))
        r["tau"].append(out.tau.copy())
        r["X"].append(out.X3.copy())
        r["Xd"].append(out.Xd3.copy())
        r["Xdot"].append(out.Xdot3.copy())
        r["C"].append(out.centres3.copy())
        r["F"].append(out.forces3.copy())
        r["active"].append(out.active.copy())
        r["f_ext"].append(np.array(f_ext, dtype=float))  # as measured at this tick
        r["objects"].append(positions.copy())
        r["Mo"].append(out.Mo_eff.copy())

    def trace(self) -> Trace:
        arr = {k: np.array(v) for k, v in self.rows.items()}
        return Trace(**arr, sphere_names=list(self.session.controller.sphere_names))


def simulate(config: str | Path | RunConfig | dict, sets: list[str] | tuple[str, ...] = (),
             duration: float | None = None, record: str | Path | None = None):
    """Run a scenario as ``ncic run --fast`` would; returns ``(trace, summary, session)``."""
    from ncic.runner import Session

    base_dir = None
    if isinstance(config, RunConfig):
        cfg = config
    elif isinstance(config, dict):
        cfg = parse(config)
    else:
        cfg, _ = load_config(config, list(sets))
        base_dir = Path(config).resolve().parent
    session = Session(cfg, base_dir=base_dir, fast=True, duration=duration, progress=False,
                      record=record is not None, out=record)
    col = _Collector(session)
    session.observer = col
    summary = session.run()
    return col.trace(), summary, session
