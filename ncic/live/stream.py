"""The live stream: a Foxglove WebSocket server beside the control loop (issue 13).

:class:`LiveStream` has the recorder's small interface — ``add_topic``, ``add_tick_layout``,
``push_tick(row)``, ``push(topic, t, msg)``, ``event(...)``, ``close()`` — so the runner fans
out to the recorder and the live stream with :class:`Fanout` (one line), and streams the
log's topics with the log's schemas (:mod:`ncic.live.encoding`).

**The loop never waits for a viewer.** On the control thread ``push_tick`` / ``push`` cost a
throttle check (one clock read, one compare) and, when the topic is due, an append to a bounded
deque (full ⇒ the sample is dropped and counted, never waited for). A row is copied (0.2 µs); a
dict message is kept by reference, so ``push`` takes messages that the caller does not mutate
afterwards — which ``frame_transforms``, ``scene_update`` and the runner's per-topic dicts are
(freshly built lists and floats); copying a ``/scene`` here would cost 15–40 µs. Nothing is
queued while no client is subscribed. Encoding and sending run on the stream's own thread in
bursts of about ``burst_s`` (50 µs CPU), each followed by a real sleep that hands the GIL back, so
a burst fits in the loop's sleep-then-spin margin instead of delaying a tick; the SDK's
per-client queues (Rust threads, no GIL) absorb a slow client by dropping its oldest messages.

Rates are per wall-clock second, so a ``--fast`` run is shown fast-forwarded at the same frame
rate; each message carries its controller time as log time (``round(t·1e9)`` ns, as in the log).
"""

from __future__ import annotations

import collections
import math
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ncic.config import ConfigError
from ncic.record.layout import tick_messages
from ncic.record.recorder import snapshot
from ncic.record.schemas import TOPIC_SCHEMAS
from ncic.report import reporter

from .encoding import ROBOT_DESCRIPTION, ROBOT_DESCRIPTION_SCHEMA, LiveEncoder, LogEncoder

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765  # the Foxglove app's default
THREE_D_TOPICS = frozenset({"/tf", "/scene"})
EVENTS_TOPIC = "/events"


class LiveError(ConfigError):
    """The live stream cannot start (bad address, port in use): exit 2 before anything moves."""


def parse_address(text: str | None) -> tuple[str, int]:
    """``[HOST:]PORT`` → (host, port); port 0 lets the OS choose."""
    if text is None or text == "":
        return DEFAULT_HOST, DEFAULT_PORT
    host, _, port = text.rpartition(":")
    host = host.strip("[]") or DEFAULT_HOST
    try:
        p = int(port)
    except ValueError:
        raise LiveError(f"--live: expected [HOST:]PORT, not {text!r}") from None
    if not 0 <= p <= 65535:
        raise LiveError(f"--live: port {p} is out of range 0..65535")
    return host, p


def package_resolver(urdf_path: Path | str | None, extra: list[str] | None = None) -> Callable[[str], bytes | None]:
    """An asset handler for ``package://PKG/REL`` URIs (the meshes a URDF names).

    PKG is looked up as a directory named PKG among the URDF's ancestors (and their children),
    then in ``ROS_PACKAGE_PATH``; only files inside that directory are served.
    """
    roots: list[Path] = []
    if urdf_path is not None:
        roots += list(Path(urdf_path).resolve().parents)
    for p in (extra or []) + os.environ.get("ROS_PACKAGE_PATH", "").split(os.pathsep):
        if p:
            roots.append(Path(p))

    def handler(uri: str) -> bytes | None:
        if not uri.startswith("package://"):
            return None
        pkg, _, rel = uri[len("package://"):].partition("/")
        for r in roots:
            for base in ((r,) if r.name == pkg else ()) + ((r / pkg),):
                try:
                    f = (base / rel).resolve()
                    if base.is_dir() and f.is_relative_to(base.resolve()) and f.is_file():
                        return f.read_bytes()
                except OSError:
                    continue
        return None

    return handler


