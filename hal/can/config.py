"""The ``backend:`` section of a run config when ``kind: can`` (or ``serial``): buses, drives, units.

One schema for every drive profile (:data:`hal.can.profile.PROFILES`), e.g.

* ``cia402`` — CANopen drives (CiA 402, cyclic synchronous torque) on one or more CAN buses;
* ``mit`` — MIT-protocol actuators (mini-cheetah, CubeMars AK, T-motor) on CAN buses;
* ``odrive`` — ODrive boards over their ASCII protocol on serial ports (``kind: serial``).

The checks common to all are here; what one profile requires (CiA 402's rated torque, MIT's
classic CAN) is its profile's :meth:`~hal.can.profile.DriveProfile.check_config`.

Per-joint units (see :mod:`hal.can.units`): the motor angle is
``θ_m = direction · gear_ratio · (q − zero_offset)`` and the motor torque is
``τ_m = direction · τ_joint / gear_ratio`` (ideal gear).
"""

from __future__ import annotations

import math
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

#: a drive profile's name (one of :data:`hal.can.profile.PROFILES`, checked by the section)
Profile = str


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class MitLimits(_Strict):
    """Ranges the actuator's firmware packs its fixed-point fields into (model-specific).

    Defaults are the CubeMars AK80-9 / mini-cheetah values. Position, velocity and torque are
    symmetric ranges ``[-X_MAX, X_MAX]``; kp in ``[0, kp_max]``, kd in ``[0, kd_max]``.
    """

    p_max: float = Field(12.5, gt=0, le=1e4, description="rad, output side")
    v_max: float = Field(50.0, gt=0, le=1e4, description="rad/s, output side")
    t_max: float = Field(18.0, gt=0, le=1e6, description="N·m, output side")
    kp_max: float = Field(500.0, gt=0, le=1e6)
    kd_max: float = Field(5.0, gt=0, le=1e6)


class DriveConfig(_Strict):
    """One drive: which joint it moves, how to address it, and its units."""

    joint: str = Field(description="joint name in the robot model")
    node_id: int = Field(ge=0, le=127, description="CANopen node id / MIT motor CAN id / ODrive axis")
    gear_ratio: float = Field(1.0, ge=1e-3, le=1e4, description="motor turns per joint turn")
    direction: Literal[1, -1] = 1
    zero_offset: float = Field(0.0, ge=-1e3, le=1e3, description="joint angle [rad] where the motor reads zero")
    # CiA 402 units
    counts_per_rad: float | None = Field(None, gt=0, le=2**32, description="encoder counts per motor radian")
    counts_per_rev: float | None = Field(None, gt=0, le=2**34, description="encoder counts per motor revolution")
    velocity_counts_per_rad_s: float | None = Field(
        None, gt=0, le=2**32, description="0x606C units per motor rad/s (default: counts_per_rad, i.e. counts/s)"
    )
    rated_torque: float | None = Field(None, ge=1e-3, le=1e6, description="motor rated torque [N·m] (0x6076)")
    # MIT actuator ranges
    mit: MitLimits | None = None

    def cpr(self) -> float:
        """Encoder counts per motor radian."""
        if self.counts_per_rad is not None:
            return self.counts_per_rad
        if self.counts_per_rev is not None:
            return self.counts_per_rev / (2 * math.pi)
        raise ValueError(f"drive {self.joint}: counts_per_rad or counts_per_rev is required")


class BusConfig(_Strict):
    """One CAN bus opened through ``can.Bus(interface=..., channel=..., bitrate=..., **options)``."""

    name: str = "can0"
    interface: str = Field(description="any python-can interface: socketcan, slcan, pcan, virtual, ...")
    channel: str | int
    bitrate: int = Field(1_000_000, gt=0, le=10_000_000)
    fd: bool = False
    data_bitrate: int | None = Field(None, gt=0, le=20_000_000, description="CAN FD data phase bit rate")
    options: dict[str, Any] = Field(default_factory=dict, description="extra can.Bus keyword arguments")
    drives: list[DriveConfig] = Field(min_length=1)


class SerialPortConfig(_Strict):
    """One ODrive board on a serial port (pyserial URL or device)."""

    port: str = Field(description="/dev/ttyACM0, or 'sim' for a simulated ODrive on a pty")
    baudrate: int = Field(115200, gt=0, le=100_000_000)
    drives: list[DriveConfig] = Field(min_length=1, description="node_id is the ODrive axis number")


class Timing(_Strict):
    """Timeouts of the master and of the drives' own watchdogs (seconds)."""

    reply_timeout: float = Field(0.02, gt=0, le=10, description="wait per cycle for TPDOs / replies")
    missed_cycles: int = Field(3, ge=1, le=10**6, description="consecutive missing replies that make a fault")
    enable_timeout: float = Field(1.0, gt=0, le=60, description="activate(): all drives operation enabled by then")
    sdo_timeout: float = Field(0.3, gt=0, le=60)
    heartbeat_period: float = Field(0.05, ge=1e-3, le=60, description="drive heartbeat producer time (0x1017)")
    heartbeat_timeout: float = Field(0.5, gt=0, le=60, description="master: a drive's heartbeat lost after this")
    watchdog: float = Field(0.1, gt=0, le=60, description="drive: no command for this long -> torque off")
    status_every: int = Field(10, ge=1, le=10**6, description="odrive: poll axis error every N cycles")


#: the injectable faults; which ones a profile's simulated drives show is its ``faults``
FaultKind = Literal["mute", "fault", "bus_error", "bus_off", "refuse_enable", "heartbeat_lost"]


