"""CiA 402 and MIT backends against simulated drives on the python-can virtual bus."""

from __future__ import annotations

import itertools
import time

import can
import numpy as np
import pytest

from hal.base import HalError, LifecycleError, TorqueCommand
from hal.can.backend import build_can_backend
from hal.can.simdrive import SW, next_state
from hal.can.testarm import planar_chain
from hal.sim.plant import ArmPlant

NAMES = ("joint1", "joint2", "joint3")
Q0 = np.array([0.3, -0.4, 0.5])
DAMP = np.array([0.2, 0.1, 0.05])
DT = 0.001
CPR = 2**16 / (2 * np.pi)  # counts per motor rad
RATED = 2.0
_chan = itertools.count()


def _model():
    return planar_chain(3, gravity=True)


def make(profile="cia402", buses=1, timing=None, gear=1.0, direction=1, **extra):
    names = NAMES
    ch = [f"t{next(_chan)}" for _ in range(buses)]
    drives = []
    for i, j in enumerate(names):
        d = {"joint": j, "node_id": i + 1, "gear_ratio": gear, "direction": direction}
        if profile == "cia402":
            d.update(counts_per_rad=CPR, rated_torque=RATED)
        drives.append(d)
    groups = [drives[k::buses] for k in range(buses)]
    cfg = {"profile": profile, "simulate": True, "timing": {"reply_timeout": 0.05, **(timing or {})},
           "buses": [{"name": f"b{k}", "interface": "virtual", "channel": ch[k], "drives": g}
                     for k, g in enumerate(groups)], **extra}
    model = _model()
    be = build_can_backend(cfg, names, DT, lambda: ArmPlant(model, Q0, damping=DAMP))
    return be


@pytest.fixture
def closing():
    made = []
    yield made
    for b in made:
        b.close()


def test_state_machine_transitions():
    s = "SWITCH ON DISABLED"
    s = next_state(s, 0x0006, False)
    assert s == "READY TO SWITCH ON"          # 2 shutdown
    s = next_state(s, 0x0007, False)
    assert s == "SWITCHED ON"                 # 3 switch on
    s = next_state(s, 0x000F, False)
    assert s == "OPERATION ENABLED"           # 4 enable operation
    assert next_state(s, 0x0007, False) == "SWITCHED ON"          # 5 disable operation
    assert next_state(s, 0x0006, False) == "READY TO SWITCH ON"   # 8 shutdown
    assert next_state(s, 0x0000, False) == "SWITCH ON DISABLED"   # 9 disable voltage
    assert next_state(s, 0x0002, False) == "QUICK STOP ACTIVE"    # 11 quick stop
    assert next_state("SWITCH ON DISABLED", 0x000F, False) == "SWITCH ON DISABLED"  # no shortcut
    assert next_state("FAULT", 0x000F, False) == "FAULT"          # no reset without the edge
    assert next_state("FAULT", 0x0080, True) == "SWITCH ON DISABLED"  # 15 fault reset
    # statusword patterns match CiA 402 (mask 0x6F / 0x4F)
    assert SW["OPERATION ENABLED"] & 0x6F == 0x27 and SW["FAULT"] & 0x4F == 0x08
    assert SW["SWITCH ON DISABLED"] & 0x4F == 0x40 and SW["READY TO SWITCH ON"] & 0x6F == 0x21


def test_enable_sequence_and_nothing_moves_before(closing):
    be = make()
    closing.append(be)
    be.configure()
    drives = be.arm.drives
    assert all(d.state == "SWITCH ON DISABLED" and d.joint_torque() == 0.0 for d in drives)
    assert all(d.mode == 10 for d in drives)  # cyclic synchronous torque
    assert all(d.rpdo.cob_id == 0x200 + d.node.id for d in drives)  # mapping written by the master
    with pytest.raises(LifecycleError):
        be.write(TorqueCommand(np.ones(3)))
    st = be.activate()
    assert all(d.state == "OPERATION ENABLED" and d.target == 0 for d in drives)
    np.testing.assert_allclose(st.q, Q0, atol=0.5 / CPR)
    assert st.t == 0.0


def test_mode_fallback_to_profile_torque(closing):
    be = make()
    closing.append(be)
    start = be._start_sim

    def start_and_refuse():  # drives that only support profile torque (4), refusing 10
        devs = start()
        for d in be.arm.drives:
            d.supported_modes = {4}
        return devs
    be._start_sim = start_and_refuse
    be.configure()
    be.activate()
    assert all(d.mode == 4 and d.enabled for d in be.arm.drives)


