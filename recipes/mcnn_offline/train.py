"""Offline MCNN (and baselines) on one task: train, evaluate, log, checkpoint.

    python recipes/mcnn_offline/train.py task=door-human method=mcnn optim.steps=20000
    python recipes/mcnn_offline/train.py task=door-expert num_episodes=10 method=mcnn_diffusion backbone=diffusion
    python recipes/mcnn_offline/train.py task=door-expert num_episodes=10 method=mcnn_bet backbone=bet
    python recipes/mcnn_offline/train.py task=door-expert num_episodes=10 method=mcnn_interp \
        'network.action_horizon=[1,8]'

Reads top to bottom: data -> policy and loss -> replay buffer -> training loop with periodic
evaluation -> selection -> final evaluation. With ``network.action_horizon=[1,8]`` the first four run once per
horizon (in ``run_dir/horizon<H>``), and only the horizon with the best validation score is evaluated. A run
stopped with Ctrl-C (or killed with SIGTERM) writes a checkpoint and resumes from it on the next identical command,
with no lost or repeated steps.
"""

from __future__ import annotations

import json
import logging
import math
import signal
import sys
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

sys.path.insert(0, str(Path(__file__).resolve().parent))
import utils  # noqa: E402

logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s: %(message)s")
log = logging.getLogger("mcnn_offline")


def run(cfg) -> dict:
    cfg = OmegaConf.to_container(cfg, resolve=True) if isinstance(cfg, DictConfig) else cfg
    utils.validate_config(cfg)  # bad values fail here, naming the key, before any data is loaded
    if str(cfg["device"]) != "cpu":
        log.warning("device=%s is available, but this recipe trains and evaluates on the CPU", cfg["device"])
    # the default folder is outputs/<task>/<method>/seed<seed>, a Minari id's "/" written "__", never outside outputs/
    run_dir = Path(cfg["run_dir"]) if cfg["run_dir"] else utils.default_run_dir(cfg)
    horizons = utils.horizon_candidates(cfg)
    if horizons is None:
        policy, ds, info, logger = train_and_select(cfg, run_dir)
    else:  # network.action_horizon=[1,8]: one policy per horizon, the best on the validation episodes is kept
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "config.json").write_text(json.dumps(cfg, indent=2))
        policy, ds, info = None, None, {}
        scores, logger = {}, utils.make_logger(cfg, run_dir)
        for h in horizons:  # each in its own folder, with its own checkpoint: an interrupted choice resumes
            sub = utils.with_action_horizon(cfg, h)
            sub["run_dir"] = str(run_dir / f"horizon{h}")
            candidate, candidate_ds, candidate_info, _ = train_and_select(sub, Path(sub["run_dir"]))
            scores[h] = utils.rollout_scores(candidate, candidate_ds, sub)  # validation seeds, never the eval seeds
            log.info("action horizon %d: validation score %.2f", h, scores[h])
            if logger is not None:
                logger.log_scalar("select/horizon_validation_score", scores[h], step=h)
            if policy is None or scores[h] > scores[info["action_horizon"]]:  # a tie keeps the shorter (sorted first)
                policy, ds, info = candidate, candidate_ds, {**candidate_info, "action_horizon": h}
        info["action_horizon_selection"] = {"validation_scores": {str(h): v for h, v in scores.items()},
                                            "chosen": info["action_horizon"],
                                            "val_seed": int(cfg["select"]["val_seed"]),
                                            "val_episodes": int(cfg["select"]["val_episodes"])}
        log.info("action horizon chosen on the validation episodes: %d", info["action_horizon"])
    return final_evaluation(policy, ds, cfg, run_dir, info, logger)


