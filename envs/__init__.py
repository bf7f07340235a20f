"""Tasks, analytic dynamics and the TorchRL model-based env (installed as ``tdm_mbrl.envs``)."""

from tdm_mbrl.envs.model_based import HISTORY_KEYS, STATE_KEYS, ModelBasedEnv
from tdm_mbrl.envs.pendulum import (
    PendulumDynamics,
    PendulumParams,
    angle_normalize,
    pendulum_cost,
    pendulum_step,
)
from tdm_mbrl.envs.tasks import (
    KNOWN_ENV_IDS,
    AcrobotTask,
    HalfCheetahTask,
    PendulumTask,
    Task,
    get_task,
)

__all__ = [
    "HISTORY_KEYS",
    "KNOWN_ENV_IDS",
    "STATE_KEYS",
    "AcrobotTask",
    "HalfCheetahTask",
    "ModelBasedEnv",
    "PendulumDynamics",
    "PendulumParams",
    "PendulumTask",
    "Task",
    "angle_normalize",
    "get_task",
    "pendulum_cost",
    "pendulum_step",
]
