# expect: loop.rate_hz: must be <=
# why: issue 14: 1e30 Hz was a ValueError traceback from ncic/loop.py
# set: loop.rate_hz=1e30
name: demo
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
  spheres:                 # Fig. 10: four link midpoints, joints 2-4, and the end-effector (n = 8)
    - {name: link1_mid, at: {link: link1, fraction: 0.5}, radius: 0.1, Mo: 2, Bo: 40, Ko: 200}
    - {name: link2_mid, at: {link: link2, fraction: 0.5}, radius: 0.1, Mo: 2, Bo: 40, Ko: 200}
    - {name: link3_mid, at: {link: link3, fraction: 0.5}, radius: 0.1, Mo: 2, Bo: 40, Ko: 200}
    - {name: link4_mid, at: {link: link4, fraction: 0.5}, radius: 0.1, Mo: 2, Bo: 40, Ko: 200}
    - {name: joint2, at: {frame: j2}, radius: 0.1, Mo: 2, Bo: 40, Ko: 200}
    - {name: joint3, at: {frame: j3}, radius: 0.1, Mo: 2, Bo: 40, Ko: 200}
    - {name: joint4, at: {frame: j4}, radius: 0.1, Mo: 2, Bo: 40, Ko: 200}
    - {name: ee, at: end_effector, radius: 0.1, Mo: 2, Bo: 40, Ko: 200}
objects:                   # passes along y = 0.40 m at 0.35 m/s, from right to left
  - kind: point
    name: object
    motion: {kind: linear, start: [1.0, 0.40, 0], velocity: [-0.35, 0, 0]}
loop: {rate_hz: 1000, duration: 4.0}
