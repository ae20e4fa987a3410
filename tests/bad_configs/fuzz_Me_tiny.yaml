# expect: controller.Me: must be positive definite
# why: hypothesis (fig09): Me = [1e-307, 1] passed as positive definite, then a LinAlgError traceback in the verdicts
# set: controller.Me=[1e-307, 1]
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
objects:
  - {kind: point, name: object, position: [0.6328427124746190, 0.2, 0]}
loop: {rate_hz: 1000, duration: 0.05}
