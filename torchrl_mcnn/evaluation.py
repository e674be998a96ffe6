"""Policy evaluation on the real MuJoCo envs: returns, D4RL normalized scores and success rates.

:func:`evaluate` runs ``episodes`` deterministic episodes of a policy in the env built by
:func:`torchrl_mcnn.envs.factory.make_env`. Episode ``i`` starts from ``env.reset(seed=seed + i)``: two
policies evaluated with the same ``seed`` (and :func:`evaluate_many` always does this) meet the
same initial states and goals, so their scores can be compared episode by episode.

Success follows the original benchmarks:

* Adroit: an episode succeeds when the goal flag (``goal_achieved`` in D4RL, ``info["success"]`` in
  gymnasium-robotics) is set on **at least** ``task.success_steps`` steps (door, hammer, relocate: 25;
  pen: 20). hand_dapg's ``evaluate_success`` uses a strict ``>`` (26 and 21 steps); this project
  counts the threshold step itself, one step more lenient.
* Franka Kitchen: the score is the number of sub-tasks completed in the episode (0-4 for the
  D4RL datasets; :attr:`EvalResult.subtasks_completed`, read from the env's
  ``info["episode_task_completions"]``), and an episode succeeds when all of them are completed.
  D4RL's kitchen return is the same count, so the normalized score is ``25 x`` it.
* PointMaze: an episode succeeds when the ball reached the goal at any step (``info["success"]``;
  the envs use ``continuing_task=True, reset_target=False``, so the goal stays put).

:attr:`EvalResult.score` is each family's headline figure: the mean number of completed sub-tasks
for Franka Kitchen, the mean D4RL normalized score where reference scores exist, else the mean
return.

Examples:
    >>> import torch
    >>> from tensordict.nn import TensorDictModule
    >>> from torchrl_mcnn.evaluation import evaluate
    >>> policy = TensorDictModule(lambda obs: torch.zeros(*obs.shape[:-1], 28), ["observation"], ["action"])
    >>> result = evaluate(policy, "door-human", episodes=2, seed=0)
    >>> result.seeds, result.lengths, result.success_rate
    ([0, 1], [200, 200], 0.0)
    >>> sorted(result.as_dict())[:3]
    ['episodes', 'lengths', 'mean_return']
"""

from __future__ import annotations

import logging
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_mcnn.data.loading import check_device
from torchrl_mcnn.envs.factory import SUBTASKS_KEY, SUCCESS_KEY, make_env, resolve_task
from torchrl_mcnn.tasks import TaskSpec, normalized_score

__all__ = [
    "EvalResult",
    "evaluate",
    "evaluate_many",
    "episode_success",
    "check_policy_output",
    "action_bounds_violation",
]

logger = logging.getLogger(__name__)

#: What to do with an action outside the env's action-spec bounds.
ActionBoundsMode = Literal["raise", "warn", "ignore"]
#: Relative tolerance of the bounds check: ``|bound| * 1e-6`` (at least ``1e-6``) past a bound is accepted,
#: so float32 rounding of an action computed in bounds (e.g. ``w * 1 + (1 - w) * 1``) is not flagged.
ACTION_BOUNDS_RTOL = 1e-6


