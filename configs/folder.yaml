# A recording of your own RGB-D camera (RealSense, Azure Kinect, phone LiDAR...) in the plain
# folder layout: color/, depth/, camera.yaml (intrinsics, depth_scale), optional poses.txt
# (docs/data.md). TUM's settings: a hand-held real sensor with auto exposure, like TUM's Kinect.
extends: tum.yaml
name: folder
data:
  kind: folder
  root: data/my_recording
  # undistort only where camera.yaml (or data.distortion) gives the distortion
  undistort: false
  # consumer depth sensors are noisy far away; to ignore depth beyond a range, set e.g. depth_max: 4.0
