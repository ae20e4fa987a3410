"""Velocity and acceleration estimators: Usui–Amidror low-pass differentiators and a Kalman tracker.

The paper (Tsuji, Kaneko et al. 1999, Sec. V) measures the joint and object accelerations needed
by (7) and (12) with the low-pass first-order differentiator "3f3" of Usui & Amidror (1982),
applied twice in cascade for the second derivative, with a 1 ms differentiation period.
docs/paper.md §3 reconstructs the family ``_n f_m``; §3.3 gives the causal real-time form, whose
pure delay (4 ms for the velocity, 8 ms for the acceleration at 1 kHz) is what limits the
stability of the acceleration feedback (docs/paper.md §7.1).

Contents
--------
* :func:`usui_amidror_taps`, :func:`cascade_taps`, :func:`usui_amidror_delay`,
  :func:`frequency_response` — the filter design (docs/paper.md §3.2, §3.3).
* :class:`LowPassDifferentiator` — causal FIR over a vector of channels, ring buffer,
  warm start.
* :class:`JointEstimator` — q̇ (3f3) and q̈ (3f3 cascade) from sampled joint positions.
* :class:`KalmanTracker` — constant-acceleration tracker of one object point (filterpy).
* :class:`ObjectEstimator` protocol, :class:`FirObjectEstimator`, :class:`KalmanObjectEstimator`
  and :func:`make_object_estimator` — the object-point estimators selectable by name.

Sign and order convention: causal taps ``b`` are *newest sample first*, i.e. the output at
step k is ``y(k) = Σ_j b[j] x(k − j)`` and refers to time ``t_k − D·dt``.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np
from filterpy.common import Q_continuous_white_noise

from ncic.kernel import fir_joint as _fir_joint
from ncic.kernel import fir_objects_addr as _fir_objects

__all__ = [
    "usui_amidror_taps",
    "usui_amidror_delay",
    "cascade_taps",
    "frequency_response",
    "LowPassDifferentiator",
    "JointEstimator",
    "KalmanTracker",
    "kalman_steady_state",
    "ObjectEstimator",
    "FirObjectEstimator",
    "KalmanObjectEstimator",
    "make_object_estimator",
]


# --------------------------------------------------------------------------------------------
# Filter design (docs/paper.md §3.2, §3.3)
# --------------------------------------------------------------------------------------------
def _check_nm(n: int, m: int) -> None:
    if int(n) != n or n < 1:
        raise ValueError(f"n must be an integer >= 1, got {n!r}")
    if int(m) != m or m < 1 or m % 2 == 0:
        raise ValueError(f"m must be an odd integer >= 1, got {m!r}")


def usui_amidror_delay(n: int, m: int, order: int = 1) -> int:
    """Pure delay of the causal ``_n f_m`` in samples: ``D = n + (m − 1)/2`` per stage (§3.3).

    ``order`` 2 is the cascade of two stages (delay 2D). 3f3: 4 samples; cascade: 8.
    """
    _check_nm(n, m)
    if order not in (1, 2):
        raise ValueError(f"order must be 1 or 2, got {order!r}")
    return order * (int(n) + (int(m) - 1) // 2)


def _integer_pattern(n: int, m: int) -> np.ndarray:
    """Integer bracket of ``_n f_m`` (newest first), before the 1/(2nmT) scale.

    docs/paper.md §3.2: the difference of two m-point moving averages centred n samples after
    and n samples before the output sample. Centred weight at offset i (on x(k+i)) is +1 for
    i ∈ n ± (m−1)/2 and −1 for i ∈ −n ± (m−1)/2; overlapping samples cancel (1f3, 2f5).
    The causal tap for x(k−j) is the centred weight at i = D − j.
    """
    _check_nm(n, m)
    h = (m - 1) // 2
    d = n + h
    w = np.zeros(2 * d + 1)  # w[i + d] is the weight of x(k+i)
    w[d + n - h : d + n + h + 1] += 1.0
    w[d - n - h : d - n + h + 1] -= 1.0
    return w[::-1].copy()  # newest first: b[j] = w[D - j]


def usui_amidror_taps(n: int, m: int, dt: float) -> np.ndarray:
    """Causal FIR taps of the Usui–Amidror low-pass differentiator ``_n f_m``, newest first.

    docs/paper.md §3.2 (reconstructed definition) with the unit-slope scale 1/(2nmT)::

        y(k − D) = 1/(2nmT) [ Σ_{i=−h}^{h} x(k−D+n+i) − Σ_{i=−h}^{h} x(k−D−n+i) ],  h = (m−1)/2

    so ``y(k) = Σ_j b[j] x(k−j)`` estimates ẋ at time ``t_k − D·dt`` with ``D = n + h``
    (:func:`usui_amidror_delay`). The paper's "3f3" (n = m = 3) is
    ``b = [1, 1, 1, 0, 0, 0, −1, −1, −1] / (18T)``, 9 taps, D = 4.
    Unit slope: ``−T Σ_j b[j]·j = 1`` (a ramp of slope s gives exactly s).
    """
    if not dt > 0:
        raise ValueError(f"dt must be > 0, got {dt!r}")
    return _integer_pattern(n, m) / (2.0 * n * m * dt)


def cascade_taps(n: int, m: int, dt: float) -> np.ndarray:
    """Taps of ``_n f_m`` applied twice (the paper's second derivative), newest first.

    docs/paper.md §3.3: ``b2 = b * b``; for 3f3 ``[1, 2, 3, 2, 1, 0, −2, −4, −6, −4, −2, 0, 1, 2,
    3, 2, 1] / (324 T²)``, 17 taps, delay 2D = 8 samples, unit curvature
    (``T² Σ_j b2[j]·j² = 2``: a parabola t² gives exactly 2).
    """
    if not dt > 0:
        raise ValueError(f"dt must be > 0, got {dt!r}")
    p = _integer_pattern(n, m)
    return np.convolve(p, p) / (2.0 * n * m * dt) ** 2


def _dirichlet(x: np.ndarray, m: int) -> np.ndarray:
    """sin(m x)/sin(x) with its limits m·(±1) at x = kπ (m odd ⇒ +m·(−1)^{k(m−1)} = +m)."""
    s = np.sin(x)
    small = np.abs(s) < 1e-12
    out = np.empty_like(x)
    out[~small] = np.sin(m * x[~small]) / s[~small]
    k = np.rint(x[small] / np.pi)
    out[small] = m * np.where((k * (m - 1)) % 2 == 0, 1.0, -1.0)
    return out


def frequency_response(n: int, m: int, dt: float, f_hz, order: int = 1) -> np.ndarray:
    """Complex frequency response of the *causal* ``_n f_m`` (order 1) or its cascade (order 2).

    docs/paper.md §3.2: the centred (non-causal, antisymmetric) filter has
    ``H₀(ω) = j sin(nωT) sin(mωT/2) / (n m T sin(ωT/2))`` ≈ jω[1 − (n²/6 + (m²−1)/24)(ωT)²];
    the causal filter adds the linear-phase delay: ``H(ω) = e^{−jωDT} H₀(ω)``; order 2 is H².
    Equals the DTFT ``Σ_j b[j] e^{−jωjT}`` of :func:`usui_amidror_taps` / :func:`cascade_taps`.
    """
    _check_nm(n, m)
    if order not in (1, 2):
        raise ValueError(f"order must be 1 or 2, got {order!r}")
    w = 2.0 * np.pi * np.atleast_1d(np.asarray(f_hz, dtype=float))
    d = usui_amidror_delay(n, m, 1)
    h0 = 1j * np.sin(n * w * dt) * _dirichlet(w * dt / 2.0, m) / (n * m * dt)
    h = np.exp(-1j * w * d * dt) * h0
    h = h**order
    return h if np.ndim(f_hz) else h[0]


# --------------------------------------------------------------------------------------------
# Causal FIR over channels
# --------------------------------------------------------------------------------------------
class LowPassDifferentiator:
    """Causal Usui–Amidror differentiator ``_n f_m`` (default the paper's 3f3) over c channels.

    docs/paper.md §3.3. ``order=1`` estimates ẋ, ``order=2`` ẍ (3f3 cascade, taps
    :func:`cascade_taps`). The estimate returned by :meth:`update` refers to time
    ``t − delay_s`` (3f3 at 1 kHz: 4 ms for ẋ, 8 ms for ẍ).

    Implementation: the delay line is a preallocated doubled ring buffer (each sample written
    twice) so the window is always one contiguous slice and the output is a single ``np.dot``
    into a preallocated vector. The buffer stores ``x − x_ref`` where ``x_ref`` is the warm-start
    value: the taps sum to zero, so this is the same filter, but a constant signal then gives an
    output of *exactly* 0.0 (no rounding of large offsets, no start-up spike) and absolute
    positions far from zero lose no precision.
    """

    def __init__(self, n_channels: int, n: int = 3, m: int = 3, dt: float = 1e-3, order: int = 1):
        if int(n_channels) != n_channels or n_channels < 1:
            raise ValueError(f"n_channels must be a positive integer, got {n_channels!r}")
        self.n_channels = int(n_channels)
        self.n, self.m, self.dt, self.order = int(n), int(m), float(dt), int(order)
        self._delay = usui_amidror_delay(n, m, order)
        taps = usui_amidror_taps(n, m, dt) if order == 1 else cascade_taps(n, m, dt)
        self.taps = taps  # newest first
        self._taps_oldest_first = np.ascontiguousarray(taps[::-1])
        L = taps.size
        self._L = L
        self._buf = np.zeros((2 * L, self.n_channels))
        self._ref = np.zeros(self.n_channels)
        self._dx = np.zeros(self.n_channels)
        self._y = np.zeros(self.n_channels)
        self._pos = L - 1  # index of the newest sample (in [0, L))
        self._started = False

    # -- properties --------------------------------------------------------------------------
    @property
    def delay_samples(self) -> int:
        """Pure delay D (order 1) or 2D (order 2) in samples."""
        return self._delay

    @property
    def delay_s(self) -> float:
        """Time the output refers to, before the newest sample: delay_samples · dt [s]."""
        return self._delay * self.dt

    @property
    def started(self) -> bool:
        return self._started

    # -- operations --------------------------------------------------------------------------
    def reset(self, x0, channels=None) -> None:
        """Warm-start the delay line as if ``x0`` had been held forever: next outputs are 0.

        ``channels`` (index array or boolean mask) restricts the warm start to those channels
        (the others keep their history); ``x0`` is then the full (c,) vector or just the
        selected values.
        """
        x0 = np.asarray(x0, dtype=float)
        if channels is None:
            if x0.shape != (self.n_channels,):
                raise ValueError(f"x0 must have shape ({self.n_channels},), got {x0.shape}")
            self._ref[:] = x0
            self._buf[:] = 0.0
            self._y[:] = 0.0
            self._started = True
            return
        ch = np.asarray(channels)
        if ch.dtype == bool:
            ch = np.flatnonzero(ch)
        vals = x0[ch] if x0.shape == (self.n_channels,) else x0
        self._ref[ch] = vals
        self._buf[:, ch] = 0.0
        self._y[ch] = 0.0

    def update(self, x, out: np.ndarray | None = None) -> np.ndarray:
        """Push the newest sample x (c,) and return the derivative estimate at ``t − delay_s``.

        The first call without a prior :meth:`reset` warm-starts with ``x`` (output 0).
        With ``out`` (c,) the result is written there (no allocation); otherwise a new array
        is returned. Inputs must be finite: a NaN stays in the delay line for L samples.
        """
        x = np.asarray(x, dtype=float)
        if x.shape != (self.n_channels,):
            raise ValueError(f"x must have shape ({self.n_channels},), got {x.shape}")
        if not self._started:
            self.reset(x)
        p = self._pos + 1
        if p == self._L:
            p = 0
        self._pos = p
        np.subtract(x, self._ref, out=self._dx)
        self._buf[p] = self._dx
        self._buf[p + self._L] = self._dx
        # rows p+1 .. p+L hold the last L samples, oldest first, newest (row p+L) last
        np.dot(self._taps_oldest_first, self._buf[p + 1 : p + 1 + self._L], out=self._y)
        if out is not None:
            out[:] = self._y
            return out
        return self._y.copy()


class JointEstimator:
    """Joint velocity (3f3) and acceleration (3f3 cascade) from sampled joint positions.

    Paper Sec. V: "the low-pass first-order differentiation filter 3f3 ... For second-order
    differentiation, the first-order filter was applied twice in cascade. The sampling time
    for differentiation was 1 ms". docs/paper.md §3.3: ``dq`` refers to ``t − 4 ms`` and
    ``ddq`` to ``t − 8 ms`` at 1 kHz (:attr:`velocity_delay_s`, :attr:`acceleration_delay_s`).
    Call :meth:`update` once per differentiation period with the newest q.
    """

    def __init__(self, n_joints: int, dt: float = 1e-3, n: int = 3, m: int = 3):
        self.n_joints = int(n_joints)
        self.dt = float(dt)
        self._d1 = LowPassDifferentiator(n_joints, n, m, dt, order=1)
        self._d2 = LowPassDifferentiator(n_joints, n, m, dt, order=2)
        self.dq = np.zeros(self.n_joints)
        self.ddq = np.zeros(self.n_joints)
        # the compiled path's own state (ncic.kernel.fir_joint): update_buffers
        from ncic.kernel import fir_state, fir_views

        self._S1 = fir_state(self.n_joints, self._d1.taps)
        self._S2 = fir_state(self.n_joints, self._d2.taps)
        self._y1 = fir_views(self._S1)[1]
        self._y2 = fir_views(self._S2)[1]
        self._all = np.ones(self.n_joints, dtype=bool)
        from ncic.kernel import address

        self._addr = (address(self._S1), self._S1.size, address(self._S2), self._S2.size)
        S1, S2 = self._S1.copy(), self._S2.copy()  # load (or compile) the compiled update now
        _fir_joint(np.zeros(self.n_joints), address(S1), S1.size, address(S2), S2.size)

    @property
    def velocity_delay_s(self) -> float:
        return self._d1.delay_s

    @property
    def acceleration_delay_s(self) -> float:
        return self._d2.delay_s

    def reset(self, q0) -> None:
        """Warm start both filters with q0: the following estimates are exactly zero."""
        from ncic.kernel import fir_reset

        self._d1.reset(q0)
        self._d2.reset(q0)
        self.dq[:] = 0.0
        self.ddq[:] = 0.0
        q0 = np.asarray(q0, dtype=float)
        for S in (self._S1, self._S2):
            fir_reset(S, q0, self._all)
            S[3] = 1.0

    def update(self, q) -> tuple[np.ndarray, np.ndarray]:
        """Push q (n_joints,) and return copies of (dq, ddq); latest values also in .dq/.ddq."""
        self._d1.update(q, out=self.dq)
        self._d2.update(q, out=self.ddq)
        return self.dq.copy(), self.ddq.copy()

    def update_buffers(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`update` compiled (ncic.kernel.fir_joint), on its own state: returns internal
        (dq, ddq) buffers, valid until the next call. Use either this or :meth:`update`."""
        _fir_joint(q, *self._addr)
        return self._y1, self._y2


# --------------------------------------------------------------------------------------------
# Kalman tracker (constant-acceleration model, filterpy)
# --------------------------------------------------------------------------------------------
def _ca_transition(dt: float) -> np.ndarray:
    """One axis of the constant-acceleration model, state [p, v, a]."""
    return np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])


