"""A learned value and a policy prior for the planners, from a TorchRL SAC agent.

The planners (:class:`~tdm_mbrl.controllers.MPPI`, :class:`~tdm_mbrl.controllers.CEM`) take
a value ``V((..., O)) -> (...)`` and a prior ``prior(observation, noise) -> action`` as plain
callables (see :class:`~tdm_mbrl.controllers.policy.PlanningPolicy`); this module builds both
from the agent :func:`~tdm_mbrl.controllers.mbpo.make_sac` makes:

- :class:`ActorPrior`: the actor's action, deterministic on zero noise, a draw of its
  tanh-Gaussian on standard normal noise (the reparameterisation SAC trains with).
- :class:`SACValue`: ``V(x) = Q(x, mu(x))`` with ``mu`` the actor's deterministic action,
  reduced over the critics by their minimum (default) or their mean.

Which critic: TD-MPC2 plans with the mean of 2 of its 5 Q functions drawn at random (its
``return_type='avg'``; the minimum of 2 random ones is its TD target), LOOP with its first
critic ``Q1`` alone. Here the default is the minimum of SAC's two critics: that is the critic
SAC's actor ascends and its TD target uses, so the value and the prior agree, and the
planner, which searches for the end state ``x_H`` of highest value, is kept from exploiting
one critic's overestimate where the critics disagree (states the agent has not learned
yet). ``reduce="mean"`` is TD-MPC2's choice (with two critics, both of them), less
pessimistic. Either is deterministic, so planning stays seeded.

SAC's critics are soft: they include the entropy bonus of the steps after the first. The
planner's ``gamma`` should be the agent's discount, so that ``gamma^H V(x_H)`` is in the
units of the imagined rewards.
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDict
from torch import Tensor

__all__ = ["ActorPrior", "SACValue"]

REDUCTIONS = ("min", "mean")


class ActorPrior:
    """A TorchRL stochastic actor as a planner's policy prior: ``(observation (..., O),
    noise (..., A) | None) -> action (..., A)``.

    The action is the actor's Gaussian pushed through its distribution's transforms (the
    tanh and the affine map into the bounds of :class:`~torchrl.modules.TanhNormal`) at
    ``loc + scale * noise``: on zero noise (or None) the actor's deterministic action, which
    equals its ``ExplorationType.DETERMINISTIC`` output; on standard normal noise a draw of its
    policy, decided by the caller's noise alone (so the planner seeds it). Works for
    distributions with a ``base_dist`` of mean ``loc`` and std ``scale`` and ``transforms``
    (TanhNormal) and for plain Normals.

    Args:
        actor: a TorchRL ``ProbabilisticActor`` reading ``"observation"`` (e.g. from
            :func:`~tdm_mbrl.controllers.mbpo.make_sac`). Used as it is: training the actor
            changes the prior.

    Example:
        >>> from tdm_mbrl.controllers.mbpo import make_sac
        >>> actor, _, _ = make_sac("Pendulum-v1", hidden=16)
        >>> prior = ActorPrior(actor)
        >>> obs = torch.zeros(5, 3)
        >>> a = prior(obs, torch.randn(5, 1))
        >>> a.shape, bool((a.abs() <= 2.0).all())
        (torch.Size([5, 1]), True)
        >>> torch.equal(prior(obs), prior(obs, torch.zeros(5, 1)))
        True
    """

    def __init__(self, actor: Any) -> None:
        if not hasattr(actor, "get_dist"):
            raise ValueError(
                f"ActorPrior needs a TorchRL ProbabilisticActor (with get_dist), got "
                f"{type(actor).__name__}"
            )
        self.actor = actor
        self.obs_key = actor.in_keys[0]

    @torch.no_grad()
    def __call__(self, observation: Tensor, noise: Tensor | None = None) -> Tensor:
        lead, o = observation.shape[:-1], observation.shape[-1]
        rows = observation.reshape(-1, o)
        dist = self.actor.get_dist(TensorDict({self.obs_key: rows}, [rows.shape[0]]))
        base = getattr(dist, "base_dist", dist)
        if not (hasattr(base, "mean") and hasattr(base, "stddev")):
            raise ValueError(f"ActorPrior cannot reparameterise a {type(dist).__name__}")
        x = base.mean
        if noise is not None:
            x = x + base.stddev * noise.reshape(x.shape).to(x)
        for transform in getattr(dist, "transforms", ()):
            x = transform(x)
        return x.reshape(*lead, x.shape[-1])


class SACValue:
    """``V(x) = reduce_i Q_i(x, mu(x))`` from a TorchRL :class:`~torchrl.objectives.SACLoss`:
    the critics it trains at the actor's deterministic action, as a planner's value
    ``((..., O)) -> (...)``.

    The critics' weights are the loss's own (``loss.qvalue_network_params``, which SAC
    trains; the ``qvalue`` module :func:`~tdm_mbrl.controllers.mbpo.make_sac` returns is only
    their template), read at every call, so the value follows training. See the module
    docstring for why the minimum is the default.

    Args:
        loss: the agent's ``SACLoss`` (its actor and its critics).
        reduce: ``"min"`` (default) or ``"mean"`` over the critics.

    Example:
        >>> from tdm_mbrl.controllers.mbpo import make_sac
        >>> _, _, loss = make_sac("Pendulum-v1", hidden=16)
        >>> value = SACValue(loss)
        >>> value(torch.zeros(4, 7, 3)).shape
        torch.Size([4, 7])
        >>> bool((value(torch.zeros(2, 3)) <= SACValue(loss, "mean")(torch.zeros(2, 3))).all())
        True
    """

    def __init__(self, loss: Any, reduce: str = "min") -> None:
        if reduce not in REDUCTIONS:
            raise ValueError(f"reduce must be one of {', '.join(REDUCTIONS)}, got {reduce!r}")
        for name in ("actor_network", "qvalue_network", "qvalue_network_params"):
            if not hasattr(loss, name):
                raise ValueError(f"SACValue needs a TorchRL SACLoss, got {type(loss).__name__}")
        self.loss, self.reduce = loss, reduce
        self.prior = ActorPrior(loss.actor_network)
        self.obs_key = self.prior.obs_key
        self.action_key = loss.tensor_keys.action
        self.value_key = loss.tensor_keys.state_action_value

    @torch.no_grad()
    def __call__(self, observation: Tensor) -> Tensor:
        loss = self.loss
        lead, o = observation.shape[:-1], observation.shape[-1]
        rows = observation.reshape(-1, o)
        # The actor's weights as SACLoss holds them (the actor itself for make_sac's agent).
        with loss.actor_network_params.to_module(loss.actor_network):
            action = self.prior(rows)
        td = TensorDict({self.obs_key: rows, self.action_key: action}, [rows.shape[0]])
        params = loss.qvalue_network_params
        qs = []
        for i in range(params.batch_size[0]):  # two critics: a loop costs nothing here
            with params[i].to_module(loss.qvalue_network):
                qs.append(loss.qvalue_network(td.clone()).get(self.value_key)[..., 0])
        q = torch.stack(qs)  # (Q, R)
        v = q.min(dim=0).values if self.reduce == "min" else q.mean(dim=0)
        return v.reshape(lead)
