"""CEM planning policy: :class:`CEMOptimizer` over imagined returns of a ModelBasedEnv."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

from torch import Tensor

from tdm_mbrl.controllers.optim import CEMOptimizer
from tdm_mbrl.controllers.policy import PlanningPolicy

if TYPE_CHECKING:
    from tdm_mbrl.envs.model_based import ModelBasedEnv


class CEM(PlanningPolicy):
    """Cross-entropy-method planning through a :class:`ModelBasedEnv`.

    A TensorDict policy (reads ``"observation"``, writes ``"action"``) with warm start, action
    bounds from the env's task and a seeded generator. The defaults are tuned on Pendulum-v1
    with exact dynamics.

    Args:
        env: the model-based env that imagines candidate rollouts.
        horizon: planning horizon H.
        num_samples: candidate sequences per iteration.
        num_elites: best candidates that define the next sampling distribution.
        noise_sigma: initial std, scalar or ``(A,)``; default a quarter of the action range.
        iterations: CEM iterations per control step.
        momentum: weight kept on the previous mean and std.
        min_std: floor of the sampling std.
        return_best: act on the best sequence seen instead of the elite mean.
        seed: generator seed; :meth:`reset` restarts it.

    Example:
        >>> import numpy as np
        >>> from tdm_mbrl.envs.model_based import ModelBasedEnv
        >>> from tdm_mbrl.envs.pendulum import PendulumDynamics
        >>> cem = CEM(ModelBasedEnv(PendulumDynamics(), "Pendulum-v1"), horizon=10,
        ...           num_samples=32, num_elites=4, iterations=2)
        >>> cem.reset()
        >>> cem.act(np.array([-1.0, 0.0, 0.0], dtype=np.float32)).shape
        (1,)
    """

    def __init__(
        self,
        env: ModelBasedEnv,
        horizon: int = 20,
        num_samples: int = 100,
        num_elites: int = 10,
        noise_sigma: float | Sequence[float] | Tensor | None = None,
        iterations: int = 2,
        momentum: float = 0.1,
        min_std: float = 0.05,
        return_best: bool = False,
        seed: int = 0,
    ) -> None:
        task = env.task
        optimizer = CEMOptimizer(
            horizon=horizon,
            action_dim=task.action_dim,
            low=task.action_low,
            high=task.action_high,
            num_samples=num_samples,
            num_elites=num_elites,
            noise_sigma=noise_sigma,
            iterations=iterations,
            momentum=momentum,
            min_std=min_std,
            return_best=return_best,
            seed=seed,
            device=env.device,
        )
        super().__init__(env, optimizer)
