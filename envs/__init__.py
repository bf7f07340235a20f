"""Tasks, analytic dynamics, the real-env loop and the TorchRL model-based env.

Installed as ``tdm_mbrl.envs``.
"""

from tdm_mbrl.envs.model_based import ModelBasedEnv
from tdm_mbrl.envs.pendulum import PendulumDynamics
from tdm_mbrl.envs.real import collect, rollout
from tdm_mbrl.envs.tasks import Task, get_task

__all__ = ["ModelBasedEnv", "PendulumDynamics", "Task", "collect", "get_task", "rollout"]
