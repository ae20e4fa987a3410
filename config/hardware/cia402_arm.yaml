# CiA 402 hardware template: a complete run config for a geared arm on CANopen torque drives.
# Copy it, put in your robot and drives, then:
#   ncic check my_arm.yaml      # schema, each bus's load at loop.rate_hz, units, stability verdicts
#   ncic run my_arm.yaml        # paced at loop.rate_hz; Ctrl-C = safe stop
# Here: the paper's 4-link arm (urdf/planar4.urdf, joints j1..j4) behind 101:1 gears on two
# CAN FD buses. For your own arm use `robot: {urdf: path/to/arm.urdf}` and one drive entry per
# URDF joint (joint names must be the URDF's). hal/can/README.md explains every backend key.
#
# Bus capacity is the hard limit: per drive and cycle one RPDO (4 B) and one TPDO (12 B on FD;
# 8 B + 4 B on classic CAN), plus one SYNC per bus. At 1 kHz a classic 1 Mbit/s bus carries
# 2 drives at 70.5 % (over the default 70 % limit), so use CAN FD (here: 2 drives per 5 Mbit/s
# FD bus, about 25 %) or more buses. `ncic check` prints each bus's load and refuses above the
# limit (exit 2, naming the bus).
#
# Real drives give no acceleration: `acceleration: measured` (the law's θ̈ is the backward
# difference of the drives' exact velocities). There is no camera on this backend: `objects:`
# are refused unless `simulate: true` (then the simulated arm sees them). Try this file without
# hardware: --set backend.simulate=true --set backend.buses[0].interface=virtual
#            --set backend.buses[1].interface=virtual
name: cia402_arm
robot:
  name: planar4
  task_space: planar_xy
  q0: [1.5707963267948966, -0.7853981633974483, -0.7853981633974483, -0.7853981633974483]  # simulate only
controller:
  kind: ncic
  acceleration: measured
  Me: [1, 1]               # kg
  Be: [20, 20]             # N s/m
  Ke: [100, 100]           # N/m
  alpha: 1.0
  joint: {Mj: 0.01, Bj: 0.2, Kj: 1.0}
  estimator: {joints: exact, objects: exact}
  spheres:                 # active once objects are seen (a camera backend / simulate: true)
    - {name: ee, at: end_effector, radius: 0.3, Mo: 0.5, Bo: 10, Ko: 50}
backend:
  kind: can
  profile: cia402            # CANopen CiA 402 drives
  mode: cst                  # 0x6060 = 10 cyclic synchronous torque; falls back to 4 (profile torque)
  fault_reset: false         # a drive found in FAULT at activation is an error unless true
  simulate: false            # true: simulated drives on the python-can virtual bus (interface: virtual)
  bus_load_limit: 0.7
  timing:
    reply_timeout: 0.002     # s, wait for this cycle's TPDOs after SYNC
    missed_cycles: 3         # consecutive cycles without TPDO -> fault, safe stop, exit 1
    enable_timeout: 1.0      # s, every drive "operation enabled" by then or activation fails
    sdo_timeout: 0.3         # s, per SDO request during configure/activate
    heartbeat_period: 0.05   # s, written to each drive's 0x1017
    heartbeat_timeout: 0.2   # s, master: heartbeat lost
    watchdog: 0.02           # s, written to 0x1400:05 (RPDO timeout): the drive drops torque itself
  buses:
    - name: can0
      interface: socketcan   # any python-can interface: socketcan, pcan, slcan, kvaser, virtual ...
      channel: can0          # pcan: PCAN_USBBUS1; slcan: /dev/ttyACM0 (classic CAN only)
      bitrate: 1000000
      fd: true
      data_bitrate: 5000000
      options: {}            # extra can.Bus(...) keyword arguments
      drives:
        # counts_per_rev (or counts_per_rad) of the motor encoder, rated_torque = 0x6076 [N·m],
        # gear_ratio = motor turns per joint turn, direction ±1, zero_offset = joint angle [rad]
        # where the motor reads 0.
        - {joint: j1, node_id: 1, counts_per_rev: 524288, rated_torque: 0.64, gear_ratio: 101}
        - {joint: j2, node_id: 2, counts_per_rev: 524288, rated_torque: 0.64, gear_ratio: 101, direction: -1}
    - name: can1
      interface: socketcan
      channel: can1
      bitrate: 1000000
      fd: true
      data_bitrate: 5000000
      drives:
        - {joint: j3, node_id: 3, counts_per_rev: 524288, rated_torque: 0.32, gear_ratio: 101}
        - {joint: j4, node_id: 4, counts_per_rev: 524288, rated_torque: 0.32, gear_ratio: 101, zero_offset: 0.785}
loop:
  rate_hz: 1000
  duration: 10.0
  sched_fifo_priority: 80    # needs CAP_SYS_NICE / rtprio; a warning otherwise
  mlockall: true
safety:
  tau_max: [60, 60, 30, 30]  # N m at the joints, below the drives' peak
  safe_stop_s: 0.5
record: {path: runs/cia402_arm.mcap}
