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
semantics:
  # The semantic term every 4th mapping iteration: on this scene as good as every iteration
  # (map mIoU 0.812 against 0.809 with rgbd masks, 0.988 against 0.984 with gt; 2-core CPU) for
  # a quarter of its cost, which keeps the CPU demo within 5 minutes.
  mapping_every: 4