def kalman_steady_state(dt: float, meas_std: float, jerk_psd: float):
    """Steady-state gain of the one-axis constant-acceleration Kalman filter and its LTI form.

    Model: ``x = [p, v, a]``, ``x_{k+1} = F x_k + w``, ``w`` from white jerk of spectral
    density ``jerk_psd`` [m²/s⁵] (``Q = q [[T⁵/20, T⁴/8, T³/6], [T⁴/8, T³/3, T²/2],
    [T³/6, T²/2, T]]``), ``z = p + v_z``, ``v_z ~ N(0, meas_std²)``. Returns ``(K (3,), A (3,3))``
    with the filtered update ``x̂_k = A x̂_{k−1} + K z_k``, ``A = (I − K H) F``, so the response
    from measurement to estimate is ``G(ω) = (I − A e^{−jωT})⁻¹ K``. Used to predict the
    tracker's lag and noise gain in tests and in ``tools/compare_estimators.py``.
    """
    from scipy.linalg import solve_discrete_are

    F = _ca_transition(dt)
    Q = Q_continuous_white_noise(dim=3, dt=dt, spectral_density=jerk_psd)
    H = np.array([[1.0, 0.0, 0.0]])
    R = np.array([[meas_std**2]])
    P = solve_discrete_are(F.T, H.T, Q, R)  # a-priori covariance
    K = (P @ H.T / (H @ P @ H.T + R)).ravel()
    A = (np.eye(3) - np.outer(K, H)) @ F
    return K, A


