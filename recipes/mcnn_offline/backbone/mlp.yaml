# @package _global_
# The MLP backbone (mcnn, mlp_bc, mcnn_interp, mlp_bc_oversample): its settings are network.* and memory.*.
backbone:
  name: mlp
