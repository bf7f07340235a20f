"""CEM planning policy: :class:`CEMOptimizer` over imagined returns of a ModelBasedEnv."""

from __future__ import annotations

from tdm_mbrl.controllers.optim import CEMOptimizer, CEMSettings
from tdm_mbrl.controllers.policy import PlanningPolicy


class CEM(PlanningPolicy):
    """Cross-entropy-method planning through a :class:`ModelBasedEnv`.

    A TensorDict policy (reads ``"observation"``, writes ``"action"``) with warm start, action
    bounds from the env's task and a seeded generator, for one env or a batch of ``K`` envs
    planned in one pass (``act`` on ``(K, O)`` observations; one warm start and one generator
    per env). The defaults are tuned on Pendulum-v1
    with exact dynamics.

    Args are :class:`~tdm_mbrl.controllers.policy.PlanningPolicy`'s: ``env``, then a
    :class:`~tdm_mbrl.controllers.optim.CEMSettings` (None: its defaults), ``value`` and ``prior``,
    and keyword overrides of any field of ``CEMSettings`` or of
    :class:`~tdm_mbrl.controllers.policy.ObjectiveSettings` (``horizon=10``, ``gamma=0.99``):
    the defaults are declared there only.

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

    Settings = CEMSettings
    Optimizer = CEMOptimizer
