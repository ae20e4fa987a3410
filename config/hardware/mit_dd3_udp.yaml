# MIT-actuator DD arm (as mit_dd3.yaml) avoiding objects tracked by ANY sensor that can send a UDP
# datagram: a motion-capture bridge, a depth pipeline, a PSD camera's driver. The datagram (JSON or
# binary) is hal/objects/udp_datagram.md; try it with the reference sender:
#   python tools/object_sender.py --port 9870 --rate 100 --latency 0.01 --noise 0.003   # Fig. 21 sweep
#   ncic sensors check config/hardware/mit_dd3_udp.yaml --seconds 5   # rate, latency, dropouts, positions
#   ncic run config/hardware/mit_dd3_udp.yaml                          # paced; Ctrl-C = safe stop
# Without hardware: --set backend.simulate=true --set backend.buses[0].interface=virtual
#                   --set backend.buses[1].interface=virtual   (simulated drives, the streamed objects)
# The tracker's frame -> robot base: objects.source.transform; its clock: clock_offset_s (receiver
# clock minus sender clock; 0 on one machine or with NTP/PTP). config/README.md explains every key.
name: mit_dd3_udp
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
    kind: udp
    host: 0.0.0.0            # every interface; 127.0.0.1 for a sender on this machine
    port: 9870
    format: auto             # json or binary, told apart by the first byte
    points: [{name: led, id: 0}]
    frame: world             # datagrams of another frame id are dropped (null: any)
    transform:               # tracker frame -> robot base: x_w = R x_s + t
      rpy_deg: [0, 0, 0]
      translation: [0, 0, 0]
    clock_offset_s: 0.0      # receiver clock - sender clock [s]
    rate_hz: 100             # the tracker's frame rate
    stale_s: 0.2             # no frame for this long -> /events; the forces fade (safety.fade_s)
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
record: {path: runs/mit_dd3_udp.mcap}
