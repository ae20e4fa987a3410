# MIT-actuator DD arm (as mit_dd3.yaml) avoiding an LED seen by a webcam over the task plane: the
# paper's Sec. V set-up with an OpenCV camera instead of the PSD camera (pip install "ncic[camera]").
# Calibrate the plane: put the LED (or a bright marker) at >= 4 known points of the robot's plane,
# note the pixel of each (e.g. from a saved frame), write them below, then
#   ncic sensors calibrate-plane config/hardware/mit_dd3_camera.yaml   # H and the reprojection error
#   ncic sensors check config/hardware/mit_dd3_camera.yaml --seconds 5 # rate, latency, positions
#   ncic run config/hardware/mit_dd3_camera.yaml
# A recording instead of a camera: capture: {video: led.avi, pace: realtime}. 3-D markers instead of
# an LED: tracker: {kind: aruco, dictionary: DICT_4X4_50, marker_size: 0.05, markers: [{id: 7, name: led}],
#   intrinsics: {fx: 900, fy: 900, cx: 320, cy: 240}, distortion: [k1, k2, p1, p2, k3],
#   extrinsics: {rpy_deg: [180, 0, 0], translation: [0.45, 0, 1.2]}}  (camera -> robot base).
# Without hardware: --set backend.simulate=true --set backend.buses[0].interface=virtual
#                   --set backend.buses[1].interface=virtual
name: mit_dd3_camera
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
  estimator: {joints: exact, objects: kalman, kalman_noise_std: 0.003}   # a sensor measures positions only
  spheres:                   # add boundary: {width: 0.02} to a sphere to blend its force in over 20 mm:
    # no force step as a noisy object crosses the surface (opt-in; docs/paper.md §1.3b)
    - {name: ee, at: end_effector, radius: 0.3, Mo: 4, Bo: 100, Ko: 400}
objects:
  source:
    kind: camera
    capture: {device: 0, fps: 60, width: 640, height: 480}
    latency_s: 0.01          # exposure + transfer before the capture stamp
    name: led
    tracker:
      kind: led_plane
      threshold: 200         # grey level of the LED (check a frame: the LED must be the brightest blob)
      min_area_px: 3
      plane_z: 0.0
      correspondences:       # pixel [u, v] <-> robot-plane [x, y] (m); >= 4, no 3 on a line
        - {pixel: [102.0, 410.0], world: [0.2, -0.3]}
        - {pixel: [548.0, 402.0], world: [0.8, -0.3]}
        - {pixel: [530.0, 78.0], world: [0.8, 0.3]}
        - {pixel: [118.0, 70.0], world: [0.2, 0.3]}
        - {pixel: [329.9, 233.2], world: [0.5, 0.0]}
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
record: {path: runs/mit_dd3_camera.mcap}
