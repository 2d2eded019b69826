# Replica (NICE-SLAM/SplaTAM layout), SplaTAM's settings: 40 tracking / 60 mapping iterations.
extends: base.yaml
name: replica
data:
  kind: replica
  root: ../shared/data/replica/room0
tracking:
  iters: 40
  lr_rotation: 0.0004
  lr_translation: 0.002
mapping:
  iters: 60
  window: 24
  scene_radius_divisor: 3.0
