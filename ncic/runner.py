"""Run a scenario: HAL lifecycle, fixed-rate loop, safety, recording, summary.

One tick (DESIGN.md): ``backend.read`` → safety check → ``controller.step`` → safety filter →
``backend.write`` → ``recorder.push`` (never blocks). The loop owns the clock, the
controller owns no I/O, the backend owns no control. A fault (a value from the safety layer,
a :class:`hal.base.HalError`, a law that fails) starts the safe stop: zero task torque plus
joint damping for ``safety.safe_stop_s``, then the drives are disabled; the reason is printed
and recorded on ``/events`` with the last ticks of state (the flight recorder).
"""

from __future__ import annotations

import gc
import re
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from hal.base import Backend, HalError, JointState, ObjectReading, TorqueCommand
from hal.registry import BackendContext, available_backends, create_backend
from ncic import __version__
from ncic.config import ConfigError, RunConfig, as_vector, dump_yaml, validation_to_config_error
from ncic.controller import Controller, point_spec
from ncic.loop import FixedRateLoop, LoopConfig, MonotonicClock, SteppedClock, apply_realtime
from ncic.model import ModelError, RobotModel
from ncic.robots import LoadedRobot, RobotLoadError, load_robot
from ncic.safety import FaultError, FlightRecorder, SafeStop, SafetyLayer, SafetyLimits
from ncic.watchdog import Watchdog


@dataclass
class RunSummary:
    """What a run did; printed at the end and returned to callers (tests, tools)."""

    ticks: int = 0
    sim_time: float = 0.0
    wall_time: float = 0.0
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
        L = [f"ncic run: {self.stop_reason}" + (f" — FAULT: {self.fault}" if self.fault else ""),
             f"  duration         {self.sim_time:.3f} s controller time, {self.ticks} ticks, "
             f"{self.wall_time:.2f} s wall ({self.sim_time / max(self.wall_time, 1e-9):.1f}x real time)"]
        if self.peak_virtual_force:
            pk = ", ".join(f"{k} {v:.2f}" for k, v in self.peak_virtual_force.items())
            L.append(f"  peak |F_o| [N]   {pk}")
        L.append(f"  min distance     object to sphere centre {self.min_object_distance:.4f} m"
                 if np.isfinite(self.min_object_distance) else "  min distance     no object seen")
        L.append(f"  peak contact     {self.peak_contact_force:.2f} N")
        L.append(f"  max |X - X_d|    {self.max_ee_deviation:.3e} m;  max |q - q_d| {self.max_joint_deviation:.3e} rad")
        if self.loop.get("fast"):
            L.append(f"  loop             --fast: not paced (lockstep simulation), "
                     f"{1e6 * self.wall_time / max(self.ticks, 1):.0f} us wall per tick")
        elif self.loop:
            lp = self.loop
            L.append(f"  loop             lateness p50 {lp.get('lateness_p50_us', 0):.1f} us, p99 "
                     f"{lp.get('lateness_p99_us', 0):.1f} us, max {lp.get('lateness_max_us', 0):.1f} us; compute p50 "
                     f"{lp.get('compute_p50_us', 0):.1f} us, p99 {lp.get('compute_p99_us', 0):.1f} us; "
                     f"overruns {lp.get('overruns', 0)}")
        if self.recorder_error:
            L.append(f"  recorder         FAILED {self.recorder_error}; the log ends there (ncic log recover)")
        elif self.recorder_dropped:
            L.append(f"  recorder         {self.recorder_dropped} samples DROPPED")
        L.append(f"  log              {self.log_path or '(recording off)'}")
        return L


