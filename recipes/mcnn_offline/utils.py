"""Helpers of the offline MCNN recipe: data, policies, losses, evaluation, checkpoints.

Shaped like TorchRL's ``sota-implementations/*/utils.py``: each ``make_*`` function builds one
piece from the config, and ``train.py`` reads top to bottom.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import json
import logging
import math
import os
import pickle
import re
import signal
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.checkpoint import GlobalRNGState
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import RandomSampler
from torchrl.objectives import BCLoss

from torchrl_mcnn import MCNNActor, MCNNLoss, MemoryTransform, MLPBCActor, NearestNeighborActor, VINNActor
from torchrl_mcnn.data import action_chunks, build_dataset, load_minari_tensordict
from torchrl_mcnn.data.loading import check_device, load_minari_dataset
from torchrl_mcnn.data.registry import DATASETS
from torchrl_mcnn.envs.factory import make_env
from torchrl_mcnn.evaluation import EvalResult, evaluate
from torchrl_mcnn.memories.builders import build_memories
from torchrl_mcnn.modules.chunking import ACT_DECAY, ActionChunkPolicy, TemporalEnsemble
from torchrl_mcnn.modules.normalization import INPUT_NORMS, input_normalization
from torchrl_mcnn.modules.trust_region import TrustRegionActor
from torchrl_mcnn.selection import HOLDOUT_CRITERIA, SELECTION_MODES
from torchrl_mcnn.tasks import TASKS, TaskSpec

logger = logging.getLogger("mcnn_offline")

MLP_METHODS = ("mcnn", "mlp_bc", "mcnn_interp", "mlp_bc_oversample")
#: the diffusion and behaviour-transformer methods (issue 10); each names the backbone group it needs
DIFFUSION_METHODS = ("diffusion_bc", "diffusion_bc_x0", "torchrl_diffusion", "mcnn_diffusion", "diffusion_interp",
                     "diffusion_bc_interp", "torchrl_diffusion_interp")
BET_METHODS = ("bet", "mcnn_bet", "bet_interp")
BACKBONE_METHODS = DIFFUSION_METHODS + BET_METHODS
#: every point a memory, the backbone trained as a full policy, lambda chosen after training. ``diffusion_interp``
#: (x0 diffusion) and ``bet_interp`` blend inside the sampler as MCNN+Diffusion / MCNN+BeT do; the variants of
#: Diffusion-BC (eps) and TorchRL's DiffusionActor blend the policy's action (:class:`MCNNPolicyWrapper`).
INTERP_BACKBONE_METHODS = ("diffusion_interp", "bet_interp", "diffusion_bc_interp", "torchrl_diffusion_interp")
#: the variant of each backbone baseline: the method that trains the same network
VARIANT_OF = {"diffusion_interp": "diffusion_bc_x0", "bet_interp": "bet", "diffusion_bc_interp": "diffusion_bc",
              "torchrl_diffusion_interp": "torchrl_diffusion"}
TRAINED_METHODS = MLP_METHODS + BACKBONE_METHODS
NONPARAMETRIC_METHODS = ("nn1", "vinn")
METHODS = TRAINED_METHODS + NONPARAMETRIC_METHODS


def method_backbone(method: str) -> str:
    """The backbone config group (``backbone=...``) a method needs: ``mlp``, ``diffusion`` or ``bet``."""
    return "diffusion" if method in DIFFUSION_METHODS else "bet" if method in BET_METHODS else "mlp"


#: the settings each backbone group (``recipes/mcnn_offline/backbone/<name>.yaml``) may hold, besides ``name``
BACKBONE_KEYS: dict[str, tuple[str, ...]] = {
    "mlp": (),
    "diffusion": ("num_steps", "beta_schedule", "lamda", "lipschitz", "eval_mode", "t_dim", "hidden", "depth",
                  "torchrl_num_steps"),
    "bet": ("window", "num_bins", "n_layer", "n_head", "n_embd", "dropout", "gamma", "offset_weight", "lamda",
            "lipschitz", "weight_decay", "kmeans_iters", "sampling"),
}


# ----------------------------------------------------------------------------- config
def _get(cfg: Mapping[str, Any], key: str) -> Any:
    """``cfg["a"]["b"]`` for ``key="a.b"`` (``None`` where a level is missing)."""
    value: Any = cfg
    for part in key.split("."):
        if not isinstance(value, Mapping) or part not in value:
            return None
        value = value[part]
    return value


def _check_int(cfg: Mapping[str, Any], key: str, *, minimum: int, optional: bool = False, what: str = "") -> None:
    value = _get(cfg, key)
    if value is None and optional:
        return
    integral = isinstance(value, int) or (isinstance(value, float) and math.isfinite(value) and value.is_integer())
    if isinstance(value, bool) or not integral or value < minimum:
        bound = "a positive integer" if minimum == 1 else f"an integer >= {minimum}"
        raise ValueError(
            f"Config key {key!r} must be {bound}{' or null' if optional else ''}{what}, got {value!r}. "
            f"Fix it in config.yaml or on the command line (e.g. {key}={max(minimum, 1)})."
        )


def _check_device(value: Any) -> None:
    """The library's device check (:func:`torchrl_mcnn.data.loading.check_device`), naming the config key."""
    try:
        check_device(value)
    except ValueError as err:
        raise ValueError(f"Config key 'device': {err}") from None


def validate_config(cfg: Mapping[str, Any]) -> None:
    """Checks the recipe config up front, so that a bad value fails at once with the key's name.

    Raises:
        ValueError: naming the first bad key (``method``, ``task``, ``optim.steps``, ``optim.batch_size``,
            ``optim.lr``, ``device``, ...) and a valid value.
    """
    method = cfg.get("method")
    if method not in METHODS:
        raise ValueError(f"Config key 'method' is {method!r}; known methods: {', '.join(METHODS)}.")
    task = cfg.get("task")
    if not isinstance(task, str) or not task.strip():
        raise ValueError(f"Config key 'task' must be a task name or a Minari id, got {task!r}.")
    _check_int(cfg, "seed", minimum=0)
    _check_int(cfg, "num_episodes", minimum=1, optional=True)
    _check_int(cfg, "num_steps", minimum=1, optional=True)
    _check_int(cfg, "eval.final_episodes", minimum=1)
    if method in TRAINED_METHODS:
        _check_int(cfg, "optim.steps", minimum=1, what=" (the number of gradient steps)")
        _check_int(cfg, "optim.batch_size", minimum=1)
        lr = _get(cfg, "optim.lr")
        if isinstance(lr, bool) or not isinstance(lr, (int, float)) or not math.isfinite(lr) or lr <= 0:
            raise ValueError(
                f"Config key 'optim.lr' must be a positive finite number, got {lr!r} (e.g. optim.lr=3e-4)."
            )
        ema = (cfg.get("optim") or {}).get("ema", 0.0)
        if isinstance(ema, bool) or not isinstance(ema, (int, float)) or not 0.0 <= ema < 1.0:
            raise ValueError(f"Config key 'optim.ema' must be a number in [0, 1) (the decay of the moving average "
                             f"of the weights that evaluation uses; 0: the weights themselves), got {ema!r}.")
        _check_int(cfg, "checkpoint.interval", minimum=0, what=" (0: only the final/interrupt checkpoint)")
        _check_int(cfg, "eval.interval", minimum=0, what=" (0: no evaluation during training)")
        if _get(cfg, "eval.interval"):
            _check_int(cfg, "eval.episodes", minimum=1)
        cells = _get(cfg, "network.num_cells")
        bad_cell = any(isinstance(c, bool) or not isinstance(c, int) or c < 1 for c in cells or ())
        if cells is not None and (not isinstance(cells, (list, tuple)) or bad_cell):
            raise ValueError(f"Config key 'network.num_cells' must be a list of positive integers, got {cells!r}.")
        norm = _get(cfg, "network.input_norm")
        if norm is not None and norm not in (*INPUT_NORMS, "auto"):
            raise ValueError(f"Config key 'network.input_norm' is {norm!r}; use one of {', '.join(INPUT_NORMS)} "
                             "or 'auto' (chosen by held-out action error).")
    _validate_backbone(cfg, method)
    _validate_action_horizon(cfg, method)
    if method in SELECTED_METHODS and cfg.get("select") is not None:
        mode = _get(cfg, "select.mode")
        if mode not in SELECTION_MODES:
            raise ValueError(f"Config key 'select.mode' is {mode!r}; use one of {', '.join(SELECTION_MODES)}.")
        _check_int(cfg, "select.interval", minimum=1, what=" (steps between candidate stopping steps)")
        if mode == "rollout":
            _check_int(cfg, "select.val_episodes", minimum=1)
            _check_int(cfg, "select.val_rounds", minimum=1, optional=True,
                       what=" (rounds of select.val_episodes in the variants' race; 1: no race)")
            z = cfg["select"].get("race_z", 2.0)
            if isinstance(z, bool) or not isinstance(z, (int, float)) or not math.isfinite(z) or z <= 0:
                raise ValueError(f"Config key 'select.race_z' must be a positive number of standard errors (how much "
                                 f"worse than the leader a candidate must be to leave the race), got {z!r}.")
        else:
            _check_int(cfg, "select.folds", minimum=2, what=" (leave-episodes-out folds)")
            _check_int(cfg, "select.holdout_max_rows", minimum=1, optional=True,
                       what=" (held-out rows scored per fold; null: all)")
            criterion = cfg["select"].get("criterion", "action_error")
            if criterion not in HOLDOUT_CRITERIA:
                raise ValueError(f"Config key 'select.criterion' is {criterion!r}; use one of "
                                 f"{', '.join(HOLDOUT_CRITERIA)}.")
            if criterion != "action_error":
                _check_int(cfg, "select.model_steps", minimum=1, optional=True,
                           what=" (the dynamics model's training steps)")
                _check_int(cfg, "select.closed_loop_max_episodes", minimum=1, optional=True,
                           what=" (held-out episodes simulated per fold; null: all)")
                bar = cfg["select"].get("model_max_error", 0.5)
                if isinstance(bar, bool) or not isinstance(bar, (int, float)) or not bar > 0:
                    raise ValueError(f"Config key 'select.model_max_error' must be a positive number (the largest "
                                     f"held-out one-step error at which select.criterion=auto trusts the dynamics "
                                     f"model), got {bar!r}.")
        if (mode == "holdout" and method not in MLP_NETWORK_METHODS
                and cfg["select"].get("criterion", "action_error") != "action_error"):
            raise ValueError(f"Config key 'select.criterion' is {cfg['select']['criterion']!r}, but holdout selection "
                             f"of {method} scores the policy's own held-out action error only: pass "
                             f"select.criterion=action_error (the closed-loop criteria run variant candidates "
                             f"around an MLP-BC network: {', '.join(MLP_NETWORK_METHODS)}).")
        if method in ("mcnn_interp", *INTERP_BACKBONE_METHODS):
            ks, lambdas = _get(cfg, "interp.ks"), _get(cfg, "interp.lambdas")
            if not ks or any(isinstance(k, bool) or not isinstance(k, int) or k < 1 for k in ks):
                raise ValueError(f"Config key 'interp.ks' must be a list of positive integers, got {ks!r}.")
            if not lambdas or any(isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x)
                                  or x < 0 for x in lambdas):
                raise ValueError(f"Config key 'interp.lambdas' must be a list of finite numbers >= 0, got {lambdas!r}.")
    _check_device(cfg.get("device", "cpu"))
    _check_search(cfg)


#: the methods that learn (or remember) action chunks, network.action_horizon > 1: every MLP and non-parametric one
CHUNKED_METHODS = MLP_METHODS + NONPARAMETRIC_METHODS


def _validate_action_horizon(cfg: Mapping[str, Any], method: str) -> None:
    """``network.action_horizon`` (int >= 1, or a list of them to choose from) and ``network.ensemble_decay``
    (finite, >= 0), and where H > 1 works."""
    net = cfg.get("network") or {}
    horizons = net.get("action_horizon")
    if isinstance(horizons, (list, tuple)):
        _validate_horizon_choice(cfg, method, horizons)
        for h in horizons:
            _validate_action_horizon(with_action_horizon(cfg, h), method)
        return
    if horizons is not None:
        _check_int(cfg, "network.action_horizon", minimum=1, what=" (actions per prediction; 1: no chunks)")
    decay = net.get("ensemble_decay", ACT_DECAY)
    if isinstance(decay, bool) or not isinstance(decay, (int, float)) or not math.isfinite(decay) or decay < 0:
        raise ValueError(f"Config key 'network.ensemble_decay' must be a finite number >= 0 (the temporal "
                         f"ensemble's m; ACT's 0.01), got {decay!r}.")
    if action_horizon(cfg) == 1:
        return
    if method not in CHUNKED_METHODS:
        raise ValueError(f"Config key 'network.action_horizon' is {action_horizon(cfg)}, but {method} does not take "
                         f"action chunks; use network.action_horizon=1, or one of {', '.join(CHUNKED_METHODS)}.")
    select = cfg.get("select") or {}
    if select.get("mode") == "holdout" and select.get("criterion", "action_error") != "action_error":
        raise ValueError(f"Config key 'select.criterion' is {select['criterion']!r}, but its dynamics model steps "
                         "one action at a time: with network.action_horizon > 1 use select.criterion=action_error.")


def search_backend(cfg: Mapping[str, Any]) -> str:
    """``search.backend`` (``exact`` when the config has no ``search`` group)."""
    return str((cfg.get("search") or {}).get("backend", "exact"))


#: ``search`` keys passed to an approximate index (:class:`~torchrl_mcnn.memories.search.ApproximateIndex`).
SEARCH_OPTIONS = ("target_recall", "warmup_queries")


