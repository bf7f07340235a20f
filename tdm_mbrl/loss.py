"""Teacher-forced next-state loss, usable as a TorchRL ``LossModule`` in any training loop."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.objectives import LossModule

from tdm_mbrl.dynamics import DynamicsModel


def _masked_mean(err: Tensor, mask: Tensor | None) -> Tensor:
    err = err.mean(-1)  # (B, T)
    if mask is None:
        return err.mean()
    mask = mask.to(err.dtype)
    return (err * mask).sum() / mask.sum().clamp_min(1.0)


#: Elementwise losses on normalized deltas: the paper compares MSE with smooth L1 (its Fig. 5).
LOSS_FUNCTIONS = ("mse", "smooth_l1")


def check_loss(loss: str) -> None:
    """Raise ValueError naming the known losses unless ``loss`` is one of them."""
    if loss not in LOSS_FUNCTIONS:
        raise ValueError(f"unknown loss {loss!r}; known: {', '.join(LOSS_FUNCTIONS)}")


def _elementwise(pred: Tensor, target: Tensor, loss: str) -> Tensor:
    check_loss(loss)
    if loss == "smooth_l1":
        return torch.nn.functional.smooth_l1_loss(pred, target, reduction="none", beta=1.0)
    return (pred - target) ** 2


def world_model_loss(
    model: DynamicsModel, td: TensorDictBase, kstep: int = 0, loss: str = "mse"
) -> TensorDict:
    """Losses over windows ``td`` of shape ``[B, T]`` (``T <= model.context_length``).

    ``loss_world_model`` is the MSE (or, with ``loss="smooth_l1"``, the smooth L1 loss with
    beta 1) between the predicted and the true normalized delta ``x_{t+1} - x_t`` at every
    step: the output at step t is scored against x_{t+1}, never x_t.
    With ``kstep > 0``, ``loss_kstep`` is the normalized-state MSE of a ``kstep``-step
    open-loop rollout over the last ``kstep`` steps of each window, fed the true actions.
    """
    obs, action, nxt = td["observation"], td["action"], td["next", "observation"]
    mask = td.get("mask", None)
    if obs.dim() != 3:
        raise ValueError(f"expected windows [B, T, O], got observation of shape {tuple(obs.shape)}")
    norm = model.normalizer
    pred = model.predict_delta(obs, action, mask)  # (B, T, O)
    target = norm.norm_delta(nxt - obs)
    out = {"loss_world_model": _masked_mean(_elementwise(pred, target, loss), mask)}
    if kstep > 0:
        t = obs.shape[1]
        if kstep >= t:
            raise ValueError(f"kstep={kstep} must be shorter than the window ({t} steps)")
        start = t - kstep
        cur = obs[:, start]
        seq = obs[:, : start + 1]
        loss = obs.new_zeros(())
        for j in range(kstep):
            i = start + j
            m = None if mask is None else mask[:, : i + 1]
            cur = model.predict_next(seq, action[:, : i + 1], m)[:, -1]  # (B, O) predicted x_{i+1}
            err = (norm.norm_obs(cur) - norm.norm_obs(nxt[:, i])) ** 2
            loss = loss + _masked_mean(err[:, None], None if mask is None else mask[:, i : i + 1])
            seq = torch.cat([seq, cur[:, None]], dim=1)
        out["loss_kstep"] = loss / kstep
    return TensorDict(out, batch_size=[])


class WorldModelLoss(LossModule):
    """TorchRL loss module for a :class:`~tdm_mbrl.dynamics.DynamicsModel` with ``predict_delta``.

    Accepts windows ``[B, T]`` directly, or the flat ``[B * slice_len]`` batches that a TorchRL
    ``ReplayBuffer`` with a ``SliceSampler(slice_len=...)`` returns.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tdm_mbrl.world_model import TransformerWorldModel, WorldModelConfig
        >>> model = TransformerWorldModel(WorldModelConfig(obs_dim=3, action_dim=1, n_layer=1))
        >>> loss_fn = WorldModelLoss(model, slice_len=8)
        >>> batch = TensorDict({"observation": torch.randn(32, 3), "action": torch.randn(32, 1),
        ...                     ("next", "observation"): torch.randn(32, 3)}, batch_size=[32])
        >>> loss_fn(batch)["loss_world_model"].shape
        torch.Size([])
    """

    def __init__(
        self,
        world_model: DynamicsModel,
        slice_len: int | None = None,
        kstep: int = 0,
        loss: str = "mse",
    ) -> None:
        super().__init__()
        check_loss(loss)
        self.loss = loss
        self.world_model = world_model
        self.slice_len = slice_len
        self.kstep = kstep
        self.in_keys = ["observation", "action", ("next", "observation")]
        self.out_keys = ["loss_world_model"] + (["loss_kstep"] if kstep else [])

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        td = tensordict
        if td.batch_dims == 1:
            if self.slice_len is None:
                raise ValueError("a flat batch needs slice_len to be cut into windows [B, T]")
            if td.batch_size[0] % self.slice_len:
                raise ValueError(
                    f"batch of {td.batch_size[0]} steps is not a multiple of slice_len={self.slice_len}"
                )
            td = td.reshape(-1, self.slice_len)
        return world_model_loss(self.world_model, td, self.kstep, self.loss)