class _Progress:
    """A progress bar for --fast runs; a one-line status each second for paced runs."""

    def __init__(self, duration: float, fast: bool, enabled: bool) -> None:
        self.duration, self.fast, self.enabled = duration, fast, enabled and sys.stderr is not None
        self.t_wall = time.monotonic()
        self.next = self.t_wall if fast else self.t_wall + 1.0  # the bar shows at once
        self.tty = enabled and sys.stderr.isatty()
        self.last_t: float | None = None

    def _bar(self, t: float, now: float) -> str:
        frac = min(1.0, t / self.duration)
        bar = "#" * int(30 * frac)
        return f"[{bar:<30}] {100 * frac:5.1f}%  t={t:7.3f} s  {t / max(now - self.t_wall, 1e-9):6.1f}x"

    def update(self, t: float, loop: FixedRateLoop, active: int, nearest: float) -> None:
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
            msg = (f"t={t:8.3f} s  rate {1.0 / max(loop.last_period_s, 1e-9):7.1f} Hz  lateness "
                   f"{loop.last_lateness_s * 1e6:7.1f} us  active spheres {active}  nearest "
                   f"{nearest if np.isfinite(nearest) else float('nan'):.3f} m")
        sys.stderr.write(("\r" + msg) if (self.fast and self.tty) else (msg + "\n"))
        sys.stderr.flush()

    def close(self, t_end: float | None = None) -> None:
        """The fast run's bar at its final state (100 % when the duration was reached)."""
        if not (self.enabled and self.fast):
            return
        t = t_end if t_end is not None else self.last_t
        if t is not None:
            msg = self._bar(t, time.monotonic())
            sys.stderr.write(("\r" + msg + "\n") if self.tty else (msg + "\n"))
        elif self.tty:
            sys.stderr.write("\n")
        sys.stderr.flush()


def load_robot_for(cfg: RunConfig, base_dir: Path | None = None) -> LoadedRobot:
    try:
        return load_robot(urdf=cfg.robot.urdf, name=cfg.robot.name, locked_joints=cfg.robot.locked_joints or None,
                          search_dirs=[base_dir] if base_dir else ())
    except RobotLoadError as e:
        key = "robot.urdf" if cfg.robot.urdf else "robot.name"
        if "cannot lock joint" in str(e):
            key = "robot.locked_joints"
        raise ConfigError(f"{key}: {e}") from None


def _positive(x: np.ndarray, path: str) -> np.ndarray:
    if np.any(x <= 0):
        j = int(np.flatnonzero(x <= 0)[0])
        raise ConfigError(f"{path}: must be > 0 (element [{j}] is {x[j]:g})")
    return x


def safety_limits(cfg: RunConfig, robot: LoadedRobot) -> SafetyLimits:
    """The limits in force: ``safety.*`` where given, else the URDF's (unknown URDF limits ⇒ wide).

    A user value is checked (length = the robot's joints, > 0, q_lower < q_upper) with its key
    path; only an *unknown* URDF limit (0 or inf) is replaced by a wide default.
    """
    s, m = cfg.safety, robot.model.nv
    if s.tau_max is not None:
        tau_max = _positive(as_vector(s.tau_max, m, "safety.tau_max"), "safety.tau_max")
    else:
        tau_max = robot.effort_limit.copy()
        tau_max = np.where(np.isfinite(tau_max) & (tau_max > 0), tau_max, 1e6)
    if s.dq_max is not None:
        dq_max = _positive(as_vector(s.dq_max, m, "safety.dq_max"), "safety.dq_max")
    else:
        dq_max = robot.velocity_limit.copy()
        dq_max = np.where(np.isfinite(dq_max) & (dq_max > 0), dq_max, 1e3)
    lo = np.where(np.isfinite(robot.lower), robot.lower, -1e9)
    hi = np.where(np.isfinite(robot.upper), robot.upper, 1e9)
    if s.q_lower is not None:
        lo = as_vector(s.q_lower, m, "safety.q_lower")
    if s.q_upper is not None:
        hi = as_vector(s.q_upper, m, "safety.q_upper")
    if np.any(lo >= hi):
        j = int(np.flatnonzero(lo >= hi)[0])
        key = "safety.q_upper" if s.q_upper is not None else "safety.q_lower"
        raise ConfigError(f"{key}: joint {robot.joint_names[j]}: need q_lower < q_upper "
                          f"({lo[j]:g} >= {hi[j]:g})")
    ddq_max = None
    if s.ddq_max is not None:
        ddq_max = _positive(as_vector(s.ddq_max, m, "safety.ddq_max"), "safety.ddq_max")
    zone = np.minimum(s.soft_zone, 0.5 * (hi - lo))
    rate = None
    if s.tau_rate_max is not None:
        rate = _positive(as_vector(s.tau_rate_max, m, "safety.tau_rate_max"), "safety.tau_rate_max")
    try:
        return SafetyLimits(tau_max=tau_max, q_lower=lo, q_upper=hi, dq_max=dq_max, ddq_max=ddq_max,
                            tau_rate_max=rate,
                            soft_zone=zone, soft_damping=s.soft_damping, object_timeout_s=s.object_timeout_s,
                            fade_s=s.fade_s, manipulability_min=s.manipulability_min)
    except ValueError as e:  # SafetyLimits' own checks: "name: what"
        raise ConfigError(f"safety.{e}") from None


