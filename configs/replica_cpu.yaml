# Replica on a CPU: half resolution and fewer iterations.
extends: replica.yaml
name: replica_cpu
data:
  resize: [600, 340]
tracking:
  iters: 40
mapping:
  iters: 30
init:
  pixel_stride: 2
