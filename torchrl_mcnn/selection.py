"""Model selection from the demonstrations alone: leave-episodes-out folds and held-out action error.

Offline imitation learning often has no simulator to validate in. This module chooses the MCNN
variant's ``k`` and ``lambda`` (and, with the recipe, the stopping step) from held-out
*episodes* of the dataset: the network is trained on the other episodes, the memories are the
other episodes' points, and a candidate is scored by its mean squared action error, in
normalized action units, on the held-out episodes' states. Whole episodes are held out, never
single steps: the states of one episode are strongly correlated, so a held-out step next to a
training step would flatter the memories (its neighbour is one step away).

Why action error: a held-out episode's states are states the policy has not been trained on,
like the states it meets at rollout time, and its actions are the expert's there. It cannot see
compounding errors (the rollout's own distribution shift), which is why rollout validation is
kept as the other option; ``docs/results.md`` compares the two.

Examples:
    >>> import torch
    >>> from torchrl_mcnn.selection import leave_episodes_out
    >>> episodes = torch.tensor([0, 0, 1, 1, 1, 2, 2, 3])
    >>> folds = leave_episodes_out(episodes, num_folds=2, seed=0)
    >>> [sorted(set(episodes[held].tolist())) for _, held in folds]
    [[0, 3], [1, 2]]
    >>> all(bool((train ^ held).all()) for train, held in folds)
    True
"""

from __future__ import annotations

import itertools
import logging
import math
from collections.abc import Callable, Hashable, Sequence
from typing import Literal

import torch
from tensordict import TensorDict

from torchrl_mcnn.functional import squash
from torchrl_mcnn.memories.bank import MemoryBank
from torchrl_mcnn.modules.dynamics import DynamicsModel
from torchrl_mcnn.modules.mcnn import MCNNActor, knn_memory_term

__all__ = [
    "leave_episodes_out",
    "variant_action_errors",
    "closed_loop_errors",
    "nearest_memories",
    "choose_candidate",
    "race_candidates",
    "SELECTION_MODES",
    "HOLDOUT_CRITERIA",
]

logger = logging.getLogger(__name__)

#: Held-out action errors :func:`variant_action_errors` can score (of the difference prediction - target).
_METRICS = {"mse": lambda e: e.pow(2).mean(), "mae": lambda e: e.abs().mean()}

#: How the recipe chooses lambda, k and the stopping step.
SELECTION_MODES = ("rollout", "holdout")

#: What holdout selection scores a candidate by (``select.criterion``): its held-out action error
#: (:func:`variant_action_errors`), its closed-loop tracking error in a dynamics model fitted on the other
#: episodes (:func:`closed_loop_errors`), or ``"auto"``: the closed loop where that model predicts the held-out
#: episodes' state changes well (one-step error below ``select.model_max_error``), else the action error.
HOLDOUT_CRITERIA = ("action_error", "closed_loop", "auto")


