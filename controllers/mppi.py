"""MPPI planning policy: :class:`MPPIOptimizer` over imagined returns of a ModelBasedEnv."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

from torch import Tensor

from tdm_mbrl.controllers.optim import MPPIOptimizer
from tdm_mbrl.controllers.policy import PlanningPolicy

if TYPE_CHECKING:
    from tdm_mbrl.envs.model_based import ModelBasedEnv


class MPPI(PlanningPolicy):
    """Model Predictive Path Integral control through a :class:`ModelBasedEnv`.

    A TensorDict policy (reads ``"observation"``, writes ``"action"``) with warm start, action
    bounds from the env's task and a seeded generator. The defaults are tuned on Pendulum-v1
    with exact dynamics (the temperature is in units of the imagined return, so tasks with a
    different reward scale need their own).

    Args:
        env: the model-based env that imagines candidate rollouts.
        horizon: planning horizon H.
        num_samples: candidate sequences per iteration.
        temperature: softmax temperature on imagined returns.
        noise_sigma: sampling std, scalar or ``(A,)``; default half the action range.
        iterations: MPPI iterations per control step.
        momentum: weight kept on the previous mean at each update.
        seed: generator seed; :meth:`reset` restarts it.

    Example:
        >>> import numpy as np
        >>> from tdm_mbrl.envs.model_based import ModelBasedEnv
        >>> from tdm_mbrl.envs.pendulum import PendulumDynamics
        >>> mppi = MPPI(ModelBasedEnv(PendulumDynamics(), "Pendulum-v1"), horizon=10,
        ...             num_samples=32)
        >>> mppi.reset()
        >>> mppi.act(np.array([-1.0, 0.0, 0.0], dtype=np.float32)).shape
        (1,)
    """

    def __init__(
        self,
        env: ModelBasedEnv,
        horizon: int = 20,
        num_samples: int = 200,
        temperature: float = 0.2,
        noise_sigma: float | Sequence[float] | Tensor | None = None,
        iterations: int = 1,
        momentum: float = 0.0,
        seed: int = 0,
    ) -> None:
        task = env.task
        optimizer = MPPIOptimizer(
            horizon=horizon,
            action_dim=task.action_dim,
            low=task.action_low,
            high=task.action_high,
            num_samples=num_samples,
            temperature=temperature,
            noise_sigma=noise_sigma,
            iterations=iterations,
            momentum=momentum,
            seed=seed,
            device=env.device,
        )
        super().__init__(env, optimizer)
