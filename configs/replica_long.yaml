# Long Replica sequences (scripts/benchmark_long_run.py's default: office0 rendered along its
# trajectory, 2000 frames at 600x340): replica.yaml with the map's memory and per-frame work
# capped, so time per frame stays flat and memory bounded whatever the sequence's length.
extends: replica.yaml
name: replica_long
mapping:
  # the keyframes held: 100 x 24 bytes a pixel (600x340: 0.5 GB on the device)
  max_keyframes: 100
  # the Gaussians: office0 at 600x340 has 478k after 100 frames and 1.19M after 600 without a
  # budget; over it the map keeps the 90% the keyframes so far see most. H100, 2000 frames: at
  # 600k the slowest 100 frames took 1.78x the first 100's time, at 400k 1.45x (through frame
  # 1559, 0.25 s/frame; docs/benchmarks.md, 2026-12-22)
  max_gaussians: 400000
output:
  checkpoint_every: 20
