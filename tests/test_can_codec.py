"""MIT fixed-point codec, CiA 402 torque/position units, bus load, config templates."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from pydantic import ValidationError

from hal.can import codec
from hal.can.busload import bus_load, classic_frame_bits, fd_frame_time
from hal.can.config import CanBackendConfig, DriveConfig, MitLimits
from hal.can.units import JointUnits

ROOT = Path(__file__).resolve().parents[1]


def test_mit_quantisation_steps_follow_bit_widths():
    lim = MitLimits(p_max=12.5, v_max=50.0, t_max=18.0, kp_max=500.0, kd_max=5.0)
    assert codec.quantum(-lim.p_max, lim.p_max, 16) == pytest.approx(25.0 / 65535)
    assert codec.quantum(-lim.v_max, lim.v_max, 12) == pytest.approx(100.0 / 4095)
    assert codec.quantum(-lim.t_max, lim.t_max, 12) == pytest.approx(36.0 / 4095)
    assert codec.quantum(0, lim.kp_max, 12) == pytest.approx(500.0 / 4095)


def test_mit_command_and_reply_round_trip_within_half_a_step():
    lim = MitLimits(p_max=12.5, v_max=50.0, t_max=18.0, kp_max=500.0, kd_max=5.0)
    rng = np.random.default_rng(0)
    steps = np.array([25 / 65535, 100 / 4095, 500 / 4095, 5 / 4095, 36 / 4095])
    for _ in range(500):
        x = np.array([rng.uniform(-12.5, 12.5), rng.uniform(-50, 50), rng.uniform(0, 500),
                      rng.uniform(0, 5), rng.uniform(-18, 18)])
        data = codec.mit_pack_command(lim, *x)
        assert len(data) == 8
        y = np.array(codec.mit_unpack_command(lim, data))
        assert np.all(np.abs(y - x) <= steps / 2 + 1e-12)
        rep = codec.mit_pack_reply(lim, 7, x[0], x[1], x[4])
        assert len(rep) == 6 and rep[0] == 7
        mid, p, v, t = codec.mit_unpack_reply(lim, rep)
        assert mid == 7
        assert abs(p - x[0]) <= steps[0] / 2 + 1e-12 and abs(v - x[1]) <= steps[1] / 2 + 1e-12
        assert abs(t - x[4]) <= steps[4] / 2 + 1e-12


def test_mit_bit_layout_and_special_frames():
    lim = MitLimits()
    # extremes: all-ones fields except kp/kd = 0
    d = codec.mit_pack_command(lim, lim.p_max, lim.v_max, 0.0, 0.0, lim.t_max)
    assert d == bytes([0xFF, 0xFF, 0xFF, 0xF0, 0x00, 0x00, 0x0F, 0xFF])
    d = codec.mit_pack_command(lim, -lim.p_max, -lim.v_max, lim.kp_max, lim.kd_max, -lim.t_max)
    assert d == bytes([0x00, 0x00, 0x00, 0x0F, 0xFF, 0xFF, 0xF0, 0x00])
    assert codec.MIT_ENTER[-1] == 0xFC and codec.MIT_EXIT[-1] == 0xFD and codec.MIT_ZERO[-1] == 0xFE
    assert codec.MIT_ENTER[:7] == b"\xff" * 7


def test_cia402_torque_units_per_mille_gear_direction():
    u = JointUnits(gear_ratio=10.0, direction=-1, rated_torque=0.5, counts_per_rad=1000.0)
    # joint 1 N·m through 10:1 is 0.1 N·m at the motor, reversed: -200 ‰ of 0.5 N·m
    assert u.torque_to_permille(1.0) == -200
    assert u.permille_to_torque(-200) == pytest.approx(1.0)
    assert u.torque_step() == pytest.approx(10 * 0.5 / 1000)
    assert u.torque_to_permille(1e6) == -32768 and u.torque_to_permille(-1e6) == 32767  # int16 saturation
    # position: 0.01 rad joint -> -0.1 rad motor -> -100 counts; zero offset shifts it
    assert u.q_to_counts(0.01) == -100
    u2 = JointUnits(gear_ratio=10.0, direction=-1, rated_torque=0.5, counts_per_rad=1000.0, zero_offset=0.2)
    assert u2.q_to_counts(0.21) == -100
    assert u2.counts_to_q(-100) == pytest.approx(0.21)


def test_cyclic_decode_is_the_three_conversions_bit_for_bit():
    """``joint_values`` (the cyclic path's one call per drive) writes out counts_to_q,
    counts_to_dq and permille_to_torque: the same operations in the same order, so equal
    exactly (not approximately) on random integers, gears, directions and offsets."""
    rng = np.random.default_rng(3)
    for _ in range(300):
        u = JointUnits(gear_ratio=float(rng.uniform(0.5, 120.0)), direction=int(rng.choice([-1, 1])),
                       zero_offset=float(rng.uniform(-3, 3)), counts_per_rad=float(rng.uniform(100, 1e6)),
                       velocity_counts_per_rad_s=float(rng.uniform(10, 1e5)), rated_torque=float(rng.uniform(0.01, 20)))
        pos, vel, trq = (int(x) for x in rng.integers(-(2**31), 2**31 - 1, 3))
        trq = trq % 65536 - 32768
        assert u.joint_values(pos, vel, trq) == (u.counts_to_q(pos), u.counts_to_dq(vel), u.permille_to_torque(trq))
        tau = float(rng.normal(0, 50))
        assert u.torque_to_permille(tau) == max(-32768, min(32767, round(1000.0 * u.motor_torque(tau) / u.rated_torque)))


def test_counts_per_rev_equals_counts_per_rad():
    d = DriveConfig(joint="j", node_id=1, counts_per_rev=4096, rated_torque=1.0)
    assert d.cpr() == pytest.approx(4096 / (2 * math.pi))


def _cfg(n_drives: int, fd: bool = False, data_bitrate=None, profile="cia402"):
    drives = [{"joint": f"j{i}", "node_id": i + 1, "counts_per_rad": 1000, "rated_torque": 1.0}
              for i in range(n_drives)]
    return CanBackendConfig.model_validate({"profile": profile, "buses": [
        {"name": "b", "interface": "virtual", "channel": "x", "fd": fd, "data_bitrate": data_bitrate,
         "drives": drives}]})


def test_frame_bits_worst_case_stuffing():
    assert classic_frame_bits(0) == 55   # SYNC
    assert classic_frame_bits(4) == 95
    assert classic_frame_bits(8) == 135
    # the bit count: 7 x (4-byte RPDO + 8-byte TPDO) + SYNC at 1 Mbit/s is 1.6-1.9 ms
    assert 1.6e-3 <= (7 * (95 + 135) + 55) / 1e6 <= 1.9e-3


def test_bus_load_classic_and_fd():
    (b7,) = bus_load(_cfg(7), 1000.0)
    hb = 7 * 65 / 1e6 / (1000 * 0.05)
    expect = (55 + 7 * (95 + 135 + 95)) / 1e6 + hb  # RPDO + TPDO1 (8 B) + TPDO2 (4 B) per drive
    assert b7.busy_per_cycle == pytest.approx(expect)
    assert b7.load == pytest.approx(expect * 1000) and not b7.ok and b7.frames_per_cycle == 22
    (b1,) = bus_load(_cfg(1), 1000.0)
    assert b1.ok and b1.load == pytest.approx((55 + 325) / 1e3 + 65 / 50e3)
    # FD, 5 Mbit/s data phase: one 12-byte TPDO per drive
    (bfd,) = bus_load(_cfg(7, fd=True, data_bitrate=5_000_000), 1000.0)
    assert bfd.frames_per_cycle == 15
    assert bfd.busy_per_cycle < b7.busy_per_cycle / 2
    assert fd_frame_time(12, 1e6, 5e6) == pytest.approx(34 / 1e6 + (1 + 4 + 96 + 25 + 5 + 17 + 5) / 5e6)
    (bm,) = bus_load(_cfg(3, profile="mit"), 1000.0)
    assert bm.busy_per_cycle == pytest.approx(3 * (135 + 115) / 1e6)


@pytest.mark.parametrize("name", ["cia402_arm.yaml", "mit_dd3.yaml"])
def test_hardware_templates_validate(name):
    doc = yaml.safe_load((ROOT / "config" / "hardware" / name).read_text())
    section = {k: v for k, v in doc["backend"].items() if k != "kind"}
    cfg = CanBackendConfig.model_validate(section)
    assert len(cfg.drives()) >= 3
    for b in bus_load(cfg, 1000.0):
        assert b.ok, str(b)


def test_config_refuses_bad_input():
    with pytest.raises(ValidationError, match="rated_torque"):
        CanBackendConfig.model_validate({"profile": "cia402", "buses": [
            {"interface": "virtual", "channel": "x", "drives": [{"joint": "a", "node_id": 1, "counts_per_rad": 1}]}]})
    with pytest.raises(ValidationError, match="extra"):
        CanBackendConfig.model_validate({"profile": "mit", "bogus": 1, "buses": [
            {"interface": "virtual", "channel": "x", "drives": [{"joint": "a", "node_id": 1}]}]})
    with pytest.raises(ValidationError, match="driven twice"):
        CanBackendConfig.model_validate({"profile": "mit", "buses": [
            {"interface": "virtual", "channel": "x", "drives": [{"joint": "a", "node_id": 1}, {"joint": "a", "node_id": 2}]}]})
