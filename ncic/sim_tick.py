"""The lean tick of a simulated ideal-mode run: the pipeline's tick in one or two compiled calls.

A tick of :class:`ncic.tick.TickPipeline` in the ``ideal`` mode on the sim backend reads the
plant's exact state and the world's exact objects, runs the compiled law
(:func:`ncic.kernel_loop.tick_loop`), steps the closed-loop simulator
(:mod:`ncic.sim_kernel`) and records. Each stage is cheap compiled arithmetic, but the Python
between them (a JointState and a TickFrame per tick, the stages' calls, copies, the flight
recorder's dict of fields) cost several times the law itself. :class:`LeanSimTick` runs the
same tick, in the same order and with the same arithmetic, as

    Pinocchio (2 calls) → cl_tick (the world's objects, law, filter, stage 0, [record]) →
    [RK4: 3 × (Pinocchio, cl_law_stage: objects, policy law, stage), then cl_record] →
    a few attribute updates

and hands every tick that is not the common case back to the pipeline before anything
advanced (:meth:`ncic.tick.TickPipeline.after_read`): a stop request or a safe stop, a
state-check failure or a camera dropout, a held multi-rate tick, a backend that is not active.
A law failure or a refused torque after the law has run continues on the pipeline's own path
from there (:meth:`ncic.tick.TickPipeline.loop_result`, then ``finish_tick``).
``tests/test_sim_tick.py`` holds lean runs equal to the pipeline's, bit for bit.

It applies (:meth:`LeanSimTick.bind`) when the run is the sim backend with an ideal camera in
ideal mode with the compiled closed-loop stages, one sub-step, the plant's exact state, no joint
estimator and no object estimator outside the kernel, one control tick per loop period, no
``on_compute`` hook and a flight recorder of (θ, θ̇, τ).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from hal.base import JointState, Lifecycle
from ncic.controller import OWN_STEP, Controller
from ncic.kernel import address
from ncic.kernel_loop import S_ALL as _S_ALL
from ncic.kernel_loop import S_DDQ as _S_DDQ

_S_ALL_DDQ = _S_ALL | _S_DDQ  # (the stage bits of a tick that also checks the joint acceleration)

_cat = pin.computeAllTerms
_jjtv = pin.computeJointJacobiansTimeVariation
_C = (0.0, 0.5, 0.5, 1.0)  # RK4's stage times
_ACTIVE = Lifecycle.ACTIVE


class LeanSimTick:
    """The lean tick of one pipeline (module docstring); ``tick(loop_tick)`` returns the
    pipeline's continue flag, or None when the pipeline must run this tick itself (nothing
    advanced)."""

    def __init__(self, pipe, sim, backend, source) -> None:
        from ncic import sim_kernel as sk

        self.pipe, self.cl, self.backend = pipe, sim, backend
        ctrl = pipe.ctrl
        self.ctrl = ctrl
        self.tk, self.pk = ctrl._tk, ctrl._pk
        self.lk = pipe._loop
        self._fade_state, self._fade_out = self.lk.fade_state, self.lk.FADE_OUT
        packed = sim._ck
        self.ck = packed
        w = sim.world
        self.plant = w.plant
        self.objects_at = w.objects_at
        self.dt = sim.dt
        packed.X[-1] = sim.dt  # (the step's dt, read by the stages; cl_begin writes the same)
        packed.views["prev"][:] = sim._prev  # (the compiled record stage keeps the previous command there)
        sim._prev = packed.views["prev"]
        self.rk4 = sim._integ == sk.RK4
        self.ab2 = sim._integ == sk.AB2
        # the law's M and nle are the plant's (no model error): no plant model pass; else the
        # plant's own computeAllTerms before each stage (sim._shared_tick is the same here: no
        # joint estimator)
        self.plant_cat = not sim._shared
        self.ms_policy = sk.MS_PLANT if self.plant_cat else sk.MS_POLICY
        self.pmodel, self.pdata = w.dynamics.model, w.dynamics.data
        self.qs, self.vs = packed.q_stage, packed.v_stage
        m = ctrl.m
        self.f3 = np.zeros(3)
        self.prev_dq = np.zeros(m)
        self._plant_ring = np.zeros((3, 4, m))
        self._plant_rows = [tuple(self._plant_ring[i]) for i in range(3)]
        self.latency = np.array([float(getattr(source, "latency_s", np.nan))])
        flight = pipe.flight
        self.flight = flight
        self.fl_n = flight.n_ticks
        self.Z = z = np.zeros(sk.Z_SIZE, dtype=np.int64)
        z[sk.Z_I], z[sk.Z_L], z[sk.Z_S], z[sk.Z_PI] = self.tk.iaddr, self.lk.laddr, packed.saddr, self.pk.iaddr
        z[sk.Z_F3] = address(self.f3)
        z[sk.Z_MS0] = sk.MS_PLANT if self.plant_cat else sk.MS_TICK
        z[sk.Z_SACC] = pipe._sacc_addr
        z[sk.Z_FT], z[sk.Z_FQ] = address(flight._t), address(flight._data["q"])
        z[sk.Z_FDQ], z[sk.Z_FTAU] = address(flight._data["dq"]), address(flight._data["tau"])
        z[sk.Z_PDQ] = address(self.prev_dq)
        z[sk.Z_LAT] = address(self.latency)
        z[sk.Z_PLANT] = address(self._plant_ring)
        z[sk.Z_P] = -1
        # the world's motions (the sim backend's camera's table) and the lean tick's own object
        # buffers: the tick's (pos, vel, acc) and the integrator stage's, then their valid masks
        obs = backend._observe
        n = obs.n
        self._obj = np.zeros((2, 3, n, 3))
        self._tick_positions = self._obj[0, 0]  # (the tick's object positions, for on_tick_lean)
        self._valid = np.zeros((2, n), dtype=bool)
        z[sk.Z_MT], z[sk.Z_NOBJ] = address(obs.table), n
        z[sk.Z_WP], z[sk.Z_NWP] = address(obs.waypoints), obs.waypoints.shape[0]
        z[sk.Z_OBJ], z[sk.Z_VAL] = address(self._obj), address(self._valid)
        #: the model passes need no reference function and no planes: two Pinocchio calls
        self.bare_pass = self.tk.traj_kind != 2 and not obs.planes
        self._t_last: float | None = None  # the last lean tick's time (its reading not built yet)
        self.zaddr = address(z)
        self.rec = None
        self._row = None
        #: ticks the lean path completed
        self.count = 0
        self._keep = (ctrl, packed, self.lk, obs)  # (what Z points into)
        sk.compile_lean()
        self._cl_tick, self._cl_law_stage, self._cl_record = sk.cl_tick, sk.cl_law_stage, sk.cl_record
        self._E_BASE, self._E_LAW, self._E_NONFINITE = sk.E_BASE, sk.E_LAW, sk.E_NONFINITE
        self._Z_RARR, self._Z_RFULL = sk.Z_RARR, sk.Z_RFULL
        self._ring_hdr = None

    @staticmethod
    def bind(pipe, backend, source) -> LeanSimTick | None:
        """The lean tick for ``pipe`` if it applies (module docstring), else None."""
        from hal.objects.simulated import SimulatedSource
        from hal.sim.backend import SimBackend

        sim = pipe.closed_loop
        ctrl = pipe.ctrl
        if (sim is None or type(backend) is not SimBackend or pipe._loop is None or type(ctrl) is not Controller
                or pipe.on_compute is not None or (pipe.on_tick is not None and pipe.on_tick_lean is None)):
            return None
        if source is not None and type(source) is not SimulatedSource:
            return None
        if not sim._ck_tried:
            sim._bind_compiled()
        w = sim.world
        flight = pipe.flight
        if (sim._ck is None or not w.exact_state or not backend.cfg.camera.ideal or w.plant.substeps != 1
                or ctrl._joint_est is not None or ctrl._oe_outside or w.stepped.__func__ is not SimBackend._stepped
                or abs(ctrl.control_period - pipe.period) > 1e-12 * pipe.period
                or set(flight._data) != {"q", "dq", "tau"}
                or any(buf.shape[1] != ctrl.m for buf in flight._data.values())):
            return None
        return LeanSimTick(pipe, sim, backend, source)

    def attach_recorder(self, rec, layout, row: np.ndarray) -> None:
        """Pack the record row's fields for ``rec`` (the pipeline's :meth:`attach_recorder`)."""
        from ncic import sim_kernel as sk

        z, off = self.Z, layout.offsets
        z[sk.Z_ROW] = address(row)
        for field, name in ((sk.Z_OT, "t"), (sk.Z_OQ, "q"), (sk.Z_ODQ, "dq"), (sk.Z_OTAU, "tau"),
                            (sk.Z_OSAT, "saturated"), (sk.Z_OPOS, "obj_pos"), (sk.Z_OVAL, "obj_valid"),
                            (sk.Z_OSTAMP, "obj_stamp"), (sk.Z_OLAT, "obj_latency"), (sk.Z_OCON, "contact")):
            z[field] = off[name][0]
        z[sk.Z_P] = layout.p
        self.rec, self._row = rec, row
        from ncic.record import Recorder

        rows = getattr(rec, "_rows", None)  # (Recorder in process or thread mode: its row ring)
        if isinstance(rec, Recorder) and rows is not None and rows.width == row.size:
            z[sk.Z_RHDR], z[sk.Z_RARR] = rows.addresses()
            z[sk.Z_RSLOTS], z[sk.Z_RWIDTH] = rows.slots, rows.width
            self._ring_hdr = rows.hdr
        else:
            self._ring_hdr = None
        o = off["period"][0]  # /loop's period, compute, overrun: consecutive fields of the row
        assert off["compute"][0] == o + 1 and off["overrun"][0] == o + 2
        z[sk.Z_OLOOP] = o

    # --- one tick ----------------------------------------------------------------------
    def tick(self, loop_tick) -> bool | None:
        pipe, ctrl, backend = self.pipe, self.ctrl, self.backend
        kern = self.tk
        if (pipe.status.signals or pipe.stop.triggered or backend.estop_reason is not None
                or backend.lifecycle is not _ACTIVE or pipe._loop is not self.lk or ctrl._tk is not kern
                or type(ctrl).step is not OWN_STEP or "step" in ctrl.__dict__ or ctrl.row is not kern.row):
            return self._sync()
        plant = self.plant
        t = plant.t
        if t + 1e-12 < ctrl._next_control and ctrl._held is not None:
            return self._sync()  # (a multi-rate hold: not with one control tick per period, but safe)
        q, v = plant.q, plant.v
        k = pipe.stats.ticks if loop_tick is None else loop_tick.k
        if pipe.on_read is not None:  # (the read stage's hook: the watchdog, the recorder's health)
            pipe.on_read(t)
            if pipe.status.signals:  # a stop request came with it: the pipeline starts the safe stop
                return self._handoff(None, k, t, q, v)
        if self.bare_pass:
            _cat(kern.model, kern.data, q, v)
            _jjtv(kern.model, kern.data, q, v)
        else:
            ctrl._model_pass(kern, t, q, v, self.objects_at(t))
        if self.plant_cat:
            _cat(self.pmodel, self.pdata, q, v)
        rec = self.rec
        push = rec is not None and k % pipe.decimate == 0
        flight = self.flight
        flight_row = flight._count % self.fl_n
        use_prev = self.ab2 and self.cl.ab2_continues(t, self.dt)
        period = compute = overrun = 0.0
        if push:  # the row's /loop fields: the loop's timing of the last tick (known before this one)
            timing = pipe.timing
            period, compute = timing.last_period_s, timing.last_compute_s
            overrun = 1.0 if timing.last_overrun else 0.0
            if self._ring_hdr is not None and rec._closed:  # (Recorder.push_tick: nothing after close)
                self.Z[self._Z_RARR] = 0
                self._ring_hdr = None
        plant_slot = self.count % 3  # the plant-state ring's slot for this step's end
        stage = _S_ALL_DDQ if pipe._ddq_check and ctrl._out_fresh else _S_ALL
        j = self._cl_tick(t, q, v, ctrl.manipulability_min, stage, use_prev, push, flight_row, plant_slot, period,
                          compute, overrun, self.zaddr)
        if j < 0:
            if j <= -self._E_BASE:
                self._stage_failed(-j - self._E_BASE)
            return self._handoff(j, k, t, q, v)
        # the controller's bookkeeping of a control tick (Controller.loop_step)
        kern.slot = j
        ctrl._advance_schedule(t)
        fade = ctrl.fade = self._fade_state[self._fade_out]
        ctrl._controlled(t, j)
        ctrl.filtered = True
        ts_ = pipe.state
        ts_.last_valid_stamp = t  # (its reading: built when a tick needs it, _sync)
        self._t_last = t
        if self.rk4:
            self._rk4_stages(t, fade)
            self._cl_record(t, q, v, push, flight_row, plant_slot, period, compute, overrun, self.zaddr)
        # the plant after the step (ClosedLoopSim._step_compiled)
        # (the step's end state: rows of the plant-state ring the compiled record stage filled, each
        # overwritten three steps later, when no one holds it any more)
        q_end, v_end, a1, tau_applied = self._plant_rows[plant_slot]
        if self.ab2:
            plant._ab2_prev = self.cl._ab2_in_x = (t, v, a1)  # (v: the step's start, which it did not change)
        plant.last_qdd = a1
        plant.q = q_end
        plant.v = v_end
        plant.t = t + self.dt
        backend._tau = tau_applied  # = SimBackend._stepped without a contact surface
        # the record stage (TickPipeline.record); the compiled calls did the arrays
        flight._count += 1
        ts_.prev_dq = self.prev_dq
        reg = bool(ctrl.row[ctrl._reg_off] != 0.0)
        if rec is not None:
            if reg != ts_.regularised:
                pipe._singularity_event(t, reg)
            if push:
                hdr = self._ring_hdr
                if hdr is None:
                    rec.push_tick(self._row)
                elif self.Z[self._Z_RFULL]:  # (Recorder.push_tick's drop: counted, reported)
                    rec._drop(t)
                else:
                    hdr[0] = hdr[0] + 1  # publish the row cl_record copied into the ring
                if k % pipe.scene_every == 0:
                    if pipe._scene_in_writer:  # (/tf only: the writer derives /scene from the row)
                        pipe._record_scene(t, None)
                    else:
                        self._sync()
                        pipe._record_scene(t, ctrl.out)
        ts_.regularised = reg
        if pipe.on_tick_lean is not None:
            pipe.on_tick_lean(t, ctrl, q, v, self._tick_positions)
        stats = pipe.stats
        stats.ticks += 1
        stats.sim_time = t + self.dt
        self.count += 1
        return pipe.max_ticks is None or stats.ticks < pipe.max_ticks

    def _sync(self) -> None:
        """The last lean tick's object reading where the pipeline keeps it (the camera-dropout
        hold, ``/scene``): the world's exact reading at that time, built now. Returns None (the
        pipeline runs the tick that asked)."""
        t = self._t_last
        if t is not None:
            state = self.pipe.state
            state.last_valid_reading = state.objects = self.objects_at(t)
            self._t_last = None

    def _rk4_stages(self, t: float, fade: float) -> None:
        """RK4's stages 1–3 (ClosedLoopSim._step_compiled with the policy at each stage)."""
        ctrl, sim, policy = self.ctrl, self.cl, self.pk
        h, q_stage, v_stage, m_source, zaddr = self.dt, self.qs, self.vs, self.ms_policy, self.zaddr
        law_stage, w_min = self._cl_law_stage, ctrl.manipulability_min
        p_model, p_data = policy.model, policy.data
        bare, plant_cat = self.bare_pass, self.plant_cat
        pcmds = ctrl._pcmds
        for k in (1, 2, 3):
            ts = t + _C[k] * h
            if bare:
                _cat(p_model, p_data, q_stage, v_stage)
                _jjtv(p_model, p_data, q_stage, v_stage)
            else:
                ctrl._model_pass(policy, ts, q_stage, v_stage, sim._objects(ts))
            j = policy.slot + 1
            if j == 8:  # (ncic.kernel.N_SLOTS)
                j = 0
            policy.slot = j
            sim.evaluations += 1
            if plant_cat:
                _cat(self.pmodel, self.pdata, q_stage, v_stage)
            r = law_stage(k, ts, fade, w_min, j, m_source, zaddr)
            if r != 0:
                if r == self._E_LAW:
                    raise np.linalg.LinAlgError("control law: M or J M^-1 J^T is not positive definite")
                self._stage_failed(r)
            pcmds[j].t = ts

    def _stage_failed(self, err: int) -> None:
        """What ClosedLoopSim raises for a failed stage."""
        from hal.base import HalError

        if err == self._E_NONFINITE:
            raise HalError("sim: the law returned a non-finite torque inside the integrator")
        raise np.linalg.LinAlgError("singular matrix (closed-loop solve)")

    def _handoff(self, r: int | None, k: int, t: float, q: np.ndarray, v: np.ndarray) -> bool:
        """A tick the lean path did not complete, after its read. ``r`` None (a stop request) or a
        code after which nothing advanced (the state check failed, a camera dropout): the
        pipeline runs the tick from its read on (:meth:`ncic.tick.TickPipeline.after_read`). The
        law failed, or the filter refused its torque (the law's state advanced): the
        controller's bookkeeping as :meth:`ncic.controller.Controller.loop_step` does it, then the
        pipeline goes on from its compute stage's result (:meth:`ncic.tick.TickPipeline.loop_result`)."""
        from ncic.kernel import H_SLOT
        from ncic.kernel_loop import R_FILTER, R_LAW

        self._sync()
        pipe, backend, ctrl = self.pipe, self.backend, self.ctrl
        # (what SimBackend.read returns for this tick)
        state = JointState(t=t, q=q.copy(), dq=v.copy(), tau=backend._tau.copy(), f_ext=backend._f_contact.copy())
        frame = pipe.frame(k, state, self.objects_at(t))
        if r not in (R_LAW, R_FILTER):
            return pipe.after_read(frame)
        if r == R_FILTER:
            j = int(self.tk.I[H_SLOT])
            self.tk.slot = j
            ctrl._advance_schedule(t)
            ctrl.fade = self.lk.fade_state[self.lk.FADE_OUT]
            ctrl._controlled(t, j)
            ctrl.filtered = False
        return pipe.finish_tick(frame, pipe.loop_result(frame, r))
