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
  # The first frame's map is what frame 1 is tracked against, without a velocity prior:
  # 300 iterations instead of 100 took room0's ATE RMSE from 0.068 to 0.023 cm (H200, measured;
  # frame 1 alone had been 0.24 cm off).
  first_frame_iters: 300
  window: 24
  scene_radius_divisor: 3.0
output:
  # SplaTAM's evaluation frames (its eval_every), for the splatam_* metrics
  splatam_eval_every: 5
