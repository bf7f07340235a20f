"""Teacher-forced next-state loss as a TorchRL ``LossModule``, usable in any training loop."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.objectives import LossModule

from tdm_mbrl.data import MASK_KEY
from tdm_mbrl.dynamics import DynamicsModel

#: Losses on normalized deltas: the paper compares MSE with smooth L1 (its Fig. 5);
#: "gaussian_nll" is PETS's likelihood, for models that predict a variance too.
LOSS_FUNCTIONS = ("mse", "smooth_l1", "gaussian_nll")
REDUCTIONS = ("mean", "sum", "none")


def check_loss(loss: str) -> None:
    """Raise ValueError naming the known losses unless ``loss`` is one of them."""
    if loss not in LOSS_FUNCTIONS:
        raise ValueError(f"unknown loss {loss!r}; known: {', '.join(LOSS_FUNCTIONS)}")


def _elementwise(pred: Tensor, target: Tensor, loss: str) -> Tensor:
    if loss == "smooth_l1":
        return torch.nn.functional.smooth_l1_loss(pred, target, reduction="none", beta=1.0)
    return (pred - target) ** 2


def _reduce(err: Tensor, mask: Tensor | None, reduction: str) -> Tensor:
    """``err (B, T, D)`` -> per-step ``(B, T)`` losses (padding zeroed), reduced."""
    per_step = err.mean(-1)  # (B, T)
    if mask is not None:
        per_step = per_step * mask.to(per_step.dtype)
    if reduction == "none":
        return per_step
    if reduction == "sum":
        return per_step.sum()
    count = per_step.new_tensor(per_step.numel()) if mask is None else mask.sum()
    return per_step.sum() / count.to(per_step.dtype).clamp_min(1.0)


def _reduce_members(
    err: Tensor, mask: Tensor | None, reduction: str, weight: Tensor | None
) -> Tensor:
    """An ensemble's ``err (E, B, T, D)``, member ``e``'s in row ``e``: per-step ``(E, B, T)``
    losses (padding zeroed, times ``weight (B, T, E)`` when given), or the sum over members of
    each member's own mean over its weighted steps, so that member ``e``'s gradient is the one
    of its own loss."""
    per_step = err.mean(-1)  # (E, B, T)
    w = per_step.new_ones(()) if mask is None else mask.to(per_step.dtype)  # (B, T)
    if weight is not None:
        w = w * weight.movedim(-1, 0).to(per_step.dtype)  # (E, B, T)
    w = w.expand_as(per_step)
    per_step = per_step * w
    if reduction == "none":
        return per_step
    if reduction == "sum":
        return per_step.sum()
    count = w.sum((1, 2))  # (E,): a member with no weighted step in the batch scores 0
    return (per_step.sum((1, 2)) / torch.where(count > 0, count, 1.0)).sum()


class WorldModelLoss(LossModule):
    """TorchRL loss module for a :class:`~tdm_mbrl.dynamics.DynamicsModel` with ``predict_delta``.

    ``loss_world_model`` is the MSE (or, with ``loss="smooth_l1"``, the smooth L1 loss with
    beta 1) between the predicted and the true normalized delta ``x_{t+1} - x_t`` at every
    step: the output at step t is scored against x_{t+1}, never x_t. With
    ``loss="gaussian_nll"`` (a model with ``predict_delta_dist``, such as PETS's
    :class:`~tdm_mbrl.baselines.GaussianMLPDynamics`) it is the Gaussian negative
    log-likelihood of the true delta, without its constant, and ``loss_var_bounds`` is the
    model's penalty on its log-variance bounds. With ``kstep > 0``,
    ``loss_kstep`` is ``kstep_weight`` times the normalized-state MSE of a ``kstep``-step
    open-loop rollout over the last ``kstep`` steps of each window, fed the true actions. As in
    every TorchRL loss, the training objective is the sum of the ``loss_*`` entries.

    The k-step rollout runs the model's ``open_loop`` (the transformer's
    :meth:`~tdm_mbrl.world_model.TransformerWorldModel.open_loop`): the window's real prefix is
    encoded once and each further rolled step decodes one token (two, interleaved) on a KV
    cache with gradients, about one extra forward pass of the window in all. A model without
    ``open_loop`` (the MLP baselines) rolls with the re-encoding reference,
    :meth:`DynamicsModel._imagine <tdm_mbrl.dynamics.DynamicsModel._imagine>`, with gradients.

    An ensemble (:class:`~tdm_mbrl.baselines.MLPEnsemble`, whose predictions carry a leading
    member dimension ``(E, B, T, O)``) is scored member by member: ``loss_world_model`` is the
    sum over members of each member's mean loss, so each member gets the gradient of its own
    loss. The optional entry ``member_weight`` ``[B, T, E]`` weighs each step in each member's
    mean (a bootstrap resample's episode counts; see ``MLPEnsemble.fit``); a single model is
    one member, weighed by ``[B, T, 1]`` (a member of ``TransformerEnsemble.fit``).

    A model with learned heads (``WorldModelConfig(reward=True, termination=True)``, see
    :mod:`tdm_mbrl.heads`) also gets ``loss_reward``, the MSE of the standardized reward
    ``("next", "reward")``, and ``loss_termination``, the binary cross-entropy of
    ``("next", "terminated")``, both on the true transitions of the window.

    Takes windows ``[B, T]`` directly, or the flat ``[B * slice_len]`` batches that a TorchRL
    ``ReplayBuffer`` with a ``SliceSampler(slice_len=...)`` returns. Steps whose mask entry
    (:data:`~tdm_mbrl.data.MASK_KEY` by default, TorchRL's ``("collector", "mask")``) is False
    do not count. Keys are set with :meth:`set_keys`, as in any TorchRL loss.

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

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys (see :meth:`set_keys`)."""

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        next_observation: NestedKey = ("next", "observation")
        reward: NestedKey = ("next", "reward")
        terminated: NestedKey = ("next", "terminated")
        mask: NestedKey = MASK_KEY
        member_weight: NestedKey = "member_weight"  # [B, T, E]; [B, T, 1] for a single model

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        world_model: DynamicsModel,
        slice_len: int | None = None,
        kstep: int = 0,
        kstep_weight: float = 1.0,
        loss: str = "mse",
        reduction: str = "mean",
    ) -> None:
        super().__init__()
        check_loss(loss)
        if reduction not in REDUCTIONS:
            raise ValueError(f"unknown reduction {reduction!r}; known: {', '.join(REDUCTIONS)}")
        if kstep < 0:
            raise ValueError(f"kstep must be >= 0, got {kstep}")
        if kstep and reduction == "none":
            raise ValueError("reduction='none' gives per-step losses; use kstep=0 with it")
        if loss == "gaussian_nll" and not hasattr(world_model, "predict_delta_dist"):
            raise ValueError(
                f"loss='gaussian_nll' needs a model that predicts a variance "
                f"(predict_delta_dist); {type(world_model).__name__} does not"
            )
        self.world_model = world_model
        self.slice_len = slice_len
        self.kstep = int(kstep)
        self.kstep_weight = float(kstep_weight)
        self.loss = loss
        self.reduction = reduction

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass  # no value estimator: the keys are read straight from tensor_keys

    @property
    def in_keys(self) -> list[NestedKey]:
        k, heads = self.tensor_keys, self.world_model.heads
        keys = [k.observation, k.action, k.next_observation, k.mask]
        if heads is not None and heads.has_reward:
            keys.append(k.reward)
        if heads is not None and heads.has_termination:
            keys.append(k.terminated)
        return keys

    @property
    def out_keys(self) -> list[str]:
        heads = self.world_model.heads
        out = ["loss_world_model"] + (["loss_kstep"] if self.kstep else [])
        if self.loss == "gaussian_nll":
            out.append("loss_var_bounds")
        if heads is not None and heads.has_reward:
            out.append("loss_reward")
        if heads is not None and heads.has_termination:
            out.append("loss_termination")
        return out

    def _windows(self, td: TensorDictBase) -> TensorDictBase:
        if td.batch_dims == 1:
            if self.slice_len is None:
                raise ValueError("a flat batch needs slice_len to be cut into windows [B, T]")
            if td.batch_size[0] % self.slice_len:
                raise ValueError(
                    f"batch of {td.batch_size[0]} steps is not a multiple of "
                    f"slice_len={self.slice_len}"
                )
            td = td.reshape(-1, self.slice_len)
        if td.batch_dims != 2:
            raise ValueError(f"expected windows [B, T] or flat steps [S], got {td.batch_size}")
        return td

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        td = self._windows(tensordict)
        keys = self.tensor_keys
        obs, action = td.get(keys.observation), td.get(keys.action)
        nxt = td.get(keys.next_observation)
        mask = td.get(keys.mask, None)
        if mask is not None:
            mask = mask.reshape(td.batch_size).bool()
        model, norm = self.world_model, self.world_model.normalizer
        target = norm.norm_delta(nxt - obs)
        weight = td.get(keys.member_weight, None)

        def reduce(err: Tensor) -> Tensor:
            if err.dim() == target.dim() + 1:  # an ensemble's (E, B, T, O)
                return _reduce_members(err, mask, self.reduction, weight)
            if weight is None:
                return _reduce(err, mask, self.reduction)
            if weight.shape[-1] != 1:
                raise ValueError(
                    f"{keys.member_weight!r} of {weight.shape[-1]} members for a single model; "
                    "it takes [B, T, 1]"
                )
            per_step = _reduce_members(err[None], mask, self.reduction, weight)  # one member
            return per_step[0] if self.reduction == "none" else per_step

        if self.loss == "gaussian_nll":
            mean, logvar = model.predict_delta_dist(obs, action, mask)  # (B, T, O) each
            err = 0.5 * ((mean - target) ** 2 * torch.exp(-logvar) + logvar)
            out = {
                "loss_world_model": reduce(err),
                "loss_var_bounds": model.var_bounds_penalty(),
            }
        else:
            pred = model.predict_delta(obs, action, mask)  # (B, T, O)
            err = _elementwise(pred, target, self.loss)
            out = {"loss_world_model": reduce(err)}
        if self.kstep:
            out["loss_kstep"] = self.kstep_weight * self._kstep_loss(obs, action, nxt, mask)
        if model.heads is not None:
            out.update(self._head_losses(td, obs, action, nxt, mask))
        return TensorDict(out, batch_size=[])

    def _head_losses(
        self, td: TensorDictBase, obs: Tensor, action: Tensor, nxt: Tensor, mask: Tensor | None
    ) -> dict[str, Tensor]:
        """The reward and termination heads' losses on the window's true transitions."""
        keys, heads = self.tensor_keys, self.world_model.heads
        reward, logit = heads(obs, action, nxt, self.world_model.normalizer)  # (B, T, 1)
        out = {}
        for name, pred, key in (
            ("reward", reward, keys.reward),
            ("termination", logit, keys.terminated),
        ):
            if pred is None:
                continue
            target = td.get(key, None)
            if target is None:
                raise ValueError(f"the model has a {name} head but the batch has no {key!r} entry")
            target = target.reshape(pred.shape).to(pred.dtype)
            if name == "reward":
                err = (pred - heads.norm_reward(target)) ** 2
            else:
                err = torch.nn.functional.binary_cross_entropy_with_logits(
                    pred, target, reduction="none"
                )
            out[f"loss_{name}"] = _reduce(err, mask, self.reduction)
        return out

    def _kstep_loss(self, obs: Tensor, action: Tensor, nxt: Tensor, mask: Tensor | None) -> Tensor:
        t = obs.shape[1]
        if self.kstep >= t:
            raise ValueError(f"kstep={self.kstep} must be shorter than the window ({t} steps)")
        model, norm = self.world_model, self.world_model.normalizer
        start = t - self.kstep
        # Real history up to x_start, then the true actions from u_start.
        prefix = obs[:, : start + 1], action[:, :start]
        open_loop = getattr(model, "open_loop", None)
        if open_loop is not None:
            pred = open_loop(*prefix, action[:, start:], mask)  # (B, kstep, O)
        else:  # the re-encoding reference, with gradients
            b = obs.shape[0]
            real = obs.new_ones(b, start + 1, dtype=torch.bool) if mask is None else mask
            rolled = DynamicsModel._imagine(
                model, *prefix, action[:, None, start:], real[:, : start + 1]
            )
            pred = rolled[:, 0]  # (B, 1, kstep, O): one candidate per row
        err = (norm.norm_obs(pred) - norm.norm_obs(nxt[:, start:])) ** 2  # (B, kstep, O)
        total = obs.new_zeros(())
        # A row whose x_start is padding (an episode that begins inside the rolled steps) has
        # no real state to roll from: its rollout would chain from the padding, so it does
        # not count.
        rolls = None if mask is None else mask[:, start : start + 1]  # (B, 1)
        for j in range(self.kstep):  # each rolled step reduced over its own real rows
            i = start + j
            m = None if mask is None else mask[:, i : i + 1] & rolls
            total = total + _reduce(err[:, j : j + 1], m, self.reduction)
        return total / self.kstep
