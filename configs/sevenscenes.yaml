# Microsoft 7-Scenes, one sequence (Kinect v1, 640x480, depth in millimetres, 65535 = none):
# TUM's settings (the same sensor family, hand-held). camera-intrinsics.txt is read where present
# (3DMatch ships one), else the published Kinect values fx = fy = 585, cx = 320, cy = 240.
# No figures measured on 7-Scenes here (no copy of it on this machine).
extends: tum.yaml
name: sevenscenes
data:
  kind: 7scenes
  root: data/7scenes/chess/seq-01
  # 7-Scenes states no lens distortion: nothing to remove
  undistort: false
  # Kinect depth beyond 4-5 m is mostly noise; to ignore it, set e.g. depth_max: 4.0
