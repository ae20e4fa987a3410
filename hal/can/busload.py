"""Worst-case CAN bus utilisation of one control cycle, per bus, with a verdict against a limit.

Classic CAN, 11-bit identifier, n data bytes, worst-case bit stuffing (Davis, Burns, Bril,
Lukkien 2007, eq. (3)), interframe space included:

    bits(n) = 8n + 47 + ⌊(34 + 8n − 1)/4⌋            (SYNC: 55, 4 bytes: 95, 8 bytes: 135)

CAN FD (11-bit id): the arbitration phase (SOF…BRS, 17 bits + ≤4 stuff bits) and the tail
(CRC delimiter, ACK, EOF, IFS: 13 bits) run at the nominal rate; ESI, DLC, data, the stuff
count (5 bits incl. its fixed stuff bit) and the CRC (17 bits up to 16 bytes, else 21, plus one
fixed stuff bit per 4) run at the data rate, with dynamic stuffing ⌊(5 + 8n − 1)/4⌋ before the
CRC.

Per cycle, CiA 402: one SYNC + per drive one RPDO (4 bytes) + the TPDOs (8 + 4 bytes classic,
12 bytes FD); MIT: per actuator one 8-byte command + one 6-byte reply; heartbeats add
``bits(1)·drives·period/heartbeat_period``. For example, 7 CiA 402 drives with one 8-byte TPDO
come to ≈1.7 ms at 1 Mbit/s, i.e. one classic bus carries 2–3 drives at 1 kHz.
"""

from __future__ import annotations

from dataclasses import dataclass

from hal.can.config import CanBackendConfig
from hal.can.profile import PROFILES

_FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def classic_frame_bits(n: int) -> int:
    """Worst-case bits on the wire of a classic 11-bit-id frame with n data bytes (incl. IFS)."""
    if not 0 <= n <= 8:
        raise ValueError("classic CAN carries 0..8 bytes")
    return 8 * n + 47 + (34 + 8 * n - 1) // 4


def fd_frame_time(n: int, nominal: float, data: float) -> float:
    """Worst-case duration [s] of an FD 11-bit-id frame with n bytes (padded to a valid DLC)."""
    n = next(L for L in _FD_LENGTHS if L >= n)
    crc = 17 if n <= 16 else 21
    nominal_bits = 17 + (17 - 1) // 4 + 13
    data_bits = 1 + 4 + 8 * n + (5 + 8 * n - 1) // 4 + 5 + crc + -(-crc // 4)
    return nominal_bits / nominal + data_bits / data


@dataclass(frozen=True)
class BusLoad:
    bus: str
    drives: int
    frames_per_cycle: int
    busy_per_cycle: float  # seconds of bus time per control cycle
    load: float  # busy_per_cycle * rate_hz
    limit: float
    ok: bool

    def __str__(self) -> str:
        verdict = "ok" if self.ok else "OVER LIMIT"
        return (f"bus {self.bus}: {self.drives} drives, {self.frames_per_cycle} frames, "
                f"{self.busy_per_cycle * 1e6:.0f} µs/cycle, load {100 * self.load:.1f} % "
                f"(limit {100 * self.limit:.0f} %): {verdict}")


def bus_load(cfg: CanBackendConfig, rate_hz: float, limit: float | None = None) -> list[BusLoad]:
    """Utilisation of each configured CAN bus at ``rate_hz`` control cycles per second, from the
    frames the profile sends per cycle (:meth:`hal.can.profile.DriveProfile.cycle_frames`)."""
    limit = cfg.bus_load_limit if limit is None else limit
    profile = PROFILES.get(cfg.profile)
    out = []
    for b in cfg.buses:
        data_rate = b.data_bitrate or b.bitrate

        def frame_time(n: int, b=b, data_rate: float = data_rate) -> float:
            return fd_frame_time(n, b.bitrate, data_rate) if b.fd else classic_frame_bits(n) / b.bitrate

        drives = len(b.drives)
        frames = profile.cycle_frames(b, cfg)
        busy = sum(frame_time(n) for n in frames.per_bus) + drives * sum(frame_time(n) for n in frames.per_drive)
        busy += drives * sum(frame_time(n) / (rate_hz * every) for n, every in frames.periodic)
        count = len(frames.per_bus) + drives * len(frames.per_drive)
        load = busy * rate_hz
        out.append(BusLoad(b.name, drives, count, busy, load, limit, load <= limit))
    return out
