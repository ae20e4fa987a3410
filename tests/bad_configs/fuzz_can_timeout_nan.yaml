# expect: backend.timing.reply_timeout: must be a finite number
# why: non-finite CAN timing
# set: backend.timing.reply_timeout=.nan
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
