# expect: objects.source.tracker.correspondences: need at least 4
# why: a plane homography from 3 points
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
  estimator: {objects: kalman}
loop: {rate_hz: 1000, duration: 0.05}
backend: {kind: sim}
objects:
  source:
    kind: camera
    capture: {images: ., fps: 30}
    tracker:
      kind: led_plane
      correspondences:
      - {pixel: [0, 0], world: [0, 0]}
      - {pixel: [100, 0], world: [1, 0]}
      - {pixel: [0, 100], world: [0, 1]}
