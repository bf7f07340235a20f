"""Collect-then-train with on-disk caching, shared by the examples and benchmarks."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from tdm_mbrl.data import collect, split_dataset
from tdm_mbrl.train import TrainConfig, train_world_model
from tdm_mbrl.world_model import TransformerWorldModel, WorldModelConfig


def train_or_load_world_model(
    env_id: str,
    model_config: WorldModelConfig,
    train_config: TrainConfig,
    num_trajectories: int,
    data_dir: str | Path,
    checkpoint: str | Path,
    seed: int = 0,
    collect_workers: int = 2,
    progress: bool = True,
) -> tuple[TransformerWorldModel, dict]:
    """A trained model for ``env_id``: loaded from ``checkpoint`` if it matches, else trained.

    The dataset (random-policy trajectories) is collected to ``data_dir`` once and reused. A
    checkpoint is reused only when its model config, training config and data provenance equal
    the requested ones, so changing an argument never silently reuses a stale model.

    Returns the model (in eval mode) and a dict with ``reused``, ``history`` and provenance.
    """
    checkpoint = Path(checkpoint)
    data_path = Path(data_dir) / f"{env_id}_random_n{num_trajectories}_s{seed}"
    provenance = {
        "env_id": env_id,
        "num_trajectories": num_trajectories,
        "data_seed": seed,
        "train_config": {
            k: v
            for k, v in dataclasses.asdict(train_config).items()
            if k not in ("checkpoint_dir", "log_dir", "progress", "resume", "device")
        },
    }
    if checkpoint.exists():
        model = TransformerWorldModel.load(checkpoint, map_location=train_config.device)
        extra = model.checkpoint_extra
        wanted = _jsonable(provenance)
        if model.config == model_config and all(
            _jsonable(extra.get(k)) == v for k, v in wanted.items()
        ):
            return model.eval(), {"reused": True, "history": None, **provenance}
    data = collect(
        env_id,
        num_trajectories,
        policy="random",
        seed=seed,
        path=data_path,
        num_workers=collect_workers,
        progress=progress,
    )
    train, val = split_dataset(data, fractions=(0.95, 0.05), seed=seed)
    model = TransformerWorldModel(model_config)
    history = train_world_model(model, train, train_config, val_dataset=val)
    checkpoint.parent.mkdir(parents=True, exist_ok=True)
    model.save(checkpoint, data_path=str(data_path), **_jsonable(provenance))
    return model.eval(), {"reused": False, "history": history, **provenance}


def _jsonable(x):
    """Tuples become lists, so configs compare equal however they were stored."""
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x
