# Long Replica sequences (scripts/benchmark_long_run.py's default: office0 rendered along its
# trajectory, 2000 frames at 600x340): replica.yaml with the map's memory and per-frame work
# capped, so time per frame stays flat and memory bounded whatever the sequence's length.
extends: replica.yaml
name: replica_long
mapping:
  # the keyframes held: 100 x 24 bytes a pixel (600x340: 0.5 GB on the device)
  max_keyframes: 100
  # the Gaussians: 477k after office0's first 100 frames at 600x340, 1.19M after 600 without a
  # budget (H100, docs/benchmarks.md); over it the map keeps the 90% its held keyframes see most
  max_gaussians: 600000
output:
  checkpoint_every: 20
