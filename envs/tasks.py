"""Task descriptions: dimensions, bounds and the exact reward and termination of each gym env.

A :class:`Task` is everything a planner needs to know about an environment besides its
dynamics. The reward and termination functions are pure batched torch functions of
``(obs, action, next_obs)``, equal to Gymnasium's on recorded transitions, so imagined
trajectories are scored exactly as the real env would score them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

from tdm_mbrl.envs.pendulum import PendulumParams, pendulum_cost


@dataclass(frozen=True, eq=False)
class Task:
    """One environment: its gym id, dimensions, action bounds, reward and termination.

    Batched functions take tensors with any leading dimensions, ``(..., O)`` and ``(..., A)``,
    and return ``(...,)``. Discrete tasks (Acrobot) are seen by models and planners as a
    continuous action vector in ``[0, 1]^n`` (one-hot for real actions);
    :meth:`to_env_action` maps it to the gym action with an argmax.

    Example:
        >>> import torch
        >>> task = get_task("Pendulum-v1")
        >>> obs = torch.tensor([[1.0, 0.0, 0.0]])  # upright, at rest
        >>> task.reward_fn(obs, torch.zeros(1, 1), obs).abs()
        tensor([0.])
    """

    env_id: str
    obs_dim: int
    action_dim: int
    action_low: Tensor  # (A,)
    action_high: Tensor  # (A,)
    dt: float
    max_episode_steps: int
    discrete: bool = False
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    # Reward of every step after a termination inside an imagined horizon (an ended
    # episode earns nothing more).
    terminal_reward: float = 0.0

    def reward_fn(self, obs: Tensor, action: Tensor, next_obs: Tensor) -> Tensor:
        """Gymnasium's reward of the transition ``obs --action--> next_obs``, shape ``(...,)``."""
        raise NotImplementedError

    def termination_fn(self, obs: Tensor, action: Tensor, next_obs: Tensor) -> Tensor:
        """Whether ``next_obs`` ends the episode, bool ``(...,)``. Default: never."""
        return torch.zeros(next_obs.shape[:-1], dtype=torch.bool, device=next_obs.device)

    def make_env(self, **overrides: Any) -> gym.Env:
        """``gym.make`` with this task's keyword arguments (``overrides`` win)."""
        return gym.make(self.env_id, **{**self.env_kwargs, **overrides})

    def to_env_action(self, action: Any) -> Any:
        """Model-space action ``(..., A)`` to the gym action: argmax (discrete) or clip."""
        action = np.asarray(action, dtype=np.float32)
        if action.shape[-1:] != (self.action_dim,):
            raise ValueError(
                f"{self.env_id}: action has shape {action.shape}, expected (..., {self.action_dim})"
            )
        if self.discrete:
            index = np.argmax(action, axis=-1)
            return int(index) if index.ndim == 0 else index
        return np.clip(action, self.action_low.numpy(), self.action_high.numpy())

    def from_env_action(self, action: Any) -> np.ndarray:
        """Gym action to the model-space action, float32 ``(..., A)`` (one-hot if discrete)."""
        if self.discrete:
            index = np.asarray(action, dtype=np.int64)
            if index.size and (index.min() < 0 or index.max() >= self.action_dim):
                raise ValueError(f"{self.env_id}: action {action} outside 0..{self.action_dim - 1}")
            return np.eye(self.action_dim, dtype=np.float32)[index]
        action = np.asarray(action, dtype=np.float32)
        if action.shape[-1:] != (self.action_dim,):
            raise ValueError(
                f"{self.env_id}: action has shape {action.shape}, expected (..., {self.action_dim})"
            )
        return action


def _bounds(low: list[float], high: list[float]) -> dict[str, Tensor]:
    return {
        "action_low": torch.tensor(low, dtype=torch.float32),
        "action_high": torch.tensor(high, dtype=torch.float32),
    }


@dataclass(frozen=True, eq=False)
class PendulumTask(Task):
    """Pendulum-v1: obs ``[cos th, sin th, thdot]``, torque in ``[-2, 2]``, never terminates."""

    params: PendulumParams = PendulumParams()

    def reward_fn(self, obs: Tensor, action: Tensor, next_obs: Tensor) -> Tensor:
        # Gymnasium scores the state *before* the step and the clipped torque.
        th = torch.atan2(obs[..., 1], obs[..., 0])
        u = action[..., 0].clamp(-self.params.max_torque, self.params.max_torque)
        return -pendulum_cost(th, obs[..., 2], u, self.params)


