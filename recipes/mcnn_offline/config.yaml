# Offline MCNN recipe (TorchRL sota-implementations style). One-line run:
#   python recipes/mcnn_offline/train.py task=door-human method=mcnn
# Any key can be overridden on the command line (hydra syntax), e.g. optim.steps=20000 memory.lamda=1.
defaults:
  - _self_
  - backbone: mlp                       # mlp | diffusion | bet (recipes/mcnn_offline/backbone/*.yaml)
  - override hydra/job_logging: stdout   # logs go to the terminal, no train.log file in the cwd
task: door-human          # pointmaze-{umaze,medium,large}, door-human, pen-expert, door-expert, or a Minari id
method: mcnn              # mcnn | mlp_bc | mcnn_interp | mlp_bc_oversample | nn1 | vinn
                          # backbone=diffusion: diffusion_bc | diffusion_bc_x0 | torchrl_diffusion | mcnn_diffusion
                          #   | diffusion_interp | diffusion_bc_interp | torchrl_diffusion_interp;
                          #   backbone=bet: bet | mcnn_bet | bet_interp
download: false           # for a remote Minari id, when online
num_episodes: null        # keep the first N episodes (e.g. 5, 10, 25, 100 expert demos)
num_steps: null           # or keep the first N transitions (PointMaze: 10000, 100000, 1000000)
build: {}                 # passed to the dataset builder when the local dataset is missing
seed: 0
device: cpu               # checked up front (a device this machine lacks is an error); training runs on the CPU
search:                   # how evaluation rollouts search the memories; training lookups are always exact
  backend: auto           # auto: exact below 100k memories, faiss above (pip install faiss-cpu; else exact) | exact | faiss | ivf
  warmup_queries: 1000    # an approximate index answers its first 1000 lookups exactly, then tunes its effort on them
                          # (the states the policy visits; leave-one-out tuning on the memories overstated the recall)
  target_recall: 0.999    # recall of the nearest memory it tunes for (missing 2.8% cost a 1-NN policy 1.7 points)

memory:                   # the paper's fixed setting
  builder: neural_gas     # neural_gas | kmeans | random
  fraction: 0.1
  lamda: 10.0
  lipschitz: 1.0
  distance_space: normalized
  squash: hard            # hard (annealed leaky clip) | leaky | tanh
  beta_schedule: official # official | constant | zero
  beta: 0.99

interp:                   # the variant: the trained network (MLP-BC; *_interp: the backbone) + every dataset point a memory
  ks: [1, 10]             # nearest memories in the memory term (1: 1-NN-like, 10: VINN-like kernel)
  lambdas: [0.0, 0.3, 1.0, 3.0, 10.0, 1.0e+9]   # 0: the memories alone (1-NN / VINN); 1e9: the network alone
  temperature: 1.0        # the k-NN kernel softmax(-d / T) (VINN: 1)

select:                   # how every trained method chooses its stopping step (and the variants, mcnn_interp
                          # and the *_interp backbones, their k and lambda)
  mode: rollout           # rollout: validation episodes in the simulator | holdout: held-out demo episodes, no simulator
                          # (mcnn and the backbones: the policy's own held-out action error)
  early_stop: true        # keep the best snapshot (every `interval` steps) instead of the last step
  interval: 1000
  val_episodes: 10        # rollout: episodes per candidate, seeds val_seed, val_seed+1, ... (disjoint from eval.seed)
  val_seed: 50000
  val_rounds: 1           # rollout, the variants' (k, lambda): race over up to this many rounds of val_episodes each;
                          # after a round, candidates worse than the leader by more than race_z paired standard
                          # errors leave (1: one round, the plain best mean; selection.race_candidates)
  race_z: 2.0
  folds: 3                # holdout: leave-episodes-out folds
  holdout_max_rows: 50000 # holdout: score at most this many held-out rows per fold (a seeded uniform sample; the
                          # exact search is quadratic in the data); null: every row
  criterion: action_error # holdout: action_error (held-out action MSE) | closed_loop (tracking error of each
                          # candidate run in a dynamics model fitted on the other episodes) | auto (closed_loop
                          # where that model's held-out one-step error < model_max_error); docs/analysis.md
  model_steps: 5000       # closed_loop/auto: the dynamics model's training steps (per fold)
  closed_loop_max_episodes: 100 # closed_loop/auto: held-out episodes simulated per fold (seeded sample); null: all
  model_max_error: 0.5    # auto: 1.0 = the model predicts the held-out state change no better than its mean

oversample:               # mlp_bc_oversample: the rebuttal baseline
  k: 5

network:
  num_cells: [256, 256]
  input_norm: none        # the network's input: none | zscore | zscore_clip | isotropic | auto (chosen by held-out action error); memories are searched z-scored
  action_horizon: 1       # H: every prediction (and memory) holds the next H actions, executed with ACT's temporal
                          # ensemble (mlp, mcnn and the non-parametric methods; 1: one action, no ensemble);
                          # a list, e.g. [1, 8]: one run per horizon, the best on the validation episodes kept
  ensemble_decay: 0.01    # the ensemble's m: a prediction made j steps ago weighs exp(m j) (ACT's 0.01)

optim:
  lr: 3.0e-4
  batch_size: 256
  steps: 20000
  ema: 0.0                # > 0: every evaluation (validation, snapshots, the final policy) uses a moving average of
                          # the weights with this decay (e.g. 0.999, as Diffusion Policy); 0: the weights themselves

eval:
  interval: 5000
  episodes: 20
  seed: 1000              # episode seeds are seed, seed+1, ...: the same for every method
  final_episodes: 50

logger:
  backend: csv            # csv | tensorboard | wandb | "" (off)
  exp_name: mcnn
  project: torchrl-mcnn
  mode: offline

checkpoint:
  interval: 2000
  resume: true

run_dir: null             # default: outputs/<task>/<method>/seed<seed> (a Minari id's "/" written "__")
progress: true

hydra:
  run:
    dir: .
  output_subdir: null
