"""One interface per kind of part of the drive backend: a *link* (the drives behind one CAN bus or
one serial port) and a *profile* (a drive protocol: CiA 402, MIT, ODrive), chosen by
``backend.profile`` from the :data:`PROFILES` registry.

Adding a profile is one module plus one line in :data:`PROFILES`' built-in table: the module
defines a :class:`DriveLink` (the master side of one bus or port), a :class:`DriveProfile`
subclass registered under the profile's name (``PROFILES.add("name", NameProfile())``),
and, for ``simulate: true``, simulated drives (:class:`hal.can.simdrive.SimulatedDrive`). The
backend (:mod:`hal.can.backend`), the bus load (:mod:`hal.can.busload`), ``ncic check``'s lines
(:mod:`hal.can.checklines`) and the config's cross-checks (:mod:`hal.can.config`) ask the
profile; none of them names one.

A link's cycle, driven by the backend: ``write(tau)`` sends this cycle's commands; ``sync()``
starts the measurement (CiA 402: SYNC; the others: nothing); ``collect(deadline, q, dq, tau,
require_enabled)`` waits for the replies and decodes them into the joint-side arrays, raising
:class:`hal.base.HalError` on any fault.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from hal.registry import Registry

if TYPE_CHECKING:
    from hal.can.config import BusConfig, CanBackendConfig, DriveConfig, SerialPortConfig, Timing
    from hal.can.simdrive import SimArm


class DriveLink(ABC):
    """The master side of the drives behind one CAN bus or one serial port, in config order."""

    def configure(self) -> None:  # noqa: B027 - optional: set the drives up (modes, mapping, watchdogs)
        """Set the drives up before activation (a profile without setup does nothing)."""

    @abstractmethod
    def enable(self) -> None:
        """Enable every drive with zero torque; :class:`HalError` when one does not enable in time."""

    def keepalive(self) -> None:  # noqa: B027 - only profiles with ``enable_keepalive``
        """Zero-torque command to the drives enabled so far (while the others are being enabled)."""

    @abstractmethod
    def write(self, tau: np.ndarray) -> None:
        """Send this cycle's joint torques [N m] (controller order; each drive takes its own)."""

    def sync(self) -> None:  # noqa: B027 - only profiles measured on a SYNC
        """Start this cycle's measurement."""

    @abstractmethod
    def collect(self, deadline: float, q: np.ndarray, dq: np.ndarray, tau: np.ndarray,
                require_enabled: bool) -> None:
        """Wait (until ``deadline``, monotonic s) for this cycle's replies; decode into q, dq, tau."""

    def check(self) -> None:  # noqa: B027 - only profiles with asynchronous fault reports
        """Raise :class:`HalError` for faults that arrived between cycles (EMCY, heartbeat, bus)."""

    @abstractmethod
    def disable(self) -> list[str]:
        """Zero torque and disable every drive, best effort; returns what could not be sent."""

    @abstractmethod
    def close(self) -> None:
        """Release the bus or port."""


@dataclass(frozen=True)
class CycleFrames:
    """The frames one control cycle puts on a CAN bus: data lengths [bytes] sent once per bus
    (SYNC) and once per drive (commands, replies), and per-drive frames sent every so many
    seconds (length, period [s]; heartbeats)."""

    per_bus: tuple[int, ...] = ()
    per_drive: tuple[int, ...] = ()
    periodic: tuple[tuple[int, float], ...] = ()


class DriveProfile(ABC):
    """What the backend, the bus load, ``ncic check`` and the config need to know of a protocol."""

    #: the name in ``backend.profile``
    name: str = ""
    #: the backend kind it runs with: ``can`` (drives on ``buses``) or ``serial`` (on ``serial``)
    transport: Literal["can", "serial"] = "can"
    #: the injected faults its simulated drives can show (``backend.simulation.faults[].kind``)
    faults: frozenset[str] = frozenset()
    #: the drives report joint torque (``JointState.tau``)
    measures_torque: bool = True
    #: enabling takes longer than the drives' command watchdog: the enabled ones get zero-torque
    #: commands from a helper thread until the first cycle
    enable_keepalive: bool = False
    #: the first state after enabling is measured by one zero-torque cycle (else the replies of
    #: the enabling are the first state)
    first_cycle_after_enable: bool = False
    #: classic CAN only (no FD frames)
    classic_can_only: bool = False

    # --- config -----------------------------------------------------------------------------
    def check_config(self, cfg: CanBackendConfig) -> None:  # noqa: B027 - optional
        """Profile-specific checks of the validated section; ``ValueError("<key path>: <what>")``
        with the path relative to ``backend``."""

    def complete_drive(self, drive: DriveConfig) -> None:  # noqa: B027 - optional
        """Fill the profile's per-drive defaults into ``drive`` (after validation)."""

    # --- the master ------------------------------------------------------------------------
    @abstractmethod
    def open_links(self, cfg: CanBackendConfig, joint_index: dict[str, int],
                   devices: list[str]) -> list[DriveLink]:
        """One link per bus or port (``devices``: the simulated ports' device names, else empty)."""

    # --- bus load, ncic check --------------------------------------------------------------
    def cycle_frames(self, bus: BusConfig, cfg: CanBackendConfig) -> CycleFrames:
        """The frames of one cycle on ``bus`` (CAN profiles)."""
        raise NotImplementedError(f"profile {self.name} has no CAN frames")

    def mode_text(self, cfg: CanBackendConfig) -> str:
        """How the drives are driven, for ``ncic check`` (after the profile name)."""
        return ""

    def drive_text(self, drive: DriveConfig) -> str:
        """The quanta of one drive (measurement and torque steps), for ``ncic check``."""
        return ""

    def timing_text(self, timing: Timing) -> str:
        """The profile's own timing figures (after the common ones), for ``ncic check``."""
        return ""

    def port_text(self, port: SerialPortConfig, rate_hz: float) -> str:
        """One serial port's line load at ``rate_hz``, for ``ncic check`` (serial profiles)."""
        return f"serial {port.port} at {port.baudrate} baud: {len(port.drives)} axes"

    # --- simulation ------------------------------------------------------------------------
    @abstractmethod
    def simulate(self, arm: SimArm, cfg: CanBackendConfig) -> Any:
        """Start simulated drives of this profile moving ``arm``; returns the running simulation
        (:class:`hal.can.simdrive.DriveSimulation`)."""


#: every drive profile: name -> its :class:`DriveProfile` (one module each)
PROFILES: Registry[DriveProfile] = Registry(
    "drive profile", {"cia402": "hal.can.cia402", "mit": "hal.can.mit", "odrive": "hal.can.odrive"})


def profile_of(name: str) -> DriveProfile:
    return PROFILES.get(name)
