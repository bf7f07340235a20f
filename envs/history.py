"""Real history on a real TorchRL env: the context entries of :class:`ModelBasedEnv`, kept
by a ``Transform`` on any env with ``"observation"`` and ``"action"`` (e.g. ``GymEnv``).

With it, every state of the real env carries the last ``context_length - 1`` real
(observation, action) pairs in the keys :class:`~tdm_mbrl.envs.ModelBasedEnv` reads, so a
stateless TorchRL planner (``MPPIPlanner``, ``CEMPlanner``) or policy that plans through the
model-based env starts every imagined rollout from the true context, not from the current
observation alone.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.data import Binary, Composite, Unbounded
from torchrl.envs.transforms import Transform

from tdm_mbrl.envs.model_based import HISTORY_KEYS

__all__ = ["HistoryTransform"]


class HistoryTransform(Transform):
    """Keeps ``history_observation (L-1, O)``, ``history_action (L-1, A)`` and
    ``history_mask (L-1,)`` on a TorchRL env, in :class:`ModelBasedEnv`'s convention.

    After a reset the history is all padding (mask False); each step pushes the pair
    ``(x_t, u_t)`` it took as the newest entry of the next state's history. A partial reset
    (TorchRL's ``"_reset"`` entry, e.g. in a batched or auto-resetting env) clears only the
    envs it resets. Actions are kept as float (a one-hot for a discrete action space).

    Args:
        context_length: ``L``, the model-based env's ``context_length``: L - 1 entries kept.
        observation_key, action_key: the env's keys.

    Example:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), HistoryTransform(context_length=4))
        >>> td = env.rollout(5)
        >>> td["history_observation"].shape, td["history_mask"][-1].tolist()
        (torch.Size([5, 3, 3]), [True, True, True])
        >>> bool((td["history_observation"][-1, -1] == td["observation"][-2]).all())
        True
    """

    def __init__(
        self,
        context_length: int,
        observation_key: NestedKey = "observation",
        action_key: NestedKey = "action",
    ) -> None:
        if context_length < 2:
            raise ValueError(
                f"context_length must be >= 2 (one history entry), got {context_length}"
            )
        super().__init__(in_keys=[observation_key, action_key], out_keys=list(HISTORY_KEYS))
        self.context_length = int(context_length)
        self.observation_key, self.action_key = observation_key, action_key

    @property
    def _k(self) -> int:
        return self.context_length - 1

    def _dims(self) -> tuple[int, int]:
        parent = self.parent
        if parent is None:
            raise ValueError("HistoryTransform must be appended to an env to know its dimensions")
        obs = parent.full_observation_spec[self.observation_key]
        act = parent.full_action_spec[self.action_key]
        return obs.shape[-1], act.shape[-1]

    def _fresh(self, batch: torch.Size, device: torch.device | None) -> tuple[Tensor, ...]:
        o, a = self._dims()
        return (
            torch.zeros(*batch, self._k, o, device=device),
            torch.zeros(*batch, self._k, a, device=device),
            torch.zeros(*batch, self._k, dtype=torch.bool, device=device),
        )

    def _reset(
        self, tensordict: TensorDictBase | None, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        batch = tensordict_reset.batch_size
        fresh = self._fresh(batch, tensordict_reset.device)
        reset = None if tensordict is None else tensordict.get("_reset", None)
        old = None if tensordict is None else [tensordict.get(k, None) for k in HISTORY_KEYS]
        for key, new, prev in zip(HISTORY_KEYS, fresh, old or [None] * 3, strict=True):
            if reset is not None and prev is not None:
                keep = ~reset.reshape(*batch, *([1] * (new.dim() - len(batch))))
                new = torch.where(keep, prev, new)  # only the envs being reset start afresh
            tensordict_reset.set(key, new)
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(self.observation_key)  # (*B, O)
        action = tensordict.get(self.action_key).to(obs.dtype)  # (*B, A)
        hist_obs, hist_act, mask = (tensordict.get(k) for k in HISTORY_KEYS)
        real = torch.ones_like(mask[..., :1])
        next_tensordict.set(
            "history_observation", torch.cat([hist_obs[..., 1:, :], obs[..., None, :]], -2)
        )
        next_tensordict.set(
            "history_action", torch.cat([hist_act[..., 1:, :], action[..., None, :]], -2)
        )
        next_tensordict.set("history_mask", torch.cat([mask[..., 1:], real], -1))
        return next_tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        o, a = self._dims()
        batch, k = observation_spec.shape, self._k
        device = observation_spec.device
        observation_spec["history_observation"] = Unbounded((*batch, k, o), device=device)
        observation_spec["history_action"] = Unbounded((*batch, k, a), device=device)
        observation_spec["history_mask"] = Binary(
            n=k, shape=(*batch, k), device=device, dtype=torch.bool
        )
        return observation_spec

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict  # entries come from reset and step only
