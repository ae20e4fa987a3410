"""Lean frame codecs for the cyclic path: CiA 402 PDOs as ``struct`` layouts, and the MIT protocol.

On a 2-core machine canopen's PDO objects cost ≈137 µs per 7-drive cycle against ≈56 µs for a
plain ``struct`` codec (tools/bench_can.py), so canopen configures the PDO mapping (SDO) and the cyclic frames are
packed here, from the very mapping that was written to the drive.
"""

from __future__ import annotations

import functools
import struct
from dataclasses import dataclass

from hal.can.config import MitLimits

# --- CiA 402 PDOs -------------------------------------------------------------------------

CONTROLWORD, STATUSWORD = 0x6040, 0x6041
MODES, MODES_DISPLAY = 0x6060, 0x6061
POSITION_ACTUAL, VELOCITY_ACTUAL = 0x6064, 0x606C
TARGET_TORQUE, TORQUE_ACTUAL, RATED_TORQUE = 0x6071, 0x6077, 0x6076

#: signedness of the objects a PDO may carry (CiA 402 data types)
SIGNED = {CONTROLWORD: False, STATUSWORD: False, MODES: True, MODES_DISPLAY: True,
          POSITION_ACTUAL: True, VELOCITY_ACTUAL: True, TARGET_TORQUE: True, TORQUE_ACTUAL: True}
_CODE = {(8, True): "b", (8, False): "B", (16, True): "h", (16, False): "H", (32, True): "i", (32, False): "I"}

#: the mapping this backend writes: RPDO1 = controlword + target torque; TPDO1 = statusword,
#: position, torque; TPDO2 = velocity (10 bytes of TPDO do not fit one classic frame).
RPDO_MAP = ((CONTROLWORD, 16), (TARGET_TORQUE, 16))
TPDO_MAPS_CLASSIC = (((STATUSWORD, 16), (POSITION_ACTUAL, 32), (TORQUE_ACTUAL, 16)), ((VELOCITY_ACTUAL, 32),))
TPDO_MAPS_FD = (((STATUSWORD, 16), (POSITION_ACTUAL, 32), (TORQUE_ACTUAL, 16), (VELOCITY_ACTUAL, 32)),)


@functools.cache
def _struct_of(entries: tuple[tuple[int, int], ...]) -> struct.Struct:
    """The little-endian ``struct`` of a PDO's mapped objects, built once per mapping (the cyclic
    path packs and unpacks with it every cycle)."""
    return struct.Struct("<" + "".join(_CODE[(bits, SIGNED.get(i, False))] for i, bits in entries))


@dataclass(frozen=True)
class PdoLayout:
    """One PDO: its COB-ID and the (index, bits) of its mapped objects, little-endian packed."""

    cob_id: int
    entries: tuple[tuple[int, int], ...]

    @property
    def fmt(self) -> struct.Struct:
        return _struct_of(self.entries)

    @property
    def indices(self) -> tuple[int, ...]:
        return tuple(i for i, _ in self.entries)

    @property
    def size(self) -> int:
        return sum(b for _, b in self.entries) // 8

    @staticmethod
    def from_mapping(cob_id: int, mapping: list[int]) -> PdoLayout:
        """From the raw 0x1600/0x1A00 entries ``index << 16 | sub << 8 | bits``."""
        return PdoLayout(cob_id, tuple((m >> 16, m & 0xFF) for m in mapping if m))


# --- MIT protocol (mini-cheetah / CubeMars AK / T-motor) ---------------------------------

MIT_ENTER = bytes.fromhex("FFFFFFFFFFFFFFFC")
MIT_EXIT = bytes.fromhex("FFFFFFFFFFFFFFFD")
MIT_ZERO = bytes.fromhex("FFFFFFFFFFFFFFFE")
P_BITS, V_BITS, KP_BITS, KD_BITS, T_BITS = 16, 12, 12, 12, 12