@dataclass
class EvalResult:
    """Per-episode results of :func:`evaluate` and their summaries.

    Attributes:
        task: the task name.
        seeds: the reset seed of each episode (``seed + i``).
        returns: undiscounted return of each episode.
        lengths: number of steps of each episode.
        success_steps: number of steps on which the env's success flag was set, per episode.
        successes: whether each episode counts as a success (see the module docstring).
        normalized: D4RL normalized score x100 per episode, or ``None`` without reference scores.
        seconds: wall-clock time of the evaluation.
        rollouts: the rollout TensorDicts (``return_rollouts=True``), else ``None``.
        subtasks_completed: for envs that report sub-tasks (Franka Kitchen), the number of distinct
            sub-tasks completed in each episode; else ``None``.
    """

    task: str
    seeds: list[int]
    returns: list[float]
    lengths: list[int]
    success_steps: list[int]
    successes: list[bool]
    normalized: list[float] | None = None
    seconds: float = 0.0
    rollouts: list[TensorDictBase] | None = field(default=None, repr=False, compare=False)
    subtasks_completed: list[int] | None = None

    @property
    def episodes(self) -> int:
        """The number of episodes."""
        return len(self.returns)

    @property
    def mean_return(self) -> float:
        """Mean episode return."""
        return float(np.mean(self.returns))

    @property
    def std_return(self) -> float:
        """Standard deviation of the episode returns (population, ``ddof=0``)."""
        return float(np.std(self.returns))

    @property
    def success_rate(self) -> float:
        """Fraction of successful episodes, in [0, 1]."""
        return float(np.mean(self.successes))

    @property
    def normalized_mean(self) -> float | None:
        """Mean D4RL normalized score (x100), or ``None``."""
        return None if self.normalized is None else float(np.mean(self.normalized))

    @property
    def normalized_std(self) -> float | None:
        """Standard deviation (``ddof=0``) of the per-episode normalized scores, or ``None``."""
        return None if self.normalized is None else float(np.std(self.normalized))

    @property
    def mean_subtasks_completed(self) -> float | None:
        """Mean number of completed sub-tasks per episode (Franka Kitchen), or ``None``."""
        return None if self.subtasks_completed is None else float(np.mean(self.subtasks_completed))

    @property
    def score_name(self) -> Literal["subtasks_completed", "normalized", "return"]:
        """What :attr:`score` is: ``"subtasks_completed"``, ``"normalized"`` or ``"return"``."""
        if self.subtasks_completed is not None:
            return "subtasks_completed"
        return "return" if self.normalized is None else "normalized"

    @property
    def score(self) -> float:
        """The headline figure: mean completed sub-tasks (Franka Kitchen), else the mean normalized
        score, else the mean return (see :attr:`score_name`).

        Examples:
            >>> EvalResult("kitchen-complete", [0, 1], [2.0, 4.0], [280, 120], [0, 1], [False, True],
            ...            subtasks_completed=[2, 4]).score
            3.0
            >>> EvalResult("door-human", [0], [1.0], [200], [0], [False], [12.5]).score
            12.5
        """
        name = self.score_name
        if name == "subtasks_completed":
            return float(self.mean_subtasks_completed)
        return float(self.normalized_mean) if name == "normalized" else self.mean_return

    @property
    def episode_scores(self) -> list[float]:
        """The headline figure of each episode (see :attr:`score_name`): :attr:`score` is their mean.

        Examples:
            >>> EvalResult("door-human", [0, 1], [1.0, 3.0], [200, 200], [0, 30], [False, True], [10.0, 20.0]).episode_scores
            [10.0, 20.0]
        """
        name = self.score_name
        values = {"subtasks_completed": self.subtasks_completed, "normalized": self.normalized}.get(name, self.returns)
        return [float(v) for v in values]

    def as_dict(self) -> dict[str, Any]:
        """The summaries and per-episode lists as plain Python values (no rollouts), for logging.

        Examples:
            >>> r = EvalResult("door-human", [0, 1], [1.0, 3.0], [200, 200], [0, 30], [False, True], [10.0, 20.0])
            >>> d = r.as_dict()
            >>> d["mean_return"], d["std_return"], d["success_rate"], d["normalized_mean"]
            (2.0, 1.0, 0.5, 15.0)
        """
        return {
            "task": self.task,
            "episodes": self.episodes,
            "mean_return": self.mean_return,
            "std_return": self.std_return,
            "normalized_mean": self.normalized_mean,
            "normalized_std": self.normalized_std,
            "success_rate": self.success_rate,
            "score": self.score,
            "score_name": self.score_name,
            "mean_subtasks_completed": self.mean_subtasks_completed,
            "seeds": list(self.seeds),
            "returns": list(self.returns),
            "normalized": None if self.normalized is None else list(self.normalized),
            "lengths": list(self.lengths),
            "success_steps": list(self.success_steps),
            "successes": list(self.successes),
            "subtasks_completed": None if self.subtasks_completed is None else list(self.subtasks_completed),
            "seconds": self.seconds,
        }


