"""The validation race (``select.val_rounds``): paired elimination of the variant's candidates, round by round."""

from __future__ import annotations

import math
import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from torchrl_mcnn.selection import choose_candidate, race_candidates


def _table(offsets: list[float], rounds: int, per_round: int, noise_sd: float, shared: float, seed: int):
    """Per (candidate, round) episode scores: episode noise shared by every candidate (the same episode seeds),
    plus each candidate's own noise and offset."""
    rng = random.Random(seed)
    common = [[rng.gauss(0, shared) for _ in range(per_round)] for _ in range(rounds)]
    return {(c, r): [common[r][e] + off + rng.gauss(0, noise_sd) for e in range(per_round)]
            for c, off in enumerate(offsets) for r in range(rounds)}


@settings(max_examples=60, deadline=None)
@given(offsets=st.lists(st.floats(-20, 20), min_size=1, max_size=8), rounds=st.integers(1, 4),
       per_round=st.integers(1, 6), noise=st.floats(0, 10), shared=st.floats(0, 30), z=st.floats(0.5, 4),
       seed=st.integers(0, 10_000), higher=st.booleans())
def test_the_race_plays_only_candidates_in_it_and_chooses_the_best_of_those_left(offsets, rounds, per_round, noise,
                                                                                 shared, z, seed, higher):
    table = _table(offsets, rounds, per_round, noise, shared, seed)
    calls = []

    def evaluate(c, r):
        calls.append((c, r))
        return table[(c, r)]

    cands = list(range(len(offsets)))
    choice, info = race_candidates(evaluate, cands, rounds=rounds, z=z, higher_is_better=higher)
    assert 1 <= info["rounds"] <= rounds
    # every round r plays exactly the candidates not dropped before it, each once
    for r in range(info["rounds"]):
        played = sorted(c for c, rr in calls if rr == r)
        assert played == [c for c in cands if info["dropped"].get(c, math.inf) >= r]
    assert len(calls) == len(set(calls))
    # the choice is never dropped, and it is the best mean of those left (ties to the earliest)
    assert choice not in info["dropped"]
    left = {c: info["means"][c] for c in cands if c not in info["dropped"]}
    assert choice == choose_candidate(left, higher_is_better=higher)
    for c in cands:
        scores = [x for r in range(rounds) if (c, r) in calls for x in table[(c, r)]]
        assert info["episodes"][c] == len(scores)
        assert info["means"][c] == pytest.approx(sum(scores) / len(scores))
    if info["rounds"] < rounds:  # stopped early: one candidate left
        assert len(left) == 1
    for c in cands:  # the first round's evidence is kept whatever happens later
        assert info["first_round_means"][c] == pytest.approx(sum(table[(c, 0)]) / per_round)


@settings(max_examples=40, deadline=None)
@given(offsets=st.lists(st.floats(-20, 20), min_size=1, max_size=8), per_round=st.integers(1, 6),
       seed=st.integers(0, 10_000), higher=st.booleans())
def test_one_round_is_the_plain_best_mean(offsets, per_round, seed, higher):
    table = _table(offsets, 1, per_round, 5.0, 10.0, seed)
    choice, info = race_candidates(lambda c, r: table[(c, r)], list(range(len(offsets))), rounds=1,
                                   higher_is_better=higher)
    means = {c: sum(table[(c, 0)]) / per_round for c in range(len(offsets))}
    assert choice == choose_candidate(means, higher_is_better=higher)
    assert info["dropped"] == {} and info["rounds"] == 1
    assert info["first_round_means"] == pytest.approx(means) and info["means"] == pytest.approx(means)


@settings(max_examples=40, deadline=None)
@given(offsets=st.lists(st.floats(-20, 20), min_size=2, max_size=8, unique=True), rounds=st.integers(2, 4),
       seed=st.integers(0, 10_000))
def test_paired_episodes_separate_any_gap_at_once(offsets, rounds, seed):
    """Without a candidate's own noise, every pairwise difference is exact after one round: only the best is left."""
    table = _table(offsets, rounds, 5, 0.0, 30.0, seed)
    choice, info = race_candidates(lambda c, r: table[(c, r)], list(range(len(offsets))), rounds=rounds)
    best = max(range(len(offsets)), key=offsets.__getitem__)
    gaps = sorted(offsets)
    if gaps[-1] - gaps[-2] > 1e-6:  # float noise below this may tie
        assert choice == best and info["rounds"] == 1 and len(info["dropped"]) == len(offsets) - 1


def test_close_candidates_get_more_episodes_than_clear_losers():
    table = _table([0.0, 10.0, 10.5], 4, 10, 10.0, 20.0, seed=3)
    choice, info = race_candidates(lambda c, r: table[(c, r)], [0, 1, 2], rounds=4)
    assert info["dropped"].get(0) == 0 and info["episodes"][0] == 10
    assert info["episodes"][1] > 10 and info["episodes"][2] > 10
    assert choice in (1, 2)


@pytest.mark.parametrize(
    "kwargs, evaluate, message",
    [
        (dict(candidates=[], rounds=2), lambda c, r: [1.0], "no candidates"),
        (dict(candidates=[0], rounds=0), lambda c, r: [1.0], "rounds must be an integer >= 1, got 0"),
        (dict(candidates=[0], rounds=True), lambda c, r: [1.0], "rounds must be an integer"),
        (dict(candidates=[0], rounds=2, z=0.0), lambda c, r: [1.0], "z must be a positive finite"),
        (dict(candidates=[0], rounds=2, z=math.inf), lambda c, r: [1.0], "z must be a positive finite"),
        (dict(candidates=[0], rounds=2), lambda c, r: [], r"evaluate\(0, 0\) returned \[\]"),
        (dict(candidates=[0], rounds=2), lambda c, r: [math.nan], "one finite score per episode"),
        (dict(candidates=[0, 1], rounds=2), lambda c, r: [1.0] * (c + 1), r"different numbers of episodes \(\[1, 2\]\)"),
    ],
)
def test_race_errors(kwargs, evaluate, message):
    with pytest.raises(ValueError, match=message):
        race_candidates(evaluate, **kwargs)