def search_options(cfg: Mapping[str, Any]) -> dict[str, Any]:
    """The ``search`` keys of :data:`SEARCH_OPTIONS` that the config sets (the index's defaults otherwise)."""
    group = cfg.get("search") or {}
    options = {k: group[k] for k in SEARCH_OPTIONS if group.get(k) is not None}
    if isinstance(options.get("warmup_queries"), float):  # 1000.0 from a yaml float or the command line
        options["warmup_queries"] = int(options["warmup_queries"])
    return options


def _check_search(cfg: Mapping[str, Any]) -> None:
    backend = search_backend(cfg)
    from torchrl_mcnn.memories.search import ApproximateIndex, make_index

    try:
        make_index(backend, num_points=0)  # an unknown name, or faiss asked for and not installed
    except ValueError as err:
        raise ValueError(f"Config key 'search.backend' is {backend!r}: {err}") from None
    except ImportError as err:
        raise ImportError(f"Config key 'search.backend' is {backend!r}: {err}") from None
    group = cfg.get("search") or {}
    recall = group.get("target_recall")
    if recall is not None and (isinstance(recall, bool) or not isinstance(recall, (int, float))
                               or not 0.0 < recall <= 1.0):
        raise ValueError(f"Config key 'search.target_recall' must be a number in (0, 1], got {recall!r} "
                         "(e.g. search.target_recall=0.999).")
    if group.get("warmup_queries") is not None:
        _check_int(cfg, "search.warmup_queries", minimum=0, what=" (first lookups answered exactly, then tuned on)")
    options = search_options(cfg)
    try:
        ApproximateIndex(**options)  # anything else the index would refuse
    except ValueError as err:
        raise ValueError(f"Config group 'search': {err}") from None


def _validate_backbone(cfg: Mapping[str, Any], method: str) -> None:
    """The ``backbone`` group: the one ``method`` needs, and only settings that group knows."""
    backbone = cfg.get("backbone")
    if backbone is None:  # a config from before the backbone groups: only the MLP methods
        if method in BACKBONE_METHODS:
            raise ValueError(f"Config key 'backbone' is missing: method={method} needs backbone={method_backbone(method)}.")
        return
    name = backbone.get("name") if isinstance(backbone, Mapping) else None
    if name not in BACKBONE_KEYS:
        raise ValueError(f"Config key 'backbone.name' is {name!r}; use one of {', '.join(BACKBONE_KEYS)} "
                         f"(backbone=mlp|diffusion|bet on the command line).")
    need = method_backbone(method)
    if method in TRAINED_METHODS and name != need:
        raise ValueError(f"Config key 'backbone' is {name!r}, but method={method} needs backbone={need} "
                         f"(add backbone={need} to the command line).")
    unknown = [k for k in backbone if k != "name" and k not in BACKBONE_KEYS[name]]
    if unknown:
        raise ValueError(f"Config key 'backbone.{unknown[0]}' is not a setting of backbone {name!r}; its settings: "
                         f"{', '.join(BACKBONE_KEYS[name]) or 'none'}.")
    for key in ("num_steps", "torchrl_num_steps", "window", "num_bins", "n_layer", "n_head", "n_embd", "hidden",
                "depth", "t_dim", "kmeans_iters"):
        if key in backbone:
            _check_int(cfg, f"backbone.{key}", minimum=1)
    for key in ("lamda", "lipschitz", "gamma", "offset_weight", "weight_decay", "dropout"):
        value = backbone.get(key)
        if key in backbone and (isinstance(value, bool) or not isinstance(value, (int, float))
                                or not math.isfinite(value) or value < 0):
            raise ValueError(f"Config key 'backbone.{key}' must be a finite number >= 0, got {value!r}.")
    if name == "bet" and backbone.get("sampling", "sample") not in ("sample", "argmax"):
        raise ValueError(f"Config key 'backbone.sampling' is {backbone.get('sampling')!r}; use 'sample' (the official "
                         "multinomial draw of the bin) or 'argmax' (the most likely bin).")
    if name == "bet" and int(backbone.get("n_embd", 120)) % int(backbone.get("n_head", 6)):
        raise ValueError(f"Config keys 'backbone.n_embd' ({backbone.get('n_embd')}) and 'backbone.n_head' "
                         f"({backbone.get('n_head')}): the embedding must be a multiple of the number of heads.")


_SAFE_PART = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._+=-]*$")


def safe_path_component(value: Any, key: str) -> str:
    """``value`` as one folder name: a Minari id's ``/`` becomes ``__``; ``..``, absolute paths, odd characters refused.

    Examples:
        >>> safe_path_component("mcnn/pointmaze/umaze-v0", "task")
        'mcnn__pointmaze__umaze-v0'
    """
    text = str(value)
    parts = text.split("/")
    bad = [p for p in parts if p in (".", "..") or not _SAFE_PART.match(p)]
    if not text or bad:
        raise ValueError(
            f"Config key {key!r} is {text!r}, which cannot name a folder under outputs/ (offending part "
            f"{bad[0] if bad else text!r}: only letters, digits, '._+=-' and '/' between parts; no '..', no "
            f"absolute path). Pass a task name or Minari id, or choose the folder with run_dir=..."
        )
    return "__".join(parts)


def default_run_dir(cfg: Mapping[str, Any], root: str | os.PathLike = "outputs") -> Path:
    """``<root>/<task>/<method>/seed<seed>`` with each part made a safe folder name; always inside ``root``.

    Raises:
        ValueError: when ``task`` or ``method`` holds ``..``, an absolute path or a character a folder name cannot.
    """
    base = Path(root)
    run_dir = base / safe_path_component(cfg["task"], "task") / safe_path_component(cfg["method"], "method") / (
        f"seed{int(cfg['seed'])}"
    )
    if not run_dir.resolve().is_relative_to(base.resolve()):  # belt and braces: e.g. a symlinked part
        raise ValueError(f"The default run folder {str(run_dir)!r} resolves outside {str(base)!r}; pass run_dir=...")
    return run_dir


#: Config keys that may differ between a checkpoint and the run that resumes it. Everything else (data, method,
#: memory, network, optimizer, seed, ...) decides what the saved weights and RNG states mean, so a change is refused.
#: ``optim.steps``: extending (or shortening) a run is legitimate; ``eval.*``, ``logger.*``, ``progress``: evaluation
#: and reporting only (evaluation draws no training randomness), ``search.*`` too (the evaluation search);
#: ``checkpoint.*``: how often to save;
#: ``run_dir``: the same folder may be spelled differently; ``download``: where the same dataset comes from.
RESUMABLE_KEYS: tuple[str, ...] = (
    "optim.steps", "eval.*", "logger.*", "progress", "checkpoint.*", "run_dir", "download", "search.*",
    "backbone.sampling",  # how BeT picks its bin in rollouts only (training reads every bin): as eval.* and search.*
)


