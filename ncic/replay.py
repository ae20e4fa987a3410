"""``ncic replay FILE``: re-run a recorded run's inputs through the controller (issue 6, item 5).

What a log holds is enough to re-run it: the resolved config (metadata ``ncic.config``), the
URDF (an attachment, checked against ``ncic.urdf_sha256``) and the object points the
controller saw (``/objects``). A replay rebuilds the run from these, applies ``--set``
changes and writes a new log, so a parameter change (``controller.spheres[0].Ko=…``) can be
judged against the same inputs.

Object source (``objects=``):

* ``"scenario"`` — the default for simulated runs: the recorded config is re-run as is. The
  simulator is deterministic for a given config and seed, so with no ``--set`` the replay
  reproduces every recorded torque bit for bit; with changes, the objects move exactly as
  before (they are scripted) while the arm responds to the new parameters.
* ``"recorded"`` — the default for hardware runs (and available for sim runs): the arm is the
  simulated plant of the recorded robot, started at the first recorded posture, and each tick
  the object reading is the recorded ``/objects`` message at or before the tick's time
  (:class:`hal.replay.ReplayBackend`; this module gives it :func:`read_recorded_objects`). The
  reading's ``stamp`` is the recorded one when the log has it,
  else the message time. Recorded readings carry no velocities, so an ``exact`` object
  estimator sees zero object velocity; a replay of a hardware run reproduces the controller's
  response to the recorded objects, not the recorded arm motion (the plant is a model).

The replay's own config (recorded in the new log) has ``backend: {kind: replay, source: FILE,
sim: {...}}`` for the recorded-objects mode, so a replay of a replay works the same way.
"""

from __future__ import annotations

import argparse
import copy
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from hal.replay import RecordedObjects, ReplayBackend
from ncic.config import TIME_MAX, ConfigError, RunConfig, apply_set, dump_yaml, parse, safe_load_text
from ncic.logs.reader import LogError, LogScan, scan
from ncic.report import reporter

__all__ = ["RecordedObjects", "ReplayBackend", "ReplayError", "compare_torques", "read_recorded_objects",
           "recorded_torques", "replay", "replay_config"]


class ReplayError(ConfigError):
    """The log cannot be replayed (no ncic metadata, no config, nothing recorded)."""


# ------------------------------------------------------------------ what the log holds
def read_recorded_objects(path: str | Path) -> RecordedObjects:
    """``backend.source``'s ``/objects`` (the replay backend's recording reader); a file that
    is not a readable log is a :class:`ConfigError` naming ``backend.source``."""
    try:
        return RecordedObjects.from_scan(scan(path))
    except LogError as e:
        raise ConfigError(f"backend.source: {e}") from None


def log_metadata(s: LogScan) -> dict[str, str]:
    for m in s.metadata:
        if m.name == "ncic":
            return dict(m.metadata)
    raise ReplayError(f"{s.path}: no 'ncic' metadata: not a recording of ncic run, cannot replay")


