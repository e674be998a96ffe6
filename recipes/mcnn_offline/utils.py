"""Helpers of the offline MCNN recipe: data, policies, losses, evaluation, checkpoints.

Shaped like TorchRL's ``sota-implementations/*/utils.py``: each ``make_*`` function builds one
piece from the config, and ``train.py`` reads top to bottom.
"""

from __future__ import annotations

import logging
import math
import os
import signal
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import RandomSampler
from torchrl.objectives import BCLoss

from torchrl_mcnn import MCNNActor, MCNNLoss, MemoryTransform, MLPBCActor, NearestNeighborActor, VINNActor
from torchrl_mcnn.builders import build_memories
from torchrl_mcnn.data import build_dataset, load_minari_tensordict
from torchrl_mcnn.data.loading import load_minari_dataset
from torchrl_mcnn.data.registry import DATASETS
from torchrl_mcnn.envs import make_env
from torchrl_mcnn.evaluation import EvalResult, evaluate
from torchrl_mcnn.tasks import TASKS, TaskSpec

logger = logging.getLogger("mcnn_offline")

TRAINED_METHODS = ("mcnn", "mlp_bc", "mcnn_interp", "mlp_bc_oversample")
NONPARAMETRIC_METHODS = ("nn1", "vinn")
METHODS = TRAINED_METHODS + NONPARAMETRIC_METHODS


# ----------------------------------------------------------------------------- data
@dataclass
class Dataset:
    """What the recipe trains on."""

    name: str
    task: TaskSpec
    data: TensorDict  # observation, action, ... (N,)
    ref_min: float | None
    ref_max: float | None
    num_episodes: int

    @property
    def obs(self) -> torch.Tensor:
        return self.data["observation"]

    @property
    def act(self) -> torch.Tensor:
        return self.data["action"]


def _task_for_minari_id(dataset_id: str, dataset) -> TaskSpec:
    """A TaskSpec for a Minari dataset that is not one of the project's (e.g. ``D4RL/pen/human-v2``)."""
    env_spec = dataset.spec.eval_env_spec or dataset.spec.env_spec
    if env_spec is None:
        raise ValueError(f"Minari dataset {dataset_id!r} stores no env spec, so it cannot be evaluated.")
    horizon = env_spec.max_episode_steps or 1000
    meta = dataset.storage.metadata
    family = "pointmaze" if "Maze" in env_spec.id else "adroit"
    return TaskSpec(
        name=dataset_id,
        env_id=env_spec.id,
        horizon=int(horizon),
        family=family,
        dataset_id=dataset_id,
        ref_min_score=meta.get("ref_min_score"),
        ref_max_score=meta.get("ref_max_score"),
        success_steps=25 if family == "adroit" else None,
        env_kwargs=dict(env_spec.kwargs or {}),
    )


def make_dataset(cfg: Mapping[str, Any]) -> Dataset:
    """Loads (building it first if it is a project dataset that is not local yet) the training data.

    ``cfg.task`` is a project task (``door-human``, ``pen-expert``, ``pointmaze-umaze``, ...) or
    any Minari id (``D4RL/pen/human-v2``, downloaded when ``cfg.download`` is set).
    ``cfg.num_episodes`` keeps the first episodes; ``cfg.num_steps`` the first transitions.
    """
    name = cfg["task"]
    build_kwargs = dict(cfg.get("build", {}) or {})
    if name in TASKS:
        task = TASKS[name]
        dataset_id = task.dataset_id
        try:
            minari_ds = load_minari_dataset(dataset_id, download=bool(cfg.get("download", False)))
        except FileNotFoundError:
            if name not in DATASETS:  # e.g. pen-human: Minari's D4RL/pen/human-v2, download=true when online
                raise
            logger.info("dataset %s is not local: building it (%s)", dataset_id, build_kwargs)
            minari_ds = build_dataset(name, **build_kwargs)
    else:
        dataset_id = name
        minari_ds = load_minari_dataset(dataset_id, download=bool(cfg.get("download", False)))
        task = _task_for_minari_id(dataset_id, minari_ds)
    num_episodes = cfg.get("num_episodes")
    td = load_minari_tensordict(dataset_id, num_episodes=num_episodes, download=bool(cfg.get("download", False)))
    num_steps = cfg.get("num_steps")
    if num_steps is not None:
        if num_steps > td.shape[0]:
            raise ValueError(f"num_steps={num_steps} but {dataset_id!r} holds {td.shape[0]} transitions.")
        td = td[:num_steps]
    meta = minari_ds.storage.metadata
    ref_min = meta.get("ref_min_score", task.ref_min_score)
    ref_max = meta.get("ref_max_score", task.ref_max_score)
    n_ep = int(td["episode"].unique().numel())
    logger.info("data: %s, %d transitions in %d episodes", dataset_id, td.shape[0], n_ep)
    return Dataset(name, task, td.select("observation", "action", "episode"), ref_min, ref_max, n_ep)


