"""Run a scenario: HAL lifecycle, fixed-rate loop, safety, recording, summary.

One tick is :class:`ncic.tick.TickPipeline` (read → estimate → control → safety → write →
record; the recorder never blocks); this module is the thin runner around it: signals, the
watchdog, the loop and its overrun stop, the progress line and the summary. The loop owns the
clock, the controller owns no I/O, the backend owns no control (the ``ideal`` mode's
closed-loop simulator, :mod:`ncic.closed_loop`, stands in for the write). A fault (a value from the safety layer,
a :class:`hal.base.HalError`, a law that fails) starts the safe stop: zero task torque plus
joint damping for ``safety.safe_stop_s``, then the drives are disabled; the reason is printed
and recorded on ``/events`` with the last ticks of state (the flight recorder).
"""

from __future__ import annotations

import gc
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from hal.base import Backend, HalError, JointState, ObjectReading
from hal.objects import open_source
from hal.registry import BackendContext, create_backend
from ncic import __version__
from ncic.config import ConfigError, RunConfig, dump_yaml, validation_to_config_error
from ncic.controller import Controller
from ncic.loop import FixedRateLoop, MonotonicClock, SteppedClock, apply_realtime
from ncic.reach import check_reach
from ncic.report import reporter
from ncic.resolve import resolve
from ncic.robots import LoadedRobot, RobotLoadError, load_robot
from ncic.safety import FlightRecorder, SafeStop, SafetyLayer
from ncic.tick import RunStatus, TickFrame, TickPipeline
from ncic.watchdog import Watchdog


@dataclass
class RunSummary:
    """What a run did; printed at the end and returned to callers (tests, tools)."""

    ticks: int = 0
    sim_time: float = 0.0
    wall_time: float = 0.0
    #: the wall time of the control loop alone (its ticks and the safe stop's; the set-up, the
    #: compiled kernels' load, the recorder's start and its final flush excluded)
    loop_wall_time: float = 0.0
    peak_virtual_force: dict[str, float] = field(default_factory=dict)
    min_object_distance: float = float("inf")
    min_surface_distance: dict[str, float] = field(default_factory=dict)
    peak_contact_force: float = 0.0
    max_ee_deviation: float = 0.0
    max_joint_deviation: float = 0.0
    log_path: str | None = None
    fault: str | None = None
    stop_reason: str = "duration"
    exit_code: int = 0
    recorder_dropped: int = 0
    #: the recorder's failure ("at t=… s: why"), None when the log is complete
    recorder_error: str | None = None
    loop: dict[str, Any] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def lines(self) -> list[str]:
        out = [f"ncic run: {self.stop_reason}" + (f" — FAULT: {self.fault}" if self.fault else ""),
             f"  duration         {self.sim_time:.3f} s controller time, {self.ticks} ticks, "
             f"{self.wall_time:.2f} s wall ({self.sim_time / max(self.wall_time, 1e-9):.1f}x real time)"]
        if self.peak_virtual_force:
            peaks = ", ".join(f"{k} {v:.2f}" for k, v in self.peak_virtual_force.items())
            out.append(f"  peak |F_o| [N]   {peaks}")
        out.append(f"  min distance     object to sphere centre {self.min_object_distance:.4f} m"
                 if np.isfinite(self.min_object_distance) else "  min distance     no object seen")
        out.append(f"  peak contact     {self.peak_contact_force:.2f} N")
        out.append(f"  max |X - X_d|    {self.max_ee_deviation:.3e} m;  "
                   f"max |q - q_d| {self.max_joint_deviation:.3e} rad")
        if self.loop.get("fast"):
            loop_wall = self.loop_wall_time
            rtf = self.sim_time / max(loop_wall, 1e-9)
            out.append(f"  loop             --fast: not paced (lockstep simulation), "
                       f"{1e6 * loop_wall / max(self.ticks, 1):.1f} us wall per tick ({rtf:.1f}x real time in "
                       f"the loop; {self.wall_time - loop_wall:.2f} s of set-up and finish)")
        elif self.loop:
            loop_stats = self.loop
            out.append(f"  loop             lateness p50 {loop_stats.get('lateness_p50_us', 0):.1f} us, p99 "
                     f"{loop_stats.get('lateness_p99_us', 0):.1f} us, "
                     f"max {loop_stats.get('lateness_max_us', 0):.1f} us; compute p50 "
                     f"{loop_stats.get('compute_p50_us', 0):.1f} us, p99 {loop_stats.get('compute_p99_us', 0):.1f} us; "
                     f"overruns {loop_stats.get('overruns', 0)}")
        if self.recorder_error:
            out.append(f"  recorder         FAILED {self.recorder_error}; the log ends there (ncic log recover)")
        elif self.recorder_dropped:
            out.append(f"  recorder         {self.recorder_dropped} samples DROPPED")
        out.append(f"  log              {self.log_path or '(recording off)'}")
        return out


