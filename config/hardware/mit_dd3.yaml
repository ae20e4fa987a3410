# MIT-protocol hardware template: the direct-drive 3-link robot of the paper's Table I on three
# actuators (mini-cheetah / CubeMars AK / T-motor), pure torque mode (kp = kd = 0).
#
# Only the `backend:` section is defined by hal/can/config.py (CanBackendConfig); the rest of
# the file (robot: the dd3 URDF, controller, spheres, objects, loop, recording) follows the
# main run-config schema — copy those sections from the config/paper/ experiment scenario.
# Joint names must be the URDF's.
#
# Bus load at 1 kHz: one command (8 B) + one reply (6 B) per actuator is 250 µs of 1 Mbit/s
# bus time, so three actuators on one bus would be 75 % (over a 70 % limit): two buses.
backend:
  kind: can
  profile: mit
  master_id: 0               # CAN id the actuators reply on (motor id in byte 0)
  simulate: false
  timing:
    reply_timeout: 0.002
    missed_cycles: 3
    enable_timeout: 0.5      # s, every actuator answers "enter motor mode" by then
    watchdog: 0.05           # s, simulated actuators leave motor mode after this without commands
                             # (set the real actuators' own CAN timeout with the vendor tool)
  buses:
    - name: can0
      interface: socketcan
      channel: can0
      bitrate: 1000000
      drives:
        # mit: the model's ranges (firmware constants), output side. Direct drive: gear_ratio 1.
        - {joint: joint1, node_id: 1, mit: {p_max: 12.5, v_max: 50.0, t_max: 18.0, kp_max: 500.0, kd_max: 5.0}}
        - {joint: joint2, node_id: 2, mit: {p_max: 12.5, v_max: 50.0, t_max: 18.0, kp_max: 500.0, kd_max: 5.0}}
    - name: can1
      interface: socketcan
      channel: can1
      bitrate: 1000000
      drives:
        - {joint: joint3, node_id: 3, direction: -1, mit: {p_max: 12.5, v_max: 50.0, t_max: 18.0, kp_max: 500.0, kd_max: 5.0}}
