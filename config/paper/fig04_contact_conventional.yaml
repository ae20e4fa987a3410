# Fig. 4: contact task under conventional impedance control (no virtual sphere).
# X_d: fifth-order polynomial from X(0) = ((1+sqrt2)/5, 0.2) to ((2+sqrt2)/5, -0.2) in 2 s.
# Environment: eq. (16) in its physically consistent, one-sided form (docs/paper.md I9), surface y_s = 0.
name: fig04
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
objects:
  - {kind: plane, name: surface, point: [0, 0, 0], normal: [0, 1, 0], contact: true, Mw: 0.5, Bw: 100, Kw: 10000}
loop: {rate_hz: 1000, duration: 4.0}