def recorded_torques(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(t [s], torque (n, m)) of a log's ``/joint_state``, in log order."""
    times, tau = [], []
    for _topic, stamp_ns, m in scan(path).decoded("/joint_state"):
        times.append(float(m.get("t", stamp_ns / 1e9)))
        tau.append(m["torque"])
    return np.asarray(times, dtype=float), np.asarray(tau, dtype=float).reshape(len(times), -1)


def compare_torques(a: str | Path, b: str | Path) -> dict[str, Any]:
    """Message-by-message comparison of two logs' ``/joint_state.torque`` on their common ticks."""
    times_a, tau_a = recorded_torques(a)
    times_b, tau_b = recorded_torques(b)
    n = min(len(times_a), len(times_b))
    same_t = bool(np.array_equal(times_a[:n], times_b[:n]))
    d = np.abs(tau_a[:n] - tau_b[:n]) if n and tau_a.shape[1] == tau_b.shape[1] else np.full((n, 1), np.nan)
    per_tick = d.max(axis=1) if n else np.zeros(0)
    return {"ticks": n, "ticks_a": len(times_a), "ticks_b": len(times_b), "same_times": same_t,
            "max_abs_diff": float(per_tick.max()) if n else float("nan"),
            "ticks_differing": int(np.sum(per_tick > 1e-9)),
            "first_difference_t": float(times_a[int(np.argmax(per_tick > 1e-9))]) if np.any(per_tick > 1e-9) else None}


def _duration(s: LogScan, rate_hz: float) -> float:
    """Controller time the recorded run covered: the ``stop`` event's t (= ticks × period), else
    the last ``/joint_state`` time + one period."""
    period = 1.0 / rate_hz
    t_stop = None
    for _topic, _ns, m in s.decoded("/events"):
        if m.get("kind") == "stop":
            t_stop = float(m["t"])
    t_js = None
    for _topic, stamp_ns, m in s.decoded("/joint_state"):
        t_js = float(m.get("t", stamp_ns / 1e9))
    cands = [x for x in (t_stop, None if t_js is None else t_js + period) if x is not None and x > 0]
    if not cands:
        raise ReplayError(f"{s.path}: no /joint_state and no stop event: nothing to replay")
    return max(cands)


# ------------------------------------------------------------------ replay()
def replay_config(path: str | Path, sets: list[str] | tuple[str, ...] = (), objects: str = "auto"
                  ) -> tuple[RunConfig, dict[str, Any]]:
    """The config a replay of ``path`` runs: recorded config, object source, ``--set`` changes.

    Returns (config, info) with info keys ``meta`` (the log's ncic metadata), ``objects`` (the
    mode used), ``duration`` [s] and ``scan``.
    """
    s = scan(path)
    meta = log_metadata(s)
    text = meta.get("config")
    if not text:
        raise ReplayError(f"{path}: metadata ncic.config is empty: cannot replay")
    try:
        raw = safe_load_text(text, f"{path}: recorded config")
    except ConfigError as e:
        raise ReplayError(str(e)) from None
    if not isinstance(raw, dict):
        raise ReplayError(f"{path}: recorded config is not a mapping")
    raw.pop("_source", None)
    backend = dict(raw.get("backend") or {"kind": "sim"})
    kind = str(backend.get("kind", "sim"))
    if kind == "replay":
        sim = dict(backend.get("sim") or {"kind": "sim"})
    elif kind == "sim":
        sim = backend
    else:  # hardware: the plant becomes the simulated model of the recorded robot
        sim = {"kind": "sim"}
    mode = objects
    objs = raw.get("objects")
    live = isinstance(objs, dict) and str((objs.get("source") or {}).get("kind", "simulated")) != "simulated"
    if live:  # a sensor's objects exist only as recorded; the replay reads them, not the sensor
        raw["objects"] = {"world": objs.get("world") or []}
    if mode == "auto":
        mode = "scenario" if kind == "sim" and not live else "recorded"
    if mode not in ("scenario", "recorded"):
        raise ReplayError(f"--objects: expected auto, scenario or recorded, not {objects!r}")
    if mode == "scenario":
        if live:
            raise ReplayError("--objects scenario: the run's objects came from a sensor (objects.source); "
                              "they exist only as recorded (use --objects recorded)")
        if kind != "sim":
            raise ReplayError(f"--objects scenario: the recording is of a {kind!r} run; its objects "
                              "exist only as recorded (use --objects recorded)")
        raw["backend"] = sim
    else:
        raw["backend"] = {"kind": "replay", "source": str(Path(path).resolve()), "sim": sim}
        if kind not in ("sim", "replay"):
            # the arm starts where the real one did
            for _topic, _ns, m in s.decoded("/joint_state"):
                raw.setdefault("robot", {})["q0"] = [float(x) for x in m["position"]]
                break
            if (raw.get("controller") or {}).get("acceleration") == "ideal":
                raw["controller"]["acceleration"] = "measured"
    raw.setdefault("record", {})
    if isinstance(raw["record"], dict):
        raw["record"].pop("path", None)
    try:
        base_rate = parse(copy.deepcopy(raw)).loop.rate_hz
    except ConfigError as e:  # the recording's own config (not a --set of the user's) is bad
        raise ReplayError(f"{path}: recorded config: {e}") from None
    duration = _duration(s, base_rate)
    for a in sets:
        apply_set(raw, a)
    cfg = parse(raw)
    return cfg, {"meta": meta, "objects": mode, "duration": duration, "scan": s, "kind": kind}


def replay(path: str | Path, sets: list[str] | tuple[str, ...] = (), out: str | Path | None = None, *,
           fast: bool = True, objects: str = "auto", progress: bool = False, observer=None,
           duration: float | None = None, live=None):
    """Re-run the recording at ``path`` with ``sets`` applied, writing a new log to ``out``
    (default ``<path stem>.replay.mcap``), as fast as possible (``fast=False``: paced in wall-clock
    time at the recorded loop rate, as ``ncic replay --paced``). Returns the run's :class:`ncic.runner.RunSummary`;
    a URDF that differs from the recorded one (hash) is a warning in ``summary.warnings``."""
    from ncic.runner import Session

    path = Path(path)
    cfg, info = replay_config(path, sets, objects)
    out = Path(out) if out is not None else path.with_name(path.stem + ".replay.mcap")
    if out.resolve() == path.resolve():
        raise ReplayError("--out: the replay must not overwrite its source")
    meta, s = info["meta"], info["scan"]
    want_sha = meta.get("urdf_sha256", "")
    dur = info["duration"] if duration is None else duration
    with tempfile.TemporaryDirectory(prefix="ncic-replay-") as tmp:
        session_kwargs = dict(out=out, fast=fast, duration=dur, progress=progress, record=True, observer=observer,
                              live=live)
        session = Session(cfg, config_text=dump_yaml(cfg), base_dir=path.resolve().parent, **session_kwargs)
        warnings = []
        if want_sha and session.robot.urdf_sha256 != want_sha and cfg.robot.urdf and s.attachments:
            # the recorded URDF itself, from the attachment
            att = next((a for a in s.attachments if a.media_type == "application/xml"), s.attachments[0])
            urdf = Path(tmp) / Path(att.name).name
            urdf.write_bytes(att.data)
            cfg = cfg.model_copy(update={"robot": cfg.robot.model_copy(update={"urdf": str(urdf)})})
            session = Session(cfg, config_text=dump_yaml(cfg), base_dir=path.resolve().parent, **session_kwargs)
        if want_sha and session.robot.urdf_sha256 != want_sha:
            warnings.append(f"the robot's URDF differs from the recorded one (sha256 {want_sha[:12]}… recorded, "
                            f"{session.robot.urdf_sha256[:12]}… now)")
        summary = session.run()
    summary.warnings = warnings + list(summary.warnings)
    return summary


# ------------------------------------------------------------------ CLI
def _cmd_replay(args) -> int:
    if not Path(args.file).is_file():
        reporter.err(f"ncic replay: {args.file}: no such file")
        return 2
    if args.duration is not None and not 0 < args.duration <= TIME_MAX:
        reporter.err(f"ncic replay: --duration: must be a finite number in (0, {TIME_MAX:g}] s")
        return 2
    from ncic.cli import open_live

    live = None
    try:
        live = open_live(args)
        summary = replay(args.file, args.set or [], args.out, fast=not args.paced, objects=args.objects,
                         progress=not args.quiet, duration=args.duration, live=live)
    except ConfigError:
        raise  # ncic.cli: exit 2 with its one line
    except LogError as e:
        reporter.err(f"ncic replay: {e}")
        return 2
    finally:
        if live is not None:
            live.close()
    for w in summary.warnings:
        reporter.err(f"ncic replay: warning: {w}")
    for line in summary.lines():
        reporter.out(line)
    if summary.log_path:
        try:
            c = compare_torques(args.file, summary.log_path)
        except (ValueError, KeyError, TypeError, IndexError, LogError) as e:
            reporter.out(f"  vs source        cannot compare: a /joint_state message is damaged ({type(e).__name__})")
            return summary.exit_code
        verdict = ("identical" if c["ticks_differing"] == 0 else
                   f"{c['ticks_differing']} tick(s) differ, first at t = {c['first_difference_t']:.4f} s")
        reporter.out(f"  vs source        {c['ticks']} common ticks; max |Δτ| {c['max_abs_diff']:.3e} N m; {verdict}")
    return summary.exit_code


def register_replay_command(subparsers) -> argparse.ArgumentParser:
    """Add ``ncic replay FILE [--set K=V ...] [--out NEW.mcap] [--paced] [--objects MODE]``."""
    p = subparsers.add_parser("replay", help="re-run a recording's inputs with changed parameters, to a new log")
    p.add_argument("file", help="recording (.mcap) of an ncic run")
    p.add_argument("--set", action="append", metavar="KEY.PATH=VALUE",
                   help="change a config value (YAML-parsed), e.g. controller.spheres[0].Ko=300")
    p.add_argument("--out", "-o", help="new MCAP file (default <file>.replay.mcap)")
    p.add_argument("--paced", action="store_true",
                   help="pace the replay in wall-clock time at the recorded loop rate (default: as fast as possible)")
    p.add_argument("--fast", action="store_true", help=argparse.SUPPRESS)  # the default now; kept for old scripts
    p.add_argument("--objects", choices=["auto", "scenario", "recorded"], default="auto",
                   help="object source: the sim scenario (sim runs' default) or the recorded /objects")
    p.add_argument("--duration", type=float, help="seconds of controller time (default: as recorded)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    from ncic.cli import add_live_arguments

    add_live_arguments(p)
    p.set_defaults(func=_cmd_replay)
    return p