class _Progress:
    """A progress bar for --fast runs; a one-line status each second for paced runs."""

    def __init__(self, duration: float, fast: bool, enabled: bool) -> None:
        self.duration, self.fast, self.enabled = duration, fast, enabled and reporter.has_err
        self.t_wall = time.monotonic()
        self.next = self.t_wall if fast else self.t_wall + 1.0  # the bar shows at once
        self.tty = enabled and reporter.err_is_tty
        self.last_t: float | None = None

    def _bar(self, t: float, now: float) -> str:
        frac = min(1.0, t / self.duration)
        bar = "#" * int(30 * frac)
        return f"[{bar:<30}] {100 * frac:5.1f}%  t={t:7.3f} s  {t / max(now - self.t_wall, 1e-9):6.1f}x"

    def update(self, t: float, loop: FixedRateLoop, frame: TickFrame) -> None:
        """``frame``: the tick's frame (or its controller: anything with the tick's ``out``); its
        ``out`` (built on first access) is read only for the paced status line, not on every tick."""
        if not self.enabled:
            return
        self.last_t = t
        now = time.monotonic()
        if now < self.next:
            return
        self.next = now + (0.25 if self.fast else 1.0)
        if self.fast:
            msg = self._bar(t, now)
        else:
            out = frame.out
            active = int(out.active.sum())
            nearest = float(np.min(out.distance)) if out.distance.size else np.inf
            msg = (f"t={t:8.3f} s  rate {1.0 / max(loop.last_period_s, 1e-9):7.1f} Hz  lateness "
                   f"{loop.last_lateness_s * 1e6:7.1f} us  active spheres {active}  nearest "
                   f"{nearest if np.isfinite(nearest) else float('nan'):.3f} m")
        reporter.progress(msg, overwrite=self.fast and self.tty)

    def close(self, t_end: float | None = None) -> None:
        """The fast run's bar at its final state (100 % when the duration was reached)."""
        if not (self.enabled and self.fast):
            return
        t = t_end if t_end is not None else self.last_t
        if t is not None:
            msg = self._bar(t, time.monotonic())
            reporter.progress(("\r" + msg) if self.tty else msg, overwrite=False)
        elif self.tty:
            reporter.progress("", overwrite=False)


def load_robot_for(cfg: RunConfig, base_dir: Path | None = None) -> LoadedRobot:
    try:
        return load_robot(urdf=cfg.robot.urdf, name=cfg.robot.name, locked_joints=cfg.robot.locked_joints or None,
                          search_dirs=[base_dir] if base_dir else ())
    except RobotLoadError as e:
        key = "robot.urdf" if cfg.robot.urdf else "robot.name"
        if "cannot lock joint" in str(e):
            key = "robot.locked_joints"
        raise ConfigError(f"{key}: {e}") from None


def _read_recording(path: str):
    from ncic.replay import read_recorded_objects

    return read_recorded_objects(path)


def backend_context(cfg: RunConfig, robot: LoadedRobot, period: float) -> BackendContext:
    """What the configured backend's factory gets: its own section ``cfg.backend`` and the
    resolved arm (initial posture, gravity, end-effector, seed, simulated world)."""
    from hal.objects.config import source_config, world_objects

    robot_cfg = cfg.robot
    return BackendContext(
        section=cfg.backend, robot=robot, period=period,
        q0=None if robot_cfg.q0 is None else np.asarray(robot_cfg.q0, dtype=float),
        gravity=None if robot_cfg.gravity is None else np.asarray(robot_cfg.gravity, dtype=float),
        end_effector=robot_cfg.end_effector or robot.end_effector, seed=cfg.seed, world=world_objects(cfg),
        sensor_objects=source_config(cfg).kind != "simulated", read_recording=_read_recording)


