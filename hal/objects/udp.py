"""``objects.source.kind: udp``: object points from any tracker that sends a datagram.

A worker thread receives datagrams (``hal/objects/udp_datagram.md``, JSON or binary) on
``host:port`` and publishes each accepted one as a frame:

* **order** — a frame is accepted only if its sequence number is newer than the last accepted
  one (serial-number order on 32 bits): duplicates and late (reordered) frames are dropped and
  counted; gaps are counted as lost. After ``restart_s`` without a frame any number starts a
  new stream (a restarted sender);
* **frame id** — with ``frame`` set, datagrams of another frame id are dropped;
* **transform** — positions go from the sender's frame to the world: ``x_w = R x_s + t``;
* **points** — each configured point (fixed order, fixed count) takes the datagram's object
  of its id (or name); a point absent from the datagram is invalid in that frame;
* **latency** — capture time on the receiver's clock is ``stamp + clock_offset_s``; latency =
  receive time − that, kept as p50/p95/max (``stats()``, the run's ``/events``).
"""

from __future__ import annotations

import socket
from typing import Any

import numpy as np

from hal.objects.base import ObjectSource
from hal.objects.config import UdpSourceCfg
from hal.objects.datagram import DatagramError, decode, seq_newer
from hal.objects.registry import SourceContext, register_source, world_planes


class UdpSource(ObjectSource):
    kind = "udp"

    def __init__(self, cfg: UdpSourceCfg, planes: tuple = ()) -> None:
        super().__init__([p.name for p in cfg.points], planes, cfg.rate_hz, cfg.stale_s)
        self.cfg = cfg
        self.T = cfg.transform.as_matrix()
        self._slot_by_id = {i: k for k, i in enumerate(cfg.ids())}
        self._slot_by_name = {p.name: k for k, p in enumerate(cfg.points)}
        self.sock: socket.socket | None = None
        self.address: tuple[str, int] | None = None
        self.counts = {"received": 0, "accepted": 0, "duplicate": 0, "out_of_order": 0, "lost": 0,
                       "malformed": 0, "wrong_frame": 0, "unknown_objects": 0}
        self.last_error: str | None = None
        self._last_seq: int | None = None
        self._last_accept = 0.0

    def _on_configure(self) -> None:
        from hal.errors import ConfigError

        try:
            info = socket.getaddrinfo(self.cfg.host, self.cfg.port, type=socket.SOCK_DGRAM)
            fam, _, _, _, addr = info[0]
            s = socket.socket(fam, socket.SOCK_DGRAM)
        except OSError as e:
            raise ConfigError(f"objects.source.host: cannot resolve {self.cfg.host!r}: {e.strerror or e}") from None
        try:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            s.bind(addr)
        except OSError as e:
            s.close()
            raise ConfigError(f"objects.source.port: cannot bind {self.cfg.host}:{self.cfg.port}: "
                              f"{e.strerror or e}") from None
        s.settimeout(0.05)  # the worker checks for stop this often
        self.sock = s
        self.address = s.getsockname()[:2]

    def _on_close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None

    def describe(self) -> str:
        host, port = self.address or (self.cfg.host, self.cfg.port)
        return f"udp {host}:{port} ({self.cfg.format}), points {', '.join(self.names)}"

    # --- the worker -----------------------------------------------------------------------
    def _run(self) -> None:
        sock = self.sock
        while not self._stop.is_set():
            try:
                data = sock.recv(65535)
            except TimeoutError:
                continue
            except OSError:
                if self._stop.is_set():
                    return
                raise
            self.handle(data, self.clock())

    def handle(self, data: bytes, received: float) -> bool:
        """Decode, order, transform and publish one datagram; True if it was accepted."""
        c = self.counts
        c["received"] += 1
        try:
            d = decode(data, self.cfg.format)
        except DatagramError as e:
            c["malformed"] += 1
            self.last_error = str(e)
            return False
        if self.cfg.frame is not None and d.frame != self.cfg.frame:
            c["wrong_frame"] += 1
            return False
        last = self._last_seq
        restart = last is not None and received - self._last_accept > self.cfg.restart_s
        if last is not None and not restart:
            if d.seq == last:
                c["duplicate"] += 1
                return False
            if not seq_newer(d.seq, last):
                c["out_of_order"] += 1
                return False
            c["lost"] += ((d.seq - last) & 0xFFFFFFFF) - 1
        self._last_seq, self._last_accept = d.seq, received
        n = len(self.names)
        pos = np.zeros((n, 3))
        valid = np.zeros(n, dtype=bool)
        for i, name, p, v in zip(d.ids, d.names, d.positions, d.valid):
            k = self._slot_by_id.get(i) if i is not None else self._slot_by_name.get(name)
            if k is None:
                c["unknown_objects"] += 1
                continue
            pos[k] = p
            valid[k] = bool(v) and bool(np.all(np.isfinite(p)))
        pos = pos @ self.T[:3, :3].T + self.T[:3, 3]
        pos[~valid] = 0.0
        c["accepted"] += 1
        self.publish(pos, valid, d.stamp + self.cfg.clock_offset_s)
        return True

    def _extra_stats(self) -> dict[str, Any]:
        return dict(self.counts)


@register_source("udp")
def _make(ctx: SourceContext) -> UdpSource:
    return UdpSource(ctx.cfg, world_planes(ctx.run_config))