def test_torque_units_reach_the_drive(closing):
    be = make(gear=10.0, direction=-1)
    closing.append(be)
    be.configure()
    be.activate()
    be.read()
    be.write(TorqueCommand(np.array([1.0, -2.0, 0.5])))
    be.read()  # the SYNC after the RPDO has applied it
    # ‰ of rated motor torque: 1000 * (-1) * tau / (10 * 2.0)
    assert [d.target for d in be.arm.drives] == [-50, 100, -25]
    np.testing.assert_allclose([d.joint_torque() for d in be.arm.drives], [1.0, -2.0, 0.5])


def _quantise_cia(tau, gear=1.0):
    step = gear * RATED / 1000.0
    return np.round(tau / step) * step


def _quantise_mit(tau, t_max=18.0):
    u = np.round((np.clip(tau, -t_max, t_max) + t_max) * 4095 / (2 * t_max))
    return u * 2 * t_max / 4095 - t_max


@pytest.mark.parametrize("profile,buses", [("cia402", 1), ("cia402", 2), ("mit", 1), ("mit", 2)])
@pytest.mark.parametrize("law", ["pd", "zero"])
def test_closed_loop_matches_direct_plant(closing, profile, buses, law):
    """PD hold (or zero torque) through the bus == the same applied torques on an ArmPlant."""
    be = make(profile, buses=buses)
    closing.append(be)
    be.configure()
    st = be.activate()
    direct = ArmPlant(_model(), Q0, damping=DAMP)
    q_ref = Q0 + np.array([0.2, -0.1, 0.15])
    if profile == "cia402":
        tol_q, quant = 0.5 / CPR + 1e-12, _quantise_cia
    else:
        tol_q, quant = 0.5 * 25 / 65535 + 1e-12, _quantise_mit
    worst = 0.0
    for _ in range(300):
        st = be.read()
        worst = max(worst, np.max(np.abs(st.q - direct.q)))
        assert np.all(np.abs(st.q - direct.q) <= tol_q)
        tau = 30.0 * (q_ref - st.q) - 2.0 * st.dq if law == "pd" else np.zeros(3)
        be.write(TorqueCommand(tau))
        direct.step(quant(tau), DT)
    assert st.t == pytest.approx(299 * DT)
    moved = np.max(np.abs(direct.q - Q0))
    assert moved > 0.05  # the arm really moved (PD towards q_ref, or falling under gravity)


def test_write_starts_the_measurement_and_the_caller_receives(closing):
    """write() = the commands, then SYNC: the arm steps with them while the loop waits for its
    next period, and read() only collects that SYNC's TPDOs. No receive thread runs in the cyclic
    phase; disabling (SDO) starts canopen's Notifier again."""
    be = make()
    closing.append(be)
    be.configure()
    st0 = be.activate()
    link = be.links[0]
    assert link.network.notifier.stopped  # (activation's zero-torque cycle: the caller receives)
    cycle = be.arm.cycle
    be.write(TorqueCommand(np.array([0.5, -0.3, 0.2])))
    deadline = time.monotonic() + 2.0
    while be.arm.cycle == cycle and time.monotonic() < deadline:
        time.sleep(0.001)
    assert be.arm.cycle == cycle + 1  # stepped on the write's SYNC, before any read
    q_arm = be.arm.plant.q.copy()
    st = be.read()
    assert be.arm.cycle == cycle + 1  # the read sent no SYNC
    assert st.t == pytest.approx(st0.t + DT)
    assert np.all(np.abs(st.q - q_arm) <= 0.5 / CPR + 1e-12)  # the state that SYNC measured
    assert be.read().t == st.t and be.arm.cycle == cycle + 1  # a read without write measures nothing
    be.deactivate()
    assert not link.network.notifier.stopped
    assert _all_off(be)


@pytest.mark.parametrize("profile", ["cia402", "mit"])
def test_a_read_later_than_the_reply_timeout_still_collects_the_cycle(closing, profile):
    """The reply timeout counts from the write that started the measurement (SYNC / the command);
    a loop whose period is longer than it reads the replies already queued, misses no cycle."""
    be = _active(profile, timing={"reply_timeout": 0.005, "missed_cycles": 1})
    closing.append(be)
    st = be.read()
    for _ in range(3):
        be.write(TorqueCommand(np.array([0.5, -0.5, 0.5])))
        time.sleep(0.03)  # six reply timeouts
        after = be.read()
        assert after.t == pytest.approx(st.t + DT)
        st = after
    assert np.max(np.abs(st.q - Q0)) > 0  # the measurements are the stepped arm's


def _active(profile="cia402", **kw):
    be = make(profile, **kw)
    be.configure()
    be.activate()
    for _ in range(3):
        be.read()
        be.write(TorqueCommand(np.zeros(3)))
    return be


