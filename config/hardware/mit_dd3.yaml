# MIT-protocol hardware template: a complete run config for the direct-drive 3-link robot of the
# paper's Table I (urdf/dd3.urdf, joints j1..j3) on three actuators (mini-cheetah / CubeMars AK /
# T-motor) in pure torque mode (kp = kd = 0: the actuator applies the feed-forward torque only).
# Copy it, set your actuators' ids and ranges, then `ncic check` and `ncic run` it.
# hal/can/README.md explains every backend key.
#
# Bus load at 1 kHz: one command (8 B) + one reply (6 B) per actuator is 250 µs of 1 Mbit/s bus
# time, so three actuators on one bus would be 75 % (over the 70 % limit; `ncic check` refuses):
# two buses. MIT frames are classic CAN only.
# Try it without hardware: --set backend.simulate=true --set backend.buses[0].interface=virtual
#                          --set backend.buses[1].interface=virtual
name: mit_dd3
robot:
  name: dd3
  task_space: planar_xy
  q0: [-0.56, 1.45, -1.43]   # simulate only: the real arm starts where it is
controller:
  kind: ncic
  acceleration: measured     # real actuators give no acceleration
  Me: [25, 25]               # kg
  Be: [200, 200]             # N s/m
  Ke: [400, 400]             # N/m
  alpha: 1.0
  joint: {Mj: 0.02, Bj: 0.9, Kj: 2.0}
  estimator: {joints: exact, objects: exact}
  spheres:                   # active once objects are seen (a camera backend / simulate: true)
    - {name: ee, at: end_effector, radius: 0.3, Mo: 4, Bo: 100, Ko: 400}
backend:
  kind: can
  profile: mit
  master_id: 0               # CAN id the actuators reply on (motor id in byte 0)
  simulate: false
  timing:
    reply_timeout: 0.002     # s, wait for each actuator's reply
    missed_cycles: 3         # consecutive missing replies -> fault, safe stop, exit 1
    enable_timeout: 0.5      # s, every actuator answers "enter motor mode" by then
    watchdog: 0.05           # s, simulated actuators leave motor mode after this without commands
                             # (set the real actuators' own CAN timeout with the vendor tool)
  buses:
    - name: can0
      interface: socketcan   # pcan: channel PCAN_USBBUS1; slcan: channel /dev/ttyACM0
      channel: can0
      bitrate: 1000000
      drives:
        # mit: the model's ranges (firmware constants), output side. Direct drive: gear_ratio 1.
        - {joint: j1, node_id: 1, mit: {p_max: 12.5, v_max: 50.0, t_max: 18.0, kp_max: 500.0, kd_max: 5.0}}
        - {joint: j2, node_id: 2, mit: {p_max: 12.5, v_max: 50.0, t_max: 18.0, kp_max: 500.0, kd_max: 5.0}}
    - name: can1
      interface: socketcan
      channel: can1
      bitrate: 1000000
      drives:
        - {joint: j3, node_id: 3, direction: -1, mit: {p_max: 12.5, v_max: 50.0, t_max: 18.0, kp_max: 500.0, kd_max: 5.0}}
loop:
  rate_hz: 1000
  duration: 10.0
  sched_fifo_priority: 80
  mlockall: true
safety:
  tau_max: [18, 18, 18]      # N m: the actuators' t_max
record: {path: runs/mit_dd3.mcap}