# ----------------------------------------------------------------------------- policies
def _action_bounds(task: TaskSpec) -> tuple[torch.Tensor, torch.Tensor]:
    env = make_env(task)
    space = env.action_spec.space
    low, high = space.low.clone(), space.high.clone()
    env.close()
    return low, high


def make_policy(method: str, ds: Dataset, cfg: Mapping[str, Any], seed: int):
    """The policy (and, for trained methods, its loss) for ``method``.

    Returns:
        ``(policy, loss_module_or_None, bank_or_None)``.
    """
    if method not in METHODS:
        raise ValueError(f"Unknown method {method!r}; known: {METHODS}.")
    obs, act = ds.obs, ds.act
    if method == "nn1":
        return NearestNeighborActor(obs, act), None, None
    if method == "vinn":
        return VINNActor(obs, act, k=int(cfg.get("vinn_k", 10))), None, None
    torch.manual_seed(seed)
    low, high = _action_bounds(ds.task)
    mem = cfg["memory"]
    net = cfg["network"]
    cells = list(net.get("num_cells", [256, 256]))
    if method in ("mlp_bc", "mlp_bc_oversample"):
        loc, scale = obs.mean(0), obs.std(0, unbiased=False).clamp_min(1e-3)
        actor = MLPBCActor(loc, scale, act.shape[-1], action_low=low, action_high=high, num_cells=cells)
        return actor, BCLoss(actor, loss_function="mse"), None
    src = mem if method == "mcnn" else cfg["interp"]
    bank = build_memories(
        obs, act, method=src["builder"], fraction=float(src["fraction"]), seed=seed,
        distance_space=mem.get("distance_space", "normalized"),
    )
    if method == "mcnn":
        actor = MCNNActor(
            bank, action_low=low, action_high=high, lamda=float(mem["lamda"]), lipschitz=float(mem["lipschitz"]),
            squash=mem.get("squash", "hard"), num_cells=cells,
        )
        loss = MCNNLoss(
            actor, beta_schedule=mem.get("beta_schedule", "official"), beta=float(mem.get("beta", 0.99)),
            reuse_memory_keys=True,
        )
    else:  # mcnn_interp: the network is trained as a full policy; memories blend in at inference
        interp = cfg["interp"]
        actor = MCNNActor(
            bank, action_low=low, action_high=high, lamda=float(interp["lamda"]), lipschitz=1.0, squash="tanh",
            num_cells=cells,
        )
        loss = MCNNLoss(actor, train_on="network", beta_schedule="zero", reuse_memory_keys=True)
    return actor, loss, bank


def make_replay_buffer(ds: Dataset, cfg: Mapping[str, Any], method: str, bank=None, seed: int = 0):
    """An in-memory replay buffer of the training pairs.

    For MCNN the nearest memory of every training point is computed once (``MemoryTransform``)
    and stored with it, so a training step does not search the bank again. For the rebuttal
    baseline ``mlp_bc_oversample`` the memories (built as for MCNN) are repeated ``k`` times.
    """
    data = ds.data.select("observation", "action")
    if bank is not None:
        data = MemoryTransform(bank)(data.clone())
    if method == "mlp_bc_oversample":
        k = int(cfg["oversample"]["k"])
        mem_bank = build_memories(ds.obs, ds.act, method=cfg["memory"]["builder"], fraction=float(cfg["memory"]["fraction"]), seed=seed)
        extra = data[mem_bank.indices]
        data = torch.cat([data] + [extra] * (k - 1), 0) if k > 1 else data
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(data.shape[0]), sampler=RandomSampler(), batch_size=int(cfg["optim"]["batch_size"])
    )
    rb.extend(data)
    return rb


