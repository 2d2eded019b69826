# Replica with semantic labels in the Semantic-NeRF layout (rgb/, depth/, semantic_class/,
# semantic_instance/, traj_w_c.txt; 640x480 renders, 90 degree field of view, depth in mm):
# the Replica settings, and the semantic metrics against the ground-truth instance labels.
extends: replica.yaml
name: replica_semantic
data:
  kind: semantic_nerf
  root: data/replica_semantic/room_0/Sequence_1
