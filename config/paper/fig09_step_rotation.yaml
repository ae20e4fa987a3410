# Fig. 9: step response with rotated virtual impedance Mo = 0.5 R(phi), Bo = 10 R(phi),
# Ko = 50 R(phi); the object is fixed 0.15 m along +x from X(0).
# Curves: controller.spheres[0].rotation_deg in {0, 45, 90}.
# phi = 0 has the closed form x(t) = -0.05 [1 - (1 + 10 t) e^(-10 t)] (docs/paper.md §6.1).
name: fig09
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
    - {name: ee, at: end_effector, radius: 0.3, Mo: 0.5, Bo: 10, Ko: 50, rotation_deg: 0}
objects:
  - {kind: point, name: object, position: [0.6328427124746190, 0.2, 0]}
loop: {rate_hz: 1000, duration: 1.5}
