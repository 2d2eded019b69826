# TUM RGB-D, SplaTAM's settings: 200 tracking / 30 mapping iterations, window 20.
extends: base.yaml
name: tum
data:
  kind: tum
  root: ../shared/data/tum_fr1_rpy
  tum_max_dt: 0.08
  # fr1/fr2 colour and depth carry the published lens distortion (SplaTAM ignores it): removing
  # it took the CPU run (160x120) from 3.09 to 2.76 cm ATE RMSE. Set false to match SplaTAM.
  undistort: true
tracking:
  iters: 200
  lr_rotation: 0.002
  lr_translation: 0.002
  early_stop_patience: 20
  # SplaTAM's threshold: 3.44 cm ATE RMSE against 3.61 at 0.9 (H100, tum_fr1_rpy, measured).
  silhouette_threshold: 0.99
  # Twice SplaTAM's 0.5: colour carries fr1_rpy's fast rotations, where depth alone misleads;
  # ATE RMSE 2.90 against 3.21 cm (H100, undistorted, measured; CPU 160x120: 2.67 against 2.76).
  color_weight: 1.0
  # Depth residuals weighted by (median depth / depth)^3: the Kinect's depth noise grows with
  # distance (quadratically by its disparity model). H100, one call: ATE RMSE 2.57 cm without,
  # exponent 1 2.31, 2 2.17 / 2.18, 3 1.97 / 1.98, 4 1.89, 5 2.07 (docs/benchmarks.md).
  depth_noise_exponent: 3.0
  # Coarse to fine: up to 30 iterations at 320x240 first, for fr1_rpy's fast rotations: ATE RMSE
  # 2.79 / 2.80 cm against 2.89 / 2.91 without (H100, two calls); 0.79 against 0.68 s/frame in one call.
  coarse_iters: 30
  # fr1's auto exposure changes surface brightness by up to 17% between frames (0.81-1.57 of
  # frame 0's over these 120; docs/data.md): estimate a gain and bias per frame with the pose.
  # H200: ATE RMSE 2.57 against 2.75 cm, PSNR 24.1 against 22.3 dB; CPU 160x120: 2.42 against 2.55
  # (lr_exposure 0.003 and 0.01: 2.53 and 2.54 on the H200, 2.43 on the CPU: within the spread).
  exposure: true
mapping:
  iters: 30
  first_frame_iters: 300
  window: 20
  scene_radius_divisor: 2.0
output:
  # SplaTAM's evaluation frames (its eval_every), for the splatam_* metrics
  splatam_eval_every: 500
