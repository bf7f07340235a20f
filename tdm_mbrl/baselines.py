"""Control models for open-loop evaluation: constant, zero-delta, and Markov MLP dynamics.

Every class follows the :class:`~tdm_mbrl.dynamics.DynamicsModel` protocol, so the evaluation,
``ModelBasedEnv`` and the planners treat them exactly like the transformer. :class:`MLPDynamics`
has the same trainable interface as the transformer (``predict_delta``, ``normalizer``,
``configure_optimizers``) and is trained by the same ``train_world_model`` loop.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import Tensor, nn

from tdm_mbrl.dynamics import DynamicsModel
from tdm_mbrl.normalizer import Normalizer


def _real_steps(td: TensorDictBase, key: Any = "observation") -> Tensor:
    """``(M, D)`` entries of ``td[key]`` on real (unpadded) steps."""
    x = td[key]
    x = x.reshape(-1, x.shape[-1])
    mask = td.get("mask", None)
    if mask is not None:
        x = x[mask.reshape(-1).bool()]
    return x


class ConstantModel(DynamicsModel):
    """Always predicts the same observation (the dataset mean): the "knows nothing" control.

    On Pendulum-v1 random-policy data it scores about 4.45 on the paper's per-trajectory MSE.

    Example:
        >>> import torch
        >>> m = ConstantModel(torch.tensor([0.0, 0.0, 1.0]), action_dim=1)
        >>> m.predict_next(torch.randn(2, 5, 3), torch.randn(2, 5, 1))[0, 0]
        tensor([0., 0., 1.])
    """

    def __init__(self, obs_mean: Tensor, action_dim: int = 1) -> None:
        super().__init__()
        obs_mean = torch.as_tensor(obs_mean, dtype=torch.float32)
        if obs_mean.ndim != 1:
            raise ValueError(f"obs_mean must be a vector (O,), got shape {tuple(obs_mean.shape)}")
        self.register_buffer("obs_mean", obs_mean.clone())
        self.obs_dim, self.action_dim, self.context_length = obs_mean.shape[0], action_dim, 1

    @classmethod
    def fit(cls, train_td: TensorDictBase) -> ConstantModel:
        """The mean observation over the real steps of a dataset ``[N, T]``."""
        obs = _real_steps(train_td)
        if obs.shape[0] == 0:
            raise ValueError("cannot fit a ConstantModel on an empty dataset")
        return cls(obs.double().mean(0).float(), action_dim=train_td["action"].shape[-1])

    def predict_next(self, obs: Tensor, action: Tensor, mask: Tensor | None = None) -> Tensor:
        self.check_inputs(obs, action)
        return self.obs_mean.to(obs.dtype).expand(obs.shape).clone()

    @torch.no_grad()
    def imagine(
        self, obs: Tensor, action: Tensor, actions: Tensor, mask: Tensor | None = None
    ) -> Tensor:
        self.check_inputs(obs, actions)
        n, h, _ = actions.shape
        return self.obs_mean.to(obs.dtype).expand(n, h, self.obs_dim).clone()  # (N, H, O)


class ZeroDeltaModel(DynamicsModel):
    """Persistence: ``x_{t+1} = x_t``. Any model worth having beats it at short horizons.

    Example:
        >>> import torch
        >>> m = ZeroDeltaModel(3, 1)
        >>> x = torch.randn(2, 5, 3)
        >>> bool((m.predict_next(x, torch.randn(2, 5, 1)) == x).all())
        True
    """

    def __init__(self, obs_dim: int, action_dim: int) -> None:
        super().__init__()
        self.obs_dim, self.action_dim, self.context_length = obs_dim, action_dim, 1

    def predict_next(self, obs: Tensor, action: Tensor, mask: Tensor | None = None) -> Tensor:
        self.check_inputs(obs, action)
        return obs.clone()

    @torch.no_grad()
    def imagine(
        self, obs: Tensor, action: Tensor, actions: Tensor, mask: Tensor | None = None
    ) -> Tensor:
        self.check_inputs(obs, actions)
        n, h, _ = actions.shape
        return obs[:, -1:].expand(n, h, self.obs_dim).clone()  # (N, H, O)


class MLPDynamics(DynamicsModel):
    """Markov one-step model: an MLP maps normalized ``(x_t, u_t)`` to the normalized delta.

    ``context_length == 1``: every step of a window is predicted independently, so training on
    the transformer's windows ``[B, L]`` shows it exactly the same transitions.

    Example:
        >>> import torch
        >>> m = MLPDynamics(3, 1, hidden=32, layers=2)
        >>> m.predict_next(torch.randn(4, 16, 3), torch.randn(4, 16, 1)).shape
        torch.Size([4, 16, 3])
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        hidden: int = 256,
        layers: int = 3,
        normalizer: Normalizer | None = None,
    ) -> None:
        super().__init__()
        if layers < 1:
            raise ValueError(f"layers must be >= 1, got {layers}")
        self.obs_dim, self.action_dim, self.context_length = obs_dim, action_dim, 1
        self.hidden, self.layers = hidden, layers
        # An identity normalizer keeps one code path when no statistics are given.
        self.normalizer = normalizer if normalizer is not None else Normalizer(obs_dim, action_dim)
        dims = [obs_dim + action_dim] + [hidden] * layers
        mods: list[nn.Module] = []
        for d_in, d_out in zip(dims[:-1], dims[1:], strict=True):
            mods += [nn.Linear(d_in, d_out), nn.SiLU()]
        mods.append(nn.Linear(dims[-1], obs_dim))
        self.net = nn.Sequential(*mods)

    def predict_delta(self, obs: Tensor, action: Tensor, mask: Tensor | None = None) -> Tensor:
        """``(B, T, O)`` normalized delta ``x_{t+1} - x_t`` for every step, independently."""
        self.check_inputs(obs, action)
        n = self.normalizer
        return self.net(torch.cat([n.norm_obs(obs), n.norm_act(action)], dim=-1))

    def predict_next(self, obs: Tensor, action: Tensor, mask: Tensor | None = None) -> Tensor:
        return obs + self.normalizer.denorm_delta(self.predict_delta(obs, action, mask))

    def config(self) -> dict[str, int]:
        return {
            "obs_dim": self.obs_dim,
            "action_dim": self.action_dim,
            "hidden": self.hidden,
            "layers": self.layers,
        }

    def save(self, path: str | Path, **extra: object) -> None:
        """Save config, weights (normalizer buffers included) and extra provenance to one file."""
        _save_checkpoint(self, path, extra)

    @classmethod
    def load(cls, path: str | Path, map_location: Any = None) -> MLPDynamics:
        return _load_checkpoint(cls, path, map_location)