def test_fault_missing_tpdo(closing):
    be = _active(timing={"reply_timeout": 0.005})
    closing.append(be)
    be.arm.drives[1].mute_tpdo = True
    with pytest.raises(HalError, match=r"joint2 .*no TPDO for 3 cycles"):
        for _ in range(5):
            be.read()
            be.write(TorqueCommand(np.zeros(3)))


def test_fault_missing_mit_reply(closing):
    be = _active("mit", timing={"reply_timeout": 0.005})
    closing.append(be)
    be.sim.drive("joint3").mute = True
    with pytest.raises(HalError, match=r"joint3 .*no reply for 3 cycles"):
        for _ in range(5):
            be.read()
            be.write(TorqueCommand(np.zeros(3)))


def test_fault_drive_fault_and_emcy(closing):
    """A drive fault with its EMCY: the EMCY (asynchronous, checked first) names the code."""
    be = _active()
    closing.append(be)
    be.arm.drives[0].inject_fault(0x2310)
    time.sleep(0.02)  # the EMCY is queued for the master's next read
    with pytest.raises(HalError, match=r"joint1 \(node 1\): EMCY 0x2310"):
        be.read()


def test_fault_bit_in_the_statusword_without_emcy(closing):
    """A drive that enters FAULT without sending EMCY (or whose EMCY was lost): the fault bit of
    the cyclic statusword alone stops the run."""
    be = _active()
    closing.append(be)
    be.arm.drives[1].state = "FAULT"  # no EMCY on the bus
    with pytest.raises(HalError, match=r"joint2 \(node 2\): drive fault \(statusword 0x0218\)"):
        be.read()


def test_fault_refuses_to_enable(closing):
    be = make(timing={"enable_timeout": 0.2})
    closing.append(be)
    be.configure()
    be.arm.drives[2].refuse_enable = True
    t0 = time.monotonic()
    with pytest.raises(HalError, match=r"joint3 .*did not reach OPERATION ENABLED within 0.2 s"):
        be.activate()
    assert time.monotonic() - t0 < 2.0
    assert be.arm.drives[2].joint_torque() == 0.0


def test_fault_found_in_fault_needs_reset_request(closing):
    be = make()
    closing.append(be)
    be.configure()
    be.arm.drives[0].inject_fault(0x4310)
    with pytest.raises(HalError, match=r"FAULT \(error code 0x4310\).*fault_reset"):
        be.activate()
    be2 = make(fault_reset=True)
    closing.append(be2)
    be2.configure()
    be2.arm.drives[0].inject_fault(0x4310)
    be2.activate()
    assert be2.arm.drives[0].state == "OPERATION ENABLED"


def test_fault_heartbeat_lost(closing):
    be = _active(timing={"heartbeat_period": 0.02, "heartbeat_timeout": 0.1, "watchdog": 2.0})
    closing.append(be)
    be.arm.drives[1].stop_heartbeat()
    time.sleep(0.2)
    with pytest.raises(HalError, match=r"joint2 .*heartbeat lost"):
        be.read()


def test_fault_bus_error_frame(closing):
    be = _active()
    closing.append(be)
    link = be.links[0]
    other = can.Bus(interface="virtual", channel=be.cfg.buses[0].channel)
    other.send(can.Message(arbitration_id=0x20000004, is_error_frame=True, data=bytes(8)))
    other.shutdown()
    time.sleep(0.02)
    with pytest.raises(HalError, match="bus b0: error frame"):
        be.read()
    assert link.watch.error


def test_fault_bus_off_send_fails(closing):
    be = _active("mit")
    closing.append(be)
    be.links[0].bus.shutdown()  # the adapter is gone: every send fails
    with pytest.raises(HalError, match="bus b0: send of 0x1 failed"):
        be.write(TorqueCommand(np.zeros(3)))


def test_drive_watchdog_in_process(closing):
    be = _active(timing={"watchdog": 0.05})
    closing.append(be)
    be.write(TorqueCommand(np.array([0.5, 0.5, 0.5])))
    be.read()
    assert all(d.joint_torque() != 0 for d in be.arm.drives)
    time.sleep(0.15)  # the controller stalls: no RPDO
    assert all(d.joint_torque() == 0.0 and d.state == "FAULT" and d.error_code == 0x8250 for d in be.arm.drives)
    with pytest.raises(HalError, match="EMCY 0x8250"):
        be.read()


def test_no_stale_command_after_reactivation(closing):
    for profile in ("cia402", "mit"):
        be = _active(profile)
        closing.append(be)
        be.write(TorqueCommand(np.array([1.0, 1.0, 1.0])))
        be.read()
        assert all(abs(d.joint_torque()) > 0.9 for d in be.arm.drives)
        be.deactivate()
        time.sleep(0.01)
        assert all(d.joint_torque() == 0.0 for d in be.arm.drives)
        be.activate()
        time.sleep(0.01)
        assert all(abs(d.joint_torque()) < 0.01 for d in be.arm.drives)


