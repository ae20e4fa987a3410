"""Hardware abstraction: the data that crosses the HAL boundary and the backend lifecycle.

The controller never touches I/O; a backend never computes control. One tick is
``state = backend.read(); objects = backend.read_objects(); ...; backend.write(cmd)``.

Lifecycle (after ros2_control): ``configure -> activate -> read/write -> deactivate -> close``.
The base class enforces it: :meth:`Backend.write` before :meth:`Backend.activate` raises
:class:`LifecycleError`, :meth:`Backend.close` is safe to call twice, and the concrete
backend only implements the ``_on_*`` hooks.
"""

from __future__ import annotations

import enum
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np


class HalError(RuntimeError):
    """A hardware fault: the loop answers it with a safe stop and prints ``reason``."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


class LifecycleError(HalError):
    """A call that the backend's current lifecycle state does not allow."""


@dataclass
class JointState:
    """What the backend measured at controller time ``t`` (seconds).

    ``q`` joint positions [rad], ``dq`` joint velocities [rad/s] when the backend measures
    them (drives report velocity; ``None`` means "estimate it"), ``tau`` the measured joint
    torque when available, ``f_ext`` the measured external force on the end-effector as a
    3-D world vector [N] (zeros where no force sensor exists).
    """

    t: float
    q: np.ndarray
    dq: np.ndarray | None = None
    tau: np.ndarray | None = None
    f_ext: np.ndarray = field(default_factory=lambda: np.zeros(3))


@dataclass
class ObjectReading:
    """Object points seen by the sensors, as 3-D world vectors (z = 0 for planar scenes).

    ``positions`` (p, 3); ``valid`` (p,) bool (a point out of view or lost is invalid);
    ``velocities`` / ``accelerations`` (p, 3) when the source knows them exactly (the
    simulator's ground truth in ``ideal`` mode); ``None`` asks the controller's estimator.
    ``planes`` are surfaces as (point (3,), outward unit normal (3,)) pairs: the virtual
    sphere then uses the signed distance to the plane (docs/paper.md I10). ``stamp`` is the
    time the reading refers to (camera latency makes it older than the tick).
    """

    stamp: float
    positions: np.ndarray
    valid: np.ndarray
    velocities: np.ndarray | None = None
    accelerations: np.ndarray | None = None
    planes: tuple[tuple[np.ndarray, np.ndarray], ...] = ()

    @staticmethod
    def empty(stamp: float = 0.0) -> ObjectReading:
        return ObjectReading(stamp, np.zeros((0, 3)), np.zeros(0, dtype=bool))


@dataclass
class TorqueCommand:
    """Joint torque command [N m], one value per joint: what every backend applies.

    (The ``ideal`` acceleration mode's torque, affine in the joint acceleration and the
    contact force, never crosses the HAL: :mod:`ncic.closed_loop` integrates it.)
    """

    tau: np.ndarray


class Lifecycle(enum.Enum):
    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    FINALIZED = "finalized"