def train_and_select(cfg: dict, run_dir: Path):
    """Data, policy, training and selection for one horizon; returns the policy, its data, what final.json
    records of them (the selection, the input normalization chosen, the training history) and the run's logger."""
    torch.manual_seed(cfg["seed"])
    if cfg["checkpoint"]["resume"] and cfg["method"] in utils.TRAINED_METHODS:
        # before config.json is overwritten: a checkpoint is only resumed with the config that wrote it
        utils.check_resume_config(run_dir / "checkpoint.pt", cfg)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.json").write_text(json.dumps(cfg, indent=2))

    # 1. data: a local Minari dataset (built here if it is a project dataset)
    ds = utils.make_dataset(cfg)
    # 1b. network.input_norm=auto: chosen by MLP-BC's held-out action error (no rollout); the checkpoint keeps "auto"
    given_cfg = cfg
    cfg, norm_choice = utils.resolve_input_norm(ds, cfg, cfg["seed"], run_dir=run_dir)

    # 2. policy and loss
    policy, loss, bank = utils.make_policy(cfg["method"], ds, cfg, seed=cfg["seed"])
    logger = utils.make_logger(cfg, run_dir)

    def log_fn(values: dict, step: int) -> None:
        if logger is not None:
            for k, v in values.items():
                logger.log_scalar(f"train/{k}", v, step=step)

    # snapshots at each candidate stopping step, for the selection (select.*) after training
    selecting = cfg["method"] in utils.SELECTED_METHODS and (
        cfg["select"]["early_stop"] or cfg["method"] in utils.VARIANT_METHODS
    )
    snapshots = utils.Snapshots(run_dir / "snapshots") if selecting else None
    if snapshots is not None and not (cfg["checkpoint"]["resume"] and (run_dir / "checkpoint.pt").exists()):
        snapshots.clear()  # training starts from step 0: an earlier run's snapshots in run_dir are not candidates
    sel_interval, eval_interval = int(cfg["select"]["interval"]), int(cfg["eval"]["interval"])
    rollout_es = selecting and cfg["select"]["mode"] == "rollout" and cfg["select"]["early_stop"]

    def eval_fn(step: int) -> dict:
        record = {}
        last = step == cfg["optim"]["steps"]
        if selecting and (step % sel_interval == 0 or last):
            snapshots.save(step, policy)
            if rollout_es:  # validation seeds, never the eval seeds
                record["validation_score"] = utils.rollout_scores(policy, ds, cfg)
        if eval_interval and (step % eval_interval == 0 or last):
            result, diag = utils.run_eval(policy, ds, cfg["eval"]["episodes"], cfg["eval"]["seed"])
            record.update(utils.summarize(result), **diag)
            if logger is not None:
                for k in ("score", "normalized_mean", "success_rate", "return_mean", *diag):
                    logger.log_scalar(f"eval/{k}", record[k], step=step)
            log.info("step %d: %s %.2f success %.2f %s", step, record["score_name"], record["score"],
                     record["success_rate"], diag)
        return record

    # 3. training (nothing to train for 1-NN and VINN)
    history = []
    if loss is not None:
        rb = utils.make_replay_buffer(ds, cfg, cfg["method"], bank=bank, seed=cfg["seed"])
        interval = math.gcd(eval_interval, sel_interval) if selecting else eval_interval
        history = utils.train_policy(
            policy, loss, rb, steps=cfg["optim"]["steps"], lr=cfg["optim"]["lr"], run_dir=run_dir,
            checkpoint_interval=cfg["checkpoint"]["interval"], eval_fn=eval_fn, eval_interval=interval,
            log_fn=log_fn, progress=cfg["progress"], resume=cfg["checkpoint"]["resume"], config=given_cfg,
            **utils.optim_options(cfg, cfg["method"]),
        )

    # 3b. selection: the stopping step, and for the variant its k and lambda (rollout or holdout, see select.mode)
    selection = {}
    if selecting:
        val_scores = {r["step"]: r["validation_score"] for r in history if "validation_score" in r}
        policy, selection = utils.select_policy(cfg["method"], policy, ds, cfg, cfg["seed"], snapshots, val_scores)

    return policy, ds, {"selection": selection, "input_norm": cfg["network"].get("input_norm"),
                        "input_norm_selection": norm_choice, "history": history,
                        "action_horizon": utils.action_horizon(cfg)}, logger


def final_evaluation(policy, ds, cfg: dict, run_dir: Path, info: dict, logger) -> dict:
    """4. The final evaluation on the shared episode seeds, written to ``run_dir/final.json`` and the logger."""
    result, diag = utils.run_eval(policy, ds, cfg["eval"]["final_episodes"], cfg["eval"]["seed"])
    final = {**utils.summarize(result), **diag, "search_backend": ds.eval_search, **info}
    (run_dir / "final.json").write_text(json.dumps(final, indent=2))
    if logger is not None:
        logger.log_scalar("final/score", final["score"], step=cfg["optim"]["steps"])
        logger.log_scalar("final/normalized_mean", final["normalized_mean"], step=cfg["optim"]["steps"])
    log.info(
        "final: %s %s (action horizon %d) %s %.2f success %.2f (%d episodes) -> %s",
        cfg["task"], cfg["method"], final["action_horizon"], final["score_name"], final["score"], final["success_rate"], result.episodes,
        run_dir,
    )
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
