# The embedded default: a scene the project generates itself (no download), sized so that the
# whole pipeline runs in a few minutes on a 2-core CPU.
extends: base.yaml
name: default
data:
  kind: generated
  root: outputs/scenes/default
  scene_frames: 30
  scene_width: 200
  scene_height: 150
tracking:
  iters: 30
mapping:
  iters: 20
  window: 10
