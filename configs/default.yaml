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
  # Faster rotation, slower translation than SplaTAM's Replica rates: at this resolution
  # translation absorbed the rotation first and needed ~200 iterations to undo it (measured).
  iters: 40
  lr_rotation: 0.002
  lr_translation: 0.001
mapping:
  iters: 20
  window: 10
