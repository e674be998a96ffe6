# @package _global_
# Behaviour-transformer backbone (bet, mcnn_bet, bet_interp). Defaults are the official MCNN miniBET ones:
# minGPT 6 layers x 6 heads x 120 embedding, dropout 0.1, window 10, K = 64 k-means bins, focal gamma 2,
# offset weight 1000, effective lambda 1, AdamW lr 5.5e-5 weight decay 2e-4, 1M steps.
backbone:
  name: bet
  window: 10
  num_bins: 64              # K
  n_layer: 6
  n_head: 6
  n_embd: 120
  dropout: 0.1
  gamma: 2.0                # focal loss (0: cross-entropy)
  offset_weight: 1000.0
  lamda: 1.0                # mcnn_bet (no x10)
  lipschitz: 1.0
  weight_decay: 2.0e-4      # AdamW
  kmeans_iters: 50
  sampling: sample          # the bin at evaluation: sample (official multinomial draw) | argmax (the most likely bin)
optim:
  lr: 5.5e-5
