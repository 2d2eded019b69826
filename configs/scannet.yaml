# ScanNet export layout, SplaTAM's settings: 100 tracking / 30 mapping iterations, window 10.
extends: base.yaml
name: scannet
data:
  kind: scannet
  root: data/scannet/scene0000_00
  crop_edge: 10
tracking:
  iters: 100
  lr_rotation: 0.0005
  lr_translation: 0.0005
mapping:
  iters: 30
  window: 10
  scene_radius_divisor: 2.0
output:
  # SplaTAM's evaluation frames (its eval_every), for the splatam_* metrics
  splatam_eval_every: 500
