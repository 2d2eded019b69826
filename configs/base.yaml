# Defaults shared by every dataset (SplaTAM's Replica recipe). Other files extend this one.
name: base
device: auto
seed: 0
init:
  pixel_stride: 1
  opacity: 0.5
  radius_scale: 1.0
tracking:
  iters: 40
  lr_rotation: 0.0004
  lr_translation: 0.002
  depth_weight: 1.0
  color_weight: 0.5
  silhouette_threshold: 0.9
  outlier_factor: 0.0
  early_stop_patience: 20
  early_stop_rel: 0.0001
mapping:
  iters: 60
  first_frame_iters: 100
  every: 1
  keyframe_every: 5
  window: 24
  lr_means: 0.0001
  lr_colors: 0.0025
  lr_opacity: 0.05
  lr_log_radii: 0.001
  prune_opacity: 0.005
  prune_radius_factor: 0.1
  scene_radius_divisor: 3.0
  # Long sequences: at most this many keyframes held and Gaussians in the map (0: no cap). Over
  # the Gaussian budget, the map keeps the 90% (budget_fill) that contribute most to the views of
  # the keyframes so far, at most budget_max_views of them spread evenly (docs/benchmarks.md,
  # "Long runs").
  max_keyframes: 0
  max_gaussians: 0
  budget_max_views: 200
densify:
  silhouette_threshold: 0.5
  depth_error_factor: 50.0
output:
  checkpoint_every: 5
semantics:
  # The map carries 16 semantic channels per Gaussian, trained on the front end's instance ids
  # (docs/semantics.md); --set semantics.enabled=false is the geometry-only baseline.
  enabled: true
  channels: 16
  segmenter: rgbd
  encoder: handcrafted
