"""Exact discrete Pendulum-v1 dynamics, written once for torch and for CasADi.

:func:`pendulum_step` takes the math functions it needs as arguments, so the batched torch
model (:class:`PendulumDynamics`) and the CasADi MPC evaluate the very same equations as
``gymnasium.envs.classic_control.PendulumEnv.step``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from tdm_mbrl.dynamics import DynamicsModel


@dataclass(frozen=True)
class PendulumParams:
    """Pendulum-v1 constants (``gymnasium/envs/classic_control/pendulum.py``)."""

    g: float = 10.0
    m: float = 1.0
    l: float = 1.0  # noqa: E741 - the physics symbol
    dt: float = 0.05
    max_speed: float = 8.0
    max_torque: float = 2.0


def pendulum_step(
    th: Any,
    thdot: Any,
    u: Any,
    *,
    sin: Callable[[Any], Any],
    clip: Callable[[Any, float, float], Any],
    params: PendulumParams = PendulumParams(),
) -> tuple[Any, Any]:
    """One Pendulum-v1 step on the angle state; backend-agnostic (torch, numpy or CasADi)."""
    p = params
    u = clip(u, -p.max_torque, p.max_torque)
    newthdot = thdot + (3.0 * p.g / (2.0 * p.l) * sin(th) + 3.0 / (p.m * p.l**2) * u) * p.dt
    newthdot = clip(newthdot, -p.max_speed, p.max_speed)
    newth = th + newthdot * p.dt
    return newth, newthdot


def angle_normalize(x: Any) -> Any:
    """Wrap to [-pi, pi), as Gymnasium does (torch or numpy)."""
    return ((x + math.pi) % (2 * math.pi)) - math.pi


def pendulum_cost(th: Any, thdot: Any, u: Any, params: PendulumParams = PendulumParams()) -> Any:
    """Gymnasium's Pendulum-v1 cost (the negative reward), with u already clipped."""
    return angle_normalize(th) ** 2 + 0.1 * thdot**2 + 0.001 * u**2


class PendulumDynamics(DynamicsModel):
    """Exact Pendulum-v1 dynamics on observations ``[cos th, sin th, thdot]``, batched torch.

    A Markov model (``context_length == 1``) that follows the :class:`DynamicsModel` protocol,
    so ``ModelBasedEnv`` wraps it exactly as it wraps a learned model.

    Example:
        >>> import torch
        >>> f = PendulumDynamics()
        >>> obs = torch.tensor([[[1.0, 0.0, 0.0]]])  # upright, at rest: (B, T, O)
        >>> f.predict_next(obs, torch.zeros(1, 1, 1)).shape
        torch.Size([1, 1, 3])
    """

    def __init__(self, params: PendulumParams = PendulumParams()) -> None:
        super().__init__()
        self.params = params
        self.obs_dim, self.action_dim, self.context_length = 3, 1, 1

    def predict_next(self, obs: Tensor, action: Tensor, mask: Tensor | None = None) -> Tensor:
        self.check_inputs(obs, action)
        th = torch.atan2(obs[..., 1], obs[..., 0])
        newth, newthdot = pendulum_step(
            th, obs[..., 2], action[..., 0], sin=torch.sin, clip=torch.clamp, params=self.params
        )
        return torch.stack([torch.cos(newth), torch.sin(newth), newthdot], dim=-1)