@dataclass
class LiveStats:
    """What the stream did: messages handed to the server, samples dropped on the control
    thread (queue full), and how long the stream's thread held the GIL at a stretch."""

    url: str
    sent: int = 0
    dropped: int = 0
    clients_seen: int = 0
    burst_p99_us: float = 0.0
    burst_max_us: float = 0.0
    error: str | None = None

    def line(self) -> str:
        s = f"ncic: live: {self.sent} messages sent, {self.dropped} dropped (queue full)"
        if self.sent:
            s += f"; encode bursts p99 {self.burst_p99_us:.0f} us, max {self.burst_max_us:.0f} us"
        return s + (f"; error: {self.error}" if self.error else "")


class _Listener:
    """ServerListener: counts subscriptions (callbacks run on SDK threads: keep them trivial)."""

    def __init__(self, stream: LiveStream) -> None:
        self.s = stream

    def on_subscribe(self, client, channel) -> None:
        s = self.s
        s._subs += 1
        s._last_sub = time.monotonic()
        s._clients.add(client.id)
        if channel.topic == ROBOT_DESCRIPTION:
            # sent a moment later, and again: the SDK calls this before the new subscriber is
            # on the channel, and a message logged at once could miss it (seen under load at
            # +50 ms, and on a CI machine compiling on both cores even at +500 ms); a few more
            # copies of the URDF cost a viewer nothing. LiveStream.close sends one more.
            s._desc_subs += 1
            now = time.monotonic()
            s._description_due.extend((now + 0.05, now + 0.5, now + 2.0))

    def on_unsubscribe(self, client, channel) -> None:
        self.s._subs = max(0, self.s._subs - 1)
        if channel.topic == ROBOT_DESCRIPTION:
            self.s._desc_subs = max(0, self.s._desc_subs - 1)


