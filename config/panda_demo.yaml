# 3-D demo: Franka Panda (example-robot-data, fingers locked) with virtual spheres on the elbow,
# the forearm, the wrist and the hand; an object passes the elbow. alpha = 1: the arm makes way
# in its null space (7 joints, 3-D translation task: 4 redundant DoF) while the hand holds still.
# Gravity acts, so the law compensates the full h (docs/paper.md §1.1, gravity compensation).
name: panda_demo
robot:
  name: panda
  task_space: translation
controller:
  kind: ncic
  acceleration: ideal
  compensation: auto       # -> full, because gravity acts on this arm
  Me: 2.0                  # kg, each axis
  Be: 40.0                 # N s/m  (zeta = 1 with Ke)
  Ke: 200.0                # N/m
  alpha: 1.0
  joint: {Mj: 0.0, Bj: 2.0, Kj: 10.0}
  spheres:
    - {name: elbow, at: {frame: panda_joint4}, radius: 0.15, Mo: 1.0, Bo: 20, Ko: 300}
    - {name: forearm, at: {link: panda_link4, fraction: 0.5}, radius: 0.15, Mo: 1.0, Bo: 20, Ko: 300}
    - {name: wrist, at: {frame: panda_link6}, radius: 0.12, Mo: 1.0, Bo: 20, Ko: 300}
    - {name: hand, at: {frame: panda_hand}, radius: 0.1, Mo: 1.0, Bo: 20, Ko: 300}
    - {name: ee, at: end_effector, radius: 0.08, Mo: 1.0, Bo: 20, Ko: 300}
objects:
  - kind: point
    name: object
    motion: {kind: linear, start: [-0.165, -0.6, 0.70], velocity: [0.0, 0.3, 0.0]}
loop: {rate_hz: 1000, duration: 4.0}
