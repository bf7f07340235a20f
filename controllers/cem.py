"""CEM planning policy: :class:`CEMOptimizer` over imagined returns of a ModelBasedEnv."""

from __future__ import annotations

from tdm_mbrl.controllers.optim import CEMOptimizer, CEMSettings
from tdm_mbrl.controllers.policy import PlanningPolicy


class CEM(PlanningPolicy):
    """Cross-entropy-method planning through a :class:`ModelBasedEnv`: each iteration refits
    the sampling mean and std to the elites (:class:`~tdm_mbrl.controllers.optim.CEMOptimizer`).

    Built as every :class:`~tdm_mbrl.controllers.policy.PlanningPolicy` is, from a
    :class:`~tdm_mbrl.controllers.optim.CEMSettings` (None: defaults tuned on Pendulum-v1 with
    exact dynamics) and keyword overrides of its fields or the objective's.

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