def _flatten(cfg: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(cfg, Mapping):
        return {prefix: cfg}
    out: dict[str, Any] = {}
    for key, value in cfg.items():
        name = f"{prefix}.{key}" if prefix else str(key)
        if isinstance(value, Mapping) and value:
            out.update(_flatten(value, name))
        else:
            out[name] = list(value) if isinstance(value, tuple) else value
    return out


def _resumable(key: str) -> bool:
    return any(key == k or (k.endswith(".*") and key.startswith(k[:-1])) for k in RESUMABLE_KEYS)


def config_differences(saved: Mapping[str, Any], current: Mapping[str, Any]) -> dict[str, tuple[Any, Any]]:
    """``{dotted key: (saved, current)}`` for the keys that differ and may not (see :data:`RESUMABLE_KEYS`)."""
    a, b = _flatten(saved), _flatten(current)
    missing = "<not set>"
    return {
        k: (a.get(k, missing), b.get(k, missing))
        for k in sorted(set(a) | set(b))
        if not _resumable(k) and a.get(k, missing) != b.get(k, missing)
    }


def check_resume_config(ckpt: Path, cfg: Mapping[str, Any]) -> None:
    """Refuses to resume ``ckpt`` (when it exists) with a config that differs from the one that wrote it.

    The checkpoint stores its config; one without it falls back to ``config.json`` beside it.

    Raises:
        ValueError: naming every differing key, with both values, and how to start over instead.
        RuntimeError: if the checkpoint cannot be loaded safely (see :func:`read_checkpoint`).
    """
    if not ckpt.exists():
        return
    saved = read_checkpoint(ckpt).get("config")
    if saved is None and (ckpt.parent / "config.json").exists():
        saved = json.loads((ckpt.parent / "config.json").read_text())
    if saved is None:
        logger.warning("%s stores no config: resuming without checking that the config is unchanged", ckpt)
        return
    _raise_on_differences(ckpt, saved, cfg)


def _raise_on_differences(ckpt: Path, saved: Mapping[str, Any], cfg: Mapping[str, Any]) -> None:
    diff = config_differences(saved, cfg)
    if diff:
        lines = "; ".join(f"{k}: {old!r} in the checkpoint, {new!r} now" for k, (old, new) in diff.items())
        raise ValueError(
            f"Cannot resume {str(ckpt)!r}: the config differs from the one that wrote it ({lines}). Resuming would "
            f"ignore the new values or fail to load the weights. Pass checkpoint.resume=false to start over in this "
            f"folder (its checkpoint is overwritten), or a new run_dir=... (keys that may change on resume: "
            f"{', '.join(RESUMABLE_KEYS)})."
        )


# ----------------------------------------------------------------------------- data
@dataclass
class Dataset:
    """What the recipe trains on, and how its evaluations search memories (``search.backend``)."""

    name: str
    task: TaskSpec
    data: TensorDict  # observation, action, ... (N,)
    ref_min: float | None
    ref_max: float | None
    num_episodes: int
    eval_search: str = "exact"  # the memory search of every rollout (run_eval); training always searches exactly
    eval_search_options: dict = field(default_factory=dict)  # search.target_recall, search.warmup_queries
    action_horizon: int = 1  # network.action_horizon: each row's "action" is its next H actions, flattened
    ensemble_decay: float = ACT_DECAY  # network.ensemble_decay: the temporal ensemble's m at evaluation (H > 1)

    @property
    def action_dim(self) -> int:
        """The env's action dimension ``A`` (the data's ``"action"`` holds ``H * A`` for a chunked recipe)."""
        return self.act.shape[-1] // self.action_horizon

    @property
    def obs(self) -> torch.Tensor:
        return self.data["observation"]

    @property
    def act(self) -> torch.Tensor:
        return self.data["action"]


def _env_spec_from_metadata(metadata: Mapping[str, Any], key: str) -> dict[str, Any] | None:
    """The env spec Minari stores under ``key`` (``eval_env_spec`` / ``env_spec``) as a plain dict.

    minari 0.5.4 keeps both as JSON strings in the dataset's metadata; ``MinariDataset.spec`` exposes
    only ``env_spec``, and ``recover_environment(eval_env=True)`` would build the env (and import
    whatever ``entry_point`` the metadata names), so the id, horizon and kwargs are read from the
    JSON instead.
    """
    raw = metadata.get(key)
    if raw is None:
        return None
    if isinstance(raw, str):
        try:
            spec = json.loads(raw)
        except json.JSONDecodeError as err:
            raise ValueError(f"The dataset's {key!r} metadata is not valid JSON ({err}).") from None
    else:  # a gymnasium EnvSpec (other minari versions)
        spec = {"id": raw.id, "max_episode_steps": raw.max_episode_steps, "kwargs": dict(raw.kwargs or {}),
                "additional_wrappers": list(getattr(raw, "additional_wrappers", ()) or ())}
    if not isinstance(spec, Mapping) or not isinstance(spec.get("id"), str):
        raise ValueError(f"The dataset's {key!r} metadata names no env id: {str(raw)[:200]!r}.")
    return dict(spec)


def _task_for_minari_id(dataset_id: str, dataset) -> TaskSpec:
    """A TaskSpec for a Minari dataset that is not one of the project's (e.g. ``D4RL/pen/human-v2``).

    The evaluation env is the dataset's ``eval_env_spec`` (else its ``env_spec``): id, horizon
    (``max_episode_steps``) and kwargs. An env the project knows keeps the project's success rule;
    other Adroit envs count a success as for door; PointMaze envs and every other env ("generic")
    succeed when ``info["success"]`` is set on any step (never, for an env that does not report it).
    """
    import gymnasium
    import gymnasium_robotics

    gymnasium.register_envs(gymnasium_robotics)
    meta = dataset.storage.metadata
    spec = _env_spec_from_metadata(meta, "eval_env_spec") or _env_spec_from_metadata(meta, "env_spec")
    if spec is None:
        raise ValueError(
            f"Minari dataset {dataset_id!r} stores no env spec (neither eval_env_spec nor env_spec in its "
            f"metadata), so it cannot be evaluated."
        )
    env_id = spec["id"]
    if env_id not in gymnasium.registry:
        # the spec's entry_point is not used: importing and calling what a dataset file names would run its code
        raise ValueError(
            f"Minari dataset {dataset_id!r} is evaluated in {env_id!r}, which is not a registered gymnasium env. "
            f"Install (and import) the package that registers it."
        )
    if spec.get("additional_wrappers"):
        logger.warning(
            "%s: the env spec lists wrappers %s, which evaluation does not apply",
            dataset_id, [w.get("name", w) if isinstance(w, Mapping) else w for w in spec["additional_wrappers"]],
        )
    horizon = spec.get("max_episode_steps")
    if horizon is None:
        horizon = 1000
        logger.warning("%s: the env spec has no max_episode_steps; evaluating %d-step episodes", dataset_id, horizon)
    known = next((t for t in TASKS.values() if t.env_id == env_id), None)
    if known is not None:
        family, success_steps = known.family, known.success_steps
    elif env_id.startswith("AdroitHand"):
        family, success_steps = "adroit", 25
    elif env_id.startswith("PointMaze"):
        family, success_steps = "pointmaze", None
    else:  # not in TaskSpec's Literal; evaluation treats every non-Adroit family alike
        family, success_steps = "generic", None
    return TaskSpec(
        name=dataset_id,
        env_id=env_id,
        horizon=int(horizon),
        family=family,
        dataset_id=dataset_id,
        ref_min_score=meta.get("ref_min_score"),
        ref_max_score=meta.get("ref_max_score"),
        success_steps=success_steps,
        env_kwargs=dict(spec.get("kwargs") or {}),
    )


def check_finite_data(data: TensorDict, dataset_id: str, keys: tuple[str, ...] = ("observation", "action")) -> None:
    """Raises if a training entry holds NaN or inf, naming the key, the first bad row and its episode.

    Examples:
        >>> td = TensorDict(observation=torch.tensor([[0.0], [float("nan")]]), action=torch.zeros(2, 1), batch_size=[2])
        >>> check_finite_data(td, "x")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: Training data 'x': 'observation' holds 1 NaN/inf value(s); the first is in row 1, ...
    """
    for key in keys:
        value = data.get(key)
        if not value.is_floating_point():
            continue
        bad = ~torch.isfinite(value.reshape(value.shape[0], -1))
        if bad.any():
            row = int(bad.any(-1).nonzero()[0])
            col = int(bad[row].nonzero()[0])
            episode = f" (episode {int(data['episode'][row])})" if "episode" in data.keys() else ""
            raise ValueError(
                f"Training data {dataset_id!r}: {key!r} holds {int(bad.sum())} NaN/inf value(s); the first is in "
                f"row {row}{episode}, column {col} ({float(value.reshape(value.shape[0], -1)[row, col])}). Clean the "
                f"dataset, or keep only the rows before it with num_steps / num_episodes."
            )


def task_spec(name: str, *, download: bool = False) -> TaskSpec:
    """The :class:`TaskSpec` of a project task, or of a Minari id read from its metadata (no data loaded).

    Raises ``FileNotFoundError`` (naming where it looked) for a Minari id that is not local and not downloaded.

    Examples:
        >>> task_spec("pointmaze-umaze").family
        'pointmaze'
    """
    if name in TASKS:
        return TASKS[name]
    return _task_for_minari_id(name, load_minari_dataset(name, download=download))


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
    check_finite_data(td, dataset_id)
    meta = minari_ds.storage.metadata
    ref_min = meta.get("ref_min_score", task.ref_min_score)
    ref_max = meta.get("ref_max_score", task.ref_max_score)
    n_ep = int(td["episode"].unique().numel())
    logger.info("data: %s, %d transitions in %d episodes", dataset_id, td.shape[0], n_ep)
    td = td.select("observation", "action", "episode")
    horizon, decay = action_horizon(cfg), float((cfg.get("network") or {}).get("ensemble_decay", ACT_DECAY))
    if horizon > 1:  # every method then learns (and remembers) chunks; run_eval adds the temporal ensemble
        td["action"] = action_chunks(td["action"], td["episode"], horizon).flatten(1)
        logger.info("actions: chunks of the next %d actions (%d values a row)", horizon, td["action"].shape[-1])
    return Dataset(name, task, td, ref_min, ref_max, n_ep, eval_search=search_backend(cfg),
                   eval_search_options=search_options(cfg), action_horizon=horizon, ensemble_decay=decay)


def action_horizon(cfg: Mapping[str, Any]) -> int:
    """``network.action_horizon`` (1 when unset): the number of future actions each prediction holds.

    Raises:
        ValueError: when it is a list of horizons to choose from (:func:`horizon_candidates`): one run trains one.
    """
    value = (cfg.get("network") or {}).get("action_horizon", 1)
    if isinstance(value, (list, tuple)):
        raise ValueError(f"Config key 'network.action_horizon' is a list {list(value)}: one training run takes one "
                         "horizon; train.py chooses among them (horizon_candidates, with_action_horizon).")
    return int(value or 1)


def horizon_candidates(cfg: Mapping[str, Any]) -> list[int] | None:
    """The horizons to choose from when ``network.action_horizon`` is a list (e.g. ``[1, 8]``), else ``None``.

    ``train.py`` then trains and selects one policy per horizon, scores each on the validation episodes
    (``select.val_seed``, ``select.val_episodes``), keeps the best (a tie: the shorter horizon) and plays only that
    one on the eval seeds: the grid's choice of ``docs/results.md`` ("The action horizon chosen on the validation
    seeds"), for one training seed.
    """
    value = (cfg.get("network") or {}).get("action_horizon")
    return sorted(int(h) for h in value) if isinstance(value, (list, tuple)) else None  # shortest first: ties keep it


def with_action_horizon(cfg: Mapping[str, Any], horizon: int) -> dict:
    """A copy of ``cfg`` with ``network.action_horizon`` set to one ``horizon``."""
    out = copy.deepcopy(dict(cfg))
    out["network"] = {**(out.get("network") or {}), "action_horizon": horizon}
    return out


def _validate_horizon_choice(cfg: Mapping[str, Any], method: str, horizons: Sequence[Any]) -> None:
    """A list of horizons: at least two, distinct, and chosen by validation rollouts."""
    if len(horizons) < 2 or len(set(map(str, horizons))) != len(horizons):
        raise ValueError(f"Config key 'network.action_horizon' is {list(horizons)}: a list of horizons to choose "
                         "from needs at least two distinct positive integers, e.g. network.action_horizon=[1,8] "
                         "(or one integer: no choice).")
    select = cfg.get("select") or {}
    if select.get("mode", "rollout") != "rollout":
        raise ValueError(f"Config key 'network.action_horizon' is a list {list(horizons)}, which is chosen by "
                         f"validation rollouts, but select.mode is {select.get('mode')!r}: pass select.mode=rollout, "
                         "or one horizon (held-out errors of chunks of different lengths are not comparable).")
    _check_int(cfg, "select.val_episodes", minimum=1, what=" (validation episodes that choose the horizon)")


# ----------------------------------------------------------------------------- policies
def _action_bounds(ds: Dataset) -> tuple[torch.Tensor, torch.Tensor]:
    """The evaluation env's action bounds, after checking that its observations and actions match the data."""
    env = make_env(ds.task)
    try:
        space = env.action_spec.space
        low, high = space.low.clone(), space.high.clone()
        env_obs = tuple(env.observation_spec["observation"].shape)
    finally:
        env.close()
    data_act = ds.act.shape[1:-1] + (ds.action_dim,)
    for what, env_shape, data_shape in (("observation", env_obs, ds.obs.shape[1:]), ("action", tuple(low.shape),
                                                                                   data_act)):
        if env_shape != tuple(data_shape):
            raise ValueError(
                f"Dataset {ds.name!r} has {what}s of shape {tuple(data_shape)}, but its evaluation env "
                f"{ds.task.env_id!r} has {what}s of shape {env_shape}: the dataset was not recorded in this env."
            )
    # a chunked recipe's actions are H actions in a row: the same bounds for each
    return low.repeat(ds.action_horizon), high.repeat(ds.action_horizon)


def make_policy(method: str, ds: Dataset, cfg: Mapping[str, Any], seed: int):
    """The policy (and, for trained methods, its loss) for ``method``.

    Returns:
        ``(policy, loss_module_or_None, bank_or_None)``.

    Raises:
        ValueError: for ``network.input_norm=auto`` not yet resolved (:func:`resolve_input_norm` picks it).
    """
    if (cfg.get("network") or {}).get("input_norm") == "auto" and reads_input_norm(method):
        raise ValueError("make_policy: network.input_norm is 'auto'; call resolve_input_norm(ds, cfg, seed) first "
                         "(train.py does), or set a normalization: " + ", ".join(INPUT_NORMS) + ".")
    if method not in METHODS:
        raise ValueError(f"Unknown method {method!r}; known: {METHODS}.")
    obs, act = ds.obs, ds.act
    if method == "nn1":
        return NearestNeighborActor(obs, act), None, None
    if method == "vinn":
        return VINNActor(obs, act, k=int(cfg.get("vinn_k", 10))), None, None
    torch.manual_seed(seed)
    low, high = _action_bounds(ds)
    if method in BACKBONE_METHODS:
        return make_backbone_policy(method, ds, cfg, seed, low, high)
    mem = cfg["memory"]
    net = cfg["network"]
    cells = list(net.get("num_cells", [256, 256]))
    if method in ("mlp_bc", "mlp_bc_oversample", "mcnn_interp"):
        # mcnn_interp trains this MLP-BC network as a full policy; the memories join after selection (make_variant)
        loc, scale, clip = input_normalization(obs, net.get("input_norm", "none"))
        actor = MLPBCActor(loc, scale, act.shape[-1], action_low=low, action_high=high, num_cells=cells,
                           input_clip=clip)
        return actor, BCLoss(actor, loss_function="mse"), None
    bank = build_memories(
        obs, act, method=mem["builder"], fraction=float(mem["fraction"]), seed=seed,
        distance_space=mem.get("distance_space", "normalized"),
    )
    # the paper's setting, faithful to the official code: the network's input is the z-scored state
    actor = MCNNActor(
        bank, action_low=low, action_high=high, lamda=float(mem["lamda"]), lipschitz=float(mem["lipschitz"]),
        squash=mem.get("squash", "hard"), num_cells=cells,
    )
    loss = MCNNLoss(
        actor, beta_schedule=mem.get("beta_schedule", "official"), beta=float(mem.get("beta", 0.99)),
        reuse_memory_keys=True,
    )
    return actor, loss, bank


def make_replay_buffer(ds: Dataset, cfg: Mapping[str, Any], method: str, bank=None, seed: int = 0):
    """An in-memory replay buffer of the training pairs.

    For MCNN the nearest memory of every training point is computed once (``MemoryTransform``)
    and stored with it, so a training step does not search the bank again. For the rebuttal
    baseline ``mlp_bc_oversample`` the memories (built as for MCNN) are repeated ``k`` times.
    """
    if method in BACKBONE_METHODS:
        return make_backbone_buffer(ds, cfg, method)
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
    with torch.no_grad():  # the actor itself, so the figures are the blend's own (any k, any lambda)
        td = policy(TensorDict({"observation": obs}, [obs.shape[0]]))
        w_train = td.get(policy.blend.out_keys[1])
        raw = td.get(policy.blend.in_keys[2])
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


@contextlib.contextmanager
def evaluation_search(policy, backend: str, options: Mapping[str, Any] | None = None):
    """Every memory bank of ``policy`` searches with ``backend`` inside the block (``search.backend``: ``auto`` is
    exact below ``AUTO_EXACT_MAX_POINTS`` memories and faiss above when it is installed). Training lookups stay
    exact: an approximate index is rebuilt whenever a loss swaps the memories in. ``options``
    (``search.target_recall``, ``search.warmup_queries``) go to an approximate index."""
    from torchrl_mcnn.memories.bank import MemoryBank

    options = {} if backend == "exact" else dict(options or {})  # the exact search has no effort to tune
    with contextlib.ExitStack() as stack:
        for module in policy.modules():  # each module once, shared ones included
            if isinstance(module, MemoryBank):
                stack.enter_context(module.searching_with(backend, **options))
        yield


def run_eval(policy, ds: Dataset, episodes: int, seed: int, env=None,
             diagnostics: bool = True) -> tuple[EvalResult, dict[str, float]]:
    """Evaluates ``policy`` on ``episodes`` seeded episodes; ``diagnostics=False`` skips the memory figures."""
    wrapped = isinstance(policy, TrustRegionActor) and isinstance(policy.actor, MCNNActor)  # its rollouts: the
    # trained MCNN actor's memory keys (the anchor writes none)
    want = diagnostics and (isinstance(policy, MCNNActor) or is_backbone_memory_actor(policy) or wrapped)
    own_env = env is None and (needs_window_env(policy) or ds.action_horizon > 1)
    if own_env:
        env = make_eval_env(policy, ds)
    played = policy  # what the rollouts run; the diagnostics below read the actor itself
    if ds.action_horizon > 1:  # the chunked actor's rollouts: one action a step from its overlapping chunks
        played = ActionChunkPolicy(policy, ds.action_horizon, ds.action_dim, ds.ensemble_decay)
        if played.ensemble.sum_key not in env.observation_spec.keys(True, True):
            raise ValueError("run_eval: a chunked recipe (network.action_horizon > 1) needs the temporal ensemble's "
                             "state in the env: build it with make_eval_env(policy, ds), or pass env=None.")
    reseed_policy(policy)  # the same sampling noise for every evaluation of the same weights
    try:
        with evaluation_search(policy, ds.eval_search, ds.eval_search_options):
            result = evaluate(
                played, ds.task, episodes=episodes, seed=seed, ref_min=ds.ref_min, ref_max=ds.ref_max, env=env,
                return_rollouts=want,
            )
    finally:
        if own_env:
            env.close()
    if not want:
        diag = {}
    elif isinstance(policy, MCNNActor):
        diag = memory_diagnostics(result, policy, ds)
    else:
        diag = rollout_memory_figures(result)
    result.rollouts = None
    return result, diag


# ----------------------------------------------------------------------------- checkpoints
class GracefulExit:
    """Ctrl-C (SIGINT) or SIGTERM asks the training loop to stop at the next step boundary.

    The loop then writes its checkpoint and raises ``KeyboardInterrupt``; nothing is interrupted
    half-way through an optimizer step or a checkpoint write. Further signals while a step or the
    checkpoint write is running are deferred (counted in :attr:`count`), so pressing Ctrl-C twice
    cannot lose the checkpoint. Inside :meth:`interruptible` (evaluation, which changes no training
    state) a signal interrupts at once.
    """

    def __init__(self):
        self.requested: int | None = None
        self.count = 0
        self._interruptible = False
        self._old: dict = {}

    def _handler(self, signum, frame):
        self.count += 1
        name = signal.Signals(signum).name
        if self.requested is None:
            self.requested = signum
            logger.warning("%s: stopping at the next step boundary, then writing a checkpoint", name)
        else:
            logger.warning("%s again: already stopping, the checkpoint is written first", name)
        if self._interruptible:
            raise KeyboardInterrupt(f"{name} during evaluation")

    @contextlib.contextmanager
    def interruptible(self) -> Iterator[None]:
        """A block that a signal may interrupt at once (it must change no state the checkpoint holds)."""
        self._interruptible = True
        try:
            yield
        finally:
            self._interruptible = False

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
        self._old.clear()
        return False


# Why not torchrl.checkpoint.Checkpoint (torchrl 0.14.1): its save publishes in two renames (old -> backup, new ->
# path) and deletes the backup in a `finally`, so a Ctrl-C between them loses the previous checkpoint too (checked in
# tests/test_shipped_parts.py); ours is one fsynced os.replace. It also writes a ZIP/directory tree, not the single
# weights-only ``checkpoint.pt`` users and tools read. Its GlobalRNGState (every RNG as tensors and plain values) is used.
CHECKPOINT_FORMAT = 2  # 1: pickled numpy RNG state (needs weights_only=False, refused now); 2: weights-only
_CHECKPOINT_KEYS = ("format", "step", "policy", "loss", "optim", "rng", "history")


def _plain(value: Any) -> Any:
    """``value`` with numpy and 0-d tensor scalars made Python numbers, tuples made lists (weights-only safe)."""
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, torch.Tensor) and value.numel() == 1:
        return value.item()
    return value