def episode_success(
    task: str | TaskSpec, flags: torch.Tensor | np.ndarray | Sequence[bool]
) -> tuple[bool, int]:
    """Applies the task's success rule to one episode's per-step success flags.

    Args:
        task: the task (name or spec).
        flags: the env's per-step success flags (``rollout["next", "success"]``), any shape.

    Returns:
        ``(success, n)`` where ``n`` is the number of steps with the flag set.

    Examples:
        >>> episode_success("door-human", [True] * 24)
        (False, 24)
        >>> episode_success("door-human", [True] * 25)
        (True, 25)
        >>> episode_success("pointmaze-umaze", [False, True, False])
        (True, 1)
        >>> episode_success("kitchen-complete", [False] * 99 + [True])  # all sub-tasks done at the last step
        (True, 1)
    """
    spec = resolve_task(task)
    n = int(torch.as_tensor(np.asarray(flags, dtype=bool)).sum().item())
    if spec.family == "adroit":
        if spec.success_steps is None:
            raise ValueError(f"Adroit task {spec.name!r} has no success_steps in its TaskSpec.")
        # The project's rule: goal achieved on >= success_steps steps (hand_dapg's evaluate_success
        # uses a strict >, one step stricter).
        return n >= spec.success_steps, n
    return n > 0, n


def _fmt(values: torch.Tensor) -> str:
    flat = values.reshape(-1).tolist()
    if len(set(flat)) == 1:
        return f"{flat[0]:g}"
    return "[" + ", ".join(f"{v:g}" for v in flat) + "]"


def action_bounds_violation(
    action: torch.Tensor, spec: Any, key: Any = "action", where: str = ""
) -> str | None:
    """A message describing how ``action`` leaves ``spec``'s bounds, or ``None`` when it does not.

    Entries more than :data:`ACTION_BOUNDS_RTOL` x ``max(1, |bound|)`` past a bound count as out of
    bounds. Specs without ``space.low`` / ``space.high`` (unbounded, discrete) are never violated.

    Args:
        action: the action, shaped like ``spec``.
        spec: the env's action spec (e.g. a :class:`~torchrl.data.Bounded`).
        key: the action key, for the message.
        where: a note for the message, e.g. ``" at step 3 of episode 0 (seed 0)"``.

    Examples:
        >>> import torch
        >>> from torchrl.data import Bounded
        >>> spec = Bounded(-1.0, 1.0, shape=(2,))
        >>> action_bounds_violation(torch.tensor([0.5, 1.0 + 1e-7]), spec) is None
        True
        >>> print(action_bounds_violation(torch.tensor([0.5, 1.5]), spec))  # doctest: +ELLIPSIS
        The policy's 'action' is outside the env's action bounds: action[1] = 1.5 is not in [-1, 1] ...
    """
    space = getattr(spec, "space", None)
    low, high = getattr(space, "low", None), getattr(space, "high", None)
    if low is None or high is None or not torch.is_floating_point(action):
        return None
    low = torch.as_tensor(low, device=action.device, dtype=action.dtype).expand_as(action)
    high = torch.as_tensor(high, device=action.device, dtype=action.dtype).expand_as(action)
    tol_low = ACTION_BOUNDS_RTOL * low.abs().clamp_min(1.0)
    tol_high = ACTION_BOUNDS_RTOL * high.abs().clamp_min(1.0)
    outside = (action < low - tol_low) | (action > high + tol_high)
    if not bool(outside.any()):
        return None
    bad = outside.nonzero()
    first = tuple(int(i) for i in bad[0])
    index = ", ".join(map(str, first))
    excess = torch.maximum(low - action, action - high).clamp_min(0.0)
    return (
        f"The policy's {key!r} is outside the env's action bounds{where}: {key}[{index}] = "
        f"{float(action[first]):g} is not in [{float(low[first]):g}, {float(high[first]):g}] "
        f"({bad.shape[0]} of {action.numel()} entries out of bounds, by up to {float(excess.max()):g}; "
        f"the bounds are low={_fmt(low)}, high={_fmt(high)}). The env would clip it silently. Squash the "
        f"policy's output into the bounds (tanh, clamp), or pass action_bounds='warn' or 'ignore' to evaluate()."
    )


