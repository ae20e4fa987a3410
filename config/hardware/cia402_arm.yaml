# CiA 402 hardware template: a 7-joint arm (Panda-like) on two CAN FD buses.
#
# Only the `backend:` section is defined by hal/can/config.py (CanBackendConfig); the rest of
# the file (robot, controller, spheres, objects, loop, recording) follows the main run-config
# schema — copy those sections from a config/paper/*.yaml scenario.
#
# Bus capacity is the hard limit (DESIGN.md): at 1 Mbit/s classic CAN one bus carries 1–2
# CiA 402 torque drives at 1 kHz (RPDO 4 B + TPDO 8 B + TPDO 4 B each, plus SYNC). With CAN FD
# at 5 Mbit/s data phase and one 12-byte TPDO, 4 drives per bus come to about 49 % load.
# `ncic check` prints each bus's load (hal.can.busload.bus_load) and refuses above the limit.
backend:
  kind: can
  profile: cia402            # CANopen CiA 402 drives
  mode: cst                  # 0x6060 = 10 cyclic synchronous torque; falls back to 4 (profile torque)
  fault_reset: false         # a drive found in FAULT at activation is an error unless true
  simulate: false            # true: simulated drives on the python-can virtual bus (interface: virtual)
  bus_load_limit: 0.7
  timing:
    reply_timeout: 0.002     # s, wait for this cycle's TPDOs after SYNC
    missed_cycles: 3         # consecutive cycles without TPDO -> safe stop
    enable_timeout: 1.0      # s, every drive "operation enabled" by then or activation fails
    heartbeat_period: 0.05   # s, written to each drive's 0x1017
    heartbeat_timeout: 0.2   # s, master: heartbeat lost
    watchdog: 0.02           # s, written to 0x1400:05 (RPDO timeout): the drive drops torque itself
  buses:
    - name: can0
      interface: socketcan   # any python-can interface: socketcan, slcan, pcan, kvaser, virtual ...
      channel: can0
      bitrate: 1000000
      fd: true
      data_bitrate: 5000000
      options: {}            # extra can.Bus(...) keyword arguments
      drives:
        # counts_per_rev (or counts_per_rad) of the motor encoder, rated_torque = 0x6076 [N·m],
        # gear_ratio = motor turns per joint turn, direction ±1, zero_offset = joint angle [rad]
        # where the motor reads 0.
        - {joint: panda_joint1, node_id: 1, counts_per_rev: 524288, rated_torque: 0.64, gear_ratio: 101}
        - {joint: panda_joint2, node_id: 2, counts_per_rev: 524288, rated_torque: 0.64, gear_ratio: 101}
        - {joint: panda_joint3, node_id: 3, counts_per_rev: 524288, rated_torque: 0.64, gear_ratio: 101, direction: -1}
        - {joint: panda_joint4, node_id: 4, counts_per_rev: 524288, rated_torque: 0.64, gear_ratio: 101}
    - name: can1
      interface: socketcan
      channel: can1
      bitrate: 1000000
      fd: true
      data_bitrate: 5000000
      drives:
        - {joint: panda_joint5, node_id: 5, counts_per_rev: 524288, rated_torque: 0.32, gear_ratio: 101}
        - {joint: panda_joint6, node_id: 6, counts_per_rev: 524288, rated_torque: 0.32, gear_ratio: 101}
        - {joint: panda_joint7, node_id: 7, counts_per_rev: 524288, rated_torque: 0.32, gear_ratio: 101, zero_offset: 0.785}
