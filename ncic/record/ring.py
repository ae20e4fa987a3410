"""Single-producer / single-consumer byte ring in POSIX shared memory.

The control process (producer) appends length-prefixed records; the writer process
(consumer) takes them out. No locks: the producer owns ``write_pos``, the consumer owns
``read_pos``; both are monotonically increasing byte counts (never wrapped), stored as aligned
64-bit words so each store is a single machine store. The producer copies the payload *before*
publishing the new ``write_pos``, and the consumer reads the payload *before* publishing the new
``read_pos``, so neither ever sees a half-written record (x86-64 store order is TSO; CPython's
interpreter issues these stores in program order).

Header words (uint64): 0 write_pos, 1 read_pos, 2 dropped, 3 pushed, 4 consumed, 5 last_drop_t
(float64 bit pattern), 6 closing, 7 spare.
"""

from __future__ import annotations

import os
import secrets
import struct
from multiprocessing import shared_memory

import numpy as np

HEADER_BYTES = 64
W, R, DROPPED, PUSHED, CONSUMED, LAST_DROP_T, CLOSING = range(7)
_LEN = struct.Struct("<I")


class ShmRing:
    """Byte ring of ``capacity`` bytes after a 64-byte header in a SharedMemory block."""

    def __init__(self, capacity: int | None = None, name: str | None = None):
        if name is None:
            assert capacity is not None and capacity > 16
            # named after the creating pid, so a segment left by a SIGKILLed process group is
            # attributable (and removable: /dev/shm/ncic-rec-<pid>-*)
            self.shm = shared_memory.SharedMemory(
                name=f"ncic-rec-{os.getpid()}-{secrets.token_hex(4)}", create=True, size=HEADER_BYTES + capacity
            )
            self.owner = True
        else:
            self.shm = shared_memory.SharedMemory(name=name)
            self.owner = False
        self.buf = self.shm.buf
        self.hdr = self.buf[:HEADER_BYTES].cast("Q")
        self.hdr_d = self.buf[:HEADER_BYTES].cast("d")
        self.data = self.buf[HEADER_BYTES:]
        self.capacity = len(self.data) if capacity is None else capacity
        if self.owner:
            for i in range(8):
                self.hdr[i] = 0
            # touch every page now: the segment is then resident from the start and the control
            # process's RSS does not creep up while the ring fills for the first time
            np.frombuffer(self.data, dtype=np.uint8)[:] = 0

    @property
    def name(self) -> str:
        return self.shm.name

    # ------------------------------------------------------------------ producer side
    def try_write(self, payload: bytes) -> bool:
        """Append one record if it fits; never waits. Returns False when the ring is full."""
        n = len(payload) + 4
        w = self.hdr[W]
        if self.capacity - (w - self.hdr[R]) < n:
            return False
        self._copy_in(w, _LEN.pack(len(payload)))
        self._copy_in(w + 4, payload)
        self.hdr[W] = w + n  # publish after the bytes are in place
        return True

    def _copy_in(self, pos: int, b: bytes) -> None:
        cap = self.capacity
        i = pos % cap
        k = min(len(b), cap - i)
        self.data[i : i + k] = b[:k]
        if k < len(b):
            self.data[: len(b) - k] = b[k:]

    # ------------------------------------------------------------------ consumer side
    def read_available(self, limit: int = 1 << 30) -> list[bytes]:
        """Take out up to ``limit`` whole records that the producer has published."""
        out: list[bytes] = []
        r = self.hdr[R]
        w = self.hdr[W]
        while r < w and len(out) < limit:
            (n,) = _LEN.unpack(self._copy_out(r, 4))
            out.append(self._copy_out(r + 4, n))
            r += 4 + n
        self.hdr[R] = r  # free the space only after the bytes were copied out
        return out

    def _copy_out(self, pos: int, n: int) -> bytes:
        cap = self.capacity
        i = pos % cap
        k = min(n, cap - i)
        if k == n:
            return bytes(self.data[i : i + n])
        return bytes(self.data[i : i + k]) + bytes(self.data[: n - k])

    def close(self, unlink: bool | None = None) -> None:
        for v in (self.hdr, self.hdr_d, self.data):
            v.release()
        self.buf = None
        self.shm.close()
        if self.owner if unlink is None else unlink:
            try:
                self.shm.unlink()
            except FileNotFoundError:
                pass


class RowRing:
    """Single-producer / single-consumer ring of fixed-size float64 rows in shared memory.

    The per-tick record (:mod:`ncic.record.layout`) goes in as one ``arr[slot] = row`` copy: no
    pickling, no length prefix. Header words (uint64): 0 rows written, 1 rows read; same
    publish-after-copy protocol as :class:`ShmRing`.
    """

    def __init__(self, slots: int | None = None, width: int | None = None, name: str | None = None):
        if name is None:
            assert slots is not None and slots >= 1 and width is not None and width >= 1
            self.shm = shared_memory.SharedMemory(
                name=f"ncic-rec-{os.getpid()}-{secrets.token_hex(4)}", create=True,
                size=HEADER_BYTES + slots * width * 8)
            self.owner = True
        else:
            self.shm = shared_memory.SharedMemory(name=name)
            self.owner = False
            assert slots is not None and width is not None
        self.slots, self.width = int(slots), int(width)
        self.hdr = self.shm.buf[:HEADER_BYTES].cast("Q")
        self.arr = np.ndarray((self.slots, self.width), dtype=np.float64, buffer=self.shm.buf, offset=HEADER_BYTES)
        if self.owner:
            self.hdr[0] = self.hdr[1] = 0
            self.arr[:] = 0.0  # resident from the start (see ShmRing)

    @property
    def name(self) -> str:
        return self.shm.name

    def addresses(self) -> tuple[int, int]:
        """(address of the header words, address of row slot 0): for a producer in compiled code
        (``ncic.sim_kernel.cl_record``), which copies a row into slot ``hdr[0] % slots`` when
        ``hdr[0] − hdr[1] < slots`` and leaves the publish (``hdr[0] += 1``) to the caller, in
        Python after the call — so the row is in place before the writer can see it."""
        hdr = np.ndarray((2,), dtype=np.uint64, buffer=self.shm.buf)
        return int(hdr.__array_interface__["data"][0]), int(self.arr.__array_interface__["data"][0])

    def try_write(self, row: np.ndarray) -> bool:
        w = self.hdr[0]
        if w - self.hdr[1] >= self.slots:
            return False
        self.arr[w % self.slots] = row
        self.hdr[0] = w + 1
        return True

    def read_available(self, limit: int = 1 << 30) -> np.ndarray:
        """A copy of up to ``limit`` published rows, oldest first (frees their slots)."""
        r, w = self.hdr[1], self.hdr[0]
        n = min(w - r, limit)
        if n <= 0:
            return self.arr[:0].copy()
        i = r % self.slots
        if i + n <= self.slots:
            out = self.arr[i:i + n].copy()
        else:
            out = np.concatenate([self.arr[i:], self.arr[: n - (self.slots - i)]])
        self.hdr[1] = r + n  # free the slots only after the rows were copied out
        return out

    def close(self, unlink: bool | None = None) -> None:
        self.hdr.release()
        del self.arr
        self.shm.close()
        if self.owner if unlink is None else unlink:
            try:
                self.shm.unlink()
            except FileNotFoundError:
                pass
