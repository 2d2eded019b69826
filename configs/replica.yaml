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
semantics:
  # The semantic term every 8th mapping iteration: +8.4% s/frame over geometry only on room0 (H100,
  # 0.475 against 0.438), every 2nd +27%, with the same agreement with S_updated (0.960) and ATE
  # (docs/benchmarks.md, 2026-12-22).
  mapping_every: 8
output:
  # SplaTAM's evaluation frames (its eval_every), for the splatam_* metrics
  splatam_eval_every: 5