def validate_for_robot(cfg: RunConfig, robot: LoadedRobot) -> None:
    """The checks that need the loaded robot and that the controller would report without the
    exact key path (or only after activation): ``robot.q0`` and ``robot.end_effector``,
    each ``controller.spheres[i].at``, and the trajectory's vector lengths."""
    m = robot.model.nv
    if cfg.robot.q0 is not None:
        as_vector(cfg.robot.q0, m, "robot.q0")
    ee = cfg.robot.end_effector or robot.end_effector
    if not robot.model.existFrame(ee):
        raise ConfigError(f"robot.end_effector: frame {ee!r} not in the model of {robot.name!r}")
    for i, sph in enumerate(cfg.controller.spheres):
        try:
            RobotModel(robot.model, ee, [point_spec(sph)], cfg.robot.task_space)
        except ModelError as e:
            raise ConfigError(f"controller.spheres[{i}].at: {e}") from None


def _validate_after_controller(cfg: RunConfig, ctrl: Controller, limits: SafetyLimits,
                               joint_names: list[str]) -> None:
    c = cfg.controller
    if c.trajectory.start is not None:
        as_vector(c.trajectory.start, ctrl.l, "controller.trajectory.start")
    if c.trajectory.goal is not None:
        as_vector(c.trajectory.goal, ctrl.l, "controller.trajectory.goal")
    if c.kind == "robust":
        from ncic.robust import RobustLaw

        try:
            RobustLaw.from_config(c, ctrl.gains, ctrl.control_period)
        except ConfigError as e:
            mm = re.match(r"^controller\.robust: ([A-Za-z_]\w*): (.*)$", str(e), re.S)
            raise (ConfigError(f"controller.robust.{mm.group(1)}: {mm.group(2)}") if mm else e) from None
    if cfg.robot.q0 is not None:
        q0 = np.asarray(cfg.robot.q0, dtype=float)
        bad = (q0 < limits.q_lower) | (q0 > limits.q_upper)
        if bad.any():
            j = int(np.flatnonzero(bad)[0])
            raise ConfigError(f"robot.q0: joint {joint_names[j]} at {q0[j]:g} rad is outside its limits "
                              f"[{limits.q_lower[j]:g}, {limits.q_upper[j]:g}]")
    if str(cfg.backend.get("kind", "sim")) == "sim" and isinstance(cfg.backend.get("torque_limit"), list):
        try:
            tl = as_vector(cfg.backend["torque_limit"], ctrl.m, "backend.torque_limit")
        except ConfigError:
            raise
        except (TypeError, ValueError) as e:
            raise ConfigError(f"backend.torque_limit: {e}") from None
        _positive(tl, "backend.torque_limit")


def _v(x: np.ndarray) -> list[float]:
    return x.tolist()