# --- CiA 402 refusals: a misbehaving simulated drive for each ------------------------------------
def _misbehaving(closing, spoil, **kw):
    """A backend whose simulated drives are altered by ``spoil(drives)`` right after they are
    built (before the master configures them)."""
    be = make(**kw)
    closing.append(be)
    start = be._start_sim

    def start_and_spoil():
        devs = start()
        spoil(be.arm.drives)
        return devs
    be._start_sim = start_and_spoil
    return be


def _all_off(be) -> bool:
    """Every simulated drive applies zero torque and is not enabled (its own state)."""
    return all(d.joint_torque() == 0.0 and d.state != "OPERATION ENABLED" for d in be.arm.drives)


def test_refuses_a_drive_whose_rated_torque_differs_from_the_config(closing):
    import struct

    from hal.can import codec

    def spoil(drives):  # drive 2 reports 3 N·m in 0x6076; the config says RATED = 2 N·m
        drives[1].node.data_store[codec.RATED_TORQUE][0] = struct.pack("<I", 3000)
    be = _misbehaving(closing, spoil)
    with pytest.raises(HalError, match=r"joint2 \(node 2\): rated torque 0x6076 is 3.0 N·m, config says 2.0"):
        be.configure()
    assert _all_off(be)


def test_refuses_a_drive_that_accepts_no_torque_mode(closing):
    def spoil(drives):
        drives[0].supported_modes = {1, 3}  # profile position / velocity only
    be = _misbehaving(closing, spoil)
    with pytest.raises(HalError, match=r"joint1 \(node 1\): refuses torque modes \[10, 4\] \(0x6060\)"):
        be.configure()
    assert _all_off(be) and be.arm.drives[0].mode == 0


def test_refuses_a_drive_without_operational_heartbeat(closing):
    def spoil(drives):  # drive 3 never produces a heartbeat (0x1017 written, producer broken)
        drives[2].node.nmt.start_heartbeat = lambda ms: None
    be = _misbehaving(closing, spoil, timing={"heartbeat_timeout": 0.1})
    t0 = time.monotonic()
    with pytest.raises(HalError, match=r"joint3 \(node 3\): no OPERATIONAL heartbeat within 0.1 s"):
        be.configure()
    assert 0.1 <= time.monotonic() - t0 < 1.0
    assert _all_off(be)


def test_fault_drive_leaves_nmt_operational(closing):
    be = _active(timing={"heartbeat_period": 0.01, "heartbeat_timeout": 0.5, "watchdog": 2.0})
    closing.append(be)
    be.arm.drives[1].node.nmt.state = "PRE-OPERATIONAL"  # e.g. a drive reset by its own firmware
    time.sleep(0.05)  # a few heartbeats with the new state
    with pytest.raises(HalError, match=r"joint2 \(node 2\): left NMT OPERATIONAL \(heartbeat state 127\)"):
        be.read()
    assert be.emergency_stop("test") == "drives disabled"
    assert _all_off(be)


def test_fault_drive_leaves_operation_enabled_without_fault_bit(closing):
    be = _active()
    closing.append(be)
    be.write(TorqueCommand(np.array([0.5, 0.5, 0.5])))
    be.read()
    be.arm.drives[2].state = "SWITCH ON DISABLED"  # e.g. its STO input opened: no fault bit
    be.write(TorqueCommand(np.array([0.5, 0.5, 0.5])))
    with pytest.raises(HalError, match=r"joint3 \(node 3\): not operation enabled \(statusword 0x0240\)"):
        be.read()
    assert be.emergency_stop("test") == "drives disabled"
    assert _all_off(be) and all(d.target == 0 for d in be.arm.drives)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_torque_write_is_refused_and_nothing_is_sent(closing, bad):
    be = _active()
    closing.append(be)
    be.write(TorqueCommand(np.array([0.5, -0.5, 0.25])))
    be.read()
    before = [d.target for d in be.arm.drives]
    with pytest.raises(HalError, match=r"torque command must be 3 finite values"):
        be.write(TorqueCommand(np.array([0.1, bad, 0.1])))
    with pytest.raises(HalError, match=r"torque command must be 3 finite values"):
        be.write(TorqueCommand(np.zeros(2)))
    time.sleep(0.01)
    assert [d.target for d in be.arm.drives] == before == [250, -250, 125]  # no frame left the master
    assert be.emergency_stop("refused torque") == "drives disabled"
    assert _all_off(be)
