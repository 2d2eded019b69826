# TUM RGB-D, SplaTAM's settings: 200 tracking / 30 mapping iterations, window 20.
extends: base.yaml
name: tum
data:
  kind: tum
  root: ../shared/data/tum_fr1_rpy
  tum_max_dt: 0.08
tracking:
  iters: 200
  lr_rotation: 0.002
  lr_translation: 0.002
  early_stop_patience: 20
mapping:
  iters: 30
  window: 20
  scene_radius_divisor: 2.0
