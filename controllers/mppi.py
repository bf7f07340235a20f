"""MPPI planning policy: :class:`MPPIOptimizer` over imagined returns of a ModelBasedEnv."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

from torch import Tensor

from tdm_mbrl.controllers.optim import MPPIOptimizer, MPPISettings
from tdm_mbrl.controllers.policy import (
    ObjectiveSettings,
    PlanningPolicy,
    Prior,
    Value,
    settings_kwargs,
)

if TYPE_CHECKING:
    from tdm_mbrl.envs.model_based import ModelBasedEnv

_O = ObjectiveSettings  # the objective's defaults
_D = MPPISettings  # the one place the defaults are written


class MPPI(PlanningPolicy):
    """Model Predictive Path Integral control through a :class:`ModelBasedEnv`.

    A TensorDict policy (reads ``"observation"``, writes ``"action"``) with warm start, action
    bounds from the env's task and a seeded generator, for one env or a batch of ``K`` envs
    planned in one pass (``act`` on ``(K, O)`` observations; one warm start and one generator
    per env). The defaults are tuned on Pendulum-v1
    with exact dynamics (the temperature is in units of the imagined return, so tasks with a
    different reward scale need their own).

    Args:
        env: the model-based env that imagines candidate rollouts.
        horizon: planning horizon H.
        num_samples: candidate sequences N per iteration.
        temperature: of the softmax on imagined returns; smaller is greedier.
        noise_sigma: sampling std, scalar or ``(A,)``; None: half the action range.
        iterations: optimization iterations per control step.
        momentum: weight kept on the previous mean at each update.
        seed: seed of the planner's generators (:meth:`reset` restarts them).
        gamma: discount of the imagined rewards and of the terminal value.
        value: ``V((..., O)) -> (...)``: add ``gamma^H V(x_H)`` to every candidate's return
            (e.g. :class:`~tdm_mbrl.controllers.value.SACValue`); None: rewards only.
        prior: ``prior(observation, noise) -> action``: a policy whose own sequences join the
            candidates (e.g. :class:`~tdm_mbrl.controllers.value.ActorPrior`).
        prior_samples: how many of the ``num_samples`` candidates the prior proposes.

    The defaults are :class:`~tdm_mbrl.controllers.optim.MPPISettings`' and, for the
    objective, :class:`~tdm_mbrl.controllers.policy.ObjectiveSettings`' (declared there
    only); ``make_planner(settings, env)`` plans with an ``MPPISettings`` instance.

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

    def __init__(
        self,
        env: ModelBasedEnv,
        *,
        horizon: int = _D.horizon,
        num_samples: int = _D.num_samples,
        temperature: float = _D.temperature,
        noise_sigma: float | Sequence[float] | Tensor | None = _D.noise_sigma,
        iterations: int = _D.iterations,
        momentum: float = _D.momentum,
        seed: int = _D.seed,
        gamma: float = _O.gamma,
        value: Value | None = None,
        prior: Prior | None = None,
        prior_samples: int = _O.prior_samples,
    ) -> None:
        settings = settings_kwargs(MPPISettings, locals())
        super().__init__(
            env,
            MPPIOptimizer.for_task(env.task, device=env.device, **settings),
            gamma=gamma,
            value=value,
            prior=prior,
            prior_samples=prior_samples,
        )