class Backend(ABC):
    """Base class of every hardware backend; subclasses implement the ``_on_*`` hooks.

    ``period`` is the loop period [s]. For a simulated backend time advances by one period
    per :meth:`write` (lockstep); for real hardware it advances with the wall clock.
    """

    #: the joint names this backend drives, in controller order
    joint_names: tuple[str, ...] = ()

    def __init__(self) -> None:
        self.lifecycle = Lifecycle.UNCONFIGURED
        #: set by :meth:`emergency_stop`; every later write is refused with this reason
        self.estop_reason: str | None = None
        #: what :meth:`emergency_stop` reports when the backend is not active
        self._inactive_note = "drives not enabled"

    # --- lifecycle, enforced here -------------------------------------------------------
    def configure(self) -> None:
        if self.lifecycle is not Lifecycle.UNCONFIGURED:
            raise LifecycleError(f"configure() in state {self.lifecycle.value}")
        self._on_configure()
        self.lifecycle = Lifecycle.INACTIVE

    def activate(self) -> JointState:
        """Enable the hardware and return the first measured state (for a bumpless start)."""
        if self.lifecycle is not Lifecycle.INACTIVE:
            raise LifecycleError(f"activate() in state {self.lifecycle.value}")
        try:
            self._on_activate()
        except BaseException:
            # some drives may be enabled already (e.g. the first of several refuses): disable
            # them before reporting, so a failed activation never leaves a drive enabled
            self._inactive_note = self._disable_best_effort()
            raise
        self.lifecycle = Lifecycle.ACTIVE
        return self.read()

    def _disable_best_effort(self) -> str:
        """``_on_emergency_stop`` that never raises (the activation error is the one to raise);
        returns what :meth:`emergency_stop` reports later."""
        try:
            self._on_emergency_stop()
        except Exception as exc:  # noqa: BLE001 - best effort on the way out of a fault
            return f"activation failed; disabling what it enabled failed: {exc}"
        return "activation failed; the drives it had enabled are disabled again"

    def read(self) -> JointState:
        if self.lifecycle not in (Lifecycle.INACTIVE, Lifecycle.ACTIVE):
            raise LifecycleError(f"read() in state {self.lifecycle.value}")
        return self._on_read()

    def read_objects(self) -> ObjectReading:
        if self.lifecycle not in (Lifecycle.INACTIVE, Lifecycle.ACTIVE):
            raise LifecycleError(f"read_objects() in state {self.lifecycle.value}")
        return self._on_read_objects()

    def write(self, cmd: TorqueCommand) -> None:
        """Apply ``cmd`` (active state only). A command that is not one finite value per joint
        is refused here, for every backend, before it reaches the hardware: :class:`HalError`
        ``"torque command must be <n> finite values, got ..."``."""
        self.check_writable()
        tau = cmd.tau
        if type(tau) is not np.ndarray or tau.dtype != np.float64:
            tau = np.asarray(tau, dtype=float)
        joints = len(self.joint_names)
        # (math.isfinite over the Python floats: a quarter of np.isfinite(tau).all() on a few joints)
        if (joints and tau.shape != (joints,)) or tau.ndim != 1 or not all(map(math.isfinite, tau.tolist())):
            raise HalError(f"torque command must be {joints or 'one per joint:'} finite values, got {tau!r}")
        self._on_write(cmd if tau is cmd.tau else TorqueCommand(tau))

    def check_writable(self) -> None:
        """Raise what :meth:`write` would raise now: after an emergency stop :class:`HalError`,
        outside the active state :class:`LifecycleError` (also used by the closed-loop
        simulator, which steps a simulated plant in place of a write)."""
        if self.estop_reason is not None:
            raise HalError(f"emergency stop: {self.estop_reason}")
        if self.lifecycle is not Lifecycle.ACTIVE:
            raise LifecycleError(f"write() in state {self.lifecycle.value}: activate first")

    def emergency_stop(self, reason: str) -> str:
        """Disable torque now, from any thread (the watchdog's path when the loop stalls, the
        loop's first reaction to a :class:`HalError`).

        Later writes raise :class:`HalError`; :meth:`deactivate` and :meth:`close` still work.
        Never raises: a stop that cannot reach the hardware (a bus that is gone) is reported in
        the returned sentence, one line saying what was done, for the user and ``/events``:
        ``"drives disabled"``, ``"drives not enabled"`` (not active), ``"activation failed; the
        drives it had enabled are disabled again"`` (a failed :meth:`activate` disables them) or
        ``"disable failed: <what could not be reached>"`` (those drives then stop by their own
        command watchdog).
        """
        if self.estop_reason is None:
            self.estop_reason = reason
        if self.lifecycle is not Lifecycle.ACTIVE:
            return self._inactive_note
        try:
            self._on_emergency_stop()
        except Exception as exc:  # noqa: BLE001 - the caller needs a sentence, not a second fault
            return f"disable failed: {exc}"
        return "drives disabled"

    def _on_emergency_stop(self) -> None:
        """Default: the same as deactivation (zero torque, drives disabled)."""
        self._on_deactivate()

    def deactivate(self) -> None:
        """Disable torque. Safe to call in any state after configure."""
        if self.lifecycle is Lifecycle.ACTIVE:
            try:
                self._on_deactivate()
            finally:
                self.lifecycle = Lifecycle.INACTIVE

    def close(self) -> None:
        """Release the hardware; safe to call twice and from any state."""
        if self.lifecycle is Lifecycle.FINALIZED:
            return
        try:
            self.deactivate()
        finally:
            try:
                self._on_close()
            finally:
                self.lifecycle = Lifecycle.FINALIZED

    def __enter__(self) -> Backend:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- what a backend implements ------------------------------------------------------
    @abstractmethod
    def _on_configure(self) -> None: ...

    @abstractmethod
    def _on_activate(self) -> None: ...

    @abstractmethod
    def _on_read(self) -> JointState: ...

    def _on_read_objects(self) -> ObjectReading:
        return ObjectReading.empty(self._on_read().t)

    @abstractmethod
    def _on_write(self, cmd: TorqueCommand) -> None: ...

    @abstractmethod
    def _on_deactivate(self) -> None: ...

    def _on_close(self) -> None:  # noqa: B027 - optional hook
        pass

    # --- optional capabilities ----------------------------------------------------------
    #: where :meth:`read_objects`' frames come from, as ``/objects`` names its source:
    #: ``simulated`` (a simulated camera on the simulated world), ``recorded`` (a replayed log)
    objects_origin: str = "simulated"

    @property
    def supports_ideal_mode(self) -> bool:
        """True for simulators whose plant the closed-loop simulator can drive (``sim_world()``)."""
        return False

    def contact_force(self) -> np.ndarray | None:
        """Ground-truth environment force on the end-effector (simulators only)."""
        return None
