"""CEM planning policy: :class:`CEMOptimizer` over imagined returns of a ModelBasedEnv."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from tdm_mbrl.controllers.optim import CEMOptimizer
from tdm_mbrl.controllers.policy import PlanningPolicy

if TYPE_CHECKING:
    from tdm_mbrl.envs.model_based import ModelBasedEnv


class CEM(PlanningPolicy):
    """Cross-entropy-method planning through a :class:`ModelBasedEnv`.

    A TensorDict policy (reads ``"observation"``, writes ``"action"``) with warm start, action
    bounds from the env's task and a seeded generator, for one env or a batch of ``K`` envs
    planned in one pass (``act`` on ``(K, O)`` observations; one warm start and one generator
    per env). The defaults are tuned on Pendulum-v1
    with exact dynamics.

    Args:
        env: the model-based env that imagines candidate rollouts.
        settings: keyword arguments of :class:`~tdm_mbrl.controllers.optim.CEMSettings`,
            where they and their defaults are declared: ``horizon`` (H), ``num_samples``,
            ``num_elites``, ``noise_sigma`` (initial std, scalar or ``(A,)``; default a
            quarter of the action range), ``iterations`` (per control step), ``momentum``,
            ``min_std``, ``return_best`` (act on the best sequence seen instead of the elite
            mean) and ``seed`` (:meth:`reset` restarts it).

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

    def __init__(self, env: ModelBasedEnv, **settings: Any) -> None:
        super().__init__(env, CEMOptimizer.for_task(env.task, device=env.device, **settings))