def write_checkpoint_file(path: Path, state: Mapping[str, Any]) -> None:
    """Writes ``state`` next to ``path``, flushes it to disk and renames it over ``path`` (atomic on POSIX).

    A crash or a signal leaves the previous file or the new one, never half of one.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    with contextlib.suppress(OSError):  # make the rename itself durable where the OS allows it
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def save_checkpoint(path: Path, *, step: int, policy, loss, optim, history: list[dict],
                    config: Mapping[str, Any] | None = None, rng: Mapping[str, Any] | None = None,
                    eval_pending: bool = False, ema: WeightAverage | None = None) -> None:
    """Atomically writes everything needed to continue exactly: weights, optimizer, loss step, RNG, config.

    Every value is a tensor or a plain container, so :func:`read_checkpoint` loads it with
    ``torch.load(weights_only=True)``. The file is written next to ``path``, flushed to disk and
    renamed over it (:func:`write_checkpoint_file`): a crash or a signal leaves the previous checkpoint or the
    new one, never half of one. ``rng`` (default: the RNG now) and ``eval_pending`` are for a signal during the
    evaluation at ``step``: the RNG from before it, and a mark that the resumed run evaluates ``step`` first.
    ``ema``: the moving average of the weights (``optim.ema``), saved beside the weights that train.
    """
    state = {
        "format": CHECKPOINT_FORMAT,
        "step": int(step),
        "policy": policy.state_dict(),
        "loss": loss.state_dict() if loss is not None else None,
        "optim": optim.state_dict() if optim is not None else None,
        "rng": dict(rng) if rng is not None else GlobalRNGState().state_dict(),
        "history": _plain(history),
        "config": _plain(config) if config is not None else None,
        "eval_pending": bool(eval_pending),
        "ema": ema.state_dict() if ema is not None else None,
    }
    write_checkpoint_file(path, state)


def read_checkpoint(path: Path, *, keys: tuple[str, ...] = _CHECKPOINT_KEYS, fmt: int = CHECKPOINT_FORMAT,
                    what: str = "this recipe") -> dict[str, Any]:
    """Loads a checkpoint with ``torch.load(weights_only=True)``: tensors and plain containers only, no code runs.

    ``keys``/``fmt``/``what`` describe the checkpoint expected (the online recipe passes its own).

    Raises:
        RuntimeError: the file holds other objects (tampered, or written before weights-only checkpoints),
            is damaged, or is not a checkpoint of ``what``; the message says how to start over.
    """
    start_over = "Delete it, or pass checkpoint.resume=false (start over in this folder) or a new run_dir=..."
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        if "weights only load failed" not in str(err).lower():
            raise RuntimeError(
                f"Checkpoint {str(path)!r} is damaged or not a torch file ({err}). {start_over}"
            ) from None
        boilerplate = ("weights only load failed", "check the documentation", "please file an issue")
        why = " ".join(
            line.strip() for line in str(err).splitlines()
            if line.strip() and not line.strip().lower().startswith(boilerplate)
        )
        raise RuntimeError(
            f"Refusing to load checkpoint {str(path)!r}: it holds objects other than tensors and plain containers, "
            f"and unpickling them could run code (torch.load with weights_only=True: {why or 'unsupported content'}). "
            f"It was tampered with, or written by an older version of this recipe. {start_over}"
        ) from None
    except Exception as err:  # truncated zip, empty file, garbage: torch raises RuntimeError, EOFError, KeyError, ...
        raise RuntimeError(
            f"Checkpoint {str(path)!r} is damaged or not a torch file ({type(err).__name__}: {err}). {start_over}"
        ) from None
    if not isinstance(state, dict) or any(k not in state for k in keys) or state["format"] != fmt:
        have = sorted(state) if isinstance(state, dict) else type(state).__name__
        raise RuntimeError(
            f"{str(path)!r} is not a checkpoint of {what} (format {fmt} with keys {list(keys)}; it has {have}). "
            f"{start_over}"
        )
    return state


def load_checkpoint(path: Path, *, policy, loss, optim, lr: float | None = None,
                    config: Mapping[str, Any] | None = None,
                    ema: WeightAverage | None = None) -> tuple[int, list[dict], bool]:
    """Restores what :func:`save_checkpoint` wrote; returns ``(step, history, eval_pending)``.

    ``eval_pending``: the evaluation at ``step`` was interrupted (checkpoints written before the mark read
    ``False``).

    Raises:
        RuntimeError: see :func:`read_checkpoint`; or the weights do not fit ``policy``/``loss``/``optim``.
        ValueError: ``config`` (or ``lr``) differs from the checkpoint's in a key that may not change.
    """
    state = read_checkpoint(path)
    if config is not None and state.get("config") is not None:
        _raise_on_differences(path, state["config"], config)
    if lr is not None and optim is not None and state["optim"] is not None:
        saved_lr = state["optim"]["param_groups"][0].get("lr")
        if saved_lr is not None and float(saved_lr) != float(lr):
            raise ValueError(
                f"Cannot resume {str(path)!r} with lr={lr}: it was trained with lr={saved_lr} (optim.lr), and the "
                f"optimizer state would silently keep the old value. Pass the same lr, checkpoint.resume=false, "
                f"or a new run_dir=..."
            )
    try:
        policy.load_state_dict(state["policy"])
        if loss is not None and state["loss"] is not None:
            loss.load_state_dict(state["loss"])
        if optim is not None and state["optim"] is not None:
            optim.load_state_dict(state["optim"])
        if ema is not None:
            ema.load_state_dict(state.get("ema"))
    except (RuntimeError, KeyError, ValueError) as err:
        first = str(err).strip().splitlines()[0]
        raise RuntimeError(
            f"Checkpoint {str(path)!r} does not fit this policy (was it written with another method, network or "
            f"memory setting?): {first}. Pass checkpoint.resume=false or a new run_dir=..."
        ) from err
    GlobalRNGState().load_state_dict(state["rng"])
    return int(state["step"]), list(state["history"]), bool(state.get("eval_pending", False))


# ----------------------------------------------------------------------------- training
class WeightAverage:
    """An exponential moving average of a policy's parameters, swapped into the policy while it is evaluated.

    The rule is torch's (``torch.optim.swa_utils.get_ema_multi_avg_fn``): the first update copies the weights, each
    later one moves the average a fraction ``1 - decay`` towards them. Written here rather than with
    ``AveragedModel`` because that deep-copies the whole policy (memory banks and search structures included),
    while the recipe evaluates, snapshots and checkpoints its one live policy: the average is copied into that
    policy's parameters for an evaluation and the training weights copied back after it. Buffers (memories, input
    normalization) are not averaged: training does not change them.

    Examples:
        >>> import torch
        >>> net = torch.nn.Linear(2, 1)
        >>> avg = WeightAverage(net, decay=0.9)
        >>> avg.update()                       # the first update: the average is the weights
        >>> with torch.no_grad():
        ...     _ = net.weight.add_(1.0)
        >>> avg.update()                       # 0.9 * old + 0.1 * new
        >>> with avg.applied():
        ...     moved = net.weight.clone()
        >>> bool(torch.allclose(moved, net.weight - 0.9))
        True
    """

    def __init__(self, policy: torch.nn.Module, decay: float):
        if not 0.0 < float(decay) < 1.0:
            raise ValueError(f"WeightAverage: decay must lie in (0, 1) (optim.ema), got {decay!r}.")
        self.decay = float(decay)
        self.names = [n for n, _ in policy.named_parameters()]
        self.params = [p for _, p in policy.named_parameters()]
        self.average: list[torch.Tensor] | None = None  # set by the first update

    @torch.no_grad()
    def update(self) -> None:
        """One step of the average, after an optimizer step."""
        if self.average is None:
            self.average = [p.detach().clone() for p in self.params]
        else:
            torch._foreach_lerp_(self.average, [p.detach() for p in self.params], 1.0 - self.decay)

    @contextlib.contextmanager
    def applied(self) -> Iterator[None]:
        """The average in the policy's parameters inside the block, the training weights back after it."""
        if self.average is None:  # nothing averaged yet (an evaluation before the first step)
            yield
            return
        saved = [p.detach().clone() for p in self.params]
        with torch.no_grad():
            torch._foreach_copy_([p.data for p in self.params], self.average)
        try:
            yield
        finally:
            with torch.no_grad():
                torch._foreach_copy_([p.data for p in self.params], saved)

    @torch.no_grad()
    def keep(self) -> None:
        """Leaves the average in the policy's parameters (after the last step: the policy trained)."""
        if self.average is not None:
            torch._foreach_copy_([p.data for p in self.params], self.average)

    def state_dict(self) -> dict[str, Any]:
        return {"decay": self.decay,
                "average": None if self.average is None else dict(zip(self.names, self.average, strict=True))}

    def load_state_dict(self, state: Mapping[str, Any] | None) -> None:
        """Restores :meth:`state_dict`'s output.

        Raises:
            KeyError: the checkpoint holds no average (it was written without ``optim.ema``), or not for these
                parameters.
        """
        if state is None:
            raise KeyError("the checkpoint holds no moving average of the weights (written without optim.ema)")
        average = state["average"]
        if average is None:
            self.average = None
            return
        if sorted(average) != sorted(self.names):
            raise KeyError(f"the checkpoint's moving average holds other parameters ({sorted(average)[:3]} ...)")
        self.average = [average[n].clone().to(p.device, p.dtype) for n, p in zip(self.names, self.params,
                                                                                 strict=True)]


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
    config: Mapping[str, Any] | None = None,
    optimizer: str = "adam",
    weight_decay: float = 0.0,
    ema_decay: float = 0.0,
) -> list[dict]:
    """The training loop: sample, loss, step; periodic eval, logging and checkpoints.

    ``ema_decay > 0`` (``optim.ema``): every evaluation (``eval_fn``: validation, snapshots, eval rollouts) sees a
    moving average of the weights (:class:`WeightAverage`), training goes on from the weights themselves, and the
    policy returned holds the average.

    With ``resume`` and a checkpoint in ``run_dir``, training continues from it with the same
    RNG state, so a run interrupted and resumed takes exactly the same steps as one that was not.
    ``config`` is stored in the checkpoint, and a resume whose config differs is refused (see
    :data:`RESUMABLE_KEYS`). ``max_steps_this_call`` stops early (for tests of the resume path).

    SIGINT/SIGTERM stop at the next step boundary (see :class:`GracefulExit`): the checkpoint is
    written with the signal handlers still installed, then ``KeyboardInterrupt`` is raised.
    """
    from tqdm.auto import tqdm

    if optimizer == "adam":
        optim = torch.optim.Adam(policy.parameters(), lr=lr, weight_decay=weight_decay)
    elif optimizer == "adamw":
        optim = torch.optim.AdamW(policy.parameters(), lr=lr, weight_decay=weight_decay)
    else:
        raise ValueError(f"optimizer={optimizer!r}; use 'adam' or 'adamw'.")
    ema = WeightAverage(policy, ema_decay) if ema_decay else None
    ckpt = run_dir / "checkpoint.pt" if run_dir is not None else None
    start, history, eval_pending = 0, [], False
    if resume and ckpt is not None and ckpt.exists():
        start, history, eval_pending = load_checkpoint(ckpt, policy=policy, loss=loss, optim=optim, lr=lr,
                                                       config=config, ema=ema)
        logger.info("resumed from %s at step %d%s", ckpt, start,
                    " (its evaluation was interrupted: it runs first)" if eval_pending else "")
    step = start
    stop = steps if max_steps_this_call is None else min(steps, start + max_steps_this_call)
    logger.info("training from step %d to %d", start, stop)
    rng_before_eval = None  # set while an evaluation runs: a signal then saves the RNG from before it

    def save() -> None:
        if ckpt is not None:
            save_checkpoint(ckpt, step=step, policy=policy, loss=loss, optim=optim, history=history, config=config,
                            rng=rng_before_eval, eval_pending=rng_before_eval is not None, ema=ema)

    def evaluate() -> None:
        nonlocal rng_before_eval
        rng_before_eval = GlobalRNGState().state_dict()
        try:
            with stopper.interruptible(), (ema.applied() if ema is not None else contextlib.nullcontext()):
                record = eval_fn(step)
        except BaseException as err:  # a signal may surface as another error inside the env/tensordict
            if stopper.requested is None:
                raise
            raise KeyboardInterrupt(f"signal {stopper.requested} during evaluation") from err
        record["step"] = step
        record["train_seconds"] = time.perf_counter() - t0
        history.append(record)
        rng_before_eval = None

    bar = tqdm(total=steps, initial=start, disable=not progress, desc="train", dynamic_ncols=True)
    t0 = time.perf_counter()
    with GracefulExit() as stopper:
        try:
            if eval_pending and eval_fn is not None:  # the evaluation a signal stopped, with the RNG it started from
                evaluate()
            while step < stop:
                if stopper.requested is not None:
                    raise KeyboardInterrupt(f"signal {stopper.requested}")
                batch = rb.sample()
                out = loss(batch)
                optim.zero_grad(set_to_none=True)
                total = loss_total(out)
                total.backward()
                optim.step()
                if ema is not None:
                    ema.update()
                step += 1
                bar.update(1)
                if log_fn is not None and (step % 100 == 0 or step == steps):
                    log_fn({k: float(v.detach().float().mean()) for k, v in out.items()}, step)
                    bar.set_postfix(loss=f"{total.item():.4f}")
                if eval_fn is not None and eval_interval and (step % eval_interval == 0 or step == steps):
                    evaluate()
                if ckpt is not None and checkpoint_interval and step % checkpoint_interval == 0:
                    save()
        except KeyboardInterrupt:
            logger.warning("interrupted at step %d: writing a checkpoint", step)
            save()
            raise
        finally:
            bar.close()
        save()
        if stopper.requested is not None:  # a signal during the last step or the final save
            logger.warning("interrupted after the last step (%d): the checkpoint is written", step)
            raise KeyboardInterrupt(f"signal {stopper.requested}")
    if ema is not None and step == steps:  # the trained policy is the average (the checkpoint keeps both)
        ema.keep()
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
    """The eval figures the recipe logs.

    ``score`` is the task's headline figure (:attr:`EvalResult.score`): the mean completed sub-tasks out of 4 on
    Franka Kitchen (the paper's metric; ``subtasks_completed_mean``), else the mean normalized score, else the mean
    return; ``score_name`` says which.
    """
    norm = result.normalized
    return {
        "score": result.score,
        "score_name": result.score_name,
        "subtasks_completed_mean": result.mean_subtasks_completed,
        "return_mean": result.mean_return,
        "return_std": result.std_return,
        "normalized_mean": float(np.mean(norm)) if norm is not None else math.nan,
        "normalized_per_episode": list(map(float, norm)) if norm is not None else None,
        "success_rate": result.success_rate,
        "episodes": result.episodes,
        "seeds": list(result.seeds),
    }