@dataclass(frozen=True, eq=False)
class AcrobotTask(Task):
    """Acrobot-v1: obs ``[cos th1, sin th1, cos th2, sin th2, dth1, dth2]``, 3 torques.

    Reward -1 per step, 0 on the step that reaches the goal height
    ``-cos th1 - cos(th1 + th2) > 1``, which also terminates the episode.

    Gymnasium's reward is flat until the goal is reached, so a planner whose horizon falls
    short of the goal sees no difference between candidates. ``height_weight > 0`` adds
    ``height_weight * tip_height(next_obs)`` to every step's reward: a shaped planning
    objective. The closed-loop return is still scored by the real env with Gymnasium's reward.

    Example:
        >>> import dataclasses, torch
        >>> task = dataclasses.replace(get_task("Acrobot-v1"), height_weight=0.5)
        >>> hanging = torch.tensor([[1.0, 0.0, 1.0, 0.0, 0.0, 0.0]])
        >>> task.reward_fn(hanging, torch.zeros(1, 3), hanging)  # -1 + 0.5 * (-2)
        tensor([-2.])
    """

    goal_height: float = 1.0
    height_weight: float = 0.0

    @staticmethod
    def tip_height(obs: Tensor) -> Tensor:
        """Height of the free end, ``-cos th1 - cos(th1 + th2)`` in ``[-2, 2]``, ``(...,)``."""
        c1, s1, c2, s2 = (obs[..., i] for i in range(4))
        # cos(th1 + th2) expanded, so no angle has to be recovered from the observation.
        return -c1 - (c1 * c2 - s1 * s2)

    def termination_fn(self, obs: Tensor, action: Tensor, next_obs: Tensor) -> Tensor:
        return self.tip_height(next_obs) > self.goal_height

    def reward_fn(self, obs: Tensor, action: Tensor, next_obs: Tensor) -> Tensor:
        done = self.termination_fn(obs, action, next_obs)
        reward = torch.where(done, 0.0, -1.0).to(next_obs.dtype)
        if self.height_weight:
            reward = reward + self.height_weight * self.tip_height(next_obs)
        return reward


@dataclass(frozen=True, eq=False)
class HalfCheetahTask(Task):
    """HalfCheetah-v5 with the x position kept as ``obs[0]`` (18 dims), so the reward is exact.

    reward = forward_reward_weight * (x' - x) / dt - ctrl_cost_weight * sum(a^2).
    Gymnasium uses the action as given (MuJoCo clamps it internally), so the control cost
    here does not clip either. With float32 observations the velocity term carries the float32
    rounding of x (about 1e-7 * |x| / dt); use float64 observations where that matters.
    """

    forward_reward_weight: float = 1.0
    ctrl_cost_weight: float = 0.1

    def reward_fn(self, obs: Tensor, action: Tensor, next_obs: Tensor) -> Tensor:
        x_velocity = (next_obs[..., 0] - obs[..., 0]) / self.dt
        ctrl_cost = self.ctrl_cost_weight * action.to(next_obs.dtype).square().sum(-1)
        return self.forward_reward_weight * x_velocity - ctrl_cost


def _pendulum() -> Task:
    p = PendulumParams()
    return PendulumTask(
        env_id="Pendulum-v1",
        obs_dim=3,
        action_dim=1,
        **_bounds([-p.max_torque], [p.max_torque]),
        dt=p.dt,
        max_episode_steps=200,
        params=p,
    )


def _acrobot() -> Task:
    return AcrobotTask(
        env_id="Acrobot-v1",
        obs_dim=6,
        action_dim=3,
        **_bounds([0.0] * 3, [1.0] * 3),
        dt=0.2,
        max_episode_steps=500,
        discrete=True,
    )


def _half_cheetah() -> Task:
    return HalfCheetahTask(
        env_id="HalfCheetah-v5",
        obs_dim=18,
        action_dim=6,
        **_bounds([-1.0] * 6, [1.0] * 6),
        dt=0.05,  # frame_skip 5 x timestep 0.01
        max_episode_steps=1000,
        env_kwargs={"exclude_current_positions_from_observation": False},
    )


_TASKS = {"Pendulum-v1": _pendulum, "Acrobot-v1": _acrobot, "HalfCheetah-v5": _half_cheetah}
KNOWN_ENV_IDS: tuple[str, ...] = tuple(_TASKS)


def get_task(env_id: str) -> Task:
    """The :class:`Task` for a gym id; raises ``ValueError`` listing the known ids otherwise.

    Example:
        >>> get_task("Acrobot-v1").action_dim
        3
    """
    try:
        factory = _TASKS[env_id]
    except KeyError:
        raise ValueError(
            f"unknown env id {env_id!r}; known ids: {', '.join(KNOWN_ENV_IDS)}"
        ) from None
    return factory()


__all__ = [
    "KNOWN_ENV_IDS",
    "AcrobotTask",
    "HalfCheetahTask",
    "PendulumTask",
    "Task",
    "get_task",
]
