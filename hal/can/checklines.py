"""What ``ncic check`` prints for a CAN / serial backend: buses, their load, units, timing, faults.

Per bus the worst-case load at the loop rate (:func:`hal.can.busload.bus_load`); per drive
the measurement and actuation quanta that bound how far a run on these drives can differ
from the ideal simulator (encoder step 1/counts_per_rad / N rad at the joint, torque step
N τ_rated / 1000 for CiA 402; the 16/12-bit fixed-point steps of MIT frames).
"""

from __future__ import annotations

from hal.can import codec
from hal.can.units import JointUnits

#: bytes per axis and cycle of the ODrive ASCII protocol: "c 0 -1.23457\n" + "u 0\n" + "f 0\n" out,
#: "0.123456789 -0.123456789\n" back (typical lengths)
_ODRIVE_TX, _ODRIVE_RX = 13 + 4 + 4, 26


def _drive_line(profile: str, d) -> str:
    u = JointUnits.from_drive(d)
    head = f"    {d.joint}: id {d.node_id}, gear {d.gear_ratio:g}, direction {d.direction:+d}"
    if d.zero_offset:
        head += f", zero {d.zero_offset:g} rad"
    if profile == "cia402":
        dq_step = 1.0 / (u.velocity_counts_per_rad_s * u.gear_ratio)
        return (f"{head}; encoder {u.counts_per_rad:.6g} counts/rad -> {1.0 / (u.counts_per_rad * u.gear_ratio):.3g} "
                f"rad, velocity step {dq_step:.3g} rad/s; torque step {u.torque_step():.3g} N m "
                f"(rated {u.rated_torque:g} N m, int16 range ±{32.767 * u.gear_ratio * u.rated_torque:.4g} N m)")
    if profile == "mit":
        lim = d.mit
        n = d.gear_ratio
        return (f"{head}; position step {codec.quantum(-lim.p_max, lim.p_max, 16) / n:.3g} rad "
                f"(±{lim.p_max / n:g}), velocity step {codec.quantum(-lim.v_max, lim.v_max, 12) / n:.3g} rad/s, "
                f"torque step {codec.quantum(-lim.t_max, lim.t_max, 12) * n:.3g} N m (±{lim.t_max * n:g})")
    return f"{head}; feedback in turns (9 decimals), torque set-point 6 significant digits"


def backend_check_lines(be) -> list[str]:
    """Lines for ``ncic check`` (``be`` is a :class:`hal.can.backend.CanBackend`)."""
    c = be.cfg
    rate = 1.0 / be.period
    n = len(c.drives())
    mode = {"cia402": f", 0x6060 mode {'10 cyclic synchronous torque' if c.mode == 'cst' else '4 profile torque'}",
            "mit": f", pure torque (kp = kd = 0), replies on id 0x{c.master_id:X}", "odrive": ", torque control"}
    L = [f"  kind {c.kind or ('serial' if c.profile == 'odrive' else 'can')}, profile {c.profile}{mode[c.profile]}, "
         f"{n} drives, " + ("SIMULATED drives and arm (lockstep time)" if c.simulate else "hardware")]
    for bl, b in zip(be.bus_loads, c.buses):
        phase = f", FD data {(b.data_bitrate or b.bitrate) / 1e6:g} Mbit/s" if b.fd else ""
        L.append(f"  {bl} at {rate:g} Hz")
        L.append(f"    {b.interface}:{b.channel}, {b.bitrate / 1e6:g} Mbit/s{phase}")
        L += [_drive_line(c.profile, d) for d in b.drives]
    for s in c.serial:
        k = len(s.drives)
        bps = s.baudrate / 10.0  # 8N1
        load = max(_ODRIVE_TX, _ODRIVE_RX) * k * rate / bps
        L.append(f"  serial {s.port} at {s.baudrate} baud: {k} axes, ~{_ODRIVE_TX * k} B out / {_ODRIVE_RX * k} B in "
                 f"per cycle = {100 * load:.0f} % of a UART at this rate (USB CDC ignores the baud rate)")
        L += [_drive_line(c.profile, d) for d in s.drives]
    t = c.timing
    L.append(f"  timing: reply {t.reply_timeout * 1e3:g} ms, fault after {t.missed_cycles} missed cycles "
             f"({t.missed_cycles / rate * 1e3:g} ms), enable within {t.enable_timeout:g} s, drive watchdog "
             f"{t.watchdog * 1e3:g} ms" + (f", heartbeat {t.heartbeat_period * 1e3:g} ms (lost after "
                                             f"{t.heartbeat_timeout * 1e3:g} ms)" if c.profile == "cia402" else ""))
    if be.world is not None:
        L.append(f"  simulated world: {len(be.world.points)} object points (ideal camera), "
                 f"{len(be.world.contact_planes)} contact surfaces (ideal wrist force sensor)")
    for f in c.simulation.faults:
        where = f.joint or f.bus or (c.buses[0].name if c.buses else "")
        when = "at activation" if f.kind == "refuse_enable" else f"from t = {f.at:g} s"
        code = f" (code 0x{f.code:04X})" if f.kind == "fault" else ""
        L.append(f"  injected fault: {f.kind}{code} on {where} {when}")
    return L