class MLPEnsemble(DynamicsModel):
    """PETS-style ensemble of :class:`MLPDynamics`: predicts the mean of its members.

    Members are trained separately by :meth:`fit` (``train_world_model`` on a bootstrap
    resample of the trajectories, each with its own seed).

    Example:
        >>> import torch
        >>> ens = MLPEnsemble(members=3, obs_dim=3, action_dim=1, hidden=16, layers=1)
        >>> ens.predict_next(torch.randn(2, 4, 3), torch.randn(2, 4, 1)).shape
        torch.Size([2, 4, 3])
    """

    def __init__(
        self,
        members: int = 5,
        obs_dim: int = 3,
        action_dim: int = 1,
        hidden: int = 256,
        layers: int = 3,
        normalizer: Normalizer | None = None,
    ) -> None:
        super().__init__()
        if members < 1:
            raise ValueError(f"an ensemble needs at least one member, got {members}")
        self.obs_dim, self.action_dim, self.context_length = obs_dim, action_dim, 1
        self.hidden, self.layers = hidden, layers
        # Each member gets its own copy of the statistics, so it stays a standalone model.
        self.members = nn.ModuleList(
            [
                MLPDynamics(
                    obs_dim,
                    action_dim,
                    hidden,
                    layers,
                    normalizer=_copy_normalizer(normalizer) if normalizer is not None else None,
                )
                for _ in range(members)
            ]
        )

    def predict_next(self, obs: Tensor, action: Tensor, mask: Tensor | None = None) -> Tensor:
        self.check_inputs(obs, action)
        return torch.stack([m.predict_next(obs, action, mask) for m in self.members]).mean(0)

    def config(self) -> dict[str, int]:
        return {
            "members": len(self.members),
            "obs_dim": self.obs_dim,
            "action_dim": self.action_dim,
            "hidden": self.hidden,
            "layers": self.layers,
        }

    def save(self, path: str | Path, **extra: object) -> None:
        """Save config, every member's weights and normalizer, and extra provenance to one file."""
        _save_checkpoint(self, path, extra)

    @classmethod
    def load(cls, path: str | Path, map_location: Any = None) -> MLPEnsemble:
        return _load_checkpoint(cls, path, map_location)

    def fit(
        self,
        dataset: TensorDictBase,
        cfg: Any,
        val_dataset: TensorDictBase | None = None,
        bootstrap: bool = True,
    ) -> list[dict]:
        """Train every member with ``train_world_model``; returns the members' histories.

        Member ``i`` uses seed ``cfg.seed + i`` and, with ``bootstrap``, trains on trajectories
        drawn with replacement (seeded the same way). Checkpoint/log folders, if set, get a
        ``member{i}`` subfolder so members never overwrite each other.
        """
        from tdm_mbrl.train import train_world_model

        histories = []
        n = dataset.batch_size[0]
        for i, member in enumerate(self.members):
            seed = int(getattr(cfg, "seed", 0)) + i
            updates: dict[str, Any] = {"seed": seed}
            for field in ("checkpoint_dir", "log_dir"):
                value = getattr(cfg, field, None)
                if value is not None:
                    updates[field] = str(Path(value) / f"member{i}")
            member_cfg = dataclasses.replace(cfg, **updates)
            data = dataset
            if bootstrap:
                g = torch.Generator().manual_seed(seed)
                data = dataset[torch.randint(n, (n,), generator=g)]
            histories.append(train_world_model(member, data, member_cfg, val_dataset=val_dataset))
        return histories


def _save_checkpoint(model: MLPDynamics | MLPEnsemble, path: str | Path, extra: dict) -> None:
    """One file: the class name, the constructor config, the weights and extra provenance."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    kind = type(model).__name__
    torch.save({"kind": kind, "config": model.config(), "state_dict": state, "extra": extra}, path)


def _load_checkpoint(cls: type, path: str | Path, map_location: Any = None) -> Any:
    """Rebuild ``cls`` from :func:`_save_checkpoint`'s file (no pickled code is run)."""
    ckpt = torch.load(path, map_location=map_location, weights_only=True)
    kind = ckpt.get("kind") if isinstance(ckpt, dict) else type(ckpt).__name__
    if kind != cls.__name__:
        raise ValueError(f"{path} is not an {cls.__name__} checkpoint (kind={kind!r})")
    model = cls(**ckpt["config"])
    model.load_state_dict(ckpt["state_dict"])
    model.checkpoint_extra = ckpt.get("extra", {})
    return model


def _copy_normalizer(normalizer: Normalizer) -> Normalizer:
    copy = Normalizer(normalizer.obs_mean.shape[0], normalizer.act_mean.shape[0])
    copy.load_state_dict(normalizer.state_dict())
    return copy