# ----------------------------------------------------------------------------- evaluation
DIAGNOSTIC_SAMPLE = 20_000  # training points used for the w-on-training-data figures (all of them below this)


def memory_diagnostics(result: EvalResult | None, policy, ds: Dataset,
                       sample: int = DIAGNOSTIC_SAMPLE) -> dict[str, float]:
    """How much the memories are used: mean w on the training data and on eval-rollout states.

    The training-data figures use ``sample`` training points drawn once with a fixed seed (every
    point when there are fewer), so that a million-point dataset against a million memories
    costs one small search instead of a full N x M one.
    """
    out: dict[str, float] = {}
    if not isinstance(policy, MCNNActor):
        return out
    obs = ds.obs
    if obs.shape[0] > sample:
        idx = torch.randperm(obs.shape[0], generator=torch.Generator().manual_seed(0))[:sample]
        obs = obs[idx]
    with torch.no_grad():
        match = policy.memory_bank.lookup(obs)
        w_train = torch.exp(-policy.blend.lamda * match.distance)
        raw = policy.backbone(policy.observation_scaler(TensorDict({"observation": obs}, [obs.shape[0]])))
        raw = raw.get(policy.blend.in_keys[2])
    out["w_train_mean"] = float(w_train.mean())
    # the hard clip's dead zone: outputs beyond +-1 get no gradient once beta = 0
    out["raw_beyond_clip_train"] = float((raw.abs() > 1).float().mean())
    if result is not None and result.rollouts:
        w = torch.cat([r["memory", "weight"].reshape(-1) for r in result.rollouts])
        d = torch.cat([r["memory", "distance"].reshape(-1) for r in result.rollouts])
        out.update(
            w_eval_mean=float(w.mean()),
            w_eval_gt_001=float((w > 0.01).float().mean()),
            w_eval_gt_05=float((w > 0.5).float().mean()),
            d_eval_median=float(d.median()),
        )
    return out


def run_eval(policy, ds: Dataset, episodes: int, seed: int, env=None,
             diagnostics: bool = True) -> tuple[EvalResult, dict[str, float]]:
    """Evaluates ``policy`` on ``episodes`` seeded episodes; ``diagnostics=False`` skips the memory figures."""
    want = diagnostics and isinstance(policy, MCNNActor)
    result = evaluate(
        policy, ds.task, episodes=episodes, seed=seed, ref_min=ds.ref_min, ref_max=ds.ref_max, env=env,
        return_rollouts=want,
    )
    diag = memory_diagnostics(result, policy, ds) if want else {}
    result.rollouts = None
    return result, diag


# ----------------------------------------------------------------------------- checkpoints
class GracefulExit:
    """Ctrl-C (SIGINT) or SIGTERM asks the training loop to stop at the next step boundary.

    The loop then writes its checkpoint and raises ``KeyboardInterrupt``; nothing is interrupted
    half-way through an optimizer step. A second signal interrupts at once.
    """

    def __init__(self):
        self.requested: int | None = None
        self._old: dict = {}

    def _handler(self, signum, frame):
        if self.requested is not None:
            raise KeyboardInterrupt(f"signal {signum} (second)")
        self.requested = signum

    def __enter__(self):
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[sig] = signal.signal(sig, self._handler)
            except ValueError:  # not in the main thread: signals stay as they are
                pass
        return self

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)
        return False


def save_checkpoint(path: Path, *, step: int, policy, loss, optim, history: list[dict]) -> None:
    """Atomically writes everything needed to continue exactly: weights, optimizer, loss step, RNG."""
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {
        "step": step,
        "policy": policy.state_dict(),
        "loss": loss.state_dict() if loss is not None else None,
        "optim": optim.state_dict() if optim is not None else None,
        "torch_rng": torch.get_rng_state(),
        "numpy_rng": np.random.get_state(),
        "history": history,
    }
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: Path, *, policy, loss, optim) -> tuple[int, list[dict]]:
    state = torch.load(path, weights_only=False)
    policy.load_state_dict(state["policy"])
    if loss is not None and state["loss"] is not None:
        loss.load_state_dict(state["loss"])
    if optim is not None and state["optim"] is not None:
        optim.load_state_dict(state["optim"])
    torch.set_rng_state(state["torch_rng"])
    np.random.set_state(state["numpy_rng"])
    return int(state["step"]), list(state["history"])


