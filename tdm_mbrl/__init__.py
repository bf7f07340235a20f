"""tdm-mbrl: transformer world models for model-based RL and MPC, as TorchRL modules."""

from __future__ import annotations

import importlib
import logging
import os
import sys
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"


def _torchrl_logs_to_stderr() -> None:
    """Send TorchRL's log lines ("Initialized LazyTensorStorage ...") to stderr, not stdout.

    stdout carries only results here (the CLI's and the scripts' one JSON line). TorchRL's
    handler writes to the stream that ``TORCHRL_CONSOLE_STREAM`` names when torchrl is
    imported, stdout by default: the variable covers an import still to come (in child
    processes too), and the handler itself one that already happened. A stream the user chose
    with the variable is kept.
    """
    if "TORCHRL_CONSOLE_STREAM" in os.environ:
        return
    os.environ["TORCHRL_CONSOLE_STREAM"] = "stderr"
    for handler in logging.getLogger("torchrl").handlers:  # none before torchrl is imported
        if isinstance(handler, logging.StreamHandler) and handler.stream in (
            sys.stdout,
            sys.__stdout__,
        ):
            handler.setStream(sys.stderr)


_torchrl_logs_to_stderr()

if TYPE_CHECKING:  # so IDEs and type checkers see the lazy exports
    from tdm_mbrl.cache import train_or_load
    from tdm_mbrl.data import EpisodeStore, load_dataset
    from tdm_mbrl.dynamics import DynamicsModel
    from tdm_mbrl.envs.real import collect
    from tdm_mbrl.evaluate import evaluate_models
    from tdm_mbrl.loss import WorldModelLoss
    from tdm_mbrl.normalizer import fit_normalizer
    from tdm_mbrl.train import TrainConfig, train_world_model
    from tdm_mbrl.world_model import TransformerWorldModel, WorldModelConfig

# Public names resolve lazily, so `import tdm_mbrl` stays cheap. `collect` lives with the
# real-env loop in tdm_mbrl.envs; it is re-exported here because users start with it.
_EXPORTS = {
    "DynamicsModel": "tdm_mbrl.dynamics",
    "EpisodeStore": "tdm_mbrl.data",
    "TrainConfig": "tdm_mbrl.train",
    "TransformerWorldModel": "tdm_mbrl.world_model",
    "WorldModelConfig": "tdm_mbrl.world_model",
    "WorldModelLoss": "tdm_mbrl.loss",
    "collect": "tdm_mbrl.envs.real",
    "evaluate_models": "tdm_mbrl.evaluate",
    "fit_normalizer": "tdm_mbrl.normalizer",
    "load_dataset": "tdm_mbrl.data",
    "train_or_load": "tdm_mbrl.cache",
    "train_world_model": "tdm_mbrl.train",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'tdm_mbrl' has no attribute {name!r}")