# ----------------------------------------------------------------------------- the variant and model selection
SELECTED_METHODS = ("mlp_bc", "mlp_bc_oversample", "mcnn_interp", "mcnn", *BACKBONE_METHODS)  # stopping step selectable
#: methods whose holdout selection scores variant candidates built around their MLP-BC network (:func:`holdout_table`);
#: every other method of :data:`SELECTED_METHODS` is scored as it stands, its own actions (:func:`holdout_step_errors`)
MLP_NETWORK_METHODS = ("mlp_bc", "mlp_bc_oversample", "mcnn_interp")
VARIANT_METHODS = ("mcnn_interp", *INTERP_BACKBONE_METHODS)  # methods whose lambda (and k) is selected
NETWORK_ONLY = 1e9  # a lambda at which w = 0 except exactly at a memory: the network alone


def make_variant(bc_actor: MLPBCActor, observations: torch.Tensor, actions: torch.Tensor, *, k: int, lamda: float,
                 temperature: float = 1.0) -> MCNNActor:
    """The variant (``mcnn_interp``): every given point is a memory, the MLP-BC network is the network part.

    The memories are searched in the data's z-scored space (as 1-NN and VINN are); the network keeps
    its own input normalization; ``k``/``lamda`` come from the selection. ``lamda = 0`` with ``k = 1``
    is 1-NN, with ``k = 10`` VINN; ``lamda = 1e9`` is the MLP-BC policy (except at exact data points).
    """
    import copy

    from torchrl_mcnn.memories.bank import MemoryBank

    scaler, net, _ = bc_actor.module
    clip = float(scaler.clip) if torch.isfinite(scaler.clip) else None
    bank = MemoryBank.from_tensors(observations, actions)
    return MCNNActor(
        bank, copy.deepcopy(net.module), action_low=bc_actor.action_low, action_high=bc_actor.action_high,
        lamda=lamda, lipschitz=1.0, squash="tanh", k=min(int(k), bank.num_memories), kernel_temperature=temperature,
        input_loc=scaler.loc, input_scale=scaler.scale, input_clip=clip,
    )


def variant_candidates(cfg: Mapping[str, Any]) -> list[tuple[int, float]]:
    """The ``(k, lambda)`` grid of the variant, simplest first (ties in the selection go to the earlier one)."""
    interp = cfg["interp"]
    out = []
    for k in interp["ks"]:
        for lam in interp["lambdas"]:
            # at lamda >= 1e9 the memory term is off whatever k is: keep one such candidate (the first k)
            if float(lam) >= NETWORK_ONLY and any(c[1] >= NETWORK_ONLY for c in out):
                continue
            out.append((int(k), float(lam)))
    return out


class Snapshots:
    """The policy's weights at each candidate stopping step, kept in memory or (with a folder) on disk.

    On disk they are written weights-only and read with ``weights_only=True``, so a resumed run still
    has the snapshots it took before it was stopped.
    """

    def __init__(self, folder: Path | None = None):
        self.folder = folder
        self._memory: dict[int, dict] = {}

    def save(self, step: int, policy) -> None:
        state = {k: v.detach().clone() for k, v in policy.state_dict().items() if isinstance(v, torch.Tensor)}
        if self.folder is None:
            self._memory[step] = state
            return
        self.folder.mkdir(parents=True, exist_ok=True)
        tmp = self.folder / f"step{step}.tmp"
        torch.save(state, tmp)
        os.replace(tmp, self.folder / f"step{step}.pt")

    def clear(self) -> None:
        """Forget every snapshot: a run that starts from step 0 must not choose among an earlier run's.

        On disk only this class's own files (``step<N>.pt`` and ``.tmp``) inside ``folder`` are deleted.
        """
        self._memory.clear()
        if self.folder is not None and self.folder.is_dir():
            for p in self.folder.iterdir():
                if p.is_file() and re.fullmatch(r"step\d+\.(pt|tmp)", p.name):
                    p.unlink()

    def steps(self) -> list[int]:
        if self.folder is None:
            return sorted(self._memory)
        if not self.folder.is_dir():
            return []
        return sorted(int(p.stem[4:]) for p in self.folder.glob("step*.pt"))

    def load(self, step: int, policy) -> None:
        state = self._memory[step] if self.folder is None else torch.load(
            self.folder / f"step{step}.pt", weights_only=True
        )
        policy.load_state_dict(state, strict=False)


def rollout_scores(policy, ds: Dataset, cfg: Mapping[str, Any], env=None) -> float:
    """The headline score (:attr:`EvalResult.score`: completed sub-tasks on Kitchen, else the mean normalized score,
    else the mean return) on the *validation* episode seeds (``select.val_seed``), never the eval seeds."""
    sel = cfg["select"]
    result, _ = run_eval(policy, ds, int(sel["val_episodes"]), int(sel["val_seed"]), env=env, diagnostics=False)
    return float(result.score)


def rollout_variant_table(bc_actor: MLPBCActor, ds: Dataset, cfg: Mapping[str, Any]) -> dict[str, float]:
    """Validation-rollout score of every variant candidate around ``bc_actor``'s (current) network.

    For a backbone (diffusion, BeT) the candidates are built by :func:`backbone_variant`. This is one round of
    :func:`rollout_variant_race` on ``select.val_seed``: one variant per ``k``, the lambdas only change its
    blend's ``lamda``.
    """
    _, race = rollout_variant_race([bc_actor], ds, cfg, [int(cfg["select"]["val_seed"])], rounds=1)
    return race["per_seed"][0]


def choose_variant_by_rollout(policy, ds: Dataset, cfg: Mapping[str, Any]) -> tuple[dict[str, float], dict[str, Any]]:
    """The variant's ``(k, lambda)`` around ``policy``'s network, chosen on the validation seeds (``select.val_seed``).

    One round (``select.val_rounds`` 1): the best of :func:`rollout_variant_table`. More: the race of
    :func:`rollout_variant_race`. Returns the choice and the evidence (``validation_variant``, and
    ``validation_race`` for a race).
    """
    from torchrl_mcnn.selection import choose_candidate

    sel = cfg["select"]
    if int(sel.get("val_rounds") or 1) > 1:
        chosen, race = rollout_variant_race([policy], ds, cfg, [int(sel["val_seed"])])
        table = race.pop("validation_variant")
        return chosen, {"validation_variant": table, "validation_race": {k: v for k, v in race.items() if k != "per_seed"}}
    table = rollout_variant_table(policy, ds, cfg)
    return parse_candidate(choose_candidate(table, higher_is_better=True)), {"validation_variant": table}


def rollout_variant_race(policies: Sequence[Any], ds: Dataset, cfg: Mapping[str, Any], val_seeds: Sequence[int],
                         rounds: int | None = None) -> tuple[dict[str, float], dict[str, Any]]:
    """The variant's ``(k, lambda)`` chosen by a race on validation rollouts, pooled over ``policies``.

    ``policies`` are trained networks (MLP-BC, or a backbone: see :func:`backbone_variant`), one per training
    seed, each validated on its own episodes: round ``r`` plays seeds ``val_seeds[i] + r * select.val_episodes``
    onwards, ``select.val_episodes`` of them, for policy ``i`` and every candidate still in the race
    (:func:`torchrl_mcnn.selection.race_candidates`, ``rounds`` (default ``select.val_rounds``) rounds at most,
    ``select.race_z``). With one round it scores every candidate once: :func:`rollout_variant_table`, pooled.

    Returns:
        The chosen ``{"k", "lamda"}`` and the evidence: ``validation_variant`` (each candidate's mean over all
        its episodes), ``per_seed`` (the same per policy), ``episodes``, ``dropped``, ``rounds`` and
        ``first_round`` (the pooled means of the first round alone).
    """
    from torchrl_mcnn.selection import race_candidates

    sel = cfg["select"]
    n, z = int(sel["val_episodes"]), float(sel.get("race_z", 2.0))
    rounds = int(sel.get("val_rounds") or 1) if rounds is None else int(rounds)
    if len(val_seeds) != len(policies):
        raise ValueError(f"rollout_variant_race: {len(policies)} policies but {len(val_seeds)} validation seeds.")
    temperature = float(cfg["interp"]["temperature"])
    variants: dict[tuple[int, int], Any] = {}
    per_seed: list[dict[str, list[float]]] = [{} for _ in policies]
    shared: dict[str, Any] = {"bank": None, "env": None}

    def variant(i: int, k: int, lam: float):
        if (i, k) not in variants:
            p = policies[i]
            if isinstance(p, MLPBCActor):
                variants[(i, k)] = make_variant(p, ds.obs, ds.act, k=k, lamda=lam, temperature=temperature)
            else:
                if shared["bank"] is None and not _is_mcnn_diffusion(p):
                    shared["bank"] = all_points_bank(ds)  # one copy of the points for every seed and k
                variants[(i, k)] = backbone_variant(p, ds, cfg, lamda=lam, k=k, bank=shared["bank"])
            if shared["env"] is None:
                shared["env"] = make_eval_env(variants[(i, k)], ds)
        _set_lamda(variants[(i, k)], lam)
        return variants[(i, k)]

    def evaluate(key: str, r: int) -> list[float]:
        c = parse_candidate(key)
        out = []
        for i, first in enumerate(val_seeds):
            result, _ = run_eval(variant(i, c["k"], c["lamda"]), ds, n, int(first) + r * n, env=shared["env"],
                                 diagnostics=False)
            per_seed[i].setdefault(key, []).extend(result.episode_scores)
            out += result.episode_scores
        return out

    try:
        key, race = race_candidates(evaluate, [candidate_key(k, lam) for k, lam in variant_candidates(cfg)],
                                    rounds=rounds, z=z, higher_is_better=True)
    finally:
        if shared["env"] is not None:
            shared["env"].close()
        for p in policies:  # a backbone variant may be the policy itself (MCNN+Diffusion): leave it as given
            if any(v is p for v in variants.values()):
                _set_lamda(p, NETWORK_ONLY)
    chosen = parse_candidate(key)
    info = {"validation_variant": race["means"], "episodes": race["episodes"], "dropped": race["dropped"],
            "rounds": race["rounds"], "first_round": race["first_round_means"],
            "per_seed": [{c: float(np.mean(v)) for c, v in t.items()} for t in per_seed]}
    return chosen, info


def candidate_key(k: int, lamda: float, step: int | None = None) -> str:
    """A JSON-friendly name of a candidate: ``"k=10,lamda=0.3"`` (``",step=4000"`` with a step)."""
    return f"k={k},lamda={lamda:g}" + (f",step={step}" if step is not None else "")


def parse_candidate(key: str) -> dict[str, float]:
    out = dict(part.split("=") for part in key.split(","))
    return {"k": int(out["k"]), "lamda": float(out["lamda"]), **({"step": int(out["step"])} if "step" in out else {})}


#: The normalizations ``network.input_norm=auto`` chooses among.
AUTO_INPUT_NORMS: tuple[str, ...] = ("none", "isotropic", "zscore")


def reads_input_norm(method: str) -> bool:
    """Whether ``method``'s network reads ``network.input_norm`` (1-NN and VINN train nothing; the paper setting
    z-scores with its bank)."""
    return method in TRAINED_METHODS and method != "mcnn"