def check_policy_output(
    tensordict: TensorDictBase | None,
    env: EnvBase,
    *,
    where: str = "",
    action_bounds: ActionBoundsMode = "raise",
) -> None:
    """Checks the action a policy wrote into ``tensordict`` against ``env``'s action spec.

    Args:
        tensordict: the tensordict after the policy ran (``None`` if the policy returned nothing).
        env: the env whose ``action_key`` and ``action_spec`` are expected.
        where: a note for the messages, e.g. ``" at step 3 of episode 0 (seed 0)"``.
        action_bounds: an action outside the spec's bounds (beyond a ``1e-6`` relative tolerance)
            raises (``"raise"``), emits a ``UserWarning`` (``"warn"``) or passes (``"ignore"``).

    Raises:
        KeyError: if there is no action entry (the message names the key and what was written).
        ValueError: if the action's shape differs from the env's action spec, it is not finite, or
            (``action_bounds="raise"``) it is outside the spec's bounds (the message names the
            bounds, the offending entry and value, and ``where``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_mcnn.envs.factory import make_env
        >>> env = make_env("pointmaze-umaze")
        >>> check_policy_output(TensorDict(action=torch.zeros(2)), env)
        >>> check_policy_output(TensorDict(action=torch.zeros(3)), env)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: The policy's 'action' has shape (3,), but this env expects shape (2,)...
        >>> check_policy_output(TensorDict(action=torch.tensor([0.0, 2.0])), env)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: The policy's 'action' is outside the env's action bounds: action[1] = 2 is not in [-1, 1] ...
    """
    if action_bounds not in ("raise", "warn", "ignore"):
        raise ValueError(f"action_bounds must be 'raise', 'warn' or 'ignore', got {action_bounds!r}.")
    key = env.action_key
    if tensordict is None or key not in tensordict.keys(True):
        keys = sorted(map(str, tensordict.keys(True, True))) if tensordict is not None else []
        raise KeyError(
            f"The policy wrote no {key!r} entry{where} (the tensordict after the policy has {keys}). "
            f"Evaluation needs a TensorDictModule reading 'observation' and writing {key!r}, "
            f"e.g. TensorDictModule(net, in_keys=['observation'], out_keys=[{key!r}])."
        )
    action = tensordict.get(key)
    expected = tuple(env.action_spec.shape)
    if tuple(action.shape) != expected:
        raise ValueError(
            f"The policy's {key!r} has shape {tuple(action.shape)}, but this env expects shape "
            f"{expected}{where} (its action spec; the observation tensordict has batch size "
            f"{tuple(tensordict.batch_size)}). Write actions of shape {expected} in env units: "
            f"nothing is broadcast."
        )
    if not torch.isfinite(action).all():
        raise ValueError(f"The policy's {key!r} is not finite{where}: {action}.")
    if action_bounds == "ignore":
        return
    problem = action_bounds_violation(action, env.action_spec, key, where)
    if problem is None:
        return
    if action_bounds == "raise":
        raise ValueError(problem)
    warnings.warn(problem, UserWarning, stacklevel=2)


class _CheckedPolicy(TensorDictModuleBase):
    """Runs the policy and checks its action at every step, so a bad action stops the episode."""

    def __init__(
        self,
        policy: TensorDictModuleBase,
        env: EnvBase,
        episode: int,
        seed: int,
        action_bounds: ActionBoundsMode = "raise",
    ):
        super().__init__()
        self.policy = policy
        self.env = env
        self.episode = episode
        self.seed = seed
        self.action_bounds = action_bounds
        self.warned = False
        self.in_keys = list(getattr(policy, "in_keys", ["observation"]))
        self.out_keys = list(getattr(policy, "out_keys", [env.action_key]))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = self.policy(tensordict)
        if out is None:  # a policy that only writes in place
            out = tensordict
        step = tensordict.get("step_count", None)
        step = int(step.reshape(-1)[0]) if step is not None else -1
        where = f" at step {step} of episode {self.episode} (seed {self.seed})"
        check_policy_output(
            out, self.env, where=where, action_bounds="raise" if self.action_bounds == "raise" else "ignore"
        )
        if self.action_bounds == "warn" and not self.warned:  # once per episode, not at every step
            key = self.env.action_key
            problem = action_bounds_violation(out.get(key), self.env.action_spec, key, where)
            if problem is not None:
                self.warned = True
                warnings.warn(
                    f"{problem} Later out-of-bounds actions of this episode are not reported.",
                    UserWarning,
                    stacklevel=2,
                )
        return out


def _set_eval(policy: Any) -> bool | None:
    if isinstance(policy, torch.nn.Module):
        was_training = policy.training
        policy.eval()
        return was_training
    return None


