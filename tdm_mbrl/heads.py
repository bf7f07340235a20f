"""Learned reward and termination: small heads on a transition ``(x_t, u_t, x_{t+1})``.

Gymnasium's rewards and terminations are functions of one transition (Pendulum's reward of
x_t and u_t, HalfCheetah's of the change in x, Hopper's termination of x_{t+1}), which is also
what a :class:`~tdm_mbrl.envs.Task`'s ``reward_fn`` and ``termination_fn`` take. Heads on the
transition therefore score an imagined trajectory exactly where a task would: after the
dynamics model predicted it, whichever path predicted it (the transformer's KV cache, the
generic re-encoding, an ensemble). They are trained teacher-forced on real transitions by
:class:`~tdm_mbrl.loss.WorldModelLoss`, beside the next-state loss.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from tdm_mbrl.normalizer import Normalizer

#: Store keys the heads are trained on.
REWARD_KEY = ("next", "reward")
TERMINATED_KEY = ("next", "terminated")


class TransitionHeads(nn.Module):
    """An MLP from a normalized transition to the reward and the termination logit.

    Inputs are ``norm_input(x_t)`` (invariant dims hidden, as the model reads them),
    ``norm_act(u_t)`` and ``norm_delta(x_{t+1} - x_t)`` under the dynamics model's :class:`~tdm_mbrl.normalizer.Normalizer` (the delta carries velocity
    terms such as HalfCheetah's ``(x' - x) / dt`` at full precision). The reward is predicted
    standardized by its own mean and std (buffers, fitted by :meth:`fit_reward`); termination
    is a logit, True where it is positive.

    Example:
        >>> import torch
        >>> heads = TransitionHeads(3, 1, reward=True, termination=True)
        >>> norm = Normalizer(3, 1)
        >>> x, u = torch.randn(5, 7, 3), torch.randn(5, 7, 1)
        >>> heads.reward(x, u, x, norm).shape, heads.terminated(x, u, x, norm).dtype
        (torch.Size([5, 7]), torch.bool)
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        reward: bool = True,
        termination: bool = False,
        hidden: int = 128,
        layers: int = 2,
    ) -> None:
        super().__init__()
        if not (reward or termination):
            raise ValueError("TransitionHeads needs reward=True or termination=True")
        self.has_reward, self.has_termination = bool(reward), bool(termination)
        dims = [2 * obs_dim + action_dim] + [hidden] * layers
        body: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:], strict=True):
            body += [nn.Linear(a, b), nn.SiLU()]
        self.body = nn.Sequential(*body)
        self.out = nn.Linear(hidden, int(reward) + int(termination))
        self.register_buffer("reward_mean", torch.zeros(1))
        self.register_buffer("reward_std", torch.ones(1))

    def forward(
        self, obs: Tensor, action: Tensor, next_obs: Tensor, norm: Normalizer
    ) -> tuple[Tensor | None, Tensor | None]:
        """Standardized reward and termination logit, ``(..., 1)`` each (``None`` if absent)."""
        x = torch.cat(
            [norm.norm_input(obs), norm.norm_act(action), norm.norm_delta(next_obs - obs)], dim=-1
        )  # (..., 2O + A)
        y = self.out(self.body(x))  # (..., 1 or 2)
        reward = y[..., :1] if self.has_reward else None
        term = y[..., -1:] if self.has_termination else None
        return reward, term

    def norm_reward(self, r: Tensor) -> Tensor:
        return (r - self.reward_mean) / self.reward_std

    def reward(self, obs: Tensor, action: Tensor, next_obs: Tensor, norm: Normalizer) -> Tensor:
        """The predicted reward ``(...,)``."""
        if not self.has_reward:
            raise ValueError("these heads have no reward head (reward=False)")
        r, _ = self(obs, action, next_obs, norm)
        return (r * self.reward_std + self.reward_mean).squeeze(-1)

    def terminated(self, obs: Tensor, action: Tensor, next_obs: Tensor, norm: Normalizer) -> Tensor:
        """Whether x_{t+1} is predicted terminal, bool ``(...,)``."""
        if not self.has_termination:
            raise ValueError("these heads have no termination head (termination=False)")
        _, logit = self(obs, action, next_obs, norm)
        return (logit > 0).squeeze(-1)

    @torch.no_grad()
    def fit_reward(self, store) -> None:
        """Set the reward statistics from the ``("next", "reward")`` of ``store`` (an
        :class:`~tdm_mbrl.data.EpisodeStore` or a view, e.g. the training split)."""
        r = store._steps(store._rows(), (REWARD_KEY,)).get(REWARD_KEY).double()
        if r.numel() == 0:
            raise ValueError("cannot fit the reward statistics on an empty dataset")
        if not bool(torch.isfinite(r).all()):
            raise ValueError("cannot fit the reward statistics: rewards contain NaN or inf")
        self.reward_mean.copy_(r.mean().reshape(1))
        self.reward_std.copy_(r.std(unbiased=False).clamp_min(1e-6).reshape(1))


__all__ = ["REWARD_KEY", "TERMINATED_KEY", "TransitionHeads"]
