# expect: controller.trajectory.goal: [0.85, 0] is out of the arm's reach
# why: Fig. 4's arm reaches 0.8 m (four 0.2 m links); the goal is 0.85 m from its first joint
name: bad
robot:
  name: planar4
  q0: [1.5707963267948966, -0.7853981633974483, -0.7853981633974483, -0.7853981633974483]
controller:
  acceleration: measured
  Me: [1, 1]
  Be: [20, 20]
  Ke: [100, 100]
  joint: {Mj: 0.01, Bj: 0.2, Kj: 1.0}
  spheres:
  - {name: ee, at: end_effector, radius: 0.3, Mo: 0.5, Bo: 10, Ko: 50}
  trajectory:
    kind: quintic
    goal: [0.85, 0.0]
objects:
- kind: point
  name: object
  position: [0.632842712474619, 0.2, 0]
loop: {rate_hz: 1000, duration: 0.05}
