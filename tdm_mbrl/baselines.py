"""Control models for open-loop evaluation: constant, zero-delta, and Markov MLP dynamics.

Every class follows the :class:`~tdm_mbrl.dynamics.DynamicsModel` protocol, so the evaluation,
``ModelBasedEnv`` and the planners treat them exactly like the transformer, and saves and loads
through its one checkpoint format (``model.save(path)``, ``DynamicsModel.load(path)``). :class:`MLPDynamics`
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

from tdm_mbrl.data import MASK_KEY, EpisodeStore
from tdm_mbrl.dynamics import DynamicsModel
from tdm_mbrl.normalizer import Normalizer


def _real_steps(td: TensorDictBase | EpisodeStore, key: Any = "observation") -> Tensor:
    """``(M, D)`` entries of ``td[key]`` on real (unpadded) steps (every step of a store)."""
    if isinstance(td, EpisodeStore):
        return td.steps[key]
    x = td[key]
    x = x.reshape(-1, x.shape[-1])
    mask = td.get(MASK_KEY, None)
    if mask is not None:
        x = x[mask.reshape(-1).bool()]
    return x


class ConstantModel(DynamicsModel):
    """Always predicts the same observation (the dataset mean): the "knows nothing" control.

    On Pendulum-v1 random-policy data its median per-trajectory MSE (the paper's metric) is
    5.2.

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
        action_dim = (
            train_td.action_dim
            if isinstance(train_td, EpisodeStore)
            else train_td["action"].shape[-1]
        )
        return cls(obs.double().mean(0).float(), action_dim=action_dim)

    def config_dict(self) -> dict[str, int]:
        return {"obs_dim": self.obs_dim, "action_dim": self.action_dim}

    @classmethod
    def from_config_dict(cls, config: dict[str, int]) -> ConstantModel:
        # The mean itself is a buffer, restored from the state_dict.
        return cls(torch.zeros(config["obs_dim"]), action_dim=config["action_dim"])

    def predict_next(self, obs: Tensor, action: Tensor, mask: Tensor | None = None) -> Tensor:
        self.check_inputs(obs, action)
        return self.obs_mean.to(obs.dtype).expand(obs.shape).clone()

    def _imagine(self, obs: Tensor, action: Tensor, actions: Tensor, mask: Tensor) -> Tensor:
        b, n, h, _ = actions.shape
        return self.obs_mean.to(obs.dtype).expand(b, n, h, self.obs_dim).clone()  # (B, N, H, O)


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

    def config_dict(self) -> dict[str, int]:
        return {"obs_dim": self.obs_dim, "action_dim": self.action_dim}

    def predict_next(self, obs: Tensor, action: Tensor, mask: Tensor | None = None) -> Tensor:
        self.check_inputs(obs, action)
        return obs.clone()

    def _imagine(self, obs: Tensor, action: Tensor, actions: Tensor, mask: Tensor) -> Tensor:
        b, n, h, _ = actions.shape
        return obs[:, None, -1:].expand(b, n, h, self.obs_dim).clone()  # (B, N, H, O)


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

    def config_dict(self) -> dict[str, int]:
        return {
            "obs_dim": self.obs_dim,
            "action_dim": self.action_dim,
            "hidden": self.hidden,
            "layers": self.layers,
        }


class MLPEnsemble(DynamicsModel):
    """A deterministic bootstrap ensemble of :class:`MLPDynamics`: predicts the mean of its
    members. (Not PETS's probabilistic ensemble: no Gaussian likelihood, no trajectory
    sampling.)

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
        if members < 1:
            raise ValueError(f"an ensemble needs at least one member, got {members}")
        super().__init__()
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
        self.obs_dim, self.action_dim, self.context_length = obs_dim, action_dim, 1

    def predict_next(self, obs: Tensor, action: Tensor, mask: Tensor | None = None) -> Tensor:
        self.check_inputs(obs, action)
        return torch.stack([m.predict_next(obs, action, mask) for m in self.members]).mean(0)

    def config_dict(self) -> dict[str, int]:
        return {"members": len(self.members), **self.members[0].config_dict()}

    def fit(
        self,
        data: Any,
        cfg: Any,
        val_data: Any | None = None,
        bootstrap: bool = True,
    ) -> list[dict]:
        """Train every member with ``train_world_model``; returns the members' histories.

        ``data`` and ``val_data`` are what ``train_world_model`` takes (an ``EpisodeStore``,
        a view of one, or a replay buffer). Member ``i`` uses seed ``cfg.seed + i`` and, with
        ``bootstrap`` (an ``EpisodeStore`` only), trains on episodes drawn with replacement
        (seeded the same way). Checkpoint/log folders, if set, get a ``member{i}`` subfolder
        so members never overwrite each other.
        """
        from tdm_mbrl.data import EpisodeStore
        from tdm_mbrl.train import train_world_model

        if bootstrap and not isinstance(data, EpisodeStore):
            raise ValueError(
                "bootstrap resamples episodes: pass an EpisodeStore or bootstrap=False"
            )
        histories = []
        for i, member in enumerate(self.members):
            seed = int(getattr(cfg, "seed", 0)) + i
            updates: dict[str, Any] = {"seed": seed}
            for field in ("checkpoint_dir", "log_dir"):
                value = getattr(cfg, field, None)
                if value is not None:
                    updates[field] = str(Path(value) / f"member{i}")
            member_cfg = dataclasses.replace(cfg, **updates)
            member_data = data
            if bootstrap:
                n = data.num_episodes
                g = torch.Generator().manual_seed(seed)
                member_data = data.subset(torch.randint(n, (n,), generator=g).numpy())
            histories.append(train_world_model(member, member_data, member_cfg, val_data=val_data))
        return histories


def _copy_normalizer(normalizer: Normalizer) -> Normalizer:
    copy = Normalizer(normalizer.obs_mean.shape[0], normalizer.act_mean.shape[0])
    copy.load_state_dict(normalizer.state_dict())
    return copy