class Session:
    """Everything one run needs, built and validated before anything moves."""

    def __init__(self, cfg: RunConfig, *, config_text: str = "", base_dir: Path | None = None,
                 out: str | Path | None = None, fast: bool | None = None, duration: float | None = None,
                 progress: bool = True, record: bool | None = None,
                 observer: Callable[[JointState, ObjectReading, Any], None] | None = None) -> None:
        self.cfg = cfg
        #: called after every control tick with the measured state and ``controller.out``
        self.observer = observer
        self.fast = cfg.loop.fast if fast is None else fast
        self.duration = cfg.loop.duration if duration is None else duration
        self.progress = progress
        self.robot = load_robot_for(cfg, base_dir)
        validate_for_robot(cfg, self.robot)
        self.controller = Controller(cfg, self.robot)
        self.limits = safety_limits(cfg, self.robot)
        _validate_after_controller(cfg, self.controller, self.limits, list(self.robot.joint_names))
        self.period = 1.0 / cfg.loop.rate_hz
        self.backend_kind = str(cfg.backend.get("kind", "sim"))
        if self.backend_kind not in available_backends():
            raise ConfigError(f"backend.kind: unknown backend {self.backend_kind!r}; "
                              f"available: {', '.join(available_backends())}")
        try:
            self.backend: Backend = create_backend(self.backend_kind, BackendContext(cfg, self.robot, self.period))
        except ConfigError:
            raise
        except ValidationError as e:  # the backend's own schema (SimCfg, CanBackendConfig)
            raise validation_to_config_error(e, prefix="backend") from None
        except (ValueError, TypeError, HalError) as e:
            raise ConfigError(f"backend: {' '.join(str(e).split())}") from None
        ideal = cfg.controller.acceleration == "ideal"
        if ideal and not self.backend.supports_ideal_mode:
            raise ConfigError("controller.acceleration: 'ideal' needs a simulated backend (use 'measured')")
        if ideal and cfg.controller.kind == "robust":
            raise ConfigError("controller.acceleration: the robust law runs with 'measured' accelerations")
        cam = getattr(getattr(self.backend, "cfg", None), "camera", None)
        if cam is not None and not cam.ideal and cfg.controller.estimator.objects == "exact" and cfg.objects:
            raise ConfigError("controller.estimator.objects: 'exact' needs an ideal camera; use 'fir' or 'kalman'")
        if cam is not None and cam.rate_hz:
            self.controller.object_dt = 1.0 / cam.rate_hz
        est_rate = cfg.controller.estimator.rate_hz
        fir = cfg.controller.estimator.objects == "fir"
        if est_rate and fir and abs(1.0 / est_rate - self.controller.object_dt) > 1e-9:
            raise ConfigError(f"controller.estimator.rate_hz: {est_rate:g} Hz differs from the object sample rate "
                              f"{1.0 / self.controller.object_dt:g} Hz (camera frames); leave it unset")
        do_record = (cfg.record.enabled or out is not None) if record is None else record
        self.log_path = None
        if do_record:
            self.log_path = Path(out or cfg.record.path or f"runs/{cfg.name}.mcap")
        self.config_text = config_text or dump_yaml(cfg)
        self._signals = 0
        #: the signal number of a second signal (immediate stop, exit code 128 + signum)
        self._immediate: int | None = None
        self._fault: str | None = None
        self._stop_reason = "duration"

    # --- recording ----------------------------------------------------------------------
    def _open_recorder(self):
        from ncic.record import TOPIC_SCHEMAS, Recorder

        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        meta = {"ncic": {"version": __version__, "config": self.config_text,
                         "urdf_sha256": self.robot.urdf_sha256, "robot": self.robot.name,
                         "backend": self.backend_kind, "joint_names": ",".join(self.robot.joint_names),
                         "sphere_names": ",".join(self.controller.sphere_names)}}
        att = [(self.robot.urdf_path.name, "application/xml", self.robot.urdf_text.encode())]
        rec = Recorder(self.log_path, metadata=meta, attachments=att, mode=self.cfg.record.mode)
        topics = ["/joint_state", "/end_effector", "/objects", "/virtual_spheres", "/contact", "/loop", "/tf",
                  "/scene"]
        if self.cfg.controller.kind == "robust":
            topics.append("/robust")
        h = {t: rec.add_topic(t, TOPIC_SCHEMAS[t]) for t in topics}
        return rec, h

    # --- the run --------------------------------------------------------------------------
    def run(self) -> RunSummary:
        """Activate, run the loop until the duration, a signal or a fault, stop safely, close.

        Stop paths (DESIGN.md contracts), all recorded on ``/events``:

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
        cfg, ctrl, be = self.cfg, self.controller, self.backend
        summary = RunSummary(log_path=str(self.log_path) if self.log_path else None)
        rec = h = None
        names = self.controller.sphere_names
        k = len(names)
        peak_F = np.zeros(k)
        state_box: dict[str, Any] = {}
        safety = SafetyLayer(self.limits, self.period, self.robot.joint_names)
        stop = SafeStop(cfg.safety.safe_stop_damping, self.limits.tau_max, cfg.safety.safe_stop_s,
                        m=self.robot.model.nv)
        flight = FlightRecorder(200, {"q": ctrl.m, "dq": ctrl.m, "tau": ctrl.m})
        loop_cfg = LoopConfig(rate_hz=cfg.loop.rate_hz, spin_ns=int(cfg.loop.spin_us * 1e3),
                              max_consecutive_overruns=None if self.fast else cfg.loop.max_consecutive_overruns,
                              sched_fifo_priority=None if self.fast else cfg.loop.sched_fifo_priority,
                              cpu_affinity=cfg.loop.cpu_affinity, mlockall=cfg.loop.mlockall, gc=cfg.loop.gc,
                              stats_capacity=max(1, min(600_000, int(self.duration * cfg.loop.rate_hz) + 10)))
        loop = FixedRateLoop(loop_cfg, SteppedClock() if self.fast else MonotonicClock(loop_cfg.spin_ns))
        ideal = cfg.controller.acceleration == "ideal"
        n_ticks = max(1, int(round(self.duration * cfg.loop.rate_hz)))
        stop_ticks = int(np.ceil(cfg.safety.safe_stop_s * cfg.loop.rate_hz)) + 2
        progress = _Progress(self.duration, self.fast, self.progress)
        watchdog = None
        last_valid: dict[str, Any] = {"stamp": None, "reading": None}
        prev_dq = {"dq": None}
        ddq_check = self.limits.ddq_max is not None
        t_wall0 = time.monotonic()

        def on_signal(signum, _frame):
            self._signals += 1
            if self._signals >= 2:
                self._immediate = signum
                loop.stop()  # a second signal: stop at once
                be.emergency_stop(f"second signal ({signal.Signals(signum).name}): immediate stop")
            else:
                self._stop_reason = f"stopped by {signal.Signals(signum).name}"

        def begin_stop(t: float, reason: str) -> None:
            stop.trigger(t, reason)
            if ideal:
                # the simulator would otherwise keep evaluating the law inside its integrator
                # and ignore the safe-stop torque
                be.attach_policy(None)

        def fault(t: float, kind: str, reason: str) -> None:
            if stop.triggered and self._fault:
                return
            self._fault = f"{kind}: {reason}"
            self._stop_reason = "safe stop after fault"
            begin_stop(t, reason)
            if rec is not None:
                rec.event(t, "fault", f"{kind}: {reason}", {"kind": kind, "flight_recorder": flight.dump()})
            sys.stderr.write(f"\nncic: FAULT ({kind}) at t={t:.4f} s: {reason} — safe stop\n")

        def record(t: float, state: JointState, objects: ObjectReading, tau: np.ndarray, out,
                   contact: np.ndarray) -> None:
            rec.push(h["/joint_state"], t, {"t": t, "position": _v(state.q),
                                            "velocity": _v(state.dq if state.dq is not None else np.zeros(ctrl.m)),
                                            "acceleration": _v(out.qdd), "torque": _v(tau),
                                            "saturated": safety.saturated.tolist()})
            rec.push(h["/end_effector"], t, {"t": t, "position": _v(out.X3), "desired": _v(out.Xd3),
                                             "velocity": _v(out.Xdot3)})
            rec.push(h["/objects"], t, {"t": t, "positions": objects.positions.tolist(),
                                        "valid": objects.valid.tolist(), "stamp": float(objects.stamp)})
            rec.push(h["/virtual_spheres"], t, {"t": t, "spheres": [
                {"name": names[i], "center": _v(out.centres3[i]), "radius": float(ctrl.spheres.radius[i]),
                 "force": _v(out.forces3[i]), "active": bool(out.active[i])} for i in range(k)]})
            rec.push(h["/contact"], t, {"t": t, "force": _v(contact)})
            record_loop(t)

        def record_loop(t: float) -> None:
            rec.push(h["/loop"], t, {"t": t, "period": loop.last_period_s, "compute": loop.last_compute_s,
                                     "overrun": bool(loop.last_overrun)})
            robust = ctrl.robust_state
            if robust is not None:
                w = ctrl.model.to_world
                rec.push(h["/robust"], t, {"t": t, "ideal": _v(w(robust.Xv)), "error": _v(w(robust.e)),
                                           "correction": _v(w(robust.E_V))})

        def record_scene(t: float, out, link_frames) -> None:
            from ncic.record import frame_transforms, scene_update

            frames = [("world", name, p, qt) for name, p, qt in link_frames]
            rec.push(h["/tf"], t, frame_transforms(t, frames))
            spheres = [(names[i], out.centres3[i], float(ctrl.spheres.radius[i]), bool(out.active[i]))
                       for i in range(k)]
            objs = [p for p, ok in zip(state_box["objects"].positions, state_box["objects"].valid) if ok]
            forces = [(out.centres3[i], out.forces3[i]) for i in range(k) if out.active[i]]  # 1 cm per N
            rec.push(h["/scene"], t, scene_update(t, spheres, objs, forces))

        scene_every = max(1, int(cfg.loop.rate_hz / 30))
        decimate = cfg.record.decimate

        def held_objects(objects: ObjectReading) -> ObjectReading:
            """Camera dropout (no point valid): hold the last valid frame, its points at rest, so
            that the virtual forces fade out over ``safety.fade_s`` (ObjectFade) instead of
            jumping to zero; the fade factor reaches 0 ``object_timeout_s + fade_s`` after it."""
            if objects.valid.any():
                last_valid["stamp"] = objects.stamp
                last_valid["reading"] = objects
                return objects
            held = last_valid["reading"]
            if held is None or held.positions.shape != objects.positions.shape:
                return objects
            z = np.zeros_like(held.positions)
            return ObjectReading(held.stamp, held.positions, held.valid,
                                 None if held.velocities is None else z,
                                 None if held.accelerations is None else z, objects.planes)

        def stopping_tick(tk, t: float, q: np.ndarray, dq: np.ndarray) -> bool:
            """Safe stop: zero task torque, joint damping only; then disable the drives."""
            tau = stop.torque(dq).copy()
            be.write(TorqueCommand(tau))
            flight.push(t, q=q, dq=dq, tau=tau)
            if rec is not None and tk.k % decimate == 0:
                pd = prev_dq["dq"]
                qdd = (dq - pd) / self.period if pd is not None else np.zeros(ctrl.m)
                rec.push(h["/joint_state"], t, {"t": t, "position": _v(q), "velocity": _v(dq),
                                                "acceleration": _v(qdd), "torque": _v(tau),
                                                "saturated": (np.abs(tau) >= self.limits.tau_max).tolist()})
                record_loop(t)
            prev_dq["dq"] = dq
            summary.ticks += 1
            summary.sim_time = t + self.period
            if stop.done(t):
                be.deactivate()
                if rec is not None:
                    rec.event(t, "disabled", f"safe stop complete after {cfg.safety.safe_stop_s:g} s: "
                                             "drives disabled", {"reason": stop.reason})
                return False
            return True

        def recorder_failed(t: float | None, why: str) -> None:
            """Recorder failure policy (README "Recorder failure"): control continues unchanged,
            stderr says so at once, the summary names it, the exit code becomes 1."""
            at = f"at t={t:.4f} s" if t is not None else "at close"
            summary.recorder_error = f"{at}: {why}"
            sys.stderr.write(f"\nncic: RECORDER FAILED {at}: {why} — control continues, not recorded from here\n")

        rec_every = max(1, int(round(0.1 * cfg.loop.rate_hz)))  # poll the writer every 0.1 s of ticks

        def tick(tk) -> bool:
            state = be.read()
            objects = be.read_objects()
            t = state.t
            if watchdog is not None:
                watchdog.kick()
            if rec is not None and summary.recorder_error is None and tk.k % rec_every == 0:
                why = rec.failure()
                if why is not None:
                    recorder_failed(t, why)
            q = np.asarray(state.q, dtype=float)
            dq = np.zeros(ctrl.m) if state.dq is None else np.asarray(state.dq, dtype=float)
            if self._signals and not stop.triggered:
                begin_stop(t, self._stop_reason)
                sys.stderr.write(f"\nncic: {self._stop_reason} at t={t:.4f} s — safe stop\n")
                if rec is not None:
                    rec.event(t, "stop", self._stop_reason)
            if not stop.triggered:
                # safety.ddq_max: the controller's latest joint acceleration (one tick old)
                ddq = ctrl.out.qdd if ddq_check and ctrl.out is not None else None
                f = safety.check_state(q, dq, ddq, t)
                if f is not None:
                    fault(t, f.kind, f.reason)
            if not stop.triggered:
                objects = held_objects(objects)
                ctrl.fade = safety.object_fade(t, last_valid["stamp"]) if objects.positions.shape[0] else 1.0
                try:
                    cmd = ctrl.step(state, objects)
                    tau = safety.filter_torque(cmd.tau, q, dq, t).copy()
                except FaultError as e:
                    fault(t, e.fault.kind, e.fault.reason)
                except (np.linalg.LinAlgError, FloatingPointError, ValueError) as e:
                    fault(t, "law", f"control law failed: {e}")
            if stop.triggered:
                return stopping_tick(tk, t, q, dq)
            state_box["objects"] = objects
            out = ctrl.out
            if ctrl.out.regularised and rec is not None and not state_box.get("regularised"):
                rec.event(t, "singularity", "operational-space inverse regularised near a singularity")
            state_box["regularised"] = out.regularised
            scene_tick = rec is not None and tk.k % decimate == 0 and tk.k % scene_every == 0
            # the link frames of this tick's posture: in ideal mode the simulator's integrator
            # evaluates the law (and so the model) at later states inside write()
            link_frames = ctrl.model.link_frames() if scene_tick else None
            be.write(cmd if ideal else TorqueCommand(tau))
            flight.push(t, q=q, dq=dq, tau=tau)
            prev_dq["dq"] = dq
            # summary bookkeeping
            nF = np.linalg.norm(out.forces3, axis=1) if k else np.zeros(0)
            np.maximum(peak_F, nF, out=peak_F)
            if k:
                dmin = float(np.min(out.distance + ctrl.spheres.radius))
                summary.min_object_distance = min(summary.min_object_distance, dmin)
            fc = be.contact_force()  # simulators: the true environment force; else the force sensor
            contact = fc if fc is not None else np.asarray(state.f_ext, dtype=float)
            if fc is not None:
                summary.peak_contact_force = max(summary.peak_contact_force, float(np.linalg.norm(fc)))
            summary.max_ee_deviation = max(summary.max_ee_deviation, float(np.linalg.norm(out.X3 - out.Xd3)))
            summary.max_joint_deviation = max(summary.max_joint_deviation,
                                              float(np.max(np.abs(q - ctrl.ref.theta_d))))
            if rec is not None and tk.k % decimate == 0:
                record(t, state, objects, tau, out, contact)
                if scene_tick:
                    record_scene(t, out, link_frames)
            if self.observer is not None:
                self.observer(state, objects, out)
            progress.update(t, loop, int(out.active.sum()), float(np.min(out.distance)) if k else np.inf)
            summary.ticks += 1
            summary.sim_time = t + self.period
            return summary.ticks < n_ticks

        def hal_failed(e: HalError) -> None:
            # before anything else: torque off at the drives. The safe stop needs a working HAL,
            # and close() alone cannot reach drives behind a bus that is gone.
            done = be.emergency_stop(e.reason)
            if self._immediate is not None and not self._fault:
                self._stop_reason = f"immediate stop by a second {signal.Signals(self._immediate).name}"
                return
            if self._fault:  # the safe stop after an earlier fault failed itself
                sys.stderr.write(f"\nncic: HAL fault during the safe stop: {e.reason} — emergency stop: {done}\n")
                if rec is not None:
                    rec.event(summary.sim_time, "emergency_stop", f"safe stop interrupted: {e.reason}",
                              {"emergency_stop": done})
                return
            if watchdog is not None and watchdog.fired:
                kind, reason, self._stop_reason = "stall", str(watchdog.reason), "watchdog"
            else:
                kind, reason, self._stop_reason = "hal", e.reason, "hardware fault"
            self._fault = f"{kind}: {reason}"
            sys.stderr.write(f"\nncic: FAULT ({kind}): {reason} — emergency stop: {done}\n")
            if rec is not None:
                rec.event(summary.sim_time, "fault", self._fault, {"kind": kind, "flight_recorder": flight.dump(),
                                                                   "emergency_stop": done})

        def run_loop(max_ticks: int):
            try:
                return loop.run(tick, max_ticks=max_ticks)
            except HalError as e:
                hal_failed(e)
                return loop.stats

        old_handlers = {}
        in_main = threading.current_thread() is threading.main_thread()
        try:
            if in_main:
                for s in (signal.SIGINT, signal.SIGTERM):
                    old_handlers[s] = signal.signal(s, on_signal)
            if self.log_path is not None:
                try:
                    rec, h = self._open_recorder()
                except OSError as e:  # before anything is enabled: a bad --out / record.path
                    raise ConfigError(f"record.path: cannot write {self.log_path}: {e.strerror or e}") from None
            if cfg.loop.gc == "freeze":  # the loop's full gc pass holds the GIL for tens of ms: do it
                gc.collect()  # before the drives are enabled, whose watchdogs (e.g. a 20 ms CiA 402
                gc.freeze()   # RPDO timeout) run from then on; the loop's own pass is then short
            be.configure()
            first = be.activate()  # nothing moves before this returns: drives enabled
            objects0 = be.read_objects()
            ctrl.start(first, objects0)
            safety.reset(first.tau if first.tau is not None else None)
            if ideal:
                be.attach_policy(ctrl.policy, tau_max=self.limits.tau_max)
            if rec is not None:
                rec.event(first.t, "start", f"scenario {cfg.name!r} started", {"backend": self.backend_kind,
                                                                               "fast": self.fast})
            if not self.fast:
                summary.warnings = apply_realtime(loop_cfg)
                for w in summary.warnings:
                    sys.stderr.write(f"ncic: warning: {w}\n")
                watchdog = Watchdog(self.period, cfg.loop.watchdog_periods, be.emergency_stop)
                watchdog.start()
            stats = run_loop(n_ticks + stop_ticks)
            if stats is not None and stats.stop_reason == "overruns" and not self._fault:
                # the loop cannot keep its period: stop safely (the stop ticks are cheap)
                t = summary.sim_time
                fault(t, "overrun", f"{stats.stop_detail} (loop.max_consecutive_overruns = "
                                    f"{cfg.loop.max_consecutive_overruns})")
                run_loop(stop_ticks)
            if watchdog is not None and watchdog.fired and not self._fault:
                self._fault = f"stall: {watchdog.reason}"
                self._stop_reason = "watchdog"
                if rec is not None:
                    rec.event(summary.sim_time, "fault", self._fault, {"kind": "stall",
                                                                       "flight_recorder": flight.dump()})
            if stats is not None:
                la, co = stats.lateness.us(), stats.compute.us()
                summary.loop = {"fast": self.fast, "ticks": stats.ticks, "overruns": stats.overruns,
                                "missed_deadlines": stats.missed_deadlines,
                                **{f"lateness_{k}_us": v for k, v in la.items()},
                                **{f"compute_{k}_us": v for k, v in co.items()}}
        except HalError as e:  # configure/activate: a bus that does not open, a drive that does not enable
            hal_failed(e)
        finally:
            if watchdog is not None:
                watchdog.stop()
            progress.close(summary.sim_time if summary.ticks else None)
            try:
                be.close()
            finally:
                if rec is not None:
                    rec.event(summary.sim_time, "stop", self._stop_reason, {"fault": self._fault,
                                                                            "ticks": summary.ticks})
                    rstats = rec.close()
                    summary.recorder_dropped = int(getattr(rstats, "dropped", 0))
                    if rstats.error and summary.recorder_error is None:  # failed late, or at finish
                        recorder_failed(None, rstats.error)
                for s, old in old_handlers.items():
                    signal.signal(s, old)
        summary.peak_virtual_force = {names[i]: float(peak_F[i]) for i in range(k)}
        summary.fault = self._fault
        summary.stop_reason = self._stop_reason if self._signals or self._fault else "duration"
        if self._fault:
            summary.exit_code = 1
        elif self._immediate is not None:
            summary.exit_code = 128 + int(self._immediate)
        else:  # an incomplete log is not a successful run
            summary.exit_code = 1 if summary.recorder_error else 0
        summary.wall_time = time.monotonic() - t_wall0
        return summary