def resolve_input_norm(ds: Dataset, cfg: Mapping[str, Any], seed: int,
                       run_dir: Path | None = None) -> tuple[dict, dict | None]:
    """``network.input_norm=auto``: the normalization whose MLP-BC has the lowest held-out action error.

    Each of :data:`AUTO_INPUT_NORMS` trains MLP-BC on the leave-episodes-out folds of :func:`holdout_table`
    (``select.folds``, the run's steps and settings) and is scored by its mean squared action error on the held-out
    episodes after the last step; no rollout is run and no evaluation or validation seed is read. Measured on
    door-expert 10, pen-expert 10 and pointmaze-umaze 10k, this error ranks the normalizations as validation rollouts do
    (``benchmarks/input_norm_holdout.py``, ``docs/method.md``). Any other value, and a method whose network does
    not read ``network.input_norm`` (``nn1``, ``vinn``, ``mcnn``), is returned unchanged.

    Returns:
        ``(cfg with the chosen network.input_norm, record)``; ``record`` (``None`` unless auto) holds the
        choice and every candidate's error, and is cached in ``run_dir/input_norm.json`` so a resumed run
        does not train the folds again. The cache is used only for the config that wrote it (the same
        :func:`config_differences` rule as a checkpoint); any other config chooses again.
    """
    if cfg["network"].get("input_norm") != "auto" or not reads_input_norm(cfg["method"]):
        return dict(cfg), None
    cache = run_dir / "input_norm.json" if run_dir is not None else None
    if cache is not None and cache.exists():
        record = json.loads(cache.read_text())
        if (record.get("seed") == seed and record.get("candidates") == list(AUTO_INPUT_NORMS)
                and isinstance(record.get("config"), dict) and not config_differences(record["config"], cfg)):
            logger.info("network.input_norm=auto: %s (cached in %s)", record["chosen"], cache)
            return _with_input_norm(cfg, record["chosen"]), record
    errors = {}
    for norm in AUTO_INPUT_NORMS:
        # always the held-out action error (what was measured to rank the normalizations), whatever
        # select.criterion the run's own selection uses
        fold_cfg = {**_with_input_norm(cfg, norm), "select": {**cfg["select"], "criterion": "action_error"}}
        table = holdout_table(ds, fold_cfg, seed, method="mlp_bc")
        last = max(parse_candidate(c)["step"] for c in table)
        errors[norm] = table[candidate_key(1, NETWORK_ONLY, last)]
    chosen = min(AUTO_INPUT_NORMS, key=lambda n: (errors[n], AUTO_INPUT_NORMS.index(n)))
    record = {"chosen": chosen, "heldout_mse": errors, "seed": seed, "candidates": list(AUTO_INPUT_NORMS),
              "folds": int(cfg["select"]["folds"]), "config": dict(cfg)}
    logger.info("network.input_norm=auto: %s (held-out action error %s)", chosen,
                ", ".join(f"{n} {e:.4f}" for n, e in errors.items()))
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        cache.write_text(json.dumps(record, indent=2))
    return _with_input_norm(cfg, chosen), record


def _with_input_norm(cfg: Mapping[str, Any], norm: str) -> dict:
    out = dict(cfg)
    out["network"] = {**cfg["network"], "input_norm": norm}
    return out


def _holdout_folds(ds: Dataset, cfg: Mapping[str, Any], seed: int):
    """The leave-episodes-out folds of the holdout selection: ``(fold, num_folds, train, held, sub, rows)`` each.

    ``sub`` is the dataset of the fold's training episodes; ``rows`` its held-out row indices, a seeded uniform
    sample of ``select.holdout_max_rows`` of them when there are more (the exact search of every held-out row
    among the other folds' points is quadratic in the data: hours at 1M transitions; the mean error is estimated
    from that many rows instead).
    """
    from torchrl_mcnn.selection import leave_episodes_out

    sel = cfg["select"]
    episodes = ds.data["episode"]
    cap = sel.get("holdout_max_rows")
    folds = leave_episodes_out(episodes, int(sel["folds"]), seed=seed)  # fewer when there are fewer episodes
    for f, (train, held) in enumerate(folds):
        sub = dataclasses.replace(ds, data=ds.data[train], num_episodes=int(episodes[train].unique().numel()),
                                  eval_search="exact", eval_search_options={})
        rows = held.nonzero().squeeze(-1)
        if cap is not None and rows.numel() > int(cap):
            pick = torch.randperm(rows.numel(), generator=torch.Generator().manual_seed(seed * 100 + f))[: int(cap)]
            rows = rows[pick.sort().values]
        yield f, len(folds), train, held, sub, rows


def holdout_table(ds: Dataset, cfg: Mapping[str, Any], seed: int, progress: bool = False,
                  method: str = "mlp_bc", metric: str = "mse", info: dict | None = None) -> dict[str, float]:
    """Held-out error of every (k, lambda, step) candidate, from leave-episodes-out folds (lower is better).

    For each fold the network of ``method`` (an MLP-BC-type method of :data:`SELECTED_METHODS`) is trained
    on the other episodes, with the same settings as the real run;
    at every ``select.interval`` steps each variant candidate, with the other episodes' points as
    memories, is scored on the held-out episodes by ``select.criterion``:

    - ``action_error`` (default): its mean squared action error (normalized units; ``metric="mae"``: the mean
      absolute error) on the held-out states, averaged over folds weighted by held-out rows;
    - ``closed_loop``: its closed-loop tracking error (:func:`torchrl_mcnn.selection.closed_loop_errors`) in a
      dynamics model fitted on the fold's other episodes (``select.model_steps`` steps), from each held-out
      episode's first state (at most ``select.closed_loop_max_episodes`` episodes per fold, a seeded sample),
      averaged over folds weighted by simulated episodes;
    - ``auto``: ``closed_loop`` when the fold models' mean one-step error on their held-out episodes is below
      ``select.model_max_error`` (the model predicts the state change: 1.0 is no better than its mean), else
      ``action_error``.

    ``info`` (a dict), when given, receives ``criterion`` (the one used), for the model criteria each fold
    model's ``model_one_step_error`` on its held-out episodes, and for ``auto`` both ``tables``. No rollout is run and no evaluation or
    validation seed is read.
    """
    from torchrl_mcnn.modules.dynamics import fit_dynamics_model, one_step_error
    from torchrl_mcnn.selection import (
        closed_loop_errors,
        nearest_memories,
        variant_action_errors,
    )

    sel = cfg["select"]
    criterion = sel.get("criterion", "action_error")
    with_model = criterion in ("closed_loop", "auto")
    with_action = criterion in ("action_error", "auto")
    closed: dict[str, float] = {}
    closed_weight = 0.0
    model_errors: list[float] = []
    episodes = ds.data["episode"]
    ks = sorted({k for k, _ in variant_candidates(cfg)})
    lambdas = list(dict.fromkeys(lam for _, lam in variant_candidates(cfg)))
    total: dict[str, float] = {}
    weight_sum = 0
    for f, num_folds, train, held, sub, rows in _holdout_folds(ds, cfg, seed):
        policy, loss, _ = make_policy(method, sub, cfg, seed=seed * 100 + f)
        rb = make_replay_buffer(sub, cfg, method, seed=seed)
        held_rows = held.nonzero().squeeze(-1)
        held_obs, held_act = ds.obs[rows], ds.act[rows]
        n_held = int(rows.numel())
        search: dict = {}
        model = None
        if with_model:  # every held-out episode whole (the row cap above is for the action error only)
            model = fit_dynamics_model(sub.obs, sub.act, episodes[train], steps=int(sel.get("model_steps", 5000)),
                                       seed=seed * 100 + f)
            model_errors.append(one_step_error(model, ds.obs[held_rows], ds.act[held_rows], episodes[held_rows]))
            cl_obs, cl_eps = ds.obs[held_rows], episodes[held_rows]
            n_cl = int(torch.unique(cl_eps).numel())
            cap_eps = sel.get("closed_loop_max_episodes")
            if cap_eps is not None:
                n_cl = min(n_cl, int(cap_eps))
        else:
            cl_obs = cl_eps = cap_eps = None
            n_cl = 0

        def fold_errors(step: int, policy=policy, sub=sub, held_obs=held_obs, held_act=held_act, n_held=n_held,
                        search=search, model=model, cl_obs=cl_obs, cl_eps=cl_eps, cap_eps=cap_eps, n_cl=n_cl,
                        fold=f) -> dict:
            base = make_variant(policy, sub.obs, sub.act, k=1, lamda=0.0, temperature=float(cfg["interp"]["temperature"]))
            # lamda 1e9 with k = 1 is the network alone (held-out points are not memories): MLP-BC's own error
            all_ks, all_lambdas = sorted({1, *ks}), list(dict.fromkeys([*lambdas, NETWORK_ONLY]))
            if with_action:
                if "neighbours" not in search:  # the memories and the queries are the fold's: one search serves every snapshot
                    search["neighbours"] = nearest_memories(base, sub.obs, held_obs, max(1, *ks))
                errs = variant_action_errors(base, sub.obs, sub.act, held_obs, held_act, ks=all_ks,
                                             lambdas=all_lambdas, neighbours=search["neighbours"], metric=metric)
                for (k, lam), e in errs.items():
                    key = candidate_key(k, lam, step)
                    total[key] = total.get(key, 0.0) + e * n_held
            if model is not None:
                errs = closed_loop_errors(base, sub.obs, sub.act, model, cl_obs, cl_eps, ks=all_ks,
                                          lambdas=all_lambdas, max_episodes=cap_eps, seed=seed * 100 + fold)
                for (k, lam), e in errs.items():
                    key = candidate_key(k, lam, step)
                    closed[key] = closed.get(key, 0.0) + e * n_cl
            return {}

        train_policy(policy, loss, rb, steps=int(cfg["optim"]["steps"]), lr=float(cfg["optim"]["lr"]),
                     eval_fn=fold_errors, eval_interval=int(sel["interval"]), progress=progress, resume=False,
                     **optim_options(cfg, "mlp_bc"))
        weight_sum += n_held
        closed_weight += n_cl
        logger.info("holdout fold %d/%d: %d held-out rows from %d episodes%s", f + 1, num_folds, n_held,
                    int(episodes[held].unique().numel()),
                    f"; dynamics model one-step error on them {model_errors[-1]:.3f}" if model is not None else "")
    used = criterion
    if criterion == "auto":
        mean_error = sum(model_errors) / len(model_errors)
        used = "closed_loop" if mean_error < float(sel.get("model_max_error", 0.5)) else "action_error"
        logger.info("select.criterion=auto: the dynamics models' held-out one-step error is %.3f (threshold %s): %s",
                    mean_error, sel.get("model_max_error", 0.5), used)
    tables = {"closed_loop": {key: v / closed_weight for key, v in closed.items()} if with_model else None,
              "action_error": {key: v / weight_sum for key, v in total.items()} if with_action else None}
    if info is not None:
        info["criterion"] = used
        if model_errors:
            info["model_one_step_error"] = model_errors
        if criterion == "auto":  # both, for a caller that decides from several seeds' models (the select grid)
            info["tables"] = tables
    return tables[used]


def _episode_windows(ds: Dataset, window: int):
    """The observation window ending at every row of ``ds``, inside its episode (what a BeT reads)."""
    from torchrl_mcnn.data.windows import EpisodeWindows

    return EpisodeWindows(ds.data.select("observation", "action", "episode"), window)


def policy_action_error(policy, ds: Dataset, rows: torch.Tensor, low: torch.Tensor, high: torch.Tensor,
                        batch: int = 4096, windows=None) -> float:
    """The mean squared error of ``policy``'s own actions on the rows ``rows`` of ``ds``, in normalized units.

    Actions are compared in the env's ``[-1, 1]`` units (``(a - mid) / half``), as :func:`holdout_table`'s
    variant errors are. The policy runs as evaluation runs it (deterministic exploration, its noise generator
    reseeded); a BeT policy reads each row's observation window inside its episode, left-padded with the
    episode's first observation as ``CatFrames`` pads it at evaluation (``windows``: those of ``ds``, built once
    by a caller that scores many snapshots; built here otherwise).
    """
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    mid, half = (high + low) / 2, (high - low) / 2
    if not _is_bet(policy):
        windows = None
    elif windows is None:
        windows = _episode_windows(ds, policy.window)
    reseed_policy(policy)
    was_training = policy.training
    policy.eval()  # as evaluate() runs it: no dropout (BeT's trunk), no training-time behaviour
    total = 0.0
    try:
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            for chunk in rows.split(batch):
                if windows is not None:
                    td = windows[chunk]
                else:
                    td = TensorDict({"observation": ds.obs[chunk]}, [chunk.numel()])
                action = policy(td).get("action").to(mid.dtype)
                target = ds.act[chunk].to(mid.dtype)
                total += float((((action - target) / half) ** 2).mean(-1).sum())
    finally:
        policy.train(was_training)
    return total / max(int(rows.numel()), 1)


