"""Line-oriented reading of a pty master: what the simulated serial devices (the ODrive and
the slcan adapter) share."""

from __future__ import annotations

import os
import select
import threading
from collections.abc import Callable, Iterator


def pty_lines(fd: int, terminator: bytes, stop: threading.Event, poll_s: float,
              on_poll: Callable[[], None] | None = None) -> Iterator[str]:
    """Yield the decoded lines written to ``fd`` (split on ``terminator``) until ``stop`` is set
    or the pty closes; ``on_poll`` runs at every wake-up (at least every ``poll_s``)."""
    buf = b""
    while not stop.is_set():
        r, _, _ = select.select([fd], [], [], poll_s)
        if on_poll is not None:
            on_poll()
        if not r:
            continue
        try:
            buf += os.read(fd, 4096)
        except OSError:
            return
        while terminator in buf:
            line, buf = buf.split(terminator, 1)
            yield line.decode(errors="replace")
