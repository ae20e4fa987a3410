"""One sweep run, as a Dask task: ``Session(...).run()`` reduced to a row of metrics.

The run is exactly ``ncic run CONFIG --set ... --fast --no-record`` (same config parsing, same
Session, same stability refusal), so its summary equals that command's to the last bit on any
worker: the simulation is deterministic and nothing here feeds back into it. The metrics the
:class:`~ncic.runner.RunSummary` lacks are computed from the Session's per-tick ``observer``
(state, objects, ``controller.out``):

* ``min_distance.<sphere>`` — min over the run of the object → sphere-centre distance
  ``d_i + r_i`` (``RunSummary.min_object_distance`` is the min over the spheres);
* ``overshoot`` [m] and ``settling_time`` [s] of the end-effector, step-response style about
  its final position X_f = X(t_end): with d(t) = X(t) − X_f and t_p the time of the largest
  excursion |d|, ``overshoot = max(0, max_{t ≥ t_p} −d(t)·d(t_p)/|d(t_p)|)`` (for a move to a
  goal: how far it passes its resting point; for a disturbance, such as an object passing: how
  far it swings back past it), and ``settling_time`` the time after which |d(t)| stays within
  2 % of |d(t_p)| (0 when the end-effector never moves by more than 1 nm). Run long enough
  that X(t_end) is the settled position;
* ``saturation`` — the fraction of control ticks on which the law's torque exceeded
  ``tau_max`` on some joint (the safety layer clips it there).

Cancellation: Dask cannot interrupt a running task, so a cancelled sweep (Ctrl-C) also sets a
``distributed.Event`` it names in each task; a running task polls it every
:data:`CANCEL_POLL_S` of wall time and, once set, stops its run as a signal would (the safe
stop, then the end), so that nothing of an interrupted sweep keeps the cluster busy.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from ncic.sweep.points import Point

#: statuses of a finished run (stored, skipped on resume); anything else ("error") is retried
FINISHED = ("ok", "fault", "unstable")
SETTLING_BAND = 0.02
#: how often [s of wall time] a running task asks whether its sweep was cancelled (one
#: scheduler round trip, ~1 ms)
CANCEL_POLL_S = 0.2
#: the stop reason (and row status) of a run its sweep's cancellation stopped
CANCELLED = "sweep cancelled"


def metric_names(spheres: list[str]) -> list[str]:
    """The metric columns of a run of a config with these sphere names (the order of a row)."""
    return ["fault", "max_ee_deviation", "max_joint_deviation", "min_distance",
            *(f"min_distance.{n}" for n in spheres), "peak_virtual_force",
            *(f"peak_virtual_force.{n}" for n in spheres), "peak_contact_force", "overshoot",
            "settling_time", "saturation", "ticks", "sim_time", "wall_time"]


class _Cancelled:
    """Whether the sweep named the Dask event ``name`` was cancelled: asked at most every
    :data:`CANCEL_POLL_S`; a cluster that does not answer counts as not cancelled."""

    def __init__(self, name: str) -> None:
        from distributed import Event, get_client

        self.event = Event(name, client=get_client())
        self.next = time.monotonic() + CANCEL_POLL_S

    def __call__(self) -> bool:
        now = time.monotonic()
        if now < self.next:
            return False
        self.next = now + CANCEL_POLL_S
        try:
            return bool(self.event.is_set())
        except Exception:  # noqa: BLE001 - the scheduler gone: the run ends by itself
            return False


class _Observer:
    """Per-tick bookkeeping for the metrics the run summary does not carry (and the sweep's
    cancellation: ``cancelled()`` true stops the run as a signal does)."""

    def __init__(self, session, cancelled=None) -> None:
        self.status = session.status
        self.cancelled = cancelled
        ctrl = session.controller
        self.radius = np.asarray(ctrl.spheres.radius, dtype=float) if ctrl.sphere_names else np.zeros(0)
        self.min_d = np.full(len(ctrl.sphere_names), np.inf)
        self.tau_max = np.asarray(session.limits.tau_max, dtype=float)
        self.t: list[float] = []
        self.X: list[np.ndarray] = []
        self.saturated = 0

    def __call__(self, state, objects, out) -> None:
        self.lean(state.t, state.q, state.dq, objects.positions, out)

    def lean(self, t: float, q, dq, positions, out) -> None:
        """The same from the lean simulated tick (ncic.sim_tick: the tick's values, no frame)."""
        if self.cancelled is not None and not self.status.signals and self.cancelled():
            self.status.request_stop(CANCELLED)  # as a first SIGINT: the safe stop next tick
        self.t.append(float(t))
        self.X.append(np.array(out.X3, dtype=float))
        if self.min_d.size:
            np.minimum(self.min_d, out.distance + self.radius, out=self.min_d)
        if np.any(np.abs(out.tau) > self.tau_max):
            self.saturated += 1


def step_metrics(t: np.ndarray, path: np.ndarray, band: float = SETTLING_BAND) -> tuple[float, float]:
    """``(overshoot [m], settling_time [s])`` of the end-effector ``path`` X (N, 3) about its end (module doc)."""
    if len(t) < 2:
        return 0.0, 0.0
    d = path - path[-1]
    n = np.linalg.norm(d, axis=1)
    p = int(np.argmax(n))
    peak = float(n[p])
    if peak < 1e-9:
        return 0.0, 0.0
    u = d[p] / peak
    overshoot = max(0.0, float(np.max(-(d[p:] @ u))))
    outside = np.flatnonzero(n > band * peak)
    settle = float(t[outside[-1] + 1]) if outside.size and outside[-1] + 1 < len(t) else float(t[-1])
    return overshoot, settle


def _worker_address() -> str:
    try:
        from distributed import get_worker

        return get_worker().address
    except (ImportError, ValueError):
        return f"local-{os.getpid()}"


def run_point(point: Point, record: str = "none", cancel: str | None = None) -> dict[str, Any]:
    """Run one point; the row of its metrics (and ``_mcap``: the log's bytes when recorded).

    ``record``: ``none`` (as ``--no-record``), ``failed`` (keep the MCAP of a run that did not
    end ``ok``), ``all``. The log is written to a local temporary file and returned as bytes,
    so workers on other machines need no shared file system. ``cancel``: the name of the
    sweep's cancellation event (module docstring); None: not cancellable (a local call).
    """
    row: dict[str, Any] = {"run": point.key, "status": "error", "error": "", "worker": _worker_address()}
    tmp = None
    if record != "none":
        fd, name = tempfile.mkstemp(suffix=".mcap", prefix=f"ncic-{point.key}-")
        os.close(fd)
        tmp = Path(name)
    try:
        _run(point, tmp, row, cancel)
        if tmp is not None and (record == "all" or row["status"] != "ok") and tmp.stat().st_size:
            row["_mcap"] = tmp.read_bytes()
    finally:
        if tmp is not None:
            tmp.unlink(missing_ok=True)
    return row


def _run(point: Point, log: Path | None, row: dict[str, Any], cancel: str | None = None) -> None:
    from ncic.cli import _verdicts
    from ncic.config import ConfigError, parse
    from ncic.runner import Session

    try:
        cfg = parse(point.raw)
        if log is not None:
            # a Dask worker is a daemonic process, which may not start the recorder's writer process
            cfg = cfg.model_copy(update={"record": cfg.record.model_copy(update={"mode": "thread"})})
        session = Session(cfg, base_dir=Path(point.base_dir) if point.base_dir else None, fast=True,
                          progress=False, record=log is not None, out=log)
        _, ok, error = _verdicts(session)
        if not ok and not session.run_settings.controller.allow_unstable:  # what `ncic run` refuses (exit 2)
            row.update(status="unstable", error=error)
            return
        obs = _Observer(session, _Cancelled(cancel) if cancel else None)
        session.observer = obs
        s = session.run()
    except ConfigError as e:
        row["error"] = " ".join(str(e).split())
        return
    except Exception as e:  # noqa: BLE001 - the row says what went wrong; the sweep goes on
        row["error"] = f"{type(e).__name__}: {' '.join(str(e).split())}"
        return
    overshoot, settle = step_metrics(np.asarray(obs.t), np.asarray(obs.X).reshape(-1, 3))
    names = session.controller.sphere_names
    # a run its sweep's cancellation stopped is not a finished run (never stored as one)
    status = "cancelled" if s.stop_reason == CANCELLED else "fault" if s.fault else "ok"
    row.update(status=status, fault=s.fault or "", exit_code=s.exit_code,
               max_ee_deviation=s.max_ee_deviation, max_joint_deviation=s.max_joint_deviation,
               min_distance=s.min_object_distance,
               **{f"min_distance.{n}": float(v) for n, v in zip(names, obs.min_d)},
               peak_virtual_force=max(s.peak_virtual_force.values(), default=0.0),
               **{f"peak_virtual_force.{n}": v for n, v in s.peak_virtual_force.items()},
               peak_contact_force=s.peak_contact_force, overshoot=overshoot, settling_time=settle,
               saturation=obs.saturated / max(len(obs.t), 1), ticks=s.ticks, sim_time=s.sim_time,
               wall_time=s.wall_time)
