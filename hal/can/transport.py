"""Opening CAN buses through python-can only (no hand-written socket code), and watching them.

``open_bus`` is ``can.Bus(interface=..., channel=..., bitrate=..., **options)`` with the FD
flags added when the bus is CAN FD. :class:`BusWatch` is a python-can listener that records
error frames and receive errors (bus-off on SocketCAN shows as either), so the cyclic path can
raise :class:`HalError` with the reason at the next read/write.
"""

from __future__ import annotations

import can

from hal.base import HalError
from hal.can.config import BusConfig


def open_bus(cfg: BusConfig) -> can.BusABC:
    kwargs = dict(cfg.options)
    if cfg.fd:
        kwargs["fd"] = True
        if cfg.data_bitrate:
            kwargs["data_bitrate"] = cfg.data_bitrate
    try:
        return can.Bus(interface=cfg.interface, channel=cfg.channel, bitrate=cfg.bitrate, **kwargs)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        raise HalError(f"bus {cfg.name}: cannot open {cfg.interface}:{cfg.channel} ({exc})") from exc


class BusWatch(can.Listener):
    """Remembers the first bus error seen (error frame, receive error)."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.error: str | None = None

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_error_frame and self.error is None:
            self.error = f"bus {self.name}: error frame received (id 0x{msg.arbitration_id:X}, data {msg.data.hex()})"

    def on_error(self, exc: Exception) -> None:
        if self.error is None:
            self.error = f"bus {self.name}: receive failed ({exc}) — bus-off or adapter lost"

    def check(self) -> None:
        if self.error is not None:
            raise HalError(self.error)


def frame(can_id: int, size: int, fd: bool = False) -> can.Message:
    """A standard-ID frame of ``size`` zero data bytes, to be filled in place (``struct.pack_into``
    on its ``data``) and sent every cycle: python-can's send copies or serialises the frame
    before it returns, so one object can carry every cycle's value (no Message built per frame
    on the control thread: ~1.3 µs each)."""
    return can.Message(arbitration_id=can_id, data=bytearray(size), is_extended_id=False, is_fd=fd and size > 8)


def send_frame(bus: can.BusABC, name: str, msg: can.Message) -> None:
    """Send a prepared frame (:func:`frame`); any python-can failure is a HalError."""
    try:
        bus.send(msg)
    except (can.CanError, OSError, ValueError) as exc:
        raise HalError(f"bus {name}: send of 0x{msg.arbitration_id:X} failed ({exc})") from exc


def send(bus: can.BusABC, name: str, can_id: int, data: bytes, fd: bool = False) -> None:
    """Send one frame built from ``data`` (:func:`send_frame`); any python-can failure (a bad
    payload, bus-off, closed, buffer full) is a HalError."""
    try:
        msg = can.Message(arbitration_id=can_id, data=data, is_extended_id=False, is_fd=fd and len(data) > 8)
    except ValueError as exc:
        raise HalError(f"bus {name}: send of 0x{can_id:X} failed ({exc})") from exc
    send_frame(bus, name, msg)