def evaluate(
    policy: TensorDictModuleBase,
    task: str | TaskSpec,
    *,
    episodes: int = 10,
    seed: int = 0,
    device: torch.device | str = "cpu",
    ref_min: float | None = None,
    ref_max: float | None = None,
    progress: bool = False,
    return_rollouts: bool = False,
    env: EnvBase | None = None,
    num_threads: int | None = 1,
    action_bounds: ActionBoundsMode = "raise",
) -> EvalResult:
    """Evaluates ``policy`` for ``episodes`` episodes with deterministic actions.

    The policy runs under ``set_exploration_type(ExplorationType.DETERMINISTIC)`` and
    ``torch.no_grad()``, in ``eval()`` mode (its training flag is restored afterwards). Episode
    ``i`` is ``env.rollout(horizon, policy, tensordict=env.reset(seed=seed + i))``, truncated at
    the task's D4RL horizon. Every call with the same ``seed`` uses the same episode seeds, so
    methods evaluated with the same ``seed`` are compared on the same initial states and goals.

    Args:
        policy: a TensorDictModule reading ``"observation"`` and writing ``"action"`` (env units,
            shape ``env.action_spec.shape``).
        task: a task name or :class:`~torchrl_mcnn.tasks.TaskSpec`.
        episodes: the number of episodes.
        seed: the first episode's seed.
        device: the env's device (the policy must already live there); ``"cuda"`` on a machine
            without CUDA is a ``ValueError`` saying so.
        ref_min: reference min return for the normalized score; defaults to the task's (PointMaze
            references come from the dataset metadata, ``ref_min_score``).
        ref_max: reference max return; as ``ref_min``.
        progress: show a tqdm progress bar over episodes.
        return_rollouts: keep each episode's rollout TensorDict (with whatever the policy wrote,
            e.g. ``("memory", "weight")``) in :attr:`EvalResult.rollouts`.
        env: an env from :func:`~torchrl_mcnn.envs.factory.make_env` to reuse (it is not closed).
        num_threads: torch intra-op threads during the evaluation (restored afterwards). A rollout
            feeds the policy one observation at a time, where extra threads only add
            synchronisation: on a loaded 2-core machine a 20k-point 1-NN step took ~6 ms with 2
            threads against ~0.06 ms with 1. ``None`` leaves the setting alone.
        action_bounds: what an action outside the env's action-spec bounds (beyond a ``1e-6``
            relative tolerance) does: ``"raise"`` (default) stops with a ``ValueError`` naming the
            bounds, the value, the step, episode and seed; ``"warn"`` emits one ``UserWarning`` per
            episode and lets the env clip it, as gymnasium's envs do; ``"ignore"`` lets it pass.

    Returns:
        An :class:`EvalResult`; ``normalized`` is ``None`` when no reference scores are available;
        ``subtasks_completed`` is filled for envs that report sub-tasks (Franka Kitchen: the
        ``("next", "subtasks_completed")`` entry of :func:`~torchrl_mcnn.envs.factory.make_env`, its last
        value per episode), and :attr:`EvalResult.score` is then their mean.

    Raises:
        ValueError: for an unknown task, ``episodes < 1``, an unavailable ``device``, or a wrongly
            shaped, non-finite or (``action_bounds="raise"``) out-of-bounds action (the message names
            the step, episode and seed).
        KeyError: if the policy writes no ``"action"``.

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> net = torch.nn.Sequential(torch.nn.Linear(8, 2), torch.nn.Tanh())  # actions in [-1, 1]
        >>> policy = TensorDictModule(net, in_keys=["observation"], out_keys=["action"])
        >>> r = evaluate(policy, "pointmaze-umaze", episodes=1, seed=3)
        >>> r.lengths, r.normalized  # no PointMaze references unless ref_min/ref_max are given
        ([300], None)
        >>> big = TensorDictModule(lambda o: torch.full((*o.shape[:-1], 2), 3.0), ["observation"], ["action"])
        >>> evaluate(big, "pointmaze-umaze", episodes=1)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: The policy's 'action' is outside the env's action bounds at step 0 of episode 0 (seed 0): ...
    """
    spec = resolve_task(task)
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}.")
    if action_bounds not in ("raise", "warn", "ignore"):
        raise ValueError(f"action_bounds must be 'raise', 'warn' or 'ignore', got {action_bounds!r}.")
    device = check_device(device)
    own_env = env is None
    if env is None:
        env = make_env(spec, device=device)
    horizon = spec.horizon
    has_refs = (ref_min if ref_min is not None else spec.ref_min_score) is not None and (
        ref_max if ref_max is not None else spec.ref_max_score
    ) is not None

    seeds = [seed + i for i in range(episodes)]
    returns: list[float] = []
    lengths: list[int] = []
    counts: list[int] = []
    successes: list[bool] = []
    subtasks: list[int] = []
    rollouts: list[TensorDictBase] = []
    start = time.perf_counter()
    previous_threads = torch.get_num_threads()
    if num_threads is not None:
        torch.set_num_threads(num_threads)
    was_training = _set_eval(policy)
    iterator: Sequence[int] = seeds
    if progress:
        from tqdm.auto import tqdm

        iterator = tqdm(seeds, desc=f"eval {spec.name}", unit="ep")
    try:
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            for i, episode_seed in enumerate(iterator):
                td0 = env.reset(seed=episode_seed)
                rollout = env.rollout(
                    max_steps=horizon,
                    policy=_CheckedPolicy(policy, env, i, episode_seed, action_bounds),
                    tensordict=td0,
                    auto_reset=False,
                    break_when_any_done=True,
                )
                ret = float(rollout.get(("next", "reward")).double().sum().item())
                ok, n = episode_success(spec, rollout.get(("next", SUCCESS_KEY)))
                done_subtasks = rollout.get(("next", SUBTASKS_KEY), None)
                if done_subtasks is not None:
                    subtasks.append(int(done_subtasks.reshape(rollout.shape[0], -1)[-1, 0].item()))
                returns.append(ret)
                lengths.append(int(rollout.shape[0]))
                counts.append(n)
                successes.append(ok)
                if return_rollouts:
                    rollouts.append(rollout)
                logger.debug(
                    "%s episode %d (seed %d): return %.3f, %d steps, success %s (%d flagged steps)",
                    spec.name,
                    i,
                    episode_seed,
                    ret,
                    rollout.shape[0],
                    ok,
                    n,
                )
    finally:
        torch.set_num_threads(previous_threads)
        if was_training:
            policy.train(True)
        if own_env:
            env.close()

    normalized = None
    if has_refs:
        normalized = [float(normalized_score(spec, r, ref_min=ref_min, ref_max=ref_max)) for r in returns]
    result = EvalResult(
        task=spec.name,
        seeds=seeds,
        returns=returns,
        lengths=lengths,
        success_steps=counts,
        successes=successes,
        normalized=normalized,
        seconds=time.perf_counter() - start,
        rollouts=rollouts if return_rollouts else None,
        subtasks_completed=subtasks if len(subtasks) == len(returns) else None,
    )
    norm = "n/a" if result.normalized_mean is None else f"{result.normalized_mean:.1f}"
    if result.subtasks_completed is not None:
        norm += f", sub-tasks completed {result.mean_subtasks_completed:.2f}"
    logger.info(
        "%s: return %.2f +- %.2f, normalized %s, success %.0f%% over %d episodes (seeds %d..%d) in %.1fs",
        spec.name,
        result.mean_return,
        result.std_return,
        norm,
        100 * result.success_rate,
        episodes,
        seeds[0],
        seeds[-1],
        result.seconds,
    )
    return result