class FaultInjection(_Strict):
    """One fault of a simulated drive or bus, from controller time ``at`` on (tests, drills).

    ``mute`` — the drive stops answering (CiA 402: no TPDO; MIT: no reply; ODrive: no feedback);
    ``fault`` — the drive enters FAULT and sends EMCY ``code`` (ODrive: axis error ``code``, IDLE);
    ``bus_error`` — an error frame appears on ``bus``; ``bus_off`` — the master's adapter of ``bus``
    is gone (every send fails); ``refuse_enable`` — the drive never reaches operation enabled /
    motor mode / closed loop (``at`` is ignored: it refuses at activation); ``heartbeat_lost`` —
    the drive's heartbeat producer stops (detected after ``timing.heartbeat_timeout`` wall time).
    """

    kind: FaultKind
    joint: str | None = Field(None, description="the drive, by joint name (drive faults)")
    bus: str | None = Field(None, description="the bus, by name (bus faults; default: the first bus)")
    at: float = Field(0.0, ge=0, le=1e7, description="controller time [s] the fault starts")
    code: int = Field(0x2310, ge=0, le=0xFFFF, description="fault: EMCY / axis error code")


class SimulationCfg(_Strict):
    """``backend.simulation``: knobs of the simulated drives (only with ``simulate: true``)."""

    faults: list[FaultInjection] = Field(default_factory=list)


class CanBackendConfig(_Strict):
    """The ``backend:`` section for ``kind: can`` / ``kind: serial``.

    Errors found across fields are raised as ``"<key path>: <message>"`` (path relative to
    ``backend``) so that the run-config loader can prefix ``backend.``.
    """

    kind: Literal["can", "serial"] | None = Field(None, description="can: cia402/mit; serial: odrive")
    profile: Profile
    buses: list[BusConfig] = Field(default_factory=list)
    serial: list[SerialPortConfig] = Field(default_factory=list)
    simulate: bool = Field(False, description="run simulated drives (virtual bus / pty) on the simulated arm")
    simulation: SimulationCfg = Field(default_factory=SimulationCfg)
    mode: Literal["cst", "pt"] = Field("cst", description="cia402: 10 cyclic sync torque, fallback 4")
    fault_reset: bool = Field(False, description="cia402: reset a drive found in FAULT at activation")
    bus_load_limit: float = Field(0.7, gt=0, le=1)
    master_id: int = Field(0, ge=0, le=0x7FF, description="mit: CAN id the actuators reply to")
    timing: Timing = Field(default_factory=Timing)

    @model_validator(mode="after")
    def _check(self) -> CanBackendConfig:
        from hal.can.profile import PROFILES

        if self.profile not in PROFILES:
            raise ValueError(f"profile: unknown drive profile {self.profile!r}; available: "
                             f"{', '.join(PROFILES.names())}")
        profile = PROFILES.get(self.profile)
        drives = self.drives()
        wires = "serial" if profile.transport == "serial" else "buses"
        if self.kind is not None and self.kind != profile.transport:
            raise ValueError(f"kind: profile {self.profile} runs with kind {profile.transport!r}, not {self.kind!r}")
        if not drives:
            raise ValueError(f"{wires}: no drives: give buses (CAN profiles) or serial (serial profiles)")
        if profile.transport == "serial":
            if self.buses:
                raise ValueError(f"buses: profile {self.profile} uses serial:, not buses:")
        elif self.serial:
            raise ValueError(f"serial: profile {self.profile} uses buses:, not serial:")
        joints = [d.joint for d in drives]
        dup = {j for j in joints if joints.count(j) > 1}
        if dup:
            raise ValueError(f"buses: joint(s) driven twice: {sorted(dup)}")
        names = [b.name for b in self.buses]
        if len(set(names)) != len(names):
            raise ValueError(f"buses: bus names must be unique (got {names})")
        for bus_index, b in enumerate(self.buses):
            ids = [d.node_id for d in b.drives]
            if len(set(ids)) != len(ids):
                raise ValueError(f"buses[{bus_index}].drives: duplicate node_id on bus {b.name}")
            if self.simulate and b.interface != "virtual":
                raise ValueError(f"buses[{bus_index}].interface: simulate: true needs interface 'virtual'")
            if b.fd and profile.classic_can_only:
                raise ValueError(f"buses[{bus_index}].fd: profile {self.profile} speaks classic CAN only")
        profile.check_config(self)
        for d in drives:
            profile.complete_drive(d)
        self._check_faults(joints, names, profile.faults)
        return self

    def _check_faults(self, joints: list[str], buses: list[str], allowed: frozenset[str]) -> None:
        for k, f in enumerate(self.simulation.faults):
            at = f"simulation.faults[{k}]"
            if not self.simulate:
                raise ValueError(f"{at}: fault injection needs simulate: true")
            if f.kind not in allowed:
                raise ValueError(f"{at}.kind: {f.kind!r} is not a fault of profile {self.profile} "
                                 f"(one of {sorted(allowed)})")
            if f.kind in ("bus_error", "bus_off"):
                if f.bus is not None and f.bus not in buses:
                    raise ValueError(f"{at}.bus: no bus named {f.bus!r} (buses: {buses})")
            elif f.joint is None:
                raise ValueError(f"{at}.joint: required for a {f.kind!r} fault")
            elif f.joint not in joints:
                raise ValueError(f"{at}.joint: no drive for joint {f.joint!r} (drives: {joints})")

    def drives(self) -> list[DriveConfig]:
        """All drives in config order (buses, then serial ports)."""
        return [d for b in self.buses for d in b.drives] + [d for s in self.serial for d in s.drives]