def leave_episodes_out(
    episodes: torch.Tensor, num_folds: int = 3, seed: int = 0
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """``num_folds`` splits of the rows into (train, held-out) masks; each episode is held out exactly once.

    Args:
        episodes: ``(N,)`` the episode id of each row.
        num_folds: number of folds (clipped to the number of episodes).
        seed: the shuffle of episodes into folds.

    Raises:
        ValueError: with fewer than 2 episodes (nothing can be held out) or ``num_folds < 2``.
    """
    ids = torch.unique(episodes)
    if ids.numel() < 2:
        raise ValueError(
            f"leave_episodes_out: the data hold {ids.numel()} episode(s); holding episodes out needs at least 2. "
            "Use rollout selection (select=rollout) or more demonstrations."
        )
    if num_folds < 2:
        raise ValueError(f"leave_episodes_out: num_folds must be >= 2, got {num_folds}.")
    num_folds = min(int(num_folds), ids.numel())
    order = ids[torch.randperm(ids.numel(), generator=torch.Generator().manual_seed(seed))]
    folds = []
    for f in range(num_folds):
        held_ids = order[f::num_folds]
        held = torch.isin(episodes, held_ids)
        folds.append((~held, held))
    return folds


def variant_action_errors(
    actor: MCNNActor,
    memory_observations: torch.Tensor,
    memory_actions: torch.Tensor,
    observations: torch.Tensor,
    actions: torch.Tensor,
    *,
    ks: Sequence[int] = (1, 10),
    lambdas: Sequence[float] = (0.0, 0.3, 1.0, 3.0, 10.0, 1e9),
    neighbours: tuple[torch.Tensor, torch.Tensor] | None = None,
    metric: Literal["mse", "mae"] = "mse",
) -> dict[tuple[int, float], float]:
    """Held-out action error of every ``(k, lambda)`` variant built around ``actor``'s network.

    The memories are ``memory_observations``/``memory_actions`` (the training episodes' points),
    z-scored as ``actor.memory_bank`` is. One ``max(ks)``-nearest search and one network pass serve
    every candidate: the blend is recomputed from them, exactly as :class:`MCNNBlend` would.

    Args:
        neighbours: the ``(index, distance)`` of each query's ``max(ks)`` nearest memories, from
            :func:`nearest_memories` with the same memories and queries. The search depends on neither the
            network nor lambda, so one search serves every snapshot of a fold (at a million points it is
            what costs). Default: searched here.
        metric: ``"mse"`` (mean squared error, the recipe's criterion) or ``"mae"`` (mean absolute error).

    Returns:
        ``{(k, lambda): mean squared (or absolute) error in normalized action units}``.

    Raises:
        ValueError: if ``max(ks)`` exceeds the number of memories, ``neighbours`` has the wrong shape, or the
            metric is unknown.
    """
    if metric not in _METRICS:
        raise ValueError(f"variant_action_errors: metric must be one of {', '.join(_METRICS)}, got {metric!r}.")
    if max(ks) > memory_observations.shape[0]:
        raise ValueError(f"variant_action_errors: k={max(ks)} but only {memory_observations.shape[0]} memories.")
    blend = actor.blend
    scaler = blend.action_scaler
    with torch.no_grad():
        if neighbours is None:
            neighbours = nearest_memories(actor, memory_observations, observations, max(ks))
        idx, dist = neighbours
        if idx.shape != dist.shape or idx.ndim != 2 or idx.shape[0] != observations.shape[0] or idx.shape[1] < max(ks):
            raise ValueError(
                f"variant_action_errors: neighbours have shapes {tuple(idx.shape)}/{tuple(dist.shape)}; expected "
                f"({observations.shape[0]}, >= {max(ks)}) each (one row per query, max(ks) nearest memories)."
            )
        if idx.numel() and (int(idx.min()) < 0 or int(idx.max()) >= memory_observations.shape[0]):
            raise ValueError(
                f"variant_action_errors: neighbour indices span [{int(idx.min())}, {int(idx.max())}] but there are "
                f"{memory_observations.shape[0]} memories: the search was made among other memories; search these "
                "with nearest_memories."
            )
        neighbours = scaler.normalize(memory_actions.to(memory_observations.dtype)[idx])  # as the bank stores them
        td = TensorDict({"observation": observations}, [observations.shape[0]])
        raw = actor.backbone(actor.observation_scaler(td)).get(blend.in_keys[2])
        network = float(blend.lipschitz) * squash(raw, blend.squash)
        target = scaler.normalize(actions)
        errors = {}
        for k, lam in itertools.product(ks, lambdas):
            a_m, w = knn_memory_term(neighbours[:, :k], dist[:, :k], float(lam), blend.temperature)
            pred = a_m * w + (1 - w) * network
            errors[(int(k), float(lam))] = float(_METRICS[metric](pred - target))
    return errors


def closed_loop_errors(
    actor: MCNNActor,
    memory_observations: torch.Tensor,
    memory_actions: torch.Tensor,
    model: DynamicsModel,
    observations: torch.Tensor,
    episodes: torch.Tensor,
    *,
    ks: Sequence[int] = (1, 10),
    lambdas: Sequence[float] = (0.0, 0.3, 1.0, 3.0, 10.0, 1e9),
    max_episodes: int | None = None,
    seed: int = 0,
    bound: float = 50.0,
) -> dict[tuple[int, float], float]:
    """Closed-loop tracking error of every ``(k, lambda)`` variant around ``actor``'s network, in a learned model.

    Each candidate starts from the first state of every held-out episode and runs in ``model`` (a
    :class:`~torchrl_mcnn.modules.dynamics.DynamicsModel` fitted on the *other* episodes) for that episode's
    length; its error is the mean, over the episodes' steps after the first, of the squared distance between
    the simulated and the demonstrated state, z-scored as ``actor.memory_bank`` is and averaged over the
    coordinates. Unlike the held-out action error it sees compounding errors: a candidate whose actions drift
    the state away from the demonstrations pays for it at every later step. It is only as good as the model:
    check the model's held-out :func:`~torchrl_mcnn.modules.dynamics.one_step_error` first (``docs/analysis.md``
    measures both). A simulated state is held within ``bound`` standard deviations of the memories' mean, so a
    diverging model gives a large, finite error. One memory search and one network pass per step serve every
    candidate.

    Args:
        memory_observations, memory_actions: the memories (the training episodes' points), as in
            :func:`variant_action_errors`.
        observations, episodes: the held-out episodes' states and ids, rows contiguous per episode and in time
            order.
        max_episodes: simulate at most this many held-out episodes (a seeded sample); ``None``: all.
        seed: the sample's seed.

    Returns:
        ``{(k, lambda): mean squared z-scored state error}``.

    Raises:
        ValueError: if ``max(ks)`` exceeds the number of memories, no held-out episode has two steps, the rows
            of an episode are not contiguous, or ``max_episodes < 1``.

    Examples:
        >>> import torch
        >>> from torchrl_mcnn.modules import MCNNActor
        >>> from torchrl_mcnn.memories import MemoryBank
        >>> from torchrl_mcnn.modules.dynamics import fit_dynamics_model
        >>> g = torch.Generator().manual_seed(0)
        >>> episodes = torch.arange(300) // 50                        # 6 episodes of 50 steps: s' = s + 0.1 a
        >>> act = torch.rand(300, 2, generator=g) * 2 - 1
        >>> obs = torch.zeros(300, 2)
        >>> for t in range(1, 300):
        ...     obs[t] = 0 if episodes[t] != episodes[t - 1] else obs[t - 1] + 0.1 * act[t - 1]
        >>> train, held = episodes < 4, episodes >= 4
        >>> model = fit_dynamics_model(obs[train], act[train], episodes[train], steps=300, seed=0)
        >>> actor = MCNNActor(MemoryBank.from_tensors(obs[train], act[train]), torch.nn.Linear(2, 2), lamda=1.0)
        >>> errors = closed_loop_errors(actor, obs[train], act[train], model, obs[held], episodes[held],
        ...                             ks=[1], lambdas=[0.0, 1e9])
        >>> sorted(errors)
        [(1, 0.0), (1, 1000000000.0)]
    """
    from torchrl_mcnn.modules.dynamics import consecutive_pairs

    if max(ks) > memory_observations.shape[0]:
        raise ValueError(f"closed_loop_errors: k={max(ks)} but only {memory_observations.shape[0]} memories.")
    if max_episodes is not None and max_episodes < 1:
        raise ValueError(f"closed_loop_errors: max_episodes must be >= 1 or None, got {max_episodes}.")
    consecutive_pairs(observations, memory_actions.new_zeros(observations.shape[0], 1), episodes)  # checks the rows
    ids, counts = torch.unique_consecutive(episodes, return_counts=True)
    keep = counts >= 2
    ids, counts = ids[keep], counts[keep]
    if ids.numel() == 0:
        raise ValueError("closed_loop_errors: no held-out episode has two steps, so there is nothing to track.")
    if max_episodes is not None and ids.numel() > max_episodes:
        pick = torch.randperm(ids.numel(), generator=torch.Generator().manual_seed(seed))[: int(max_episodes)]
        ids, counts = ids[pick], counts[pick]
    n_e, horizon, dim = ids.numel(), int(counts.max()), observations.shape[1]
    tracks = observations.new_zeros(n_e, horizon, dim)
    mask = torch.zeros(n_e, horizon, dtype=torch.bool)
    for i, e in enumerate(ids.tolist()):
        o = observations[episodes == e]
        tracks[i, : o.shape[0]] = o
        mask[i, : o.shape[0]] = True
    blend, bank = actor.blend, actor.memory_bank
    scaler = blend.action_scaler
    loc, scale = bank.loc.to(observations.dtype), bank.scale.to(observations.dtype)
    search = MemoryBank.from_tensors(
        memory_observations, torch.zeros(memory_observations.shape[0], 1, dtype=memory_observations.dtype),
        loc=bank.loc, scale=bank.scale, eps=0.0,
    )
    memory_norm = scaler.normalize(memory_actions.to(memory_observations.dtype))  # as the bank stores them
    cands = [(int(k), float(lam)) for k in ks for lam in lambdas]
    n_c, kmax = len(cands), max(ks)
    states = tracks[:, 0].unsqueeze(0).expand(n_c, -1, -1).clone()  # (C, E, D)
    low, high = loc - bound * scale, loc + bound * scale
    error = torch.zeros(n_c, dtype=torch.float64)
    with torch.no_grad():
        for t in range(horizon - 1):
            query = states.reshape(n_c * n_e, dim)
            idx, dist = search.knn(query, kmax)
            td = TensorDict({"observation": query}, [query.shape[0]])
            raw = actor.backbone(actor.observation_scaler(td)).get(blend.in_keys[2])
            network = (float(blend.lipschitz) * squash(raw, blend.squash)).reshape(n_c, n_e, -1)
            neighbours = memory_norm[idx].reshape(n_c, n_e, kmax, -1)
            dist = dist.reshape(n_c, n_e, kmax)
            actions = torch.empty_like(network)
            for c, (k, lam) in enumerate(cands):
                a_m, w = knn_memory_term(neighbours[c, :, :k], dist[c, :, :k], lam, blend.temperature)
                actions[c] = scaler.unnormalize(a_m * w + (1 - w) * network[c])
            states = torch.maximum(torch.minimum(model(states, actions), high), low)
            live = mask[:, t + 1].to(states.dtype)
            error += (((states - tracks[:, t + 1]) / scale).pow(2).mean(-1) * live).sum(-1).double()
    steps = float(mask[:, 1:].sum())
    return {cand: float(error[c] / steps) for c, cand in enumerate(cands)}


def nearest_memories(
    actor: MCNNActor, memory_observations: torch.Tensor, observations: torch.Tensor, k: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(index, distance)`` of the ``k`` nearest of ``memory_observations`` to each query, z-scored as
    ``actor.memory_bank`` is (exact search), for :func:`variant_action_errors`."""
    bank = MemoryBank.from_tensors(
        memory_observations, torch.zeros(memory_observations.shape[0], 1, dtype=memory_observations.dtype),
        loc=actor.memory_bank.loc, scale=actor.memory_bank.scale, eps=0.0,
    )
    with torch.no_grad():
        idx, dist = bank.knn(observations, k)
    return idx, dist


def choose_candidate(scores: dict, *, higher_is_better: bool) -> tuple:
    """The best candidate; ties go to the earliest (callers list the simpler candidates first)."""
    if not scores:
        raise ValueError("choose_candidate: no candidates.")
    keys = list(scores)
    sign = 1.0 if higher_is_better else -1.0
    return max(keys, key=lambda c: (sign * scores[c], -keys.index(c)))


def race_candidates(
    evaluate: Callable[[Hashable, int], Sequence[float]],
    candidates: Sequence[Hashable],
    *,
    rounds: int,
    z: float = 2.0,
    higher_is_better: bool = True,
) -> tuple[Hashable, dict]:
    """Chooses among candidates by a paired race: more validation episodes only where they are still needed.

    Round ``r`` scores every candidate still in the race on the same batch of episodes (``evaluate(candidate, r)``
    returns one score per episode, in the same episode order for every candidate, so that the comparisons are
    paired). After a round, a candidate whose paired mean difference to the leader (the best mean so far) is worse
    by more than ``z`` standard errors of that difference leaves the race. The race ends when one candidate is
    left or after ``rounds`` rounds; the choice is the best mean of the candidates left, ties to the earliest
    (callers list the simpler candidates first). With ``rounds=1`` this is :func:`choose_candidate` on the first
    round's means.

    Why: a fixed number of validation episodes either cannot rank close candidates (a 20-episode mean of a
    high-variance task carries a standard error of 13 points, ``docs/analysis.md``) or spends most of its
    episodes on candidates that are clearly worse after the first batch. Racing (Maron and Moore's Hoeffding
    races, here with paired normal-approximation bounds) spends the extra episodes on the candidates the
    evidence cannot yet separate, with the same episodes for every candidate of a round.

    Args:
        evaluate: ``evaluate(candidate, round)`` -> the per-episode scores of that round's episodes.
        candidates: the candidates, simplest first.
        rounds: the largest number of rounds (``>= 1``).
        z: how many standard errors worse a candidate must be to leave the race (``> 0``).
        higher_is_better: whether a higher score is better.

    Returns:
        The chosen candidate and the evidence: ``means`` (over each candidate's episodes), ``episodes`` (how many
        each was scored on), ``dropped`` (the round after which each eliminated candidate left), ``rounds``
        (the rounds run) and ``first_round_means`` (every candidate's mean over the first round alone: the
        evidence of a one-round choice).

    Raises:
        ValueError: with no candidates, ``rounds < 1``, ``z`` not a positive finite number, or when
            ``evaluate`` returns no score, a non-finite score, or different episode counts within a round.

    Examples:
        >>> import random
        >>> rng = random.Random(0)
        >>> noise = [[rng.gauss(0, 10) for _ in range(10)] for _ in range(3)]  # one batch of episodes per round
        >>> offset = {"a": 0.0, "b": 5.0, "c": 5.2}
        >>> choice, info = race_candidates(lambda c, r: [x + offset[c] for x in noise[r]], list(offset), rounds=3)
        >>> choice, info["dropped"], info["episodes"]
        ('c', {'a': 0, 'b': 0}, {'a': 10, 'b': 10, 'c': 10})
    """
    if not candidates:
        raise ValueError("race_candidates: no candidates.")
    if isinstance(rounds, bool) or not isinstance(rounds, int) or rounds < 1:
        raise ValueError(f"race_candidates: rounds must be an integer >= 1, got {rounds!r}.")
    if isinstance(z, bool) or not isinstance(z, (int, float)) or not math.isfinite(z) or z <= 0:
        raise ValueError(f"race_candidates: z must be a positive finite number of standard errors, got {z!r}.")
    sign = 1.0 if higher_is_better else -1.0
    order = {c: i for i, c in enumerate(candidates)}
    scores: dict = {c: [] for c in candidates}
    alive, dropped = list(candidates), {}
    played = 0
    for r in range(rounds):
        counts = set()
        for c in alive:
            got = [float(x) for x in evaluate(c, r)]
            if not got or not all(math.isfinite(x) for x in got):
                raise ValueError(f"race_candidates: evaluate({c!r}, {r}) returned {got!r}; expected one finite "
                                 "score per episode.")
            scores[c].extend(got)
            counts.add(len(got))
        if len(counts) != 1:
            raise ValueError(f"race_candidates: round {r} scored the candidates on different numbers of episodes "
                             f"({sorted(counts)}); every candidate of a round must play the same episodes.")
        played = r + 1
        if r == 0:
            first = {c: sum(v) / len(v) for c, v in scores.items()}
        mean = {c: sign * sum(scores[c]) / len(scores[c]) for c in alive}
        leader = max(alive, key=lambda c: (mean[c], -order[c]))
        if r == rounds - 1:
            break
        lead = torch.tensor(scores[leader], dtype=torch.float64)
        keep = []
        for c in alive:
            diff = sign * (lead - torch.tensor(scores[c], dtype=torch.float64))
            se = float(diff.std()) / math.sqrt(diff.numel()) if diff.numel() > 1 else math.inf
            if c != leader and float(diff.mean()) > z * se:
                dropped[c] = r
            else:
                keep.append(c)
        alive = keep
        if len(alive) == 1:
            break
    mean = {c: sum(scores[c]) / len(scores[c]) for c in alive}
    choice = max(alive, key=lambda c: (sign * mean[c], -order[c]))
    info = {"means": {c: sum(v) / len(v) for c, v in scores.items()}, "episodes": {c: len(v) for c, v in scores.items()},
            "dropped": dropped, "rounds": played, "first_round_means": first}
    return choice, info
