"""One control tick as an explicit pipeline: read → estimate → control → safety → write → record.

:class:`TickPipeline` is the tick that every caller runs: the paced loop and ``--fast``
(:class:`ncic.runner.Session`), ``ncic replay`` (a Session too), ``tools/bench.py`` (the
stages without I/O, :meth:`TickPipeline.compute`) and ``tools/section5.py`` (the
``on_compute`` hook). Its stages, each a method:

* **read** — ``backend.read()`` and the object source's ``read(t)`` (:mod:`hal.objects`; else
  ``backend.read_objects()``); a pending stop request (first
  SIGINT/SIGTERM) starts the safe stop here; the state is checked (NaN, limits).
* **estimate** — the object reading the law sees: a camera dropout holds the last valid frame
  with its points at rest, and the fade factor of the virtual forces
  (:class:`ncic.safety.ObjectFade`) follows the age of the last valid frame.
* **control** — ``controller.step(state, objects, fade)``: the law (and the estimators).
* **safety** — ``safety.filter_torque``: soft-zone damping, rate limit, saturation; a fault
  (NaN, a law that fails) starts the safe stop, whose torque replaces the law's from then on.
* **write** — ``backend.write(TorqueCommand(τ))``; in the ``ideal`` acceleration mode the
  closed-loop simulator (:mod:`ncic.closed_loop`) steps the simulated plant instead, with the
  law inside its integrator and the same safety filter.
* **record** — the flight recorder, the run's statistics, and every ``record.decimate``-th tick
  one per-tick row (:mod:`ncic.record.layout`) to the recorder, plus ``/tf`` and ``/scene`` at
  30 Hz.

Inputs are explicit: the fade is an argument of the control stage, the object sample period an
argument of :meth:`start`. State that lives from tick to tick is in :class:`TickState`, what the
run has seen in :class:`RunStats`, the stop/fault status shared with the runner in
:class:`RunStatus`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hal.base import Backend, JointState, ObjectReading, TorqueCommand
from ncic.controller import OWN_STEP, Controller
from ncic.kernel_loop import R_FILTER, R_LAW, LoopKernel, stats_state, tick_stats
from ncic.report import reporter
from ncic.safety import FaultError, FlightRecorder, SafeStop, SafetyLayer

_F64 = np.dtype(np.float64)
_C1 = (8,)  # the strides of a contiguous float64 vector


@dataclass
class RunStatus:
    """Stop requests and faults, shared by the tick and the runner (signal handlers write it)."""

    signals: int = 0
    #: the signal number of a second signal (immediate stop, exit code 128 + signum)
    immediate: int | None = None
    fault: str | None = None
    stop_reason: str = "duration"

    def request_stop(self, reason: str) -> None:
        """A stop request (a signal, a cancelled sweep's run): the next tick starts the safe stop;
        the first request names the reason."""
        if not self.signals:
            self.stop_reason = reason
        self.signals += 1


@dataclass
class RunStats:
    """What the run has seen so far (the summary's figures)."""

    k: int
    ticks: int = 0
    sim_time: float = 0.0
    peak_force_sq: np.ndarray = field(default=None)  # type: ignore[assignment]  # peak |F_o|² per sphere
    min_object_distance: float = float("inf")
    peak_contact_force: float = 0.0
    max_ee_deviation: float = 0.0
    max_joint_deviation: float = 0.0

    def __post_init__(self) -> None:
        if self.peak_force_sq is None:
            self.peak_force_sq = np.zeros(self.k)

    @property
    def peak_force(self) -> np.ndarray:
        """Peak |F_o| per sphere [N]."""
        return np.sqrt(self.peak_force_sq)


def _acc_field(i: int, doc: str) -> property:
    def get(self) -> float:
        return float(self._acc[i])

    def put(self, value: float) -> None:
        self._acc[i] = value

    return property(get, put, doc=doc)


class _AccumulatedStats(RunStats):
    """:class:`RunStats` whose per-tick maxima live in one float array (``_acc``, the layout of
    :func:`ncic.kernel_loop.stats_state`), updated by the compiled record stage or through
    these properties."""

    min_object_distance = _acc_field(0, "min over ticks and spheres of (distance + radius) [m]")
    max_ee_deviation = _acc_field(1, "max |X − X_d| [m]")
    max_joint_deviation = _acc_field(2, "max over joints of |θ − θ_d| [rad]")

    def __init__(self, k: int, acc: np.ndarray) -> None:
        object.__setattr__(self, "_acc", acc)
        super().__init__(k)

    @property
    def peak_force_sq(self) -> np.ndarray:  # type: ignore[override]
        """Peak |F_o|² per sphere (a view of the accumulator)."""
        return self._acc[3:3 + self.k]

    @peak_force_sq.setter
    def peak_force_sq(self, value) -> None:
        if value is not None:
            self._acc[3:3 + self.k] = value


@dataclass
class TickState:
    """Carried from one tick to the next."""

    last_valid_stamp: float | None = None
    last_valid_reading: ObjectReading | None = None
    prev_dq: np.ndarray | None = None
    regularised: bool = False
    objects: ObjectReading | None = None  # the reading the law saw last (for /scene)


@dataclass
class TickFrame:
    """One tick's data, for the hooks (valid during the hook call only)."""

    k: int
    t: float
    state: JointState
    objects: ObjectReading
    q: np.ndarray
    dq: np.ndarray
    fade: float = 1.0
    cmd: TorqueCommand | None = None
    tau: np.ndarray | None = None
    #: the controller computed a new torque this tick (False: multi-rate hold)
    recomputed: bool = True
    #: the controller whose ``out`` :attr:`out` is (set by the control stage)
    ctrl: Any = None
    _out: Any = None

    @property
    def out(self) -> Any:
        """The controller's :class:`ncic.controller.TickOutput` of this tick, built on first
        access (the tick itself does not need it: its record stage reads the row views)."""
        o = self._out
        if o is None and self.ctrl is not None:
            o = self._out = self.ctrl.out
        return o

    @out.setter
    def out(self, value: Any) -> None:
        self._out = value


class _Timing:
    """Stand-in for the loop's last-tick timing when no loop runs the pipeline."""

    last_period_s = 0.0
    last_compute_s = 0.0
    last_overrun = False


class TickPipeline:
    """The control tick of one run (see the module docstring).

    ``closed_loop``: the ideal mode's :class:`ncic.closed_loop.ClosedLoopSim` (``None``: the
    torque is written to the backend). A recorder is attached with :meth:`attach_recorder`.
    ``on_compute(frame)`` runs after the safety stage, before the write; ``on_tick(frame)``
    after the record stage (normal ticks only, not the safe-stop ones).
    """

    #: bind the lean tick where it applies (False: every tick takes the stages; the lean tick's
    #: equality test runs both)
    lean_allowed = True

    def __init__(self, ctrl: Controller, safety: SafetyLayer, stop: SafeStop, backend: Backend | None = None, *,
                 period: float, closed_loop=None, flight: FlightRecorder | None = None,
                 status: RunStatus | None = None, decimate: int = 1, scene_every: int = 1,
                 max_ticks: int | None = None, safe_stop_s: float = 0.0,
                 on_compute: Callable[[TickFrame], None] | None = None,
                 on_tick: Callable[[TickFrame], None] | None = None,
                 on_read: Callable[[float], None] | None = None, source=None) -> None:
        self.ctrl, self.safety, self.stop, self.backend = ctrl, safety, stop, backend
        #: the object source (:mod:`hal.objects`); ``None``: the backend's own ``read_objects``
        self.source = source
        self.period = period
        self.closed_loop = closed_loop
        m = ctrl.m
        self.m = m
        self.flight = flight if flight is not None else FlightRecorder(200, {"q": m, "dq": m, "tau": m})
        self.status = status if status is not None else RunStatus()
        self.names = list(ctrl.sphere_names)
        self.k = len(self.names)
        self.radii = np.asarray(ctrl.spheres.radius, dtype=float)
        #: the run statistics, their per-tick maxima in one array that the compiled record stage
        #: updates (ncic.kernel_loop.tick_stats)
        self._sacc = stats_state(self.radii)
        self._sacc_addr = self._sacc.__array_interface__["data"][0]
        self.stats = _AccumulatedStats(self.k, self._sacc)
        self.state = TickState()
        self.decimate = max(1, int(decimate))
        self.scene_every = max(1, int(scene_every))
        self.max_ticks = max_ticks
        self.safe_stop_s = safe_stop_s
        self.on_compute, self.on_tick, self.on_read = on_compute, on_tick, on_read
        #: ``on_tick_lean(t, ctrl, q, dq, object positions)``: what ``on_tick`` does, for a tick that
        #: built no frame (the lean tick: :mod:`ncic.sim_tick`; the arrays valid during the call);
        #: None with an ``on_tick``: every tick builds its frame
        self.on_tick_lean: Callable[..., None] | None = None
        #: the lean tick of a simulated ideal-mode run (:class:`ncic.sim_tick.LeanSimTick`), bound
        #: by :meth:`start` when it applies
        self._lean = None
        self.timing = _Timing()
        self._ddq_check = safety.limits.ddq_max is not None
        self._fade = safety._fade  # = safety.object_fade, one call less per tick
        self._zero = np.zeros(m)
        self._shape = (m,)
        self._fused, self._faddr = False, None
        self._enable_fused()
        #: the whole tick in one compiled call (ncic.kernel_loop), bound by :meth:`start` (or
        #: here, for a controller already started)
        self._loop = None
        if ctrl.layout is not None:
            self._bind_loop(ctrl.layout.p)
        self.rec = None
        self._poses = None  # the /tf frames (ncic.frames.BodyPoses), bound at the first scene
        self._scene_in_writer = False  # the recorder's writer derives /scene from the rows
        self._h: dict[str, int] = {}
        self._row = self._views = None

    # --- set-up -------------------------------------------------------------------------
    def attach_recorder(self, rec, n_objects: int) -> None:
        """Register the per-tick row layout (one ``push_tick`` per recorded tick; ``n_objects``
        object points) and the topics with their own push path (``/tf``, ``/scene``)."""
        from ncic.record import TOPIC_SCHEMAS

        self.rec = rec
        n_obj = int(n_objects)
        layout = self.ctrl.layout  # the compiled tick writes its fields into ctrl.row (ncic.kernel)
        if layout is None or layout.p != n_obj:
            raise RuntimeError("attach_recorder: start the pipeline first (the controller's row has the layout)")
        # /objects names its source (the row layout is the same)
        kind = getattr(self.source, "kind", "")
        if kind == "simulated" and self.backend is not None:  # the backend's objects: simulated or replayed
            kind = self.backend.objects_origin
        layout = layout.with_source(kind)
        # /scene from the rows in the writer process (ncic.record.Recorder, scene_every rows:
        # the ticks k with k % decimate == 0 and k % scene_every == 0 are every (lcm / decimate)-th
        # row); with a live stream attached (its fan-out) the control process builds it, the
        # stream needs the same message at the same tick
        from ncic.record import Recorder

        self._scene_in_writer = isinstance(rec, Recorder)
        if self._scene_in_writer:
            rec.add_tick_layout(layout, self.names, self.radii,
                                scene_every=math.lcm(self.decimate, self.scene_every) // self.decimate)
        else:
            rec.add_tick_layout(layout, self.names, self.radii)
        self._layout = layout
        self._row = self.ctrl.row
        self._views = layout.views(self._row)
        self._h = {t: rec.add_topic(t, TOPIC_SCHEMAS[t]) for t in (("/tf",) if self._scene_in_writer else
                                                                    ("/tf", "/scene"))}
        self._bind_poses()  # (loads its compiled kernel now, not in the loop's first /tf)
        if self._lean is not None:
            self._lean.attach_recorder(rec, layout, self._row)

    def _bind_poses(self):
        """The ``/tf`` frames of the tick's model pass (:class:`ncic.frames.BodyPoses`)."""
        from ncic.frames import BodyPoses

        ctrl = self.ctrl
        self._poses = BodyPoses(ctrl.model.model, ctrl._tk.addr[5])
        return self._poses

    def start(self, first: JointState, objects: ObjectReading, object_dt: float | None = None) -> None:
        """Bumpless start of the controller (``object_dt``: the object sample period, the
        camera's frame period) and of the safety layer's rate limiter."""
        self.ctrl.start(first, objects, object_dt=object_dt)
        self.safety.reset(first.tau)
        self._bind_loop(int(objects.positions.shape[0]))
        self._lean = None
        if self.closed_loop is not None:
            tau_max = self.safety.limits.tau_max
            self.closed_loop.reset(self._zero if first.tau is None else np.clip(first.tau, -tau_max, tau_max))
            if self.lean_allowed:
                from ncic.sim_tick import LeanSimTick

                self._lean = LeanSimTick.bind(self, self.backend, self.source)

    def _enable_fused(self) -> None:
        """On the stage-by-stage path the controller's step runs the safety filter compiled, right
        after its kernel (:func:`ncic.kernel.safety_filter_addr`, no numpy filter call) when the
        layer is the compiled one of the controller's m joints; the tick kernel is loaded (or,
        once, compiled) here, not in the first tick. (No third compiled entry that links the law
        and the filter: numba re-optimises everything an entry links, ≈ 2 s of a cold compile.)"""
        from ncic.kernel import compile_tick

        s = self.safety
        self._fused = type(s) is SafetyLayer and s.m == self.m and isinstance(self.ctrl, Controller)
        if self._fused:
            compile_tick()
            self._faddr = s.kernel_filter

    def _bind_loop(self, n_objects: int) -> None:
        """The compiled whole tick (:func:`ncic.kernel_loop.tick_loop`: check, fade, estimators,
        law, filter) when the safety layer and the controller are the compiled ones."""
        self._loop = self._loop_step = None
        ctrl = self.ctrl
        if not self._fused or type(ctrl) is not Controller:
            return
        self._loop = LoopKernel(self.m, self.safety, self._fade, ctrl._joint_est, n_objects, ctrl._tk.iaddr)
        self._loop_step = ctrl.loop_step(self._loop, self._shape)
        self._loop_starts = ctrl.starts

    # --- stages -------------------------------------------------------------------------
    def read(self, k: int | None = None) -> TickFrame:
        backend = self.backend
        state = backend.read()
        t = state.t
        src = self.source
        if src is None:
            objects = backend.read_objects()
        else:
            objects = src.read(t)
            for kind, msg, data in src.pop_events():  # a stale or dead sensor: on /events; the fade acts
                reporter.fault(msg)
                if self.rec is not None:
                    self.rec.event(t, kind, msg, data)
        if self.on_read is not None:
            self.on_read(t)
        return self.frame(self.stats.ticks if k is None else k, state, objects)

    def frame(self, k: int, state: JointState, objects: ObjectReading) -> TickFrame:
        """The frame of tick ``k`` from what was read."""
        q = np.asarray(state.q, dtype=float)
        dq = self._zero if state.dq is None else np.asarray(state.dq, dtype=float)
        return TickFrame(k, state.t, state, objects, q, dq)

    def estimate(self, frame: TickFrame) -> None:
        """Camera dropout (no point valid): hold the last valid frame, its points at rest, so
        that the virtual forces fade out over ``safety.fade_s`` (ObjectFade) instead of jumping
        to zero; the fade factor reaches 0 ``object_timeout_s + fade_s`` after it."""
        objects, tick_state = frame.objects, self.state
        if np.count_nonzero(objects.valid):  # (= valid.any(), a quarter of its call overhead)
            tick_state.last_valid_stamp = objects.stamp
            tick_state.last_valid_reading = objects
        else:
            held = tick_state.last_valid_reading
            if held is not None and held.positions.shape == objects.positions.shape:
                z = np.zeros_like(held.positions)
                objects = ObjectReading(held.stamp, held.positions, held.valid,
                                        None if held.velocities is None else z,
                                        None if held.accelerations is None else z, objects.planes)
        frame.objects = objects
        frame.fade = self._fade(frame.t, tick_state.last_valid_stamp) if objects.positions.shape[0] else 1.0

    def control(self, frame: TickFrame) -> None:
        ctrl = self.ctrl
        frame.cmd = ctrl.step(frame.state, frame.objects, frame.fade)
        frame.ctrl = ctrl  # fr.out: ctrl.out, built only when read (hooks, the record stage)
        frame.recomputed = ctrl.recomputed

    def safety_stage(self, frame: TickFrame) -> None:
        frame.tau = self.safety.filter_torque(frame.cmd.tau, frame.q, frame.dq, frame.t).copy()

    def write(self, frame: TickFrame) -> None:
        closed_loop = self.closed_loop
        if closed_loop is None:
            self.backend.write(TorqueCommand(frame.tau))
            return
        self.backend.check_writable()
        s = self.safety
        closed_loop.step(self.ctrl.affine, frame.tau, s.saturated | s.rate_limited, frame.fade, self.period)

    def record(self, frame: TickFrame) -> None:
        tick_state, stats = self.state, self.stats
        self.flight.push(frame.t, q=frame.q, dq=frame.dq, tau=frame.tau)
        tick_state.prev_dq = frame.dq
        tick_state.objects = frame.objects
        ctrl = self.ctrl
        if self._loop is not None:  # the statistics in one compiled call
            tick_stats(frame.q, ctrl._tk.iaddr, self._sacc_addr)
            reg = bool(ctrl.row[ctrl._reg_off] != 0.0)
        else:
            reg = self._record_stats(frame, stats)
        contact_force = self.backend.contact_force()  # simulators: the true environment force; else the force sensor
        contact = contact_force if contact_force is not None else np.asarray(frame.state.f_ext, dtype=float)
        if contact_force is not None:
            stats.peak_contact_force = max(stats.peak_contact_force, math.sqrt(float(contact_force @ contact_force)))
        rec = self.rec
        if rec is not None:
            if reg != tick_state.regularised:
                self._singularity_event(frame.t, reg)
            if frame.k % self.decimate == 0:
                self._push_row(frame, contact)
                if frame.k % self.scene_every == 0:
                    self._record_scene(frame.t, frame.out)
        tick_state.regularised = reg

    def _record_stats(self, frame: TickFrame, stats: RunStats) -> bool:
        """The run statistics of one tick from the controller's output (numpy); returns whether
        the operational-space inverse was regularised."""
        out, k = frame.out, self.k
        # (ndarray methods and math on floats: the numpy module functions cost a wrapper each)
        if k:
            forces = out.forces3
            # |F|² per sphere, the square root at the end
            np.maximum(stats.peak_force_sq, np.einsum("ij,ij->i", forces, forces), out=stats.peak_force_sq)
            dmin = float((out.distance + self.radii).min())
            if dmin < stats.min_object_distance:
                stats.min_object_distance = dmin
        d = out.X3 - out.Xd3
        stats.max_ee_deviation = max(stats.max_ee_deviation, math.sqrt(float(d @ d)))
        stats.max_joint_deviation = max(stats.max_joint_deviation,
                                        float(abs(frame.q - self.ctrl.ref.theta_d).max()))
        return bool(out.regularised)

    def _singularity_event(self, t: float, entered: bool) -> None:
        """One ``/events`` entry per entry into / exit from the near-singular region, where the
        manipulability w = √det(J Jᵀ) is below ``safety.manipulability_min`` and the operational
        space is regularised (:func:`ncic.impedance.operational_space`)."""
        ctrl = self.ctrl
        w, w_min = ctrl.manipulability, ctrl.manipulability_min
        data = {"w": w, "manipulability_min": w_min}
        if entered:
            self.rec.event(t, "singularity", f"near a singularity (manipulability {w:.3g} < {w_min:.3g}): "
                                             "operational-space inertia regularised", data)
        else:
            self.rec.event(t, "singularity_left", f"left the near-singular region (manipulability {w:.3g} "
                                                  f">= {w_min:.3g}): exact operational space", data)

    def _push_row(self, frame: TickFrame, contact: np.ndarray) -> None:
        """The row's fields the law does not write (the kernel wrote its own on the control tick):
        the measured state, the applied (post-safety) torque, the objects (and their source's
        frame latency), the contact force and the loop's timing; ``t`` is this tick's (a
        multi-rate hold tick logs the held values)."""
        v, timing, o = self._views, self.timing, frame.objects
        v["t"][0] = frame.t
        v["q"][:] = frame.q
        v["dq"][:] = frame.dq
        v["tau"][:] = frame.tau
        v["saturated"][:] = self.safety.saturated
        if v["obj_pos"].shape == o.positions.shape:
            v["obj_pos"][:] = o.positions
            v["obj_valid"][:] = o.valid
        v["obj_stamp"][0] = o.stamp
        # the latency of the frame read on this tick (NaN: none yet, or no object source)
        v["obj_latency"][0] = getattr(self.source, "latency_s", math.nan)
        v["contact"][:] = contact
        v["period"][0] = timing.last_period_s
        v["compute"][0] = timing.last_compute_s
        v["overrun"][0] = timing.last_overrun
        self.rec.push_tick(self._row)

    def _record_scene(self, t: float, out) -> None:
        from ncic.record import frame_transforms, scene_update

        ctrl, k, names, rec = self.ctrl, self.k, self.names, self.rec
        poses = self._poses
        if poses is None or poses.aomi != ctrl._tk.addr[5]:  # (a restarted controller's model pass)
            poses = self._bind_poses()
        rec.push(self._h["/tf"], t, frame_transforms(t, poses()))
        if self._scene_in_writer:  # (the writer derives /scene from this tick's row)
            return
        spheres = [(names[i], out.centres3[i], float(self.radii[i]), bool(out.active[i])) for i in range(k)]
        o = self.state.objects
        objs = [p for p, ok in zip(o.positions, o.valid) if ok]
        forces = [(out.centres3[i], out.forces3[i]) for i in range(k) if out.active[i]]  # 1 cm per N
        rec.push(self._h["/scene"], t, scene_update(t, spheres, objs, forces))

    # --- faults and the safe stop --------------------------------------------------------
    def begin_stop(self, t: float, reason: str) -> None:
        self.stop.trigger(t, reason)

    def fault(self, t: float, kind: str, reason: str) -> None:
        """Start the safe stop after a fault: recorded on /events with the flight recorder."""
        status = self.status
        if self.stop.triggered and status.fault:
            return
        status.fault = f"{kind}: {reason}"
        status.stop_reason = "safe stop after fault"
        self.begin_stop(t, reason)
        if self.rec is not None:
            self.rec.event(t, "fault", f"{kind}: {reason}", {"kind": kind, "flight_recorder": self.flight.dump()})
        reporter.fault(f"FAULT ({kind}) at t={t:.4f} s: {reason} — safe stop")

    def _stopping_tick(self, frame: TickFrame) -> bool:
        """Safe stop: zero task torque, joint damping only; then disable the drives."""
        t, q, dq = frame.t, frame.q, frame.dq
        tau = self.stop.torque(dq).copy()
        self.backend.write(TorqueCommand(tau))
        self.flight.push(t, q=q, dq=dq, tau=tau)
        if self.rec is not None and frame.k % self.decimate == 0:
            prev_dq = self.state.prev_dq
            v, timing = self._views, self.timing
            v["t"][0] = t
            v["q"][:] = q
            v["dq"][:] = dq
            v["qdd"][:] = (dq - prev_dq) / self.period if prev_dq is not None else 0.0
            v["tau"][:] = tau
            v["saturated"][:] = np.abs(tau) >= self.safety.limits.tau_max
            v["period"][0] = timing.last_period_s
            v["compute"][0] = timing.last_compute_s
            v["overrun"][0] = timing.last_overrun
            self.rec.push_tick(self._row)
        self.state.prev_dq = dq
        self.stats.ticks += 1
        self.stats.sim_time = t + self.period
        if self.stop.done(t):
            self.backend.deactivate()
            if self.rec is not None:
                self.rec.event(t, "disabled", f"safe stop complete after {self.safe_stop_s:g} s: "
                                              "drives disabled", {"reason": self.stop.reason})
            return False
        return True

    # --- without I/O --------------------------------------------------------------------
    def compute(self, frame: TickFrame) -> bool:
        """check → estimate → control → safety on a read frame; False after a fault (the safe
        stop has begun; :meth:`fault` reported it)."""
        dq, ctrl = frame.dq, self.ctrl
        loop_kernel = self._loop
        if loop_kernel is not None and self._loop_starts != ctrl.starts:  # the controller was restarted
            self._bind_loop(ctrl.layout.p)
            loop_kernel = self._loop
        if loop_kernel is None:
            return self._compute(frame)
        # the compiled whole tick (Controller.loop_step: it declines, with None, what it cannot run)
        o = frame.objects
        r = self._loop_step(frame.state, o, frame.q, dq, self._ddq_check and ctrl._out_fresh)
        if r is not None and r >= 0:
            tick_state = self.state
            frame.fade = ctrl.fade
            frame.cmd = ctrl._held
            frame.ctrl = ctrl
            frame.tau = loop_kernel.tau_slots[r]  # (valid for N_SLOTS - 1 ticks; TickFrame: during the hooks)
            tick_state.last_valid_stamp = o.stamp  # (the kernel ran: a point was valid, or there are none)
            tick_state.last_valid_reading = o
            return True
        return self.loop_result(frame, r)

    def loop_result(self, frame: TickFrame, r: int | None) -> bool:
        """The rest of :meth:`compute` after a compiled tick that did not complete (``r``: an
        ``R_*`` code of :meth:`ncic.controller.Controller.loop_step`, or None: it did not run)."""
        ctrl, loop_kernel, q, dq = self.ctrl, self._loop, frame.q, frame.dq
        if r == R_LAW:
            self.fault(frame.t, "law", "control law failed: control law: M or J M^-1 J^T is not positive definite")
            return False
        if r == R_FILTER:  # the numpy filter names the fault
            o = frame.objects
            self.state.last_valid_stamp = o.stamp
            self.state.last_valid_reading = o
            frame.fade = ctrl.fade
            frame.cmd = cmd = ctrl._held
            frame.ctrl = ctrl
            try:
                frame.tau = self.safety.filter_torque(cmd.tau, q, dq, frame.t).copy()
            except FaultError as e:
                self.fault(frame.t, e.fault.kind, e.fault.reason)
                return False
            return True
        # nothing advanced (a state fault, a camera dropout, a held tick, ...): the numpy path,
        # with the fade's state
        loop_kernel.fade_to_python()
        try:
            return self._compute(frame)
        finally:
            loop_kernel.fade_from_python()

    def _compute(self, frame: TickFrame) -> bool:
        """:meth:`compute` on the numpy path (stage by stage)."""
        t, q, dq, safety, ctrl = frame.t, frame.q, frame.dq, self.safety, self.ctrl
        # safety.ddq_max (off by default): the controller's latest joint acceleration, one tick old
        ddq = None
        if self._ddq_check:
            out = ctrl.out
            ddq = out.qdd if out is not None else None
        f = safety.check_state(q, dq, ddq, t)
        if f is not None:
            self.fault(t, f.kind, f.reason)
            return False
        self.estimate(frame)
        try:  # = self.control(fr); self.safety_stage(fr), with the filter inside the kernel's call
            # (the compiled call's types: a contiguous float64 dq of the m joints, else the two calls)
            # and Controller's own step (not one a test or tool replaced)
            step = ctrl.step
            if (self._fused and dq.shape == self._shape and dq.dtype is _F64 and dq.strides == _C1
                    and getattr(step, "__func__", None) is OWN_STEP):
                frame.cmd = cmd = step(frame.state, frame.objects, frame.fade, filter_dq=dq, filter_addr=self._faddr)
            else:
                frame.cmd = cmd = step(frame.state, frame.objects, frame.fade)
                ctrl.filtered = False
            frame.ctrl = ctrl
            frame.recomputed = ctrl.recomputed
            if ctrl.filtered:  # = safety.filter_torque(cmd.tau, q, dq, t), already done
                frame.tau = safety._out.copy()
            else:
                frame.tau = safety.filter_torque(cmd.tau, q, dq, t).copy()
        except FaultError as e:
            self.fault(t, e.fault.kind, e.fault.reason)
            return False
        except (np.linalg.LinAlgError, FloatingPointError, ValueError) as e:
            self.fault(t, "law", f"control law failed: {e}")
            return False
        return True

    # --- one tick -----------------------------------------------------------------------
    def tick(self, loop_tick=None) -> bool:
        """read → estimate → control → safety → write → record; False: the run is over.

        ``loop_tick``: the loop's :class:`ncic.loop.Tick` (its ``k`` phases the decimation).
        A simulated ideal-mode run takes the lean tick (:mod:`ncic.sim_tick`: the same stages in
        one or two compiled calls) on every tick it can."""
        lean = self._lean
        if lean is not None:
            r = lean.tick(loop_tick)
            if r is not None:
                return r
        return self.after_read(self.read(None if loop_tick is None else loop_tick.k))

    def after_read(self, frame: TickFrame) -> bool:
        """The tick after its read stage: a pending stop request starts the safe stop, then
        compute and :meth:`finish_tick`."""
        status, stop = self.status, self.stop
        if status.signals and not stop.triggered:
            self.begin_stop(frame.t, status.stop_reason)
            reporter.fault(f"{status.stop_reason} at t={frame.t:.4f} s — safe stop")
            if self.rec is not None:
                self.rec.event(frame.t, "stop", status.stop_reason)
        return self.finish_tick(frame, not stop.triggered and self.compute(frame))

    def finish_tick(self, frame: TickFrame, ok: bool) -> bool:
        """The tick after its compute stage (``ok``: False after a fault or in the safe stop):
        the safe stop's tick, or on_compute → write → record → on_tick."""
        if not ok:
            return self._stopping_tick(frame)
        if self.on_compute is not None:
            self.on_compute(frame)
        self.write(frame)
        self.record(frame)
        if self.on_tick is not None:
            self.on_tick(frame)
        stats = self.stats
        stats.ticks += 1
        stats.sim_time = frame.t + self.period
        return self.max_ticks is None or stats.ticks < self.max_ticks
