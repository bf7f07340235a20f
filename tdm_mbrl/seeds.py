"""Every seed rule of the project in one module: seed specs, and the reset-seed ranges that keep
evaluation, tuning, training and data starts apart.

Reset seeds (what ``env.reset(seed=...)`` gets) live in ranges that never meet:

- 0-99: reported evaluation starts; 1000-9999: tuning starts (never reported);
- :data:`TRAIN_SEED_OFFSET` and up (10,000+): the real episodes a training run plays itself,
  an agent's collector (:func:`train_seed_start`) or a refit loop's planner
  (:func:`refit_round_seeds`);
- :data:`DATA_SEED_BASE` and up (10^9+): every trajectory :func:`~tdm_mbrl.envs.collect`
  records (:func:`data_reset_seed`).

Training seeds (a model's initial weights and its windows) are small integers, one per reported
model; the members of an ensemble of models draw theirs from :func:`member_seed`, a range no
single model's training seed uses.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

__all__ = [
    "DATA_SEED_BASE",
    "DATA_SEED_STRIDE",
    "PLAN_SEED_OFFSET",
    "TRAIN_SEED_OFFSET",
    "TRAIN_SEED_STRIDE",
    "MEMBER_SEED_OFFSET",
    "data_reset_seed",
    "member_seed",
    "parse_seeds",
    "refit_round_seeds",
    "seed_list",
    "train_seed_start",
]

#: Reset seeds of collected data start here: evaluation starts (0-99 reported, 1000+ for
#: tuning, 10,000+ for agents' and refit rounds' own episodes) all lie below it.
DATA_SEED_BASE = 10**9
#: Reset seeds per data seed: data seeds ``s`` and ``s + 1`` never share a start.
DATA_SEED_STRIDE = 10**6
#: A training run's own real episodes (an agent's collector, a refit loop's planner) start
#: here, above every evaluation and tuning start.
TRAIN_SEED_OFFSET = 10_000
#: Seeds per training seed within a range: training seed ``s`` starts at ``offset + 1000 s``.
TRAIN_SEED_STRIDE = 1000
#: The planner rounds of ``benchmarks/pets_loop.py`` start here, apart from its data seeds.
PLAN_SEED_OFFSET = 20_000
#: Ensemble members' training seeds start here, above every single model's training seed.
MEMBER_SEED_OFFSET = 10**7


def member_seed(seed: int, members: int, i: int) -> int:
    """The training seed of member ``i`` of an ensemble of ``members`` models trained with
    ``seed``: ``MEMBER_SEED_OFFSET + members * seed + i``. Ensembles of different seeds share
    no member seed, and no member shares a seed (its initial weights, its windows) with the
    single model of any training seed, so an ensemble's members are not copies of the
    single models it is compared with.

    Example:
        >>> member_seed(0, 5, 1), member_seed(1, 5, 0)
        (10000001, 10000005)
    """
    if not 0 <= i < members:
        raise ValueError(f"member index {i} outside an ensemble of {members}")
    return MEMBER_SEED_OFFSET + members * int(seed) + i


def parse_seeds(spec: str) -> list[int]:
    """``"0-99"`` or ``"0,3,7"`` or ``"0-4,10"`` -> a list of ints.

    Example:
        >>> parse_seeds("0-2,7")
        [0, 1, 2, 7]
    """
    seeds: list[int] = []
    for part in spec.split(","):
        part = part.strip()
        if not part:
            continue
        if "-" in part:
            lo, hi = part.split("-", 1)
            if int(hi) < int(lo):
                raise ValueError(f"empty seed range {part!r}")
            seeds.extend(range(int(lo), int(hi) + 1))
        else:
            seeds.append(int(part))
    if not seeds:
        raise ValueError(f"no seeds in {spec!r}")
    return seeds


def seed_list(seeds: str | int | Iterable[int]) -> list[int]:
    """Seeds as a list from ``"0-99"`` or ``"1,5,9"``, an int, or an iterable of ints.

    Example:
        >>> seed_list("0-2,7"), seed_list(4)
        ([0, 1, 2, 7], [4])
    """
    if isinstance(seeds, str):
        return parse_seeds(seeds)
    if isinstance(seeds, (int, np.integer)):
        return [int(seeds)]
    out = [int(s) for s in seeds]
    if not out:
        raise ValueError("no seeds given")
    return out


def data_reset_seed(seed: int, i: int) -> int:
    """The reset seed of trajectory ``i`` of the data collected with ``seed``.

    Example:
        >>> data_reset_seed(0, 5), data_reset_seed(2, 0)
        (1000000005, 1002000000)
    """
    return DATA_SEED_BASE + seed * DATA_SEED_STRIDE + i


def train_seed_start(seed: int, offset: int = TRAIN_SEED_OFFSET) -> int:
    """The first seed of training seed ``seed``'s own range: ``offset + 1000 * seed``.

    Example:
        >>> train_seed_start(0), train_seed_start(2), train_seed_start(1, PLAN_SEED_OFFSET)
        (10000, 12000, 21000)
    """
    return offset + TRAIN_SEED_STRIDE * seed


def refit_round_seeds(
    rounds: int, per_round: int, start: int = TRAIN_SEED_OFFSET
) -> list[list[int]]:
    """The reset seeds of ``rounds`` plan-collect-refit rounds of ``per_round`` episodes
    each, consecutive from ``start``.

    Example:
        >>> refit_round_seeds(3, 1)
        [[10000], [10001], [10002]]
        >>> refit_round_seeds(2, 2, start=train_seed_start(1, PLAN_SEED_OFFSET))
        [[21000, 21001], [21002, 21003]]
    """
    return [[start + r * per_round + e for e in range(per_round)] for r in range(rounds)]
