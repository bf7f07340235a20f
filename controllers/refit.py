"""Plan -> collect -> refit: the model-based loop, as library functions.

:func:`refit` appends real episodes, whole, to the training store and fine-tunes the model on
the mix; :func:`plan_collect_refit` alternates closed-loop episodes of a planner on the real
env with :func:`refit`. Random and on-policy episodes share one store and are mixed by a
sampling weight per episode tag, never by duplicating rows.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
from tensordict import TensorDictBase

from tdm_mbrl.controllers.closed_loop import run_closed_loop
from tdm_mbrl.data import EpisodeStore
from tdm_mbrl.dynamics import DynamicsModel
from tdm_mbrl.train import TrainConfig, train_world_model

__all__ = ["ON_POLICY_TAG", "plan_collect_refit", "refit"]

#: Tag of the episodes a planner collected (random data has tag 0).
ON_POLICY_TAG = 1


def mix_weights(store: EpisodeStore, share: float, tag: int = ON_POLICY_TAG) -> dict[int, float]:
    """Per-tag sampling weights that give episodes tagged ``tag`` ``share`` of the windows.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> store = EpisodeStore.in_memory(1, 1)
        >>> steps = lambda n: TensorDict({"observation": torch.zeros(n, 1),
        ...     "action": torch.zeros(n, 1), ("next", "observation"): torch.zeros(n, 1),
        ...     "episode": torch.zeros(n, dtype=torch.long)}, [n])
        >>> _ = store.extend(steps(30)); _ = store.extend(steps(10), tag=1)
        >>> mix_weights(store, 0.5)
        {0: 1.0, 1: 3.0}
    """
    if not 0.0 < share < 1.0:
        raise ValueError(f"share must be in (0, 1), got {share}")
    lengths, tags = store.lengths, store.tags
    other, mine = lengths[tags != tag].sum(), lengths[tags == tag].sum()
    if mine == 0 or other == 0:
        return {}
    return {0: 1.0, tag: float(other / mine * share / (1.0 - share))}


def refit(
    model: DynamicsModel,
    store: EpisodeStore,
    episodes: TensorDictBase,
    cfg: TrainConfig,
    share: float = 0.5,
    val_data: EpisodeStore | None = None,
    tag: int = ON_POLICY_TAG,
) -> dict:
    """Append ``episodes`` (flat steps, whole episodes) to ``store`` and fine-tune ``model``.

    The model trains on every episode of the (writable) ``store``; those tagged ``tag`` make
    ``share`` of the windows. The normalizer keeps the statistics the model was trained with.
    Returns the training history; the model is left in eval mode.
    """
    store.extend(episodes, tag=tag)
    cfg = dataclasses.replace(
        cfg, fit_normalizer=False, tag_weights=mix_weights(store, share, tag) or None
    )
    history = train_world_model(model, store, cfg, val_data)
    model.eval()
    return history


def plan_collect_refit(
    model: DynamicsModel,
    store: EpisodeStore,
    policy: Any,
    env_id: str,
    seeds: Sequence[Iterable[int]],
    cfg: TrainConfig,
    share: float = 0.5,
    val_data: EpisodeStore | None = None,
    max_steps: int | None = None,
    progress: bool = False,
    num_envs: int = 1,
) -> list[dict]:
    """One round per entry of ``seeds``: run ``policy`` (which plans through ``model``) on the
    real env from those reset seeds, ``num_envs`` at once (one batched plan for all), then
    :func:`refit` on the new episodes.

    Returns one record per round: its seeds, the returns of its episodes (before the refit)
    and the best validation loss after it.
    """
    rounds = []
    for r, round_seeds in enumerate(seeds):
        res = run_closed_loop(
            env_id, policy, list(round_seeds), max_steps, progress=progress, num_envs=num_envs
        )
        history = refit(model, store, res.episodes, cfg, share, val_data)
        rounds.append(
            {
                "round": r,
                "collect_seeds": [int(s) for s in res.seeds],
                "returns": [float(x) for x in res.returns],
                "mean": float(np.mean(res.returns)),
                "ms_per_step": res.summary()["ms_per_step"],
                "best_val_after_refit": history["best_val"],
            }
        )
    return rounds
