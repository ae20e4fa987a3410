# The DD robot (dd3, paper Table I) on simulated CiA 402 drives over python-can's virtual bus:
# the Section V set-up of Fig. 17 (virtual sphere at the end-effector, r = 0.3 m, an LED fixed
# 0.2 m along +y from the initial end-effector) with the NCIC law in measured-acceleration mode.
# The drives report encoder counts (2^20 per rev), velocity in counts/s and torque in per mille
# of the rated torque, exactly as real CiA 402 drives do; the arm and time are lockstep, so
#   ncic run config/demo_can.yaml --fast
# is deterministic and matches the same scenario on `backend: {kind: sim}` within the
# quantisation of the drives (tests/test_can_daemon.py). Swap `simulate: true` for false and
# `interface: virtual` for socketcan/pcan/slcan to drive real hardware (hal/can/README.md).
name: demo_can
robot:
  name: dd3                # urdf/dd3.urdf: joints j1..j3
  task_space: planar_xy
  q0: [-0.56, 1.45, -1.43]
controller:
  kind: ncic
  acceleration: measured   # real drives: theta'' from the drives' exact velocities (backward difference)
  Me: [25, 25]             # kg
  Be: [200, 200]           # N s/m
  Ke: [400, 400]           # N/m
  alpha: 1.0
  joint: {Mj: 0.02, Bj: 0.9, Kj: 2.0}
  estimator: {joints: exact, objects: exact}
  spheres:
    - {name: ee, at: end_effector, radius: 0.3, Mo: 4, Bo: 100, Ko: 400}
objects:
  - {kind: point, name: led, position: [0.47638037, 0.19720439, 0]}
backend:
  kind: can
  profile: cia402
  simulate: true           # simulated drives + arm; the objects above are seen by an ideal camera
  timing: {reply_timeout: 0.05, watchdog: 0.5, heartbeat_timeout: 1.0}
  buses:
    - name: can0
      interface: virtual
      channel: demo_can0
      bitrate: 1000000
      fd: true
      data_bitrate: 5000000
      drives:
        - {joint: j1, node_id: 1, counts_per_rev: 1048576, rated_torque: 50.0}
        - {joint: j2, node_id: 2, counts_per_rev: 1048576, rated_torque: 25.0}
        - {joint: j3, node_id: 3, counts_per_rev: 1048576, rated_torque: 7.5}
loop: {rate_hz: 1000, duration: 2.0}
record: {path: runs/demo_can.mcap}
