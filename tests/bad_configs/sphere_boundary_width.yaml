# expect: controller.spheres[0].boundary.width: must be > 0
# why: a boundary layer of zero width (no layer: leave out boundary)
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
  - {name: ee, at: end_effector, radius: 0.3, Mo: 0.5, Bo: 10, Ko: 50, boundary: {width: 0}}
objects:
- kind: point
  name: object
  position: [0.632842712474619, 0.2, 0]
loop: {rate_hz: 1000, duration: 0.05}
