# Fig. 5: the contact task under NCIC, one virtual circle at the end-effector (n = 1),
# X_o the closest surface point (signed distance, docs/paper.md I10).
# Curves: controller.spheres[0].Ko in {100, 200, 300} N/m with Mo = 0.5 kg, Bo = 10 N s/m.
# With the paper's r = 0.3 the end-effector never reaches the surface (docs/paper.md I11:
# contact needs Ke (y_s - y_d) > Ko r); tools/reproduce_paper.py also runs r = 0.1.
name: fig05
robot:
  name: planar4            # urdf/planar4.urdf: link length 0.2 m (docs/paper.md I1), 3.75 kg, I 0.8 kg m^2
  task_space: planar_xy
  q0: [1.5707963267948966, -0.7853981633974483, -0.7853981633974483, -0.7853981633974483]
controller:
  kind: ncic
  acceleration: ideal      # algebraic loop solved exactly (docs/paper.md §7.1)
  Me: [1, 1]               # kg
  Be: [20, 20]             # N s/m
  Ke: [100, 100]           # N/m
  alpha: 1.0
  joint: {Mj: 0.01, Bj: 0.2, Kj: 1.0}
  trajectory: {kind: quintic, goal: [0.6828427124746190, -0.2], duration: 2.0}
  spheres:
    - {name: ee, at: end_effector, radius: 0.3, Mo: 0.5, Bo: 10, Ko: 100}
objects:
  - {kind: plane, name: surface, point: [0, 0, 0], normal: [0, 1, 0], contact: true, Mw: 0.5, Bw: 100, Kw: 10000}
loop: {rate_hz: 1000, duration: 4.0}