class Session:
    """Everything one run needs, built and validated before anything moves."""

    def __init__(self, cfg: RunConfig, *, config_text: str = "", base_dir: Path | None = None,
                 out: str | Path | None = None, fast: bool | None = None, duration: float | None = None,
                 progress: bool = True, record: bool | None = None,
                 observer: Callable[[JointState, ObjectReading, Any], None] | None = None,
                 live: Any = None) -> None:
        self.cfg = cfg
        #: an :class:`ncic.live.LiveStream` (already listening) that the run also streams to
        self.live = live
        #: called after every control tick with the measured state and ``controller.out``
        self.observer = observer
        self.progress = progress
        self.robot = load_robot_for(cfg, base_dir)
        #: the runtime settings of every config key (ncic.resolve): what the run is built from
        self.run_settings = run = resolve(cfg, self.robot)
        self.fast = run.loop.fast if fast is None else fast
        self.duration = run.loop.duration if duration is None else duration
        self.controller = Controller(cfg, self.robot, run)
        self.limits = run.safety
        self.period = run.loop.period
        self.backend_kind = run.backend_kind
        try:
            self.backend: Backend = create_backend(backend_context(cfg, self.robot, self.period))
        except ConfigError:
            raise
        except ValidationError as e:  # a registered backend validating its own keys
            raise validation_to_config_error(e, prefix="backend") from None
        except (ValueError, TypeError, HalError) as e:
            raise ConfigError(f"backend: {' '.join(str(e).split())}") from None
        ideal = run.controller.acceleration == "ideal"
        if ideal and not self.backend.supports_ideal_mode:
            raise ConfigError("controller.acceleration: 'ideal' needs a simulated backend (use 'measured')")
        if ideal and run.controller.kind == "robust":
            raise ConfigError("controller.acceleration: the robust law runs with 'measured' accelerations")
        #: the posture the run starts from, when known before activation (a simulator's plant)
        self.q_start = self.backend.sim_world().plant.q.copy() if self.backend.supports_ideal_mode else None
        check_reach(self.controller, self.q_start)  # an unreachable goal: refused before anything moves
        cam = getattr(getattr(self.backend, "cfg", None), "camera", None)
        if cam is not None and not cam.ideal and run.estimator.objects == "exact" and cfg.objects:
            raise ConfigError("controller.estimator.objects: 'exact' needs an ideal camera; use 'fir' or 'kalman'")
        #: the object sample period [s]: the camera's frame period, else the loop's
        self.object_dt = 1.0 / cam.rate_hz if cam is not None and cam.rate_hz else self.period
        # objects.source: socket bound / device or file opened
        self.source = open_source(cfg, self.backend, self.fast, base_dir, warn=reporter.warn)
        if self.source.kind != "simulated" and self.source.rate_hz:
            self.object_dt = 1.0 / self.source.rate_hz
        est_period = run.estimator.object_period
        fir = run.estimator.objects == "fir"
        if est_period and fir and abs(est_period - self.object_dt) > 1e-9:
            raise ConfigError(f"controller.estimator.rate_hz: {1.0 / est_period:g} Hz differs from the object sample "
                              f"rate {1.0 / self.object_dt:g} Hz (camera frames); leave it unset")
        do_record = (run.record.enabled or out is not None) if record is None else record
        self.log_path = None
        if do_record:
            self.log_path = Path(out or run.record.path)
        self.config_text = config_text or dump_yaml(cfg)
        #: stop requests and faults (signal handlers, the tick and the runner write it)
        self.status = RunStatus()
        #: called after the safety stage of every control tick, before the write (tools/section5.py)
        self.on_compute: Callable[[TickFrame], None] | None = None

    # --- recording ----------------------------------------------------------------------
    def _open_recorder(self):
        from ncic.record import Recorder

        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        meta = {"ncic": {"version": __version__, "config": self.config_text,
                         "urdf_sha256": self.robot.urdf_sha256, "robot": self.robot.name,
                         "backend": self.backend_kind, "joint_names": ",".join(self.robot.joint_names),
                         "sphere_names": ",".join(self.controller.sphere_names)}}
        att = [(self.robot.urdf_path.name, "application/xml", self.robot.urdf_text.encode())]
        return Recorder(self.log_path, metadata=meta, attachments=att, mode=self.run_settings.record.mode)

    # --- the run --------------------------------------------------------------------------
    def run(self) -> RunSummary:
        """Activate, run the loop until the duration, a signal or a fault, stop safely, close.

        Stop paths (the run's contract), all recorded on ``/events``:

        * duration reached — exit 0;
        * first SIGINT/SIGTERM — a ``stop`` event naming the signal, then the safe stop, exit 0;
        * a fault (safety check, NaN, law failure, overrun storm) — a ``fault`` event with the
          flight recorder (``data.flight_recorder``, the last 200 ticks of q, dq, τ), then the
          safe stop: zero task torque + joint damping ``−b·q̇`` for ``safety.safe_stop_s``, then
          the drives are disabled (``disabled`` event); exit 1;
        * a stall (no tick for ``loop.watchdog_periods`` periods) — the watchdog thread
          emergency-stops the HAL; the next write fails and the run ends with a ``stall`` fault,
          exit 1; a :class:`HalError` likewise (kind ``hal``), exit 1. On any HalError (also one
          during a safe stop) the first action is :meth:`Backend.emergency_stop` (zero torque,
          drives disabled); stderr and the ``/events`` record say what it did
          (``data.emergency_stop``: "drives disabled", or which drives it could not reach: they
          stop by their own command watchdog);
        * a second signal — the HAL is emergency-stopped at once, exit 128 + signal number
          (130 for SIGINT, 143 for SIGTERM) unless a fault came first (exit 1).
        """
        cfg, ctrl, backend, status, src = self.cfg, self.controller, self.backend, self.status, self.source
        run = self.run_settings
        summary = RunSummary(log_path=str(self.log_path) if self.log_path else None)
        rec = None
        names = self.controller.sphere_names
        safety = SafetyLayer(self.limits, self.period, self.robot.joint_names)
        stop = SafeStop(run.stop.damping, self.limits.tau_max, run.stop.duration_s, m=run.robot.m)
        loop_cfg = run.loop.loop_config(fast=self.fast, duration=self.duration)
        loop = FixedRateLoop(loop_cfg, SteppedClock() if self.fast else MonotonicClock(loop_cfg.spin_ns))
        rate_hz = run.loop.rate_hz
        n_ticks = max(1, int(round(self.duration * rate_hz)))
        stop_ticks = int(np.ceil(run.stop.duration_s * rate_hz)) + 2
        progress = _Progress(self.duration, self.fast, self.progress)
        watchdog: Watchdog | None = None
        closed_loop = None
        if run.controller.acceleration == "ideal":
            from ncic.closed_loop import ClosedLoopSim

            closed_loop = ClosedLoopSim(backend.sim_world(), ctrl.policy, self.limits, self.period)
        observer = self.observer

        def on_tick(frame: TickFrame) -> None:
            if observer is not None:
                observer(frame.state, frame.objects, frame.out)
            progress.update(frame.t, loop, frame)

        rec_every = max(1, int(round(0.1 * rate_hz)))  # poll the writer every 0.1 s of ticks
        read_count = [0]

        def recorder_failed(t: float | None, why: str) -> None:
            """Recorder failure policy (README "Recorder failure"): control continues unchanged,
            stderr says so at once, the summary names it, the exit code becomes 1."""
            when = f"at t={t:.4f} s" if t is not None else "at close"
            summary.recorder_error = f"{when}: {why}"
            reporter.fault(f"RECORDER FAILED {when}: {why} — control continues, not recorded from here")

        def on_read(t: float) -> None:
            if watchdog is not None:
                watchdog.kick()
            n = read_count[0]
            read_count[0] = n + 1
            if rec is not None and summary.recorder_error is None and n % rec_every == 0:
                why = rec.failure()
                if why is not None:
                    recorder_failed(t, why)

        pipe = TickPipeline(ctrl, safety, stop, backend, period=self.period, closed_loop=closed_loop,
                            flight=FlightRecorder(200, {"q": ctrl.m, "dq": ctrl.m, "tau": ctrl.m}), status=status,
                            decimate=run.record.decimate, scene_every=max(1, int(rate_hz / 30)),
                            max_ticks=n_ticks, safe_stop_s=run.stop.duration_s, on_compute=self.on_compute,
                            on_tick=on_tick, on_read=on_read, source=self.source)
        pipe.timing = loop
        # the lean tick's hook (no frame): the progress, and an observer that takes the tick's
        # values without a frame (``observer.lean(t, q, dq, object positions, out)``, e.g. ncic.trace)
        lean_observer = getattr(observer, "lean", None)
        if observer is None:
            pipe.on_tick_lean = lambda t, ctrl, q, dq, positions: progress.update(t, loop, ctrl)
        elif lean_observer is not None:
            def on_tick_lean(t, ctrl, q, dq, positions) -> None:
                lean_observer(t, q, dq, positions, ctrl.out)
                progress.update(t, loop, ctrl)
            pipe.on_tick_lean = on_tick_lean
        self.pipeline = pipe
        stats = pipe.stats
        t_wall0 = time.monotonic()

        def on_signal(signum, _frame):
            status.request_stop(f"stopped by {signal.Signals(signum).name}")
            if status.signals >= 2:
                status.immediate = signum
                loop.stop()  # a second signal: stop at once
                backend.emergency_stop(f"second signal ({signal.Signals(signum).name}): immediate stop")

        def hal_failed(e: HalError) -> None:
            # before anything else: torque off at the drives. The safe stop needs a working HAL,
            # and close() alone cannot reach drives behind a bus that is gone.
            done = backend.emergency_stop(e.reason)
            if status.immediate is not None and not status.fault:
                status.stop_reason = f"immediate stop by a second {signal.Signals(status.immediate).name}"
                return
            if status.fault:  # the safe stop after an earlier fault failed itself
                reporter.fault(f"HAL fault during the safe stop: {e.reason} — emergency stop: {done}")
                if rec is not None:
                    rec.event(stats.sim_time, "emergency_stop", f"safe stop interrupted: {e.reason}",
                              {"emergency_stop": done})
                return
            if watchdog is not None and watchdog.fired:
                kind, reason, status.stop_reason = "stall", str(watchdog.reason), "watchdog"
            else:
                kind, reason, status.stop_reason = "hal", e.reason, "hardware fault"
            status.fault = f"{kind}: {reason}"
            reporter.fault(f"FAULT ({kind}): {reason} — emergency stop: {done}")
            if rec is not None:
                rec.event(stats.sim_time, "fault", status.fault, {"kind": kind, "flight_recorder": pipe.flight.dump(),
                                                                  "emergency_stop": done})

        def run_loop(max_ticks: int, collect: bool = True):
            t0 = time.perf_counter()
            try:
                return loop.run(pipe.tick, max_ticks=max_ticks, collect=collect)
            except HalError as e:
                hal_failed(e)
                return loop.stats
            finally:
                summary.loop_wall_time += time.perf_counter() - t0

        old_handlers = {}
        in_main = threading.current_thread() is threading.main_thread()
        try:
            if in_main:
                for s in (signal.SIGINT, signal.SIGTERM):
                    old_handlers[s] = signal.signal(s, on_signal)
            if self.log_path is not None:
                try:
                    rec = self._open_recorder()
                except (OSError, RuntimeError) as e:  # before anything is enabled: a bad --out / record.path
                    why = e.strerror if isinstance(e, OSError) and e.strerror else str(e).split(": ", 1)[-1]
                    raise ConfigError(f"record.path: cannot write {self.log_path}: {why}") from None
            if self.live is not None:  # fan out to the live stream; waits for a viewer (--live-wait) here
                rec, _ = self.live.attach(self, rec)
            if run.loop.gc == "freeze":  # the loop's gc pass holds the GIL: do it before the drives are
                # enabled, whose watchdogs (e.g. a 20 ms CiA 402 RPDO timeout) run from then on; the
                # loop's own pass is then short. The young generations only: the old one holds the
                # imports and what earlier runs left, a full pass over it finds next to nothing and
                # costs 30-100 ms per run in a long-lived process (a sweep's worker: every task);
                # the interpreter's own full passes deal with it between runs.
                gc.collect(1)
                gc.freeze()
            backend.configure()
            first = backend.activate()  # nothing moves before this returns: drives enabled
            src.activate()
            objects0 = src.read(first.t)
            pipe.start(first, objects0, object_dt=self.object_dt)
            if rec is not None:
                pipe.attach_recorder(rec, objects0.positions.shape[0])
                rec.event(first.t, "start", f"scenario {cfg.name!r} started", {"backend": self.backend_kind,
                                                                               "fast": self.fast,
                                                                               "objects_source": src.describe()})
            if not self.fast:
                summary.warnings = apply_realtime(loop_cfg)
                for w in summary.warnings:
                    reporter.warn(w)
                watchdog = Watchdog(self.period, run.loop.watchdog_periods, backend.emergency_stop)
                watchdog.start()
            lstats = run_loop(n_ticks + stop_ticks)
            if lstats is not None and lstats.stop_reason == "overruns" and not status.fault:
                # the loop cannot keep its period: stop safely (the stop ticks are cheap)
                pipe.fault(stats.sim_time, "overrun", f"{lstats.stop_detail} (loop.max_consecutive_overruns = "
                                                      f"{run.loop.max_consecutive_overruns})")
                run_loop(stop_ticks, collect=False)  # (no gc pass: the drives are on, the watchdog armed)
            if status.immediate is not None and not status.fault:  # the loop saw the stop request first
                status.stop_reason = f"immediate stop by a second {signal.Signals(status.immediate).name}"
            if watchdog is not None and watchdog.fired and not status.fault:
                status.fault = f"stall: {watchdog.reason}"
                status.stop_reason = "watchdog"
                if rec is not None:
                    rec.event(stats.sim_time, "fault", status.fault, {"kind": "stall",
                                                                      "flight_recorder": pipe.flight.dump()})
            if lstats is not None:
                lateness, compute = lstats.lateness.us(), lstats.compute.us()
                summary.loop = {"fast": self.fast, "ticks": lstats.ticks, "overruns": lstats.overruns,
                                "missed_deadlines": lstats.missed_deadlines,
                                **{f"lateness_{k}_us": v for k, v in lateness.items()},
                                **{f"compute_{k}_us": v for k, v in compute.items()}}
        except HalError as e:  # configure/activate: a bus that does not open, a drive that does not enable
            hal_failed(e)
        finally:
            if watchdog is not None:
                watchdog.stop()
            progress.close(stats.sim_time if stats.ticks else None)
            try:
                backend.close()
            finally:
                src.close()
                if rec is not None:
                    rec.event(stats.sim_time, "stop", status.stop_reason, {"fault": status.fault,
                                                                           "ticks": stats.ticks,
                                                                           "objects_source": src.stats()})
                    rstats = rec.close()
                    summary.recorder_dropped = int(getattr(rstats, "dropped", 0))
                    if rstats.error and summary.recorder_error is None:  # failed late, or at finish
                        recorder_failed(None, rstats.error)
                for s, old in old_handlers.items():
                    signal.signal(s, old)
        summary.ticks, summary.sim_time = stats.ticks, stats.sim_time
        summary.min_object_distance = stats.min_object_distance
        summary.peak_contact_force = stats.peak_contact_force
        summary.max_ee_deviation, summary.max_joint_deviation = stats.max_ee_deviation, stats.max_joint_deviation
        summary.peak_virtual_force = {names[i]: float(stats.peak_force[i]) for i in range(len(names))}
        summary.fault = status.fault
        summary.stop_reason = status.stop_reason if status.signals or status.fault else "duration"
        if status.fault:
            summary.exit_code = 1
        elif status.immediate is not None:
            summary.exit_code = 128 + int(status.immediate)
        else:  # an incomplete log is not a successful run
            summary.exit_code = 1 if summary.recorder_error else 0
        summary.wall_time = time.monotonic() - t_wall0
        return summary
