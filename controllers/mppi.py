"""MPPI planning policy: :class:`MPPIOptimizer` over imagined returns of a ModelBasedEnv."""

from __future__ import annotations

from tdm_mbrl.controllers.optim import MPPIOptimizer, MPPISettings
from tdm_mbrl.controllers.policy import PlanningPolicy


class MPPI(PlanningPolicy):
    """Model Predictive Path Integral control through a :class:`ModelBasedEnv`.

    A TensorDict policy (reads ``"observation"``, writes ``"action"``) with warm start, action
    bounds from the env's task and a seeded generator, for one env or a batch of ``K`` envs
    planned in one pass (``act`` on ``(K, O)`` observations; one warm start and one generator
    per env). The defaults are tuned on Pendulum-v1
    with exact dynamics (the temperature is in units of the imagined return, so tasks with a
    different reward scale need their own).

    Args are :class:`~tdm_mbrl.controllers.policy.PlanningPolicy`'s: ``env``, then a
    :class:`~tdm_mbrl.controllers.optim.MPPISettings` (None: its defaults), ``value`` and ``prior``,
    and keyword overrides of any field of ``MPPISettings`` or of
    :class:`~tdm_mbrl.controllers.policy.ObjectiveSettings` (``horizon=10``, ``gamma=0.99``):
    the defaults are declared there only.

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
