# Fig. 8: end-effector response to an object oscillating along x (cosine, period 2 s,
# amplitude 0.3 m). Its centre is not given (docs/paper.md I12): here x_o = X0 + 0.4 + 0.3 cos(pi t),
# i.e. from 0.7 m beyond the end-effector to 0.1 m from it. Curves: Ko in {0, 50, 100} N/m.
name: fig08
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
  spheres:
    - {name: ee, at: end_effector, radius: 0.3, Mo: 0.5, Bo: 10, Ko: 0}
objects:
  - kind: point
    name: object
    motion: {kind: cosine, center: [0.8828427124746190, 0.2, 0], amplitude: [0.3, 0, 0], period: 2.0}
loop: {rate_hz: 1000, duration: 4.0}
