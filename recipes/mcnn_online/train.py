"""Offline-to-online fine-tuning of an MCNN (or MLP) actor on one task: train, evaluate, log, checkpoint.

    python recipes/mcnn_online/train.py task=door-expert num_episodes=5 actor=mcnn loss=td3bc

Reads top to bottom: data (the Minari dataset, TED keys) -> actor, critics and loss (torchrl's TD3BCLoss,
IQLLoss or SACLoss) -> the offline/online replay buffer (torchrl's OfflineToOnlineReplayBuffer) -> the
offline phase (gradient steps on the offline data) -> the online phase (torchrl's Collector, the offline
share of each batch annealed, ``online.utd`` gradient steps per env step) with evaluation every
``eval.interval`` env steps on fixed episode seeds -> final evaluation. A run stopped with Ctrl-C (or
SIGTERM) writes a checkpoint and resumes from it on the next identical command, in either phase, with no
lost or repeated steps; the env episode in progress restarts (see ``utils.fine_tune``).
"""

from __future__ import annotations

import importlib.util
import json
import logging
import signal
import sys
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf


def _load_utils():
    # this recipe's utils.py under its own name: the offline recipe's helpers are also a module named "utils"
    name = "mcnn_online_utils"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, Path(__file__).resolve().parent / "utils.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


utils = _load_utils()
logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s: %(message)s")
log = logging.getLogger("mcnn_online")


def run(cfg, *, stop_after_batches: int | None = None) -> dict:
    cfg = OmegaConf.to_container(cfg, resolve=True) if isinstance(cfg, DictConfig) else cfg
    utils.validate_config(cfg)  # bad values fail here, naming the key, before any data is loaded
    if str(cfg["device"]) != "cpu":
        log.warning("device=%s is available, but this recipe trains and evaluates on the CPU", cfg["device"])
    torch.manual_seed(cfg["seed"])
    run_dir = Path(cfg["run_dir"]) if cfg["run_dir"] else utils.default_run_dir(cfg)
    if cfg["checkpoint"]["resume"]:
        utils.check_resume_config(run_dir / "checkpoint.pt", cfg)  # before config.json is overwritten
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.json").write_text(json.dumps(cfg, indent=2))

    # 1. data: the training pairs (the offline recipe's make_dataset) and the offline transitions (TED keys)
    ds = utils.offline.make_dataset(cfg)
    offline_rb = utils.make_offline_buffer(cfg, ds)
    eval_env = utils.make_env(ds.task)
    action_spec = eval_env.action_spec

    # 2. actor, critics, loss, optimizer, target updates
    selection = utils.select_memory_term(cfg, ds, run_dir)  # memory.select=holdout: k, lambda from the data alone
    agent = utils.make_agent(cfg, ds, action_spec, selection)

    # 3. replay buffer: offline data + online experience, the offline share annealed
    rb = utils.make_replay_buffer(cfg, offline_rb)
    logger = utils.offline.make_logger(cfg, run_dir)

    def log_fn(values: dict, step: int) -> None:
        if logger is not None:
            for k, v in values.items():
                logger.log_scalar(f"train/{k}", v, step=step)

    def eval_fn(frames: int, grad_steps: int) -> dict:
        result, diag = utils.offline.run_eval(agent.actor, ds, cfg["eval"]["episodes"], cfg["eval"]["seed"],
                                              env=eval_env)
        record = {**utils.offline.summarize(result), **diag}
        if logger is not None:
            for k in ("normalized_mean", "success_rate", "return_mean", *diag):
                logger.log_scalar(f"eval/{k}", record[k], step=frames)
        log.info("online step %d (grad step %d): normalized %.1f success %.2f", frames, grad_steps,
                 record["normalized_mean"], record["success_rate"])
        return record

    # 4. offline phase, then online phase (collector + updates + periodic evaluation)
    try:
        counters, history = utils.fine_tune(cfg, ds, agent, rb, run_dir=run_dir, eval_fn=eval_fn, log_fn=log_fn,
                                            stop_after_batches=stop_after_batches)

        # 5. final evaluation on the shared episode seeds (the last periodic one when it was the same evaluation:
        # the policy is deterministic, the seeds and the weights are the same)
        last = history[-1] if history else None
        if last is not None and last["frames"] == counters["frames"] and last["episodes"] == cfg["eval"][
            "final_episodes"
        ] and last["seeds"][0] == cfg["eval"]["seed"]:
            summary = {k: v for k, v in last.items() if k not in ("frames", "grad_steps", "wall_seconds")}
        else:
            result, diag = utils.offline.run_eval(agent.actor, ds, cfg["eval"]["final_episodes"], cfg["eval"]["seed"],
                                                  env=eval_env)
            summary = {**utils.offline.summarize(result), **diag}
    finally:
        eval_env.close()
    final = {**summary, "counters": counters, "history": history}
    (run_dir / "final.json").write_text(json.dumps(final, indent=2))
    if logger is not None:
        logger.log_scalar("final/normalized_mean", final["normalized_mean"], step=counters["frames"])
    log.info("final: %s %s+%s normalized %.1f success %.2f (%d episodes) -> %s", cfg["task"], cfg["actor"],
             cfg["loss"], final["normalized_mean"], final["success_rate"], final["episodes"], run_dir)
    return final


@hydra.main(config_path=".", config_name="config", version_base=None)
def main(cfg: DictConfig) -> None:
    try:
        run(cfg)
    except KeyboardInterrupt as stop:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # the checkpoint is written: exit quietly
        log.warning("stopped (%s); the checkpoint is written: run the same command again to resume", stop)
        sys.exit(130)


if __name__ == "__main__":
    main()
