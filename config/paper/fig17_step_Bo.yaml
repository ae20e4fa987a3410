# Fig. 17: step responses of the DD robot's end-effector under NCIC with the robust impedance
# controller (eqs. 29-51, docs/paper.md §4). Virtual circle at the EE, r = 0.3 m, Mo = 4 kg,
# Ko = 400 N/m; curves: Bo in {20, 100, 200} N s/m (--set controller.spheres[0].Bo=100).
# The object sits 0.2 m from the initial EE position along +y (EE at theta(0) = (0.4764, -0.0028)).
# Analytic: 29 y'' + (200 + Bo) y' + 800 y = -40, steady y = -0.050 m (docs/paper.md §6.7).
# Realistic DD robot (issue 3, item 4): the true plant has Table I's viscous friction, the
# controller's model 15 % lighter masses/inertias and no friction; 3f3 derivatives at 1 ms,
# control (and torque hold) at 2.6 ms; 2^20-count encoders; torque limits 200/100/30 N m.
# The robust term off: --set controller.robust.enabled=false (E_V = 0).
# The paper's Fig. 17 posture was theta(0) = [0.8, -1.02, -1.49]; --set robot.q0=[0.8,-1.02,-1.49].
name: fig17
robot:
  name: dd3                # urdf/dd3.urdf: paper Table I (docs/paper.md I16)
  task_space: planar_xy
  q0: [-0.56, 1.45, -1.43]
  model_error: {mass_scale: 0.85, inertia_scale: 0.85, friction: unmodelled}
controller:
  kind: robust
  acceleration: measured   # theta'' from the 3f3 cascade (8 ms delay), as in the paper
  rate_hz: 384.61538461538464   # control period 2.6 ms; the torque is held in between
  Me: [25, 25]             # kg
  Be: [200, 200]           # N s/m
  Ke: [400, 400]           # N/m
  alpha: 1.0
  joint: {Mj: 0.02, Bj: 0.9, Kj: 2.0}
  robust: {poles: [-6, -6, -6], enabled: true}   # K = (5400, 2300, 250) per axis (I2: not 0.925 Ke)
  estimator: {joints: fir, objects: fir, n: 3, m: 3}
  spheres:
    - {name: ee, at: end_effector, radius: 0.3, Mo: 4, Bo: 20, Ko: 400}
objects:
  - {kind: point, name: led, position: [0.47638037, 0.19720439, 0]}
backend:
  kind: sim
  substeps: 2
  encoder_cpr: 1048576
  measure_velocity: false  # velocities come from the 3f3 filter, not the drive
  torque_limit: [200, 100, 30]
  camera: {rate_hz: 1000, latency_s: 0.001, noise: 0.0}   # PSD camera; noise: 0.003 for +-3 mm
loop: {rate_hz: 1000, duration: 4.0}
record: {enabled: false}
