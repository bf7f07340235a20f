"""tdm-mbrl: transformer world models for model-based RL and MPC, as TorchRL modules."""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

# Public names resolve lazily, so `import tdm_mbrl` stays cheap and the core never imports
# envs or controllers at module level.
_EXPORTS = {
    "DynamicsModel": "tdm_mbrl.dynamics",
    "TransformerWorldModel": "tdm_mbrl.world_model",
    "WorldModelConfig": "tdm_mbrl.world_model",
    "Normalizer": "tdm_mbrl.normalizer",
    "WorldModelLoss": "tdm_mbrl.loss",
    "world_model_loss": "tdm_mbrl.loss",
    "TrainConfig": "tdm_mbrl.train",
    "train_world_model": "tdm_mbrl.train",
    "collect": "tdm_mbrl.data",
    "load_dataset": "tdm_mbrl.data",
    "split_dataset": "tdm_mbrl.data",
    "dataset_meta": "tdm_mbrl.data",
    "check_dataset": "tdm_mbrl.data",
    "ConstantModel": "tdm_mbrl.baselines",
    "ZeroDeltaModel": "tdm_mbrl.baselines",
    "MLPDynamics": "tdm_mbrl.baselines",
    "MLPEnsemble": "tdm_mbrl.baselines",
    "evaluate_models": "tdm_mbrl.evaluate",
    "paper_protocol": "tdm_mbrl.evaluate",
    "horizon_errors": "tdm_mbrl.evaluate",
    "train_or_load_world_model": "tdm_mbrl.pipeline",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'tdm_mbrl' has no attribute {name!r}")
