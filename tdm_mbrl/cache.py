"""The one train-or-load cache: a trained model is reused only when everything that made it
is the same.

The key is a hash of the checkpoint format (:data:`~tdm_mbrl.dynamics.CHECKPOINT_FORMAT`),
the model's kind and full config, its initial weights (so a different seed or initialization
is a different model), every :class:`~tdm_mbrl.train.TrainConfig` field that changes the result
(:func:`train_key`), and the identity of the training and validation data
(:meth:`~tdm_mbrl.data.EpisodeStore.identity`). An entry written under another format is never
found: the model trains again. Scripts, benchmarks and the CLI all go through
:func:`train_or_load`, so changing any of these never silently reuses a stale checkpoint.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from tdm_mbrl.data import EpisodeStore
from tdm_mbrl.dynamics import CHECKPOINT_FORMAT, DynamicsModel
from tdm_mbrl.train import TrainConfig, train_world_model

if TYPE_CHECKING:
    from torchrl.record.loggers import Logger

__all__ = ["cache_key", "cached_path", "train_key", "train_or_load"]

# TrainConfig fields that never change the trained weights.
_NOT_IN_KEY = ("checkpoint_dir", "log_dir", "progress", "resume", "device")


def train_key(cfg: TrainConfig) -> dict[str, Any]:
    """Every :class:`~tdm_mbrl.train.TrainConfig` field that changes the trained weights, as a
    dict: all of them but where the run writes, shows and resumes, and its device.

    Example:
        >>> key = train_key(TrainConfig(patience=3))
        >>> key["patience"], key["min_lr"], "progress" in key
        (3, 1e-05, False)
    """
    return {k: v for k, v in asdict(cfg).items() if k not in _NOT_IN_KEY}


def _weights_digest(model: DynamicsModel) -> str:
    h = hashlib.sha1()
    for name, value in sorted(model.state_dict().items()):
        h.update(name.encode())
        h.update(value.detach().cpu().contiguous().view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def cache_key(
    model: DynamicsModel,
    data: EpisodeStore | Any,
    cfg: TrainConfig,
    val_data: EpisodeStore | None = None,
    **extra: Any,
) -> dict:
    """Everything that determines the trained model, as a JSON-able dict (hash it for a name)."""
    identity = getattr(data, "identity", None)
    if identity is None:
        raise ValueError(
            f"cannot cache a model trained on {type(data).__name__}: it has no identity(); "
            "use an EpisodeStore"
        )
    return json.loads(
        json.dumps(
            {
                "format": CHECKPOINT_FORMAT,
                "kind": type(model).__name__,
                "config": model.config_dict(),
                "initial_weights": _weights_digest(model),
                "train": train_key(cfg),
                "data": identity(),
                "val_data": None if val_data is None else val_data.identity(),
                "extra": extra,
            },
            sort_keys=True,
            default=str,
        )
    )


def _entry(
    model: DynamicsModel,
    data: EpisodeStore,
    cfg: TrainConfig,
    cache_dir: str | Path,
    val_data: EpisodeStore | None,
    extra: dict[str, Any],
) -> tuple[dict, Path]:
    """The key of this run and the path of its entry in ``cache_dir``."""
    key = cache_key(model, data, cfg, val_data, **extra)
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]
    return key, Path(cache_dir) / f"{type(model).__name__}-{digest}.pt"


def _load_entry(model: DynamicsModel, path: Path, key: dict) -> DynamicsModel | None:
    """The model cached at ``path`` if it was trained under ``key``, else None."""
    if not path.exists():
        return None
    cached = type(model).load(path, map_location=model.device)
    return cached if cached.checkpoint_extra.get("cache_key") == key else None


def cached_path(
    model: DynamicsModel,
    data: EpisodeStore,
    cfg: TrainConfig,
    cache_dir: str | Path,
    val_data: EpisodeStore | None = None,
    **extra: Any,
) -> Path | None:
    """The entry of ``cache_dir`` that :func:`train_or_load` would load for the same
    arguments, or None where it would train (so a caller can check, before any training,
    what training would write over).

    Example:
        >>> import tempfile
        >>> from tdm_mbrl.envs import collect
        >>> from tdm_mbrl.world_model import TransformerWorldModel, WorldModelConfig
        >>> store = collect("Pendulum-v1", 2, horizon=5, num_workers=1, progress=False)
        >>> m = TransformerWorldModel(WorldModelConfig(3, 1, context_length=5, n_layer=1, n_embd=16))
        >>> cached_path(m, store, TrainConfig(steps=1), tempfile.mkdtemp()) is None  # it would train
        True
    """
    key, path = _entry(model, data, cfg, cache_dir, val_data, extra)
    return path if _load_entry(model, path, key) is not None else None


def train_or_load(
    model: DynamicsModel,
    data: EpisodeStore,
    cfg: TrainConfig,
    cache_dir: str | Path,
    val_data: EpisodeStore | None = None,
    fit: Callable[..., Any] | None = None,
    logger: Logger | None = None,
    **extra: Any,
) -> tuple[DynamicsModel, dict]:
    """``model`` trained on ``data`` with ``cfg``, from ``cache_dir`` if that exact run is there.

    Args:
        model: the untrained model (its initial weights are part of the key).
        data, val_data: episode stores or views (see :func:`~tdm_mbrl.train.train_world_model`).
        cfg: the training config.
        cache_dir: folder of ``<kind>-<hash>.pt`` checkpoints (the one checkpoint format).
        fit: ``fit(model, data, cfg, val_data) -> history`` instead of
            :func:`train_world_model` (e.g. ``MLPEnsemble.fit``); name it in ``extra``.
        logger: a TorchRL logger for the training run (``logger=`` of
            :func:`~tdm_mbrl.train.train_world_model`, or of ``fit``); not part of the key, and
            unused when the model comes from the cache.
        extra: anything else that changes the result (JSON-able), part of the key.

    Returns:
        The model in eval mode (the cached one, or ``model`` trained) and a dict with
        ``reused``, ``path``, ``history`` and ``key``.

    Example:
        >>> from tdm_mbrl.envs import collect
        >>> from tdm_mbrl.world_model import TransformerWorldModel, WorldModelConfig
        >>> import tempfile
        >>> store = collect("Pendulum-v1", 4, horizon=12, num_workers=1, progress=False)
        >>> cfg = TrainConfig(steps=2, batch_size=4, warmup_steps=1, progress=False)
        >>> d = tempfile.mkdtemp()
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <...>
        >>> m = TransformerWorldModel(WorldModelConfig(3, 1, context_length=12, n_layer=1, n_embd=16))
        >>> _, info = train_or_load(m, store, cfg, d)
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <...>
        >>> m = TransformerWorldModel(WorldModelConfig(3, 1, context_length=12, n_layer=1, n_embd=16))
        >>> train_or_load(m, store, cfg, d)[1]["reused"]
        True
    """
    key, path = _entry(model, data, cfg, cache_dir, val_data, extra)
    cached = _load_entry(model, path, key)
    if cached is not None:
        history = cached.checkpoint_extra.get("history")
        return cached.eval(), {
            "reused": True,
            "path": str(path),
            "history": history,
            "key": key,
        }
    log = {} if logger is None else {"logger": logger}
    history = (fit or train_world_model)(model, data, cfg, val_data, **log)
    model.save(path, cache_key=key, history=_jsonable(history))
    return model.eval(), {"reused": False, "path": str(path), "history": history, "key": key}


def _jsonable(x: Any) -> Any:
    return json.loads(json.dumps(x, default=float))
