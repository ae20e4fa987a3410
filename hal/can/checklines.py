"""What ``ncic check`` prints for a CAN / serial backend: buses, their load, units, timing, faults.

Per bus the worst-case load at the loop rate (:func:`hal.can.busload.bus_load`); per drive
the measurement and actuation quanta that bound how far a run on these drives can differ
from the ideal simulator, as its profile states them (:meth:`DriveProfile.drive_text`: CiA 402's
encoder step 1/counts_per_rad / N rad at the joint and torque step N τ_rated / 1000, the
16/12-bit fixed-point steps of MIT frames, ...).
"""

from __future__ import annotations

from hal.can.profile import PROFILES, DriveProfile


def _drive_line(profile: DriveProfile, d) -> str:
    head = f"    {d.joint}: id {d.node_id}, gear {d.gear_ratio:g}, direction {d.direction:+d}"
    if d.zero_offset:
        head += f", zero {d.zero_offset:g} rad"
    return f"{head}; {profile.drive_text(d)}"


def backend_check_lines(backend) -> list[str]:
    """Lines for ``ncic check`` (``be`` is a :class:`hal.can.backend.CanBackend`)."""
    c = backend.cfg
    profile = PROFILES.get(c.profile)
    rate = 1.0 / backend.period
    n = len(c.drives())
    lines = [f"  kind {c.kind or profile.transport}, profile {c.profile}{profile.mode_text(c)}, {n} drives, "
             + ("SIMULATED drives and arm (lockstep time)" if c.simulate else "hardware")]
    for load, b in zip(backend.bus_loads, c.buses):
        phase = f", FD data {(b.data_bitrate or b.bitrate) / 1e6:g} Mbit/s" if b.fd else ""
        lines.append(f"  {load} at {rate:g} Hz")
        lines.append(f"    {b.interface}:{b.channel}, {b.bitrate / 1e6:g} Mbit/s{phase}")
        lines += [_drive_line(profile, d) for d in b.drives]
    for s in c.serial:
        lines.append(f"  {profile.port_text(s, rate)}")
        lines += [_drive_line(profile, d) for d in s.drives]
    t = c.timing
    lines.append(f"  timing: reply {t.reply_timeout * 1e3:g} ms, fault after {t.missed_cycles} missed cycles "
                 f"({t.missed_cycles / rate * 1e3:g} ms), enable within {t.enable_timeout:g} s, drive watchdog "
                 f"{t.watchdog * 1e3:g} ms" + profile.timing_text(t))
    if backend.world is not None:
        lines.append(f"  simulated world: {len(backend.world.points)} object points (ideal camera), "
                     f"{len(backend.world.contact_planes)} contact surfaces (ideal wrist force sensor)")
    for f in c.simulation.faults:
        where = f.joint or f.bus or (c.buses[0].name if c.buses else "")
        when = "at activation" if f.kind == "refuse_enable" else f"from t = {f.at:g} s"
        code = f" (code 0x{f.code:04X})" if f.kind == "fault" else ""
        lines.append(f"  injected fault: {f.kind}{code} on {where} {when}")
    return lines
