# Fig. 21: the DD robot avoiding a moving object (NCIC with the robust impedance controller,
# eqs. 29-51). One virtual circle at the end-effector, r = 0.2 m, Mo = 4 kg, Bo = 80 N s/m,
# Ko = 400 N/m. The paper does not give the object's path (a hand-held LED on a stick); chosen
# here: a sweep along x that passes 0.12 m above the initial EE position (0.4764, -0.0028),
#   X_o(t) = (0.4764 + 0.3 cos(2 pi t / 4), 0.1172)   [m],
# i.e. it starts 0.32 m away (outside the circle), crosses above the EE at t = 1 s and 3 s at up
# to 0.47 m/s and turns 0.3 m to the side. Quasi-static push at the crossing:
# Ko (r - 0.12) Ke/(Ke + Ko) / Ke = 0.04 m along -y.
# Realistic DD robot as in fig17_step_Bo.yaml (model error, unmodelled friction, 3f3, 2.6 ms control).
name: fig21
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
    - {name: ee, at: end_effector, radius: 0.2, Mo: 4, Bo: 80, Ko: 400}
objects:
  - kind: point
    name: led
    motion: {kind: cosine, center: [0.47638037, 0.11720439, 0], amplitude: [0.3, 0, 0], period: 4.0}
backend:
  kind: sim
  substeps: 2
  encoder_cpr: 1048576
  measure_velocity: false
  torque_limit: [200, 100, 30]
  camera: {rate_hz: 1000, latency_s: 0.001, noise: 0.0}
loop: {rate_hz: 1000, duration: 4.5}
record: {enabled: false}