# ----------------------------------------------------------------------------- training
def train_policy(
    policy,
    loss,
    rb: TensorDictReplayBuffer,
    *,
    steps: int,
    lr: float,
    run_dir: Path | None = None,
    checkpoint_interval: int = 0,
    eval_fn=None,
    eval_interval: int = 0,
    log_fn=None,
    progress: bool = True,
    resume: bool = True,
    max_steps_this_call: int | None = None,
) -> list[dict]:
    """The training loop: sample, loss, step; periodic eval, logging and checkpoints.

    With ``resume`` and a checkpoint in ``run_dir``, training continues from it with the same
    RNG state, so a run interrupted and resumed takes exactly the same steps as one that was not.
    ``max_steps_this_call`` stops early (for tests of the resume path).
    """
    from tqdm.auto import tqdm

    optim = torch.optim.Adam(policy.parameters(), lr=lr)
    ckpt = run_dir / "checkpoint.pt" if run_dir is not None else None
    start, history = 0, []
    if resume and ckpt is not None and ckpt.exists():
        start, history = load_checkpoint(ckpt, policy=policy, loss=loss, optim=optim)
        logger.info("resumed from %s at step %d", ckpt, start)
    step = start
    stop = steps if max_steps_this_call is None else min(steps, start + max_steps_this_call)
    logger.info("training from step %d to %d", start, stop)
    bar = tqdm(total=steps, initial=start, disable=not progress, desc="train", dynamic_ncols=True)
    t0 = time.perf_counter()
    try:
        with GracefulExit() as stopper:
            while step < stop:
                if stopper.requested is not None:
                    raise KeyboardInterrupt(f"signal {stopper.requested}")
                batch = rb.sample()
                out = loss(batch)
                optim.zero_grad(set_to_none=True)
                out["loss_bc"].backward()
                optim.step()
                step += 1
                bar.update(1)
                if log_fn is not None and (step % 100 == 0 or step == steps):
                    log_fn({k: v.item() for k, v in out.items()}, step)
                    bar.set_postfix(loss=f"{out['loss_bc'].item():.4f}")
                if eval_fn is not None and eval_interval and (step % eval_interval == 0 or step == steps):
                    record = eval_fn(step)
                    record["step"] = step
                    record["train_seconds"] = time.perf_counter() - t0
                    history.append(record)
                if ckpt is not None and checkpoint_interval and step % checkpoint_interval == 0:
                    save_checkpoint(ckpt, step=step, policy=policy, loss=loss, optim=optim, history=history)
    except KeyboardInterrupt:
        logger.warning("interrupted at step %d: writing a checkpoint", step)
        if ckpt is not None:
            save_checkpoint(ckpt, step=step, policy=policy, loss=loss, optim=optim, history=history)
        raise
    finally:
        bar.close()
    if ckpt is not None:
        save_checkpoint(ckpt, step=step, policy=policy, loss=loss, optim=optim, history=history)
    return history


def make_logger(cfg: Mapping[str, Any], run_dir: Path):
    """A torchrl logger: ``csv`` (default), ``tensorboard`` or ``wandb``; ``None`` disables logging."""
    backend = cfg["logger"]["backend"]
    if not backend:
        return None
    from torchrl.record.loggers import get_logger

    kwargs = {}
    if backend == "wandb":
        kwargs = {"project": cfg["logger"].get("project", "torchrl-mcnn"), "mode": cfg["logger"].get("mode", "offline")}
    return get_logger(backend, logger_name=str(run_dir), experiment_name=cfg["logger"].get("exp_name", "mcnn"), **kwargs)


def summarize(result: EvalResult) -> dict[str, Any]:
    """The eval figures the recipe logs."""
    norm = result.normalized
    return {
        "return_mean": result.mean_return,
        "return_std": result.std_return,
        "normalized_mean": float(np.mean(norm)) if norm is not None else math.nan,
        "normalized_per_episode": list(map(float, norm)) if norm is not None else None,
        "success_rate": result.success_rate,
        "episodes": result.episodes,
        "seeds": list(result.seeds),
    }