class KalmanTracker:
    """Position/velocity/acceleration of one object point from noisy camera positions.

    filterpy ``KalmanFilter`` with a constant-acceleration model per axis: state
    ``[px, vx, ax, py, vy, ay, pz, vz, az]`` (per-axis blocks), process noise from white jerk of
    spectral density ``jerk_psd`` [m²/s⁵] (the filter's only tuning knob besides the camera
    noise: larger = less lag, more noise), measurement noise ``meas_std`` [m] per axis.
    Uniform noise of ±e has std e/√3 (the paper's PSD camera: ±3 mm ⇒ 1.73 mm).

    * The time step is the difference of camera stamps, so variable frame intervals are
      handled (F and Q are rebuilt when dt changes).
    * An invalid reading (object lost) only predicts. After ``max_coast_s`` without a valid
      reading the state is frozen instead of extrapolated (a constant-acceleration prediction
      diverges quadratically), and the next valid reading re-initialises the track.
    * A reading whose stamp is not newer than the last one is a repeated frame (the 2.6 ms
      control loop reading a 10 ms camera): it is ignored and the current estimate returned.
    * Before the first valid reading the estimate is NaN (:attr:`initialized` is False).

    The estimate refers to the reading's stamp (no pure delay, unlike the FIR; the tracking
    lag on a smooth motion is set by ``jerk_psd``, see :func:`kalman_steady_state`).
    """

    def __init__(
        self,
        meas_std: float = 1.0e-3,
        jerk_psd: float = 1.0e3,
        init_vel_std: float = 1.0,
        init_acc_std: float = 10.0,
        max_coast_s: float = 0.5,
    ):
        if not meas_std > 0 or not jerk_psd > 0:
            raise ValueError("meas_std and jerk_psd must be > 0")
        self.meas_std = float(meas_std)
        self.jerk_psd = float(jerk_psd)
        self.init_vel_std = float(init_vel_std)
        self.init_acc_std = float(init_acc_std)
        self.max_coast_s = float(max_coast_s)
        # imported here: filterpy.kalman imports scipy.stats (~0.7 s per process), which no
        # other estimator needs (every `ncic run` subprocess and sweep worker would pay it)
        from filterpy.kalman import KalmanFilter

        kf = KalmanFilter(dim_x=9, dim_z=3)
        H = np.zeros((3, 9))
        H[0, 0] = H[1, 3] = H[2, 6] = 1.0
        kf.H = H
        kf.R = np.eye(3) * self.meas_std**2
        self.kf = kf
        self._dt_cached: float | None = None
        self.reset()

    @property
    def initialized(self) -> bool:
        return self._t is not None

    def reset(self) -> None:
        """Forget the track; the next valid reading initialises it."""
        self._t: float | None = None  # time of the state estimate
        self._t_valid: float | None = None  # stamp of the last valid reading
        self._last_stamp: float | None = None
        self.kf.x = np.zeros((9, 1))
        self.kf.P = np.eye(9)

    def _set_dt(self, dt: float) -> None:
        if self._dt_cached is None or abs(dt - self._dt_cached) > 1e-12:
            self.kf.F = np.kron(np.eye(3), _ca_transition(dt))
            self.kf.Q = Q_continuous_white_noise(
                dim=3, dt=dt, spectral_density=self.jerk_psd, block_size=3, order_by_dim=True
            )
            self._dt_cached = dt

    def _init_track(self, stamp: float, z: np.ndarray) -> None:
        x = np.zeros((9, 1))
        x[0::3, 0] = z
        self.kf.x = x
        self.kf.P = np.diag(np.tile([self.meas_std**2, self.init_vel_std**2, self.init_acc_std**2], 3))
        self._t = stamp
        self._t_valid = stamp

    def estimate(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Current (pos, vel, acc), each (3,); NaN before the first valid reading."""
        if self._t is None:
            nan = np.full(3, np.nan)
            return nan, nan.copy(), nan.copy()
        x = self.kf.x[:, 0]
        return x[0::3].copy(), x[1::3].copy(), x[2::3].copy()

    def update(self, stamp: float, position, valid: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Process one camera reading; return (pos, vel, acc) at ``stamp``, each (3,)."""
        stamp = float(stamp)
        if self._last_stamp is not None and stamp <= self._last_stamp:
            return self.estimate()
        self._last_stamp = stamp
        valid = bool(valid)
        z = np.asarray(position, dtype=float) if valid else None
        if valid and (z.shape != (3,) or not np.all(np.isfinite(z))):
            valid = False  # a non-finite reading is a lost reading
        if self._t is None:
            if valid:
                self._init_track(stamp, z)
            return self.estimate()
        coasting_too_long = stamp - self._t_valid > self.max_coast_s
        if valid:
            if coasting_too_long:
                self._init_track(stamp, z)
                return self.estimate()
            self._set_dt(stamp - self._t)
            self.kf.predict()
            self.kf.update(z)
            self._t = stamp
            self._t_valid = stamp
        elif not coasting_too_long:
            self._set_dt(stamp - self._t)
            self.kf.predict()
            self._t = stamp
        return self.estimate()


# --------------------------------------------------------------------------------------------
# Object-point estimators, selectable by name
# --------------------------------------------------------------------------------------------
@runtime_checkable
class ObjectEstimator(Protocol):
    """Estimates position, velocity and acceleration of p object points from camera readings.

    ``update(stamp, positions (p, 3), valid (p,)) -> (pos, vel, acc)`` each (p, 3), float64.
    Rows of objects never seen are NaN (see ``has_estimate``). ``velocity_delay_s`` and
    ``acceleration_delay_s`` state the pure delay of the estimates relative to ``stamp``
    (0 for the Kalman tracker, D·dt and 2D·dt for the FIR, docs/paper.md §3.3).
    """

    n_objects: int

    def update(
        self, stamp: float, positions: np.ndarray, valid: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...

    def reset(self) -> None: ...

    @property
    def has_estimate(self) -> np.ndarray: ...

    @property
    def velocity_delay_s(self) -> float: ...

    @property
    def acceleration_delay_s(self) -> float: ...


def _check_readings(n_objects: int, positions, valid) -> tuple[np.ndarray, np.ndarray]:
    positions = np.asarray(positions, dtype=float).reshape(n_objects, 3)
    valid = np.asarray(valid, dtype=bool).reshape(n_objects)
    # a non-finite reading is a lost reading, never a NaN pushed into a filter
    valid = valid & np.all(np.isfinite(positions), axis=1)
    return positions, valid


class FirObjectEstimator:
    """3f3 (``_n f_m``) velocity and 3f3-cascade acceleration of p object points at the sensor rate.

    docs/paper.md §3.3, as the paper does for the LED ("3f3 ... applied twice in cascade").
    The FIR assumes uniform sampling with period ``dt``: each reading with a new stamp is one
    sample; a repeated stamp returns the held estimate; a gap longer than 1.5·dt (dropped
    frames) restarts every track. ``pos`` is the latest measured position (undelayed);
    ``vel`` refers to ``stamp − D·dt`` and ``acc`` to ``stamp − 2D·dt``.

    While an object's reading is invalid its last estimate is held; when it reappears its
    channels are warm-started with the new position, so the estimate restarts from 0 instead
    of a spike made of the jump between the old and new positions.
    """

    def __init__(self, n_objects: int, dt: float, n: int = 3, m: int = 3):
        self.n_objects = int(n_objects)
        self.dt = float(dt)
        c = 3 * self.n_objects
        self._d1 = LowPassDifferentiator(max(c, 1), n, m, dt, order=1)
        self._d2 = LowPassDifferentiator(max(c, 1), n, m, dt, order=2)
        self._x = np.zeros(max(c, 1))
        self._y1 = np.zeros(max(c, 1))
        self._y2 = np.zeros(max(c, 1))
        self._nm = (n, m)
        self._shape = (self.n_objects, 3)
        self.reset()

    @property
    def velocity_delay_s(self) -> float:
        return self._d1.delay_s

    @property
    def acceleration_delay_s(self) -> float:
        return self._d2.delay_s

    @property
    def has_estimate(self) -> np.ndarray:
        return self._seen.copy()

    def reset(self) -> None:
        p = self.n_objects
        self._pos = np.full((p, 3), np.nan)
        self._vel = np.full((p, 3), np.nan)
        self._acc = np.full((p, 3), np.nan)
        self._seen = np.zeros(p, dtype=bool)
        self._tracking = np.zeros(p, dtype=bool)  # valid at the previous sample
        self._last_stamp: float | None = None
        self._x[:] = 0.0
        # the compiled path's own state (ncic.kernel.fir_objects): update_buffers
        from ncic.kernel import fir_objects_state, fir_state

        c = max(3 * p, 1)
        self._So = fir_objects_state(p, self.dt)
        self._S1 = fir_state(c, self._d1.taps)
        self._S2 = fir_state(c, self._d2.taps)
        self._bufs = tuple(self._So[3 + 3 * p * i:3 + 3 * p * (i + 1)].reshape(p, 3) for i in (1, 2, 3))
        from ncic.kernel import address

        self._addr = tuple(x for S in (self._So, self._S1, self._S2) for x in (address(S), S.size))
        if not getattr(self, "_warm", False):  # load (or compile) the compiled update now, on copies
            self._warm = True
            cp = [S.copy() for S in (self._So, self._S1, self._S2)]
            _fir_objects(0.0, np.zeros((p, 3)), np.zeros(p, dtype=bool), *(x for S in cp for x in (address(S), S.size)))

    def update_buffers(self, stamp: float, positions, valid) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`update` compiled (ncic.kernel.fir_objects), on its own state: returns internal
        (pos, vel, acc) buffers (NaN rows never seen), valid until the next call."""
        if type(positions) is not np.ndarray or positions.shape != self._shape:
            positions = np.asarray(positions, dtype=float).reshape(self.n_objects, 3)
        if type(valid) is not np.ndarray or valid.dtype != np.bool_:
            valid = np.asarray(valid, dtype=bool).reshape(self.n_objects)
        _fir_objects(float(stamp), positions, valid, *self._addr)
        return self._bufs

    def _out(self):
        return self._pos.copy(), self._vel.copy(), self._acc.copy()

    def update(self, stamp: float, positions, valid) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        positions, valid = _check_readings(self.n_objects, positions, valid)
        stamp = float(stamp)
        if self._last_stamp is not None:
            if stamp <= self._last_stamp:
                return self._out()
            if stamp - self._last_stamp > 1.5 * self.dt:
                self._tracking[:] = False  # dropped frames: the delay line is no longer uniform
        self._last_stamp = stamp
        if self.n_objects == 0:
            return self._out()
        x = self._x.reshape(self.n_objects, 3)
        x[valid] = positions[valid]  # invalid rows keep their last value (finite, ignored)
        warm = valid & ~self._tracking
        if np.any(warm):
            ch = np.repeat(warm, 3)
            self._d1.reset(self._x, channels=ch)
            self._d2.reset(self._x, channels=ch)
        self._d1.update(self._x, out=self._y1)
        self._d2.update(self._x, out=self._y2)
        self._pos[valid] = positions[valid]
        self._vel[valid] = self._y1.reshape(self.n_objects, 3)[valid]
        self._acc[valid] = self._y2.reshape(self.n_objects, 3)[valid]
        self._seen |= valid
        self._tracking = valid.copy()
        return self._out()


class KalmanObjectEstimator:
    """One :class:`KalmanTracker` per object point (constant-acceleration model, filterpy)."""

    def __init__(
        self,
        n_objects: int,
        dt: float,
        meas_std: float = 1.0e-3,
        jerk_psd: float = 1.0e3,
        init_vel_std: float = 1.0,
        init_acc_std: float = 10.0,
        max_coast_s: float | None = None,
    ):
        self.n_objects = int(n_objects)
        self.dt = float(dt)  # nominal camera period; the trackers use the stamps
        coast = 50.0 * self.dt if max_coast_s is None else float(max_coast_s)
        self.trackers = [
            KalmanTracker(meas_std, jerk_psd, init_vel_std, init_acc_std, coast)
            for _ in range(self.n_objects)
        ]
        self._last_stamp: float | None = None
        self._cache = self._collect()

    velocity_delay_s = 0.0
    acceleration_delay_s = 0.0

    @property
    def has_estimate(self) -> np.ndarray:
        return np.array([t.initialized for t in self.trackers], dtype=bool)

    def reset(self) -> None:
        for t in self.trackers:
            t.reset()
        self._last_stamp = None
        self._cache = self._collect()

    def _collect(self):
        p = self.n_objects
        pos, vel, acc = np.empty((p, 3)), np.empty((p, 3)), np.empty((p, 3))
        for i, t in enumerate(self.trackers):
            pos[i], vel[i], acc[i] = t.estimate()
        return pos, vel, acc

    def update(self, stamp: float, positions, valid) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        positions, valid = _check_readings(self.n_objects, positions, valid)
        stamp = float(stamp)
        if self._last_stamp is not None and stamp <= self._last_stamp:
            return tuple(a.copy() for a in self._cache)
        self._last_stamp = stamp
        for i, t in enumerate(self.trackers):
            t.update(stamp, positions[i], bool(valid[i]))
        self._cache = self._collect()
        return tuple(a.copy() for a in self._cache)

    update_buffers = update  # (filterpy: the per-tick update stays in Python)


def make_object_estimator(kind: str, n_objects: int, dt: float, **params) -> ObjectEstimator:
    """Build the object estimator named ``kind``: ``"fir"`` (3f3, params n, m) or ``"kalman"``
    (params meas_std, jerk_psd, init_vel_std, init_acc_std, max_coast_s). ``dt`` is the camera
    period [s]. Unknown kinds or parameters raise ValueError naming them.
    """
    kinds = {"fir": FirObjectEstimator, "kalman": KalmanObjectEstimator}
    if kind not in kinds:
        raise ValueError(f"object estimator kind must be one of {sorted(kinds)}, got {kind!r}")
    allowed = {"fir": {"n", "m"}, "kalman": {"meas_std", "jerk_psd", "init_vel_std", "init_acc_std",
                                              "max_coast_s"}}[kind]
    unknown = set(params) - allowed
    if unknown:
        raise ValueError(
            f"unknown parameter(s) for {kind!r} estimator: {sorted(unknown)}; allowed {sorted(allowed)}"
        )
    return kinds[kind](n_objects, dt, **params)
