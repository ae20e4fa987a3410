# Fig. 20: change of the DD robot's posture for an object close to its second joint (NCIC with
# the robust impedance controller, eqs. 29-51). alpha = 1: the joint-2 circle's torque is filtered by Gamma (eq. 15) and acts in the null space only.
# Circles at joint 2 (r = 0.3 m) and at the end-effector (r = 0.1 m): by the convention that
# sphere n is the EE, the paper's "r(1) = 0.3, r(2) = 0.1" gives r_joint2 = 0.3 (docs/paper.md I15).
# The object is 0.2 m from the initial EE along -y, i.e. at (0.4764, -0.2028): 0.274 m from joint 2
# (inside its circle) and 0.2 m from the EE (outside); on the +y side it would reach neither.
# It is removed at t = 2 s; theta_d = theta(0). The EE circle's impedance is not given in the
# paper (irrelevant while the object stays outside it): the joint-2 values are used.
# Without the joint impedance (7): --set controller.joint.enabled=false (the posture does not return).
# Realistic DD robot as in fig17_step_Bo.yaml (model error, unmodelled friction, 3f3, 2.6 ms control).
name: fig20_alpha1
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
  robust: {poles: [-6, -6, -6], enabled: true}
  estimator: {joints: fir, objects: fir, n: 3, m: 3}
  spheres:
    - {name: joint2, at: {frame: j2}, radius: 0.3, Mo: 4, Bo: 80, Ko: 400}
    - {name: ee, at: end_effector, radius: 0.1, Mo: 4, Bo: 80, Ko: 400}
objects:
  - {kind: point, name: led, position: [0.47638037, -0.20279561, 0], disappear: 2.0}
backend:
  kind: sim
  substeps: 2
  encoder_cpr: 1048576
  measure_velocity: false
  torque_limit: [200, 100, 30]
  camera: {rate_hz: 1000, latency_s: 0.001, noise: 0.0}
loop: {rate_hz: 1000, duration: 8.0}
record: {enabled: false}