def holdout_step_errors(ds: Dataset, cfg: Mapping[str, Any], seed: int, method: str, progress: bool = False,
                        info: dict | None = None) -> dict:
    """Held-out action error of ``method``'s policy at every ``select.interval`` step (lower is better).

    The holdout selection of a method scored as it stands (``mcnn``, the backbones; not those of
    :data:`MLP_NETWORK_METHODS`): for each leave-episodes-out fold the policy of ``method`` (its memories, if it
    has any, built from the fold's training episodes only) is trained on the other episodes with the real run's
    settings, and at each snapshot step its own actions are scored on the held-out states
    (:func:`policy_action_error`; at most ``select.holdout_max_rows`` rows per fold, a seeded sample). The folds
    are averaged weighted by held-out rows. No rollout is run and no evaluation or validation seed is read.

    Returns ``{step: error}``; for a backbone variant (:data:`INTERP_BACKBONE_METHODS`) ``{candidate_key(k,
    lamda, step): error}`` instead, each ``(k, lamda)`` of :func:`variant_candidates` scored around the fold's
    trained backbone with the fold's training points as the memories.
    """
    sel = cfg["select"]
    episodes = ds.data["episode"]
    low, high = _action_bounds(ds)
    total: dict[int, float] = {}
    weight_sum = 0
    windows = None  # a BeT's observation windows of ds: the same for every fold and snapshot, built once
    for f, num_folds, _, held, sub, rows in _holdout_folds(ds, cfg, seed):
        policy, loss, bank = make_policy(method, sub, cfg, seed=seed * 100 + f)
        rb = make_replay_buffer(sub, cfg, method, bank=bank, seed=seed)
        n_held = int(rows.numel())
        if _is_bet(policy) and windows is None:
            windows = _episode_windows(ds, policy.window)

        # the variants' memories (the fold's points), built once per fold for every snapshot and k
        fold_bank = (all_points_bank(sub) if method in INTERP_BACKBONE_METHODS and not _is_mcnn_diffusion(policy)
                     else None)

        def fold_errors(step: int, policy=policy, rows=rows, n_held=n_held, windows=windows, sub=sub,
                        fold_bank=fold_bank) -> dict:
            if method not in INTERP_BACKBONE_METHODS:
                scores = {step: policy_action_error(policy, ds, rows, low, high, windows=windows)}
            else:
                scores = _variant_fold_errors(policy, sub, ds, cfg, rows, low, high, step, windows, bank=fold_bank)
            for key, err in scores.items():
                total[key] = total.get(key, 0.0) + err * n_held
            return {}

        train_policy(policy, loss, rb, steps=int(cfg["optim"]["steps"]), lr=float(cfg["optim"]["lr"]),
                     eval_fn=fold_errors, eval_interval=int(sel["interval"]), progress=progress, resume=False,
                     **optim_options(cfg, method))
        weight_sum += n_held
        logger.info("holdout fold %d/%d (%s): %d held-out rows from %d episodes", f + 1, num_folds, method,
                    n_held, int(episodes[held].unique().numel()))
    if info is not None:
        info["criterion"] = "action_error"
    return {key: v / weight_sum for key, v in sorted(total.items(), key=lambda kv: str(kv[0]))}


def _variant_fold_errors(policy, sub: Dataset, ds: Dataset, cfg: Mapping[str, Any], rows: torch.Tensor,
                         low: torch.Tensor, high: torch.Tensor, step: int, windows, bank=None) -> dict[str, float]:
    """Held-out action error of each ``(k, lamda)`` variant around a fold's backbone at ``step`` (memories: ``sub``,
    ``bank`` its :func:`all_points_bank` when built by the caller)."""
    from torchrl_mcnn.modules.wrapper import MCNNPolicyWrapper

    out: dict[str, float] = {}
    variants: dict[int, Any] = {}
    if bank is None and not _is_mcnn_diffusion(policy):
        bank = all_points_bank(sub)
    try:
        for k, lam in variant_candidates(cfg):
            if k not in variants:
                variants[k] = backbone_variant(policy, sub, cfg, lamda=lam, k=k, bank=bank)
        if all(isinstance(v, MCNNPolicyWrapper) for v in variants.values()):
            return wrapper_variant_errors(variants, variant_candidates(cfg), ds, rows, low, high, step=step)
        for k, lam in variant_candidates(cfg):
            _set_lamda(variants[k], lam)
            out[candidate_key(k, lam, step)] = policy_action_error(variants[k], ds, rows, low, high, windows=windows)
    finally:
        if any(v is policy for v in variants.values()):  # diffusion_interp: training goes on as the backbone
            _set_lamda(policy, NETWORK_ONLY)
    return out


def wrapper_variant_errors(variants: Mapping[int, Any], candidates, ds: Dataset, rows: torch.Tensor,
                           low: torch.Tensor, high: torch.Tensor, *, step: int, batch: int = 4096) -> dict[str, float]:
    """Held-out action error of every ``(k, lamda)`` candidate of wrapper variants, the wrapped policy run once.

    A :class:`~torchrl_mcnn.modules.wrapper.MCNNPolicyWrapper`'s inner action does not depend on ``k`` or
    ``lamda``, so it is computed once per row (noise generator reseeded first, as :func:`policy_action_error`
    does) and each candidate only redoes its lookup (once per ``k``) and blend: the same errors as
    :func:`policy_action_error` on each candidate (the policy runs as there: deterministic exploration, its own
    noise generator reseeded; TorchRL's ``DiffusionActor`` adds no noise then), at one policy call instead of one
    per candidate. ``variants`` maps each ``k`` to a wrapper around the same policy.
    """
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from torchrl_mcnn.modules.wrapper import MCNNPolicyWrapper

    first = next(iter(variants.values()))
    if any(v.policy is not first.policy for v in variants.values()):
        raise ValueError("wrapper_variant_errors: the variants must wrap one policy (one per k).")
    mid, half = (high + low) / 2, (high - low) / 2
    candidates = [(int(k), float(lam)) for k, lam in candidates]
    totals = dict.fromkeys(candidates, 0.0)
    raw_key = MCNNPolicyWrapper.RAW_KEY
    modes = {k: v.training for k, v in variants.items()}
    reseed_policy(first)
    try:
        for v in variants.values():
            v.eval()
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            for chunk in rows.split(batch):
                obs = ds.obs[chunk]
                base = first(TensorDict({"observation": obs}, [chunk.numel()]))  # its lookup and the policy's action
                raw = base.get(raw_key)
                target = ds.act[chunk].to(mid.dtype)
                for k, variant in variants.items():  # one search per k: the first k's is the one just made
                    td = base if variant is first else variant.lookup(
                        TensorDict({"observation": obs, raw_key: raw}, [chunk.numel()]))
                    for kk, lam in candidates:
                        if kk == k:
                            _set_lamda(variant, lam)
                            action = variant.blend(td.clone(False)).get(variant.blend.out_keys[0]).to(mid.dtype)
                            totals[(kk, lam)] += float((((action - target) / half) ** 2).mean(-1).sum())
    finally:
        for k, v in variants.items():
            v.train(modes[k])
    n = max(int(rows.numel()), 1)
    return {candidate_key(k, lam, step): total / n for (k, lam), total in totals.items()}


def select_policy(method: str, policy: MLPBCActor, ds: Dataset, cfg: Mapping[str, Any], seed: int,
                  snapshots: Snapshots, val_scores: Mapping[int, float]) -> tuple[Any, dict[str, Any]]:
    """After training: the stopping step (``select.early_stop``) and, for ``mcnn_interp``, ``k`` and ``lambda``.

    ``select.mode`` says from what: ``"rollout"``, validation episodes in the simulator (seeds
    ``select.val_seed + i``, disjoint from ``eval.seed``; ``val_scores`` holds the trained policy's score
    at each snapshot step, for ``mcnn_interp`` its MLP-BC network's); ``"holdout"``, held-out demonstration
    episodes, no simulator at all (:func:`holdout_table` for :data:`MLP_NETWORK_METHODS`, the policy's own
    held-out action error, :func:`holdout_step_errors`, for the others). Returns the policy to evaluate and
    what was chosen (with the evidence).
    """
    from torchrl_mcnn.selection import choose_candidate

    sel = cfg["select"]
    mode = sel["mode"]
    steps = snapshots.steps()
    last = int(cfg["optim"]["steps"])
    info: dict[str, Any] = {"select": mode}
    early = bool(sel["early_stop"]) and bool(steps)
    if mode == "holdout" and method in INTERP_BACKBONE_METHODS:  # (k, lambda, step) by held-out action error
        errors = holdout_step_errors(ds, cfg, seed, method, info=info)
        info["holdout_errors"] = errors
        grid = steps if early else [last]
        scored = sorted({parse_candidate(key)["step"] for key in errors})
        missing = [st for st in grid if st not in scored]
        if missing:
            raise RuntimeError(f"Holdout selection of {method}: no held-out error at snapshot steps {missing} "
                               f"(scored: {scored}); snapshots in {str(snapshots.folder)!r} come from another "
                               "run: pass checkpoint.resume=false or a new run_dir=...")
        scores = {candidate_key(k, lam, st): errors[candidate_key(k, lam, st)]
                  for st in grid for k, lam in variant_candidates(cfg)}
        chosen = parse_candidate(choose_candidate(scores, higher_is_better=False))
    elif mode == "holdout" and method not in MLP_NETWORK_METHODS:  # the policy scored as it stands
        errors = holdout_step_errors(ds, cfg, seed, method, info=info)
        info["holdout_errors"] = {str(st): e for st, e in errors.items()}
        grid = steps if early else [last]
        missing = [st for st in grid if st not in errors]
        if missing:  # the folds score at every select.interval step and the last, as the snapshots are taken
            raise RuntimeError(f"Holdout selection of {method}: no held-out error at snapshot steps {missing} "
                               f"(scored: {sorted(errors)}); snapshots in {str(snapshots.folder)!r} come from another "
                               "run: pass checkpoint.resume=false or a new run_dir=...")
        chosen = {"step": choose_candidate({st: errors[st] for st in grid}, higher_is_better=False)}
    elif mode == "holdout":
        table = holdout_table(ds, cfg, seed, method=method, info=info)
        info["holdout_errors"] = table
        grid = steps if early else [last]
        if method == "mcnn_interp":
            scores = {candidate_key(k, lam, st): table[candidate_key(k, lam, st)]
                      for st in grid for k, lam in variant_candidates(cfg)}
            chosen = parse_candidate(choose_candidate(scores, higher_is_better=False))
        else:
            scores = {st: table[candidate_key(1, NETWORK_ONLY, st)] for st in grid}
            chosen = {"step": choose_candidate(scores, higher_is_better=False)}
    elif mode == "rollout":
        unscored = [st for st in steps if st not in val_scores] if early else []
        if unscored:  # checkpoints from before ``eval_pending`` could resume past an interrupted evaluation
            raise RuntimeError(
                f"Snapshot steps {unscored} in {str(snapshots.folder)!r} have no validation score (select.mode=rollout): "
                f"their evaluation was interrupted and not rerun. Pass checkpoint.resume=false or a new run_dir=..."
            )
        chosen = {"step": choose_candidate({st: val_scores[st] for st in steps}, higher_is_better=True)
                  if early else last}
        # the trained policy's validation score at each snapshot step (mcnn_interp: its network alone)
        info["validation_snapshots"] = {str(k): v for k, v in val_scores.items()}
    else:
        raise ValueError(f"Unknown select.mode {mode!r}; use one of {SELECTION_MODES}.")
    if chosen["step"] in steps:
        snapshots.load(chosen["step"], policy)
    if method in ("mcnn_interp", *INTERP_BACKBONE_METHODS) and mode == "rollout":
        kl, evidence = choose_variant_by_rollout(policy, ds, cfg)
        info.update(evidence)
        chosen.update(kl)
    if method in INTERP_BACKBONE_METHODS:
        policy = backbone_variant(policy, ds, cfg, lamda=chosen["lamda"], k=chosen["k"])
    elif method == "mcnn_interp":
        policy = make_variant(policy, ds.obs, ds.act, k=chosen["k"], lamda=chosen["lamda"],
                              temperature=float(cfg["interp"]["temperature"]))
    info["chosen"] = chosen
    logger.info("selection (%s): %s", mode, chosen)
    return policy, info



# ----------------------------------------------------------------------------- backbones (issue 10)
def loss_total(out) -> torch.Tensor:
    """The sum of a loss module's ``loss_*`` entries (``loss_bc``; ``loss_bin + loss_offset``; ``loss_diffusion``).

    Raises:
        KeyError: when the output holds no ``loss_*`` entry, naming the keys it holds.
    """
    terms = [v for k, v in out.items() if isinstance(k, str) and k.startswith("loss_")]
    if not terms:
        raise KeyError(f"The loss output holds no 'loss_*' entry to minimise (keys: {sorted(out.keys())}).")
    return sum(terms[1:], terms[0])


def _backbone_spec(low: torch.Tensor, high: torch.Tensor):
    from torchrl.data import Bounded

    return Bounded(low, high, shape=low.shape, dtype=low.dtype)


