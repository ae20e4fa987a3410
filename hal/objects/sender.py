"""A reference tracker: streams object datagrams (``udp_datagram.md``) of a scripted or recorded
motion at a rate, with optional latency, noise, loss and reordering (all seeded).

Frame k is captured at wall time ``t_k = epoch + k / rate`` (the motion evaluated at
``t_k − epoch``), stamped with ``t_k − clock_offset`` (the sender's clock), and sent at
``t_k + latency`` — or, with probability ``reorder``, one and a half periods later (so it
arrives after the next frame); with probability ``loss`` it is not sent at all. Noise is
uniform in ±``noise`` on x and y (and z unless every scripted z is 0, as the simulated camera).
``tools/object_sender.py`` is its command line.
"""

from __future__ import annotations

import heapq
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from hal.objects.datagram import encode_binary, encode_json

Motion = Callable[[float], np.ndarray]  # time [s] -> positions (p, 3)


def cosine_motion(center, amplitude, period: float, phase_deg: float = 0.0) -> Motion:
    """X(s) = c + A cos(2π s / T + φ) for one point (the Fig. 8 / Fig. 21 object)."""
    c, A = np.asarray(center, dtype=float), np.asarray(amplitude, dtype=float)
    w, ph = 2.0 * np.pi / period, np.deg2rad(phase_deg)
    return lambda s: (c + A * np.cos(w * s + ph))[None, :]


def recorded_motion(times, positions) -> Motion:
    """Piecewise-linear playback of a recording: ``times`` (N,), ``positions`` (N, p, 3)."""
    ts = np.asarray(times, dtype=float)
    ps = np.asarray(positions, dtype=float)
    if ps.ndim == 2:
        ps = ps[:, None, :]

    def at(s: float) -> np.ndarray:
        s = float(np.clip(s, ts[0], ts[-1]))
        k = int(np.clip(np.searchsorted(ts, s, side="right") - 1, 0, len(ts) - 2))
        a = (s - ts[k]) / (ts[k + 1] - ts[k]) if ts[k + 1] > ts[k] else 0.0
        return ps[k] + a * (ps[k + 1] - ps[k])

    return at


@dataclass
class SenderConfig:
    host: str = "127.0.0.1"
    port: int = 9870
    rate_hz: float = 100.0
    latency_s: float = 0.0
    noise: float = 0.0
    loss: float = 0.0
    reorder: float = 0.0
    seed: int = 0
    fmt: str = "binary"
    frame: str = "world"
    ids: tuple[int, ...] = (0,)
    names: tuple[str, ...] | None = None
    clock_offset_s: float = 0.0  # receiver clock − sender clock: the stamps are shifted by −offset
    duration: float = float("inf")


class ObjectSender:
    """Streams ``motion`` in a thread (:meth:`start`, :meth:`stop`), the caller's (:meth:`run`), or
    step by step (:meth:`pump`: everything due by ``now``, for a sender on a simulated clock)."""

    def __init__(self, cfg: SenderConfig, motion: Motion, epoch: float | None = None,
                 clock: Callable[[], float] = time.time) -> None:
        self.cfg = cfg
        self.motion = motion
        self.clock = clock
        self.epoch = clock() if epoch is None else float(epoch)
        self.rng = np.random.default_rng(cfg.seed)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sent = self.dropped = self.reordered = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._queue: list[tuple[float, int, bytes]] = []
        self._k: int | None = None
        self._k_end = np.inf if not np.isfinite(cfg.duration) else int(cfg.duration * cfg.rate_hz)
        p0 = np.asarray(motion(0.0))
        self._planar = bool(np.allclose(p0[:, 2], 0.0))

    def frame(self, k: int) -> tuple[float, bytes]:
        """Capture time (sender clock) and the encoded datagram of frame k."""
        c = self.cfg
        t = self.epoch + k / c.rate_hz
        p = np.array(self.motion(t - self.epoch), dtype=float)
        if c.noise > 0:
            n = self.rng.uniform(-c.noise, c.noise, p.shape)
            if self._planar:
                n[:, 2] = 0.0
            p = p + n
        valid = np.ones(len(p), dtype=bool)
        stamp = t - c.clock_offset_s
        if c.fmt == "json":
            return t, encode_json(k, stamp, c.frame, c.ids, p, valid, c.names)
        return t, encode_binary(k, stamp, c.frame, c.ids, p, valid)

    @property
    def done(self) -> bool:
        return self._k is not None and self._k >= self._k_end and not self._queue

    def next_event(self) -> float:
        """When :meth:`pump` has something to do next (sender clock)."""
        c = self.cfg
        t_cap = self.epoch + (self._k or 0) / c.rate_hz if (self._k or 0) < self._k_end else np.inf
        return min(t_cap, self._queue[0][0] if self._queue else np.inf)

    def pump(self, now: float) -> int:
        """Capture every frame due by ``now`` and send every datagram due by ``now``; returns how many
        were sent."""
        c = self.cfg
        if self._k is None:  # the first frame not in the past
            self._k = max(0, int(np.ceil((now - self.epoch) * c.rate_hz - 1e-9)))
        while self._k < self._k_end and self.epoch + self._k / c.rate_hz <= now + 1e-12:
            t_cap, data = self.frame(self._k)
            if self.rng.random() < c.loss:
                self.dropped += 1
            else:
                delay = c.latency_s
                if self.rng.random() < c.reorder:
                    delay += 1.5 / c.rate_hz  # arrives after the next frame
                    self.reordered += 1
                heapq.heappush(self._queue, (t_cap + delay, self._k, data))
            self._k += 1
        n = 0
        while self._queue and self._queue[0][0] <= now + 1e-12:
            _, _, data = heapq.heappop(self._queue)
            try:
                self.sock.sendto(data, (c.host, c.port))
                self.sent += 1
                n += 1
            except OSError:
                pass  # nobody listening yet (ICMP port unreachable): a tracker keeps sending
        return n

    def run(self) -> None:
        while not self._stop.is_set() and not self.done:
            self.pump(self.clock())
            wait = self.next_event() - self.clock()
            if wait > 0:
                self._stop.wait(min(wait, 0.05))

    def start(self) -> ObjectSender:
        self._thread = threading.Thread(target=self.run, name="ncic-object-sender", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self.sock.close()
