"""A simulated Lawicel/SLCAN serial CAN adapter on a pty, bridging to a python-can ``virtual`` bus.

python-can's ``slcan`` interface opens the pty's slave device like a USB adapter; this adapter
answers on the master side (ASCII, ``\\r``-terminated): ``S0``–``S8`` set bit rate (closed
only), ``O`` open, ``L`` listen-only, ``C`` close, ``V``/``N`` version/serial, ``tIIILDD..`` /
``TIIIIIIIILDD..`` send standard/extended frame (ack ``z\\r`` / ``Z\\r``), ``rIIIL`` remote;
``\\r`` acks, BEL (``\\a``) for an error. Frames on the virtual bus go out as ``tIIILDD..\\r``
while the channel is open.
"""

from __future__ import annotations

import os
import threading
import tty

import can

from hal.can.pty_lines import pty_lines

BITRATES = {"S0": 10_000, "S1": 20_000, "S2": 50_000, "S3": 100_000, "S4": 125_000, "S5": 250_000,
            "S6": 500_000, "S7": 750_000, "S8": 1_000_000}


class SimSlcanAdapter:
    def __init__(self, channel: str | int) -> None:
        self.master_fd, self.slave_fd = os.openpty()
        tty.setraw(self.slave_fd)
        self.device = os.ttyname(self.slave_fd)
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.is_open = False
        self.bitrate: int | None = None
        self.log: list[str] = []  # commands received (not frames), for inspection
        self.frames_in = 0
        self._wlock = threading.Lock()
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._serial_loop, daemon=True, name="slcan-rx"),
                         threading.Thread(target=self._can_loop, daemon=True, name="slcan-tx")]
        for t in self._threads:
            t.start()

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(1.0)
        self.bus.shutdown()
        for fd in (self.master_fd, self.slave_fd):
            try:
                os.close(fd)
            except OSError:
                pass

    def _out(self, s: str) -> None:
        with self._wlock:
            os.write(self.master_fd, s.encode())

    def handle(self, cmd: str) -> str:
        """Answer one command (without its ``\\r``); returns the reply to write."""
        if not cmd:
            return "\r"
        c = cmd[0]
        if c in "tTr":
            if not self.is_open:
                return "\a"
            ext = c == "T"
            n_id = 8 if ext else 3
            try:
                cid = int(cmd[1:1 + n_id], 16)
                dlc = int(cmd[1 + n_id])
                data = bytes.fromhex(cmd[2 + n_id:2 + n_id + 2 * dlc]) if c != "r" else b""
            except ValueError:
                return "\a"
            self.frames_in += 1
            self.bus.send(can.Message(arbitration_id=cid, data=data, is_extended_id=ext,
                                      is_remote_frame=c == "r", dlc=dlc))
            return "Z\r" if ext else "z\r"
        self.log.append(cmd)
        if cmd in BITRATES:
            if self.is_open:
                return "\a"
            self.bitrate = BITRATES[cmd]
            return "\r"
        if c in "OL":
            self.is_open = True
            return "\r"
        if c == "C":
            self.is_open = False
            return "\r"
        if c == "V":
            return "V1013\r"
        if c == "N":
            return "NSIM1\r"
        return "\a"

    def _serial_loop(self) -> None:
        for line in pty_lines(self.master_fd, b"\r", self._stop, 0.01):
            self._out(self.handle(line))

    def _can_loop(self) -> None:
        while not self._stop.is_set():
            m = self.bus.recv(0.01)
            if m is None or not self.is_open or m.is_error_frame:
                continue
            if m.is_extended_id:
                s = f"T{m.arbitration_id:08X}{m.dlc:d}"
            else:
                s = f"t{m.arbitration_id:03X}{m.dlc:d}"
            try:
                self._out(s + bytes(m.data).hex().upper() + "\r")
            except OSError:
                return