def evaluate_many(
    policies: Mapping[str, TensorDictModuleBase],
    task: str | TaskSpec,
    **kwargs: Any,
) -> dict[str, EvalResult]:
    """Evaluates several policies on the same episode seeds (paired comparison).

    Each policy gets :func:`evaluate` with the same ``kwargs`` (so the same ``seed`` and
    ``episodes``); ``result[a].returns[i]`` and ``result[b].returns[i]`` come from the same
    initial state and goal. One env is built and reused for all policies.

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> zero = TensorDictModule(lambda o: torch.zeros(*o.shape[:-1], 28), ["observation"], ["action"])
        >>> one = TensorDictModule(lambda o: torch.ones(*o.shape[:-1], 28), ["observation"], ["action"])
        >>> res = evaluate_many({"zero": zero, "one": one}, "door-human", episodes=2, seed=5)
        >>> res["zero"].seeds == res["one"].seeds == [5, 6]
        True
    """
    spec = resolve_task(task)
    env = kwargs.pop("env", None)
    own_env = env is None
    if env is None:
        env = make_env(spec, device=check_device(kwargs.get("device", "cpu")))
    try:
        return {name: evaluate(policy, spec, env=env, **kwargs) for name, policy in policies.items()}
    finally:
        if own_env:
            env.close()