def _bounded_actions(ds: Dataset, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    """The data's actions inside the env's bounds (the backbones work in normalized [-1, 1] units; the envs clip)."""
    return ds.act.clamp(low.to(ds.act.dtype), high.to(ds.act.dtype))


def make_backbone_policy(method: str, ds: Dataset, cfg: Mapping[str, Any], seed: int, low: torch.Tensor,
                         high: torch.Tensor):
    """The diffusion or BeT policy of ``method`` and its loss: ``(policy, loss, None)``.

    Every backbone's network reads ``network.input_norm`` of the observation; memories are searched in
    the bank's own z-scored space. ``*_interp``: every dataset point is a memory and the backbone is
    trained as a full policy (lambda is 1e9 until the selection sets it).
    """
    from torchrl_mcnn.memories.bank import MemoryBank

    bb = dict(cfg["backbone"])
    mem = cfg["memory"]
    spec = _backbone_spec(low, high)
    obs, act = ds.obs, _bounded_actions(ds, low, high)
    norm = cfg["network"].get("input_norm", "none")
    if method in DIFFUSION_METHODS:
        from torchrl_mcnn.modules.diffusion import (
            DiffusionPolicyActor,
            MCNNDiffusionActor,
            make_torchrl_diffusion_actor,
        )
        from torchrl_mcnn.objectives.diffusion import DiffusionPolicyLoss, MCNNDiffusionLoss

        if method in ("torchrl_diffusion", "torchrl_diffusion_interp"):  # as shipped: raw observation, 100 steps
            actor, loss = make_torchrl_diffusion_actor(obs.shape[-1], spec, num_steps=int(bb.get("torchrl_num_steps", 100)))
            return actor, loss, None
        kw = dict(num_steps=int(bb.get("num_steps", 5)), beta_schedule=bb.get("beta_schedule", "vp"),
                  mode=bb.get("eval_mode", "stochastic"), seed=seed, t_dim=int(bb.get("t_dim", 16)),
                  hidden=int(bb.get("hidden", 256)), depth=int(bb.get("depth", 3)))
        if method in ("diffusion_bc", "diffusion_bc_x0", "diffusion_bc_interp"):
            prediction = "x0" if method == "diffusion_bc_x0" else "epsilon"
            actor = DiffusionPolicyActor.from_data(obs, spec, input_norm=norm, prediction=prediction, **kw)
            return actor, DiffusionPolicyLoss(actor), None
        loc, scale, clip = input_normalization(obs, norm)
        if method == "mcnn_diffusion":
            bank = build_memories(obs, act, method=mem["builder"], fraction=float(mem["fraction"]), seed=seed,
                                  distance_space=mem.get("distance_space", "normalized"))
            lamda = float(bb.get("lamda", 10.0))
        else:
            bank, lamda = MemoryBank.from_tensors(obs, act), NETWORK_ONLY
        actor = MCNNDiffusionActor(bank, action_spec=spec, lamda=lamda, lipschitz=float(bb.get("lipschitz", 1.0)),
                                   input_loc=loc, input_scale=scale, input_clip=clip, **kw)
        loss = MCNNDiffusionLoss(actor, reuse_memory_keys=False,
                                 train_on="blend" if method == "mcnn_diffusion" else "network")
        return actor, loss, None
    from torchrl_mcnn.modules.bet import BeTActor, MCNNBeTActor
    from torchrl_mcnn.objectives.bet import BeTLoss, MCNNBeTLoss

    kw = dict(action_spec=spec, num_bins=int(bb.get("num_bins", 64)), input_norm=norm, seed=seed,
              kmeans_iters=int(bb.get("kmeans_iters", 50)), sampling=bb.get("sampling", "sample"), **_bet_trunk(bb))
    lkw = dict(gamma=float(bb.get("gamma", 2.0)), offset_weight=float(bb.get("offset_weight", 1000.0)))
    if method in ("bet", "bet_interp"):  # bet_interp: BeT trained as a full policy; memories join after selection
        actor = BeTActor.from_data(obs, act, **kw)
        return actor, BeTLoss(actor, **lkw), None
    bank = build_memories(obs, act, method=mem["builder"], fraction=float(mem["fraction"]), seed=seed,
                          distance_space=mem.get("distance_space", "normalized"))
    actor = MCNNBeTActor.from_data(bank, obs, act, lamda=float(bb.get("lamda", 1.0)),
                                   lipschitz=float(bb.get("lipschitz", 1.0)), **kw)
    loss = MCNNBeTLoss(actor, beta_schedule=mem.get("beta_schedule", "official"), beta=float(mem.get("beta", 0.99)),
                       **lkw)
    return actor, loss, None


def _bet_trunk(bb: Mapping[str, Any]) -> dict[str, Any]:
    return dict(window=int(bb.get("window", 10)), n_layer=int(bb.get("n_layer", 6)), n_head=int(bb.get("n_head", 6)),
                n_embd=int(bb.get("n_embd", 120)), dropout=float(bb.get("dropout", 0.1)))


class WindowBuffer:
    """Batches of observation windows (:class:`~torchrl_mcnn.data.windows.EpisodeWindows`) behind ``sample()``.

    Drawn with torch's global generator, so a checkpoint's RNG state resumes the same batches
    (what ``TensorDictReplayBuffer`` + ``RandomSampler`` give the other methods).
    """

    def __init__(self, windows, batch_size: int):
        self.windows, self.batch_size = windows, int(batch_size)

    def sample(self):
        return self.windows.sample(self.batch_size)

    def __len__(self) -> int:
        return len(self.windows)


def make_backbone_buffer(ds: Dataset, cfg: Mapping[str, Any], method: str):
    """The training batches of a backbone: windows for BeT, transitions for diffusion (actions within bounds)."""
    low, high = _action_bounds(ds)
    data = ds.data.select("observation", "action", "episode").clone()
    data["action"] = _bounded_actions(ds, low, high)
    batch = int(cfg["optim"]["batch_size"])
    if method in BET_METHODS:
        from torchrl_mcnn.data.windows import EpisodeWindows

        return WindowBuffer(EpisodeWindows(data, int(cfg["backbone"].get("window", 10))), batch)
    data = data.select("observation", "action")
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(data.shape[0]), sampler=RandomSampler(), batch_size=batch)
    rb.extend(data)
    return rb


def backbone_optimizer(cfg: Mapping[str, Any], method: str) -> dict[str, Any]:
    """``train_policy``'s optimizer keywords: AdamW with ``backbone.weight_decay`` for BeT (official), else Adam."""
    if method in BET_METHODS:
        return {"optimizer": "adamw", "weight_decay": float(cfg["backbone"].get("weight_decay", 2e-4))}
    return {}


def optim_options(cfg: Mapping[str, Any], method: str) -> dict[str, Any]:
    """Every ``train_policy`` keyword the config decides besides steps and lr: the optimizer
    (:func:`backbone_optimizer`) and ``optim.ema``. Every place the recipe trains (the run, the holdout folds, the
    benchmark grids) passes these, so a setting means the same wherever a network is trained."""
    return {**backbone_optimizer(cfg, method), "ema_decay": float((cfg.get("optim") or {}).get("ema", 0.0))}


def _unwrap(policy):
    """The policy inside an :class:`~torchrl_mcnn.modules.wrapper.MCNNPolicyWrapper` (else ``policy``)."""
    from torchrl_mcnn.modules.wrapper import MCNNPolicyWrapper

    return policy.policy if isinstance(policy, MCNNPolicyWrapper) else policy


def _is_bet(policy) -> bool:
    from torchrl_mcnn.modules.bet import BeTActor, MCNNBeTActor

    return isinstance(_unwrap(policy), (BeTActor, MCNNBeTActor))


def needs_window_env(policy) -> bool:
    """Whether ``policy`` reads an observation window (BeT), so its env needs ``make_bet_env_transform``."""
    return _is_bet(policy)


def make_policy_env(policy, task):
    """The evaluation env of ``task`` for ``policy``: with the observation-window transform for BeT."""
    env = make_env(task)
    if _is_bet(policy):
        from torchrl_mcnn.modules.bet import make_bet_env_transform

        env.append_transform(make_bet_env_transform(_unwrap(policy).window))
    return env


def make_eval_env(policy, ds: Dataset):
    """:func:`make_policy_env` for ``ds``'s rollouts: with the temporal ensemble's primer for a chunked recipe."""
    env = make_policy_env(policy, ds.task)
    if ds.action_horizon > 1:
        env.append_transform(TemporalEnsemble(ds.action_horizon, ds.action_dim).make_tensordict_primer())
    return env


def reseed_policy(policy) -> None:
    """Restarts a seeded stochastic policy's own noise generator (diffusion, BeT): evaluations repeat exactly."""
    from torchrl_mcnn.modules.diffusion import DiffusionPolicyActor, MCNNDiffusionActor

    policy = _unwrap(policy)
    if isinstance(policy, (DiffusionPolicyActor, MCNNDiffusionActor)):
        policy.sampler.reseed()
    elif _is_bet(policy):
        policy.set_seed(policy.sampler.seed)


def is_backbone_memory_actor(policy) -> bool:
    from torchrl_mcnn.modules.bet import MCNNBeTActor
    from torchrl_mcnn.modules.diffusion import MCNNDiffusionActor
    from torchrl_mcnn.modules.wrapper import MCNNPolicyWrapper

    return isinstance(policy, (MCNNDiffusionActor, MCNNBeTActor, MCNNPolicyWrapper))


def rollout_memory_figures(result: EvalResult) -> dict[str, float]:
    """w on eval steps, the share with w > 0.01 and > 0.5, and the median memory distance (as for the MLP)."""
    if not result.rollouts:
        return {}
    w = torch.cat([r["memory", "weight"].reshape(-1) for r in result.rollouts])
    d = torch.cat([r["memory", "distance"].reshape(-1) for r in result.rollouts])
    return dict(w_eval_mean=float(w.mean()), w_eval_gt_001=float((w > 0.01).float().mean()),
                w_eval_gt_05=float((w > 0.5).float().mean()), d_eval_median=float(d.median()))


def _is_mcnn_diffusion(policy) -> bool:
    """``diffusion_interp``'s actor: its variants keep its own bank (every point, built with the actor)."""
    from torchrl_mcnn.modules.diffusion import MCNNDiffusionActor

    return isinstance(policy, MCNNDiffusionActor)


def _set_lamda(actor, lamda: float) -> None:
    blend = actor.blend if hasattr(actor, "blend") else actor.sampler
    blend.lamda.fill_(float(lamda))


def all_points_bank(ds: Dataset):
    """Every point of ``ds`` a memory, actions inside the env's bounds: the bank of the backbone variants.

    Built once per dataset by the callers that try several ``k`` (:func:`rollout_variant_race`, holdout
    scoring) and shared by the variants: one copy of the points and one search structure, not one per ``k``.
    """
    from torchrl_mcnn.memories.bank import MemoryBank

    low, high = _action_bounds(ds)
    return MemoryBank.from_tensors(ds.obs, _bounded_actions(ds, low, high))


def backbone_variant(policy, ds: Dataset, cfg: Mapping[str, Any], *, lamda: float, k: int = 1, bank=None):
    """The backbone's variant at ``(k, lamda)``: every dataset point a memory, the trained backbone the network.

    ``diffusion_interp`` trains an MCNN+Diffusion actor over all points as a full policy, so its
    variant is that actor with ``lamda`` set (for another ``k``, a copy of it that looks up ``k`` memories);
    ``bet_interp`` trains BeT, whose network and bins are put into an MCNN+BeT actor over all points. Any other
    policy (Diffusion-BC eps, TorchRL's DiffusionActor: ``diffusion_bc_interp``, ``torchrl_diffusion_interp``)
    has its action blended by an :class:`~torchrl_mcnn.modules.wrapper.MCNNPolicyWrapper` (a wrapper passed in
    gets ``lamda`` set). ``lamda = 0`` is 1-NN (VINN's action for ``k > 1``), ``1e9`` the backbone; ``k`` and the
    kernel temperature (``interp.temperature``) mean what they mean for ``mcnn_interp``. ``bank``: the
    :func:`all_points_bank` of ``ds`` when the caller has built it (else it is built here).
    """
    from torchrl_mcnn.modules.bet import BeTActor, MCNNBeTActor
    from torchrl_mcnn.modules.diffusion import MCNNDiffusionActor
    from torchrl_mcnn.modules.wrapper import MCNNPolicyWrapper

    temperature = float(cfg["interp"].get("temperature", 1.0))
    low, high = _action_bounds(ds)
    if isinstance(policy, MCNNPolicyWrapper) and policy.blend.k != k:
        policy = policy.policy
    if isinstance(policy, BeTActor):
        bb = dict(cfg["backbone"])
        bins = policy.sampler.centers
        variant = MCNNBeTActor(all_points_bank(ds) if bank is None else bank, bins,
                               action_spec=_backbone_spec(low, high), lamda=float(lamda),
                               lipschitz=float(bb.get("lipschitz", 1.0)), seed=policy.sampler.seed, k=k,
                               kernel_temperature=temperature, **_bet_trunk(bb))
        variant.network.load_state_dict(policy.network.state_dict())
        variant.eval()
        return variant
    if not isinstance(policy, (MCNNDiffusionActor, MCNNPolicyWrapper)):
        variant = MCNNPolicyWrapper(policy, all_points_bank(ds) if bank is None else bank,
                                    action_spec=_backbone_spec(low, high), lamda=float(lamda), k=k,
                                    kernel_temperature=temperature)
        variant.eval()
        return variant
    if isinstance(policy, MCNNDiffusionActor) and policy.blend.k != k:
        return _diffusion_with_k(policy, cfg, k=k, lamda=lamda, temperature=temperature)
    _set_lamda(policy, lamda)
    return policy


def _diffusion_with_k(policy, cfg: Mapping[str, Any], *, k: int, lamda: float, temperature: float):
    """A copy of an MCNN+Diffusion actor (the same weights, bank and sampler seed) looking up ``k`` memories."""
    from torchrl_mcnn.modules.diffusion import MCNNDiffusionActor

    bb = dict(cfg["backbone"])
    scaler = policy.action_scaler
    variant = MCNNDiffusionActor(
        policy.memory_bank, action_low=scaler.low, action_high=scaler.high, lamda=float(lamda),
        lipschitz=float(policy.blend.lipschitz), k=k, kernel_temperature=temperature,
        num_steps=policy.schedule.num_steps, beta_schedule=bb.get("beta_schedule", "vp"), mode=policy.sampler.mode,
        seed=policy.sampler.seed, t_dim=int(bb.get("t_dim", 16)), hidden=int(bb.get("hidden", 256)),
        depth=int(bb.get("depth", 3)),
    )
    # the saved k (and kernel temperature) decide the keys the lookup and blend use: the copy's own
    state = {key: ({**value, "k": k, **({"temperature": temperature} if "temperature" in value else {})}
                   if key.endswith("_extra_state") and isinstance(value, dict) and "k" in value else value)
             for key, value in policy.state_dict().items()}
    variant.load_state_dict(state)
    _set_lamda(variant, lamda)
    variant.eval()
    return variant


BACKBONE_DIR = Path(__file__).resolve().parent / "backbone"


def apply_backbone(cfg: dict, name: str) -> dict:
    """``cfg`` with the backbone group ``name`` merged in, as hydra's ``backbone=<name>`` does (for plain dicts).

    Raises:
        ValueError: when there is no ``backbone/<name>.yaml``, naming the groups there are.
    """
    import yaml

    path = BACKBONE_DIR / f"{name}.yaml"
    if not path.is_file():
        have = sorted(p.stem for p in BACKBONE_DIR.glob("*.yaml"))
        raise ValueError(f"Config key 'backbone' is {name!r}; the groups are {', '.join(have)} ({BACKBONE_DIR}).")

    def merge(dst: dict, src: Mapping) -> None:
        for key, value in src.items():
            if isinstance(value, Mapping) and isinstance(dst.get(key), dict) and key != "backbone":
                merge(dst[key], value)
            else:
                dst[key] = dict(value) if isinstance(value, Mapping) else value

    merge(cfg, yaml.safe_load(path.read_text()) or {})
    return cfg
