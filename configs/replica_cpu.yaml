# Replica on a CPU: quarter resolution (300x170), SplaTAM's iteration counts. This is the setting
# of the CPU room0 figures in docs/benchmarks.md.
extends: replica.yaml
name: replica_cpu
device: cpu
data:
  resize: [300, 170]