def float_to_uint(x: float, lo: float, hi: float, bits: int) -> int:
    """Fixed-point field: round((x − lo)(2ᵇ − 1)/(hi − lo)), x clipped to [lo, hi].

    The firmware truncates; rounding here halves the worst-case error to step/2.
    """
    x = min(max(x, lo), hi)
    return int(round((x - lo) * ((1 << bits) - 1) / (hi - lo)))


def uint_to_float(u: int, lo: float, hi: float, bits: int) -> float:
    """Inverse of :func:`float_to_uint`: lo + u (hi − lo)/(2ᵇ − 1)."""
    return lo + u * (hi - lo) / ((1 << bits) - 1)


def quantum(lo: float, hi: float, bits: int) -> float:
    """Step of a fixed-point field, (hi − lo)/(2ᵇ − 1)."""
    return (hi - lo) / ((1 << bits) - 1)


def mit_pack_command(lim: MitLimits, p: float, v: float, kp: float, kd: float, t: float) -> bytes:
    """The 8-byte command: p[16] v[12] kp[12] kd[12] t[12], big-endian bit order."""
    p_int = float_to_uint(p, -lim.p_max, lim.p_max, P_BITS)
    v_int = float_to_uint(v, -lim.v_max, lim.v_max, V_BITS)
    kpi = float_to_uint(kp, 0.0, lim.kp_max, KP_BITS)
    kdi = float_to_uint(kd, 0.0, lim.kd_max, KD_BITS)
    t_int = float_to_uint(t, -lim.t_max, lim.t_max, T_BITS)
    return bytes((p_int >> 8, p_int & 0xFF, v_int >> 4, ((v_int & 0xF) << 4) | (kpi >> 8), kpi & 0xFF,
                  kdi >> 4, ((kdi & 0xF) << 4) | (t_int >> 8), t_int & 0xFF))


def mit_unpack_command(lim: MitLimits, d: bytes) -> tuple[float, float, float, float, float]:
    """(p, v, kp, kd, t) of an 8-byte command (what the actuator's firmware does)."""
    p_int = (d[0] << 8) | d[1]
    v_int = (d[2] << 4) | (d[3] >> 4)
    kpi = ((d[3] & 0xF) << 8) | d[4]
    kdi = (d[5] << 4) | (d[6] >> 4)
    t_int = ((d[6] & 0xF) << 8) | d[7]
    return (uint_to_float(p_int, -lim.p_max, lim.p_max, P_BITS), uint_to_float(v_int, -lim.v_max, lim.v_max, V_BITS),
            uint_to_float(kpi, 0.0, lim.kp_max, KP_BITS), uint_to_float(kdi, 0.0, lim.kd_max, KD_BITS),
            uint_to_float(t_int, -lim.t_max, lim.t_max, T_BITS))


def mit_pack_reply(lim: MitLimits, motor_id: int, p: float, v: float, t: float) -> bytes:
    """The 6-byte reply: id[8] p[16] v[12] t[12]."""
    p_int = float_to_uint(p, -lim.p_max, lim.p_max, P_BITS)
    v_int = float_to_uint(v, -lim.v_max, lim.v_max, V_BITS)
    t_int = float_to_uint(t, -lim.t_max, lim.t_max, T_BITS)
    return bytes((motor_id & 0xFF, p_int >> 8, p_int & 0xFF, v_int >> 4, ((v_int & 0xF) << 4) | (t_int >> 8),
                  t_int & 0xFF))


def mit_unpack_reply(lim: MitLimits, d: bytes) -> tuple[int, float, float, float]:
    """(motor id, p, v, t) of a 6-byte reply."""
    p_int = (d[1] << 8) | d[2]
    v_int = (d[3] << 4) | (d[4] >> 4)
    t_int = ((d[4] & 0xF) << 8) | d[5]
    return (d[0], uint_to_float(p_int, -lim.p_max, lim.p_max, P_BITS),
            uint_to_float(v_int, -lim.v_max, lim.v_max, V_BITS), uint_to_float(t_int, -lim.t_max, lim.t_max, T_BITS))