class LiveStream:
    """A Foxglove WebSocket server streaming the run's topics, throttled, off the control thread.

    The server binds when constructed (a port in use raises :class:`LiveError` at once);
    ``rate_3d_hz`` throttles ``/tf`` and ``/scene``, ``rate_plot_hz`` every other topic
    (per-tick rows included); ``/events`` are not throttled. ``wait_s`` > 0 makes
    :meth:`attach` wait (before the drives are enabled) until a client has subscribed;
    ``linger_s`` keeps the server up that long after :meth:`close` while a client is subscribed,
    so that it receives the last messages.
    """

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, *, rate_3d_hz: float = 30.0,
                 rate_plot_hz: float = 100.0, wait_s: float = 0.0, linger_s: float = 1.0, queue_len: int = 256,
                 encoder: LiveEncoder | None = None, name: str = "ncic", clock: Callable[[], float] = time.monotonic,
                 burst_s: float = 5e-5, yield_s: float = 2e-4, idle_s: float = 2e-3, announce: bool = True) -> None:
        try:
            import foxglove
        except ImportError:
            raise LiveError("--live: needs the foxglove-sdk package (pip install 'ncic[live]')") from None

        for key, v in (("--live-rate-3d", rate_3d_hz), ("--live-rate-plot", rate_plot_hz)):
            if not v > 0:
                raise LiveError(f"{key}: must be > 0 Hz (got {v:g})")
        if wait_s < 0 or linger_s < 0:
            raise LiveError("--live-wait / --live-linger: must be >= 0 s")
        self.encoder = encoder if encoder is not None else LogEncoder()
        self.period_3d = 1.0 / float(rate_3d_hz)
        self.period_plot = 1.0 / float(rate_plot_hz)
        self.wait_s, self.linger_s = float(wait_s), float(linger_s)
        self._clock = clock
        self._burst_s, self._yield_s, self._idle_s = float(burst_s), float(yield_s), float(idle_s)
        self._cap = int(queue_len)
        self._q: collections.deque = collections.deque()
        self._ev: collections.deque = collections.deque(maxlen=4096)
        #: CPU time [s] of the stream thread's bursts: about how long it holds the GIL at a stretch
        self._bursts: collections.deque = collections.deque(maxlen=100_000)
        self._channels: dict[str, Any] = {}
        self._period: dict[str, float] = {}
        self._next: dict[str, float] = {}
        self._next_tick = 0.0
        self._layout = None
        self._tick_names: list[str] = []
        self._tick_radii = np.zeros(0)
        self._description: bytes | None = None
        #: monotonic times the description is due (to new subscribers; 0: at once)
        self._description_due: collections.deque[float] = collections.deque()
        self._subs = 0
        self._desc_subs = 0  # subscriptions to ROBOT_DESCRIPTION
        self._last_sub = 0.0
        self._clients: set[int] = set()
        self._closing = False
        self._closed = False
        self._stats_out: LiveStats | None = None
        self._close_lock = threading.Lock()
        self._ctx = foxglove.Context()  # our own: nothing else logs to the server
        self._assets: Callable[[str], bytes | None] = lambda uri: None
        try:
            self.server = foxglove.start_server(
                name=name, host=host, port=int(port), context=self._ctx, server_listener=_Listener(self),
                asset_handler=lambda uri: self._assets(uri))
        except RuntimeError as e:
            msg = str(e).replace("FoxgloveError: ", "")
            raise LiveError(f"--live: cannot listen on {host}:{port}: {msg}") from None
        self.host, self.port = host, int(self.server.port)
        shown = "127.0.0.1" if host in ("0.0.0.0", "") else host
        self.url = f"ws://{shown}:{self.port}"
        self.stats = LiveStats(self.url)
        if announce:
            reporter.err(f"ncic: live: {self.url}", flush=True)
        self._thread = threading.Thread(target=self._main, name="ncic-live", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ setup (not the hot path)
    def add_topic(self, topic: str, schema: dict | None = None) -> str:
        """Advertise a topic; returns the handle :meth:`push` takes (the topic name)."""
        if topic in self._channels:
            return topic
        import foxglove

        sch = getattr(self.encoder, "schemas", None)
        if schema is not None and isinstance(sch, dict):
            sch.setdefault(topic, schema)
        (spec,) = self.encoder.channels([topic])
        self._channels[topic] = foxglove.Channel(
            topic, schema=foxglove.Schema(name=spec.schema_name, encoding=spec.schema_encoding, data=spec.schema),
            message_encoding=spec.message_encoding, context=self._ctx)
        self._period[topic] = self.period_3d if topic in THREE_D_TOPICS else self.period_plot
        self._next[topic] = 0.0
        return topic

    def add_tick_layout(self, layout, sphere_names: list[str], radii) -> None:
        """Register the per-tick row layout (:mod:`ncic.record.layout`) and advertise its topics."""
        self._tick_names = list(sphere_names)
        self._tick_radii = np.asarray(radii, dtype=float).copy()
        bind = getattr(self.encoder, "bind_layout", None)
        if bind is not None:  # an encoder whose per-tick messages depend on the layout (CDR)
            bind(layout, self._tick_names, self._tick_radii)
        for topic, _m in tick_messages(layout, layout.new_row(), self._tick_names, self._tick_radii):
            self.add_topic(topic, TOPIC_SCHEMAS.get(topic))
        self._layout = layout

    def set_robot_description(self, urdf_text: str, urdf_path: Path | str | None = None) -> None:
        """Publish the URDF on ``/robot_description`` (again to each new subscriber) and serve
        the ``package://`` meshes it names as assets."""
        self.add_topic(ROBOT_DESCRIPTION, ROBOT_DESCRIPTION_SCHEMA)
        self._description = self.encoder.encode(ROBOT_DESCRIPTION, 0.0, {"data": urdf_text})
        self._assets = package_resolver(urdf_path)
        self._description_due.append(0.0)

    def wait_for_client(self, timeout: float, settle: float = 0.3,
                        cancelled: Callable[[], bool] = lambda: False) -> bool:
        """Block until a client has subscribed and sent no new subscription for ``settle`` s,
        ``timeout`` s passed or ``cancelled()`` (a signal). Returns whether a client subscribed."""
        reporter.err(f"ncic: live: waiting up to {timeout:g} s for a client to subscribe", flush=True)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not cancelled():
            if self._subs > 0 and time.monotonic() - self._last_sub >= settle:
                return True
            time.sleep(0.01)
        if self._subs == 0 and not cancelled():
            reporter.err("ncic: live: no client subscribed; running anyway")
        return self._subs > 0

    def attach(self, session, rec=None, handles: dict | None = None):
        """Advertise a run's topics, publish its URDF, wait for a client when asked, and return
        ``(fanout, handles)``: the recorder interface over the recorder (or None) and this stream.

        This is all the runner calls (before the drives are enabled); everything it pushes to
        the returned object then reaches both.
        """
        topics = list(handles) if handles else (
            ["/joint_state", "/end_effector", "/objects", "/virtual_spheres", "/contact", "/loop", "/tf", "/scene"]
            + (["/robust"] if session.run_settings.controller.kind == "robust" else []))
        for topic in topics + [EVENTS_TOPIC]:
            self.add_topic(topic, TOPIC_SCHEMAS[topic])
        lay = getattr(rec, "_layout", None)
        if lay is not None:  # the recorder already has its tick layout: stream those topics too
            self.add_tick_layout(lay, rec._tick_names, rec._tick_radii)
        robot = session.robot
        self.set_robot_description(robot.urdf_text, getattr(robot, "urdf_path", None))
        if self.wait_s > 0:  # a first SIGINT/SIGTERM (the runner counts them) ends the wait
            self.wait_for_client(self.wait_s, cancelled=lambda: getattr(session, "_signals", 0) > 0)
        return Fanout(rec, self), (handles if handles is not None else {topic: topic for topic in topics})

    # ------------------------------------------------------------------ hot path
    def push_tick(self, row: np.ndarray) -> None:
        """Queue one per-tick row when the plot rate is due and a client listens (copied). Never blocks."""
        if not self._subs or self._layout is None:
            return
        now = self._clock()
        nxt = self._next_tick
        if now < nxt:
            return
        # keep the average rate exact (next = previous due time + period) unless far behind
        nxt += self.period_plot
        self._next_tick = nxt if nxt > now else now + self.period_plot
        if len(self._q) >= self._cap:
            self.stats.dropped += 1
            return
        self._q.append((None, float(row[0]), row.copy()))

    def push(self, topic: str, t: float, msg: dict) -> None:
        """Queue one message when its topic's rate is due and a client listens. Never blocks.

        The message is kept by reference until encoded: do not mutate it (or arrays in it) after."""
        if not self._subs:
            return
        now = self._clock()
        nxt = self._next.get(topic)
        if nxt is None or now < nxt:
            return
        nxt += self._period[topic]
        self._next[topic] = nxt if nxt > now else now + self._period[topic]
        if len(self._q) >= self._cap:
            self.stats.dropped += 1
            return
        # by reference: a copy on this thread would cost 15-40 us for a /tf or /scene (C pickler;
        # a Python deep copy ~200 us), one tick in 33 late by that much
        self._q.append((topic, t, msg))

    def event(self, t: float, kind: str, reason: str, data: dict | None = None) -> None:
        """An ``/events`` message; not throttled (events are rare)."""
        if self._closed:
            return
        msg = {"t": float(t), "kind": str(kind), "reason": str(reason)}
        if data is not None:
            msg["data"] = snapshot(data)
        self._ev.append((EVENTS_TOPIC, float(t), msg))

    @property
    def subscribed(self) -> bool:
        return self._subs > 0

    # ------------------------------------------------------------------ the stream's thread
    def _send(self, topic: str, t: float, data: bytes) -> None:
        channel = self._channels.get(topic)
        if channel is not None:
            channel.log(data, log_time=max(0, int(round(t * 1e9))))
            self.stats.sent += 1

    def _one(self, item) -> None:
        topic, t, payload = item
        if topic is None:  # a per-tick row
            for tick_topic, data in self.encoder.encode_tick(self._layout, payload, self._tick_names, self._tick_radii):
                self._send(tick_topic, t, data)
        else:
            self._send(topic, t, self.encoder.encode(topic, t, payload))

    def _main(self) -> None:
        while True:
            try:
                due = self._description_due
                if due and self._description is not None:
                    now = math.inf if self._closing else time.monotonic()
                    if now >= due[0]:  # one send for every copy due by now
                        while due and now >= due[0]:
                            due.popleft()
                        self._send(ROBOT_DESCRIPTION, 0.0, self._description)
                if self._ev:
                    self._one(self._ev.popleft())
                    continue
                if self._q:
                    # a burst of at most burst_s, then hand the GIL back (a real sleep): the
                    # control thread, waking 200 us before its deadline to spin, then finds the
                    # GIL free within one burst
                    # measured in this thread's CPU time: the time it holds the GIL (waiting
                    # for the GIL or being preempted does not count against the budget)
                    t0 = time.thread_time()
                    end = t0 + self._burst_s
                    while self._q:
                        self._one(self._q.popleft())
                        if time.thread_time() >= end and not self._closing:
                            break
                    self._bursts.append(time.thread_time() - t0)
                    if not self._closing:
                        time.sleep(self._yield_s)
                    continue
                if self._closing:
                    return
                time.sleep(self._idle_s)
            except Exception as e:  # a message that cannot be encoded: report once, go on
                if self.stats.error is None:
                    self.stats.error = f"{type(e).__name__}: {e}"
                    reporter.err(f"ncic: live: {self.stats.error}")

    # ------------------------------------------------------------------ close
    def close(self, timeout: float = 10.0) -> LiveStats:
        """Send what is queued, linger while a client is subscribed, stop the server. Idempotent."""
        with self._close_lock:
            return self._close(timeout)

    def _close(self, timeout: float) -> LiveStats:
        if self._stats_out is not None:
            return self._stats_out
        if self._desc_subs > 0:  # a last copy (the closing pass sends what is due), then the linger
            self._description_due.append(0.0)
        self._closing = True
        self._thread.join(timeout)
        self._closed = True
        if self._subs > 0 and self.linger_s > 0:
            time.sleep(self.linger_s)
        self.stats.clients_seen = len(self._clients)
        if self._bursts:
            b = np.asarray(self._bursts) * 1e6
            self.stats.burst_p99_us, self.stats.burst_max_us = float(np.percentile(b, 99)), float(b.max())
        self.server.stop()
        self._stats_out = self.stats
        reporter.err(self.stats.line(), flush=True)
        return self.stats

    def __enter__(self) -> LiveStream:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Fanout:
    """The recorder's interface over the recorder (may be None) and the live stream.

    Handles: the recorder's own (ints, mapped back to topics for the stream) or topic names.
    ``close`` closes the recorder first (its stats are returned), then the stream.
    """

    def __init__(self, rec, live: LiveStream) -> None:
        self.rec = rec
        self.live = live
        self._topic_of: dict = {h: topic for topic, h in (rec.topics.items() if rec is not None else ())}

    def add_topic(self, topic: str, schema: dict):
        handle = self.rec.add_topic(topic, schema) if self.rec is not None else topic
        self._topic_of[handle] = topic
        self.live.add_topic(topic, schema)
        return handle

    def push(self, handle, t: float, msg: dict) -> None:
        if self.rec is not None:
            self.rec.push(handle, t, msg)
        self.live.push(self._topic_of.get(handle, handle), t, msg)

    def add_tick_layout(self, layout, sphere_names: list[str], radii) -> None:
        if self.rec is not None:
            self.rec.add_tick_layout(layout, sphere_names, radii)
        self.live.add_tick_layout(layout, sphere_names, radii)

    def push_tick(self, row: np.ndarray) -> None:
        if self.rec is not None:
            self.rec.push_tick(row)
        self.live.push_tick(row)

    def event(self, t: float, kind: str, reason: str, data: dict | None = None) -> None:
        if self.rec is not None:
            self.rec.event(t, kind, reason, data)
        self.live.event(t, kind, reason, data)

    def failure(self) -> str | None:
        """The recorder's failure (the runner polls it; the live stream never fails a run)."""
        return self.rec.failure() if self.rec is not None else None

    @property
    def dropped(self) -> int:
        return self.rec.dropped if self.rec is not None else 0

    @property
    def topics(self) -> dict:
        return self.rec.topics if self.rec is not None else {topic: topic for topic in self.live._channels}

    def close(self, timeout: float = 30.0):
        try:
            return self.rec.close(timeout) if self.rec is not None else None
        finally:
            self.live.close()
