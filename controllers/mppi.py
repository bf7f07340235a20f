"""MPPI planning policy: :class:`MPPIOptimizer` over imagined returns of a ModelBasedEnv."""

from __future__ import annotations

from tdm_mbrl.controllers.optim import MPPIOptimizer, MPPISettings
from tdm_mbrl.controllers.policy import PlanningPolicy


class MPPI(PlanningPolicy):
    """Model Predictive Path Integral control through a :class:`ModelBasedEnv`: the samples
    are weighted by a softmax over imagined returns
    (:class:`~tdm_mbrl.controllers.optim.MPPIOptimizer`), whose temperature is in the units of
    the return, so a task with another reward scale needs its own.

    ``MPPI(env, settings, value=..., prior=..., **overrides)`` as
    :class:`~tdm_mbrl.controllers.policy.PlanningPolicy` says: ``settings`` an
    :class:`~tdm_mbrl.controllers.optim.MPPISettings`, or None for the defaults (tuned on
    Pendulum-v1, exact dynamics).

    Example:
        >>> import numpy as np
        >>> from tdm_mbrl.envs.model_based import ModelBasedEnv
        >>> from tdm_mbrl.envs.pendulum import PendulumDynamics
        >>> mppi = MPPI(ModelBasedEnv(PendulumDynamics(), "Pendulum-v1"), horizon=10,
        ...             num_samples=32)
        >>> mppi.reset()
        >>> mppi.act(np.array([-1.0, 0.0, 0.0], dtype=np.float32)).shape
        (1,)
        >>> mppi.reset()  # four envs from here on, planned together
        >>> mppi.act(np.zeros((4, 3), dtype=np.float32)).shape
        (4, 1)
    """

    Settings = MPPISettings
    Optimizer = MPPIOptimizer
