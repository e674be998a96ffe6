# @package _global_
# Diffusion backbone (diffusion_bc: epsilon prediction, the official baseline; diffusion_bc_x0; torchrl_diffusion:
# TorchRL's DiffusionActor as shipped; mcnn_diffusion: the official x0 blend at every step; diffusion_interp).
# Official (MCNN diffusion_BC/): T = 5, VP schedule, 3 x 256 Mish denoiser, effective lambda 10, 1M steps, lr 3e-5.
backbone:
  name: diffusion
  num_steps: 5              # T, denoising steps
  beta_schedule: vp         # vp | linear | cosine
  lamda: 10.0               # mcnn_diffusion's effective lambda (official `lamda * 10`)
  lipschitz: 1.0
  eval_mode: stochastic     # stochastic (official sampling) | deterministic (x_T = 0, no added noise)
  t_dim: 16
  hidden: 256
  depth: 3
  torchrl_num_steps: 100    # torchrl_diffusion: DiffusionActor's own default
optim:
  lr: 3.0e-4                # the recipe's lr (the official 3e-5 is tuned for 1M steps)
