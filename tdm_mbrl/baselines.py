"""Control models for open-loop evaluation: constant, zero-delta, Markov MLP dynamics, a
deterministic bootstrap ensemble of MLPs and PETS's probabilistic ensemble.

Every class follows the :class:`~tdm_mbrl.dynamics.DynamicsModel` protocol, so the evaluation,
``ModelBasedEnv`` and the planners treat them exactly like the transformer, and saves and loads
through its one checkpoint format (``model.save(path)``, ``DynamicsModel.load(path)``). :class:`MLPDynamics`
has the same trainable interface as the transformer (``predict_delta``, ``normalizer``,
``configure_optimizers``) and is trained by the same ``train_world_model`` loop.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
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
        return self.net(torch.cat([n.norm_input(obs), n.norm_act(action)], dim=-1))

    def predict_next(self, obs: Tensor, action: Tensor, mask: Tensor | None = None) -> Tensor:
        return obs + self.normalizer.denorm_delta(self.predict_delta(obs, action, mask))

    def config_dict(self) -> dict[str, int]:
        return {
            "obs_dim": self.obs_dim,
            "action_dim": self.action_dim,
            "hidden": self.hidden,
            "layers": self.layers,
        }


class GaussianMLPDynamics(MLPDynamics):
    """A Markov MLP that predicts a diagonal Gaussian over the normalized delta: PETS's member.

    The network outputs a mean and a log-variance per dimension. The log-variance is kept
    between learned bounds with PETS's soft clamp, ``max - softplus(max - v)`` and then
    ``min + softplus(v - min)`` (smooth, so it may pass a bound by a hair), so it can neither
    explode nor collapse. It is trained by
    ``train_world_model`` with ``TrainConfig(loss="gaussian_nll")``; ``WorldModelLoss`` adds
    the bounds' penalty ``loss_var_bounds`` (see :meth:`var_bounds_penalty`).

    Example:
        >>> import torch
        >>> m = GaussianMLPDynamics(3, 1, hidden=32, layers=2)
        >>> mean, logvar = m.predict_delta_dist(torch.randn(4, 16, 3), torch.randn(4, 16, 1))
        >>> mean.shape, bool((logvar < m.max_logvar + 1e-3).all())
        (torch.Size([4, 16, 3]), True)
    """

    #: PETS's weight of the log-variance bounds' penalty.
    VAR_BOUNDS_WEIGHT = 0.01

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        hidden: int = 200,
        layers: int = 4,
        normalizer: Normalizer | None = None,
    ) -> None:
        super().__init__(obs_dim, action_dim, hidden, layers, normalizer)
        last = self.net[-1]
        self.net[-1] = nn.Linear(last.in_features, 2 * obs_dim)  # mean and log-variance
        # Initial bounds of PETS (in normalized units); both are learned.
        self.max_logvar = nn.Parameter(torch.full((obs_dim,), 0.5))
        self.min_logvar = nn.Parameter(torch.full((obs_dim,), -10.0))

    def predict_delta_dist(
        self, obs: Tensor, action: Tensor, mask: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """Mean and bounded log-variance ``(B, T, O)`` each, of the normalized delta."""
        self.check_inputs(obs, action)
        n = self.normalizer
        out = self.net(torch.cat([n.norm_input(obs), n.norm_act(action)], dim=-1))
        mean, logvar = out.chunk(2, dim=-1)  # (B, T, O) each
        logvar = self.max_logvar - nn.functional.softplus(self.max_logvar - logvar)
        logvar = self.min_logvar + nn.functional.softplus(logvar - self.min_logvar)
        return mean, logvar

    def predict_delta(self, obs: Tensor, action: Tensor, mask: Tensor | None = None) -> Tensor:
        """The mean of the predicted normalized delta, ``(B, T, O)``."""
        return self.predict_delta_dist(obs, action, mask)[0]

    def sample_next(
        self,
        obs: Tensor,
        action: Tensor,
        generator: torch.Generator | None = None,
        noise: Tensor | None = None,
    ) -> Tensor:
        """A draw of x_{t+1} from the predicted Gaussian, same shape as ``obs``.

        ``noise`` is the standard normal draw itself (same shape as ``obs``); without it one is
        drawn from ``generator`` (default: the global torch RNG).
        """
        mean, logvar = self.predict_delta_dist(obs, action)
        if noise is None:
            noise = torch.randn(
                mean.shape, generator=generator, device=mean.device, dtype=mean.dtype
            )
        return obs + self.normalizer.denorm_delta(mean + (0.5 * logvar).exp() * noise)

    def var_bounds_penalty(self) -> Tensor:
        """PETS's regularizer that pulls the log-variance bounds together."""
        return self.VAR_BOUNDS_WEIGHT * (self.max_logvar.sum() - self.min_logvar.sum())


class MLPEnsemble(DynamicsModel):
    """A deterministic bootstrap ensemble of :class:`MLPDynamics`: predicts the mean of its
    members. Not PETS's control: see :class:`ProbabilisticEnsemble` for that.

    Members are trained separately by :meth:`fit` (``train_world_model`` on a bootstrap
    resample of the trajectories, each with its own seed).

    Example:
        >>> import torch
        >>> ens = MLPEnsemble(members=3, obs_dim=3, action_dim=1, hidden=16, layers=1)
        >>> ens.predict_next(torch.randn(2, 4, 3), torch.randn(2, 4, 1)).shape
        torch.Size([2, 4, 3])
    """

    member_class: type[MLPDynamics] = MLPDynamics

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
                self.member_class(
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
        (seeded the same way), where ``cfg.seed * members + i``: ensembles of different
        training seeds share no member seed. Checkpoint/log folders, if set, get a ``member{i}`` subfolder
        so members never overwrite each other.
        """
        from tdm_mbrl.data import EpisodeStore
        from tdm_mbrl.train import train_world_model

        if bootstrap and not isinstance(data, EpisodeStore):
            raise ValueError(
                "bootstrap resamples episodes: pass an EpisodeStore or bootstrap=False"
            )
        histories = []
        cfg = self._member_config(cfg)
        for i, member in enumerate(self.members):
            seed = int(getattr(cfg, "seed", 0)) * len(self.members) + i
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

    def _member_config(self, cfg: Any) -> Any:
        return cfg


class ProbabilisticEnsemble(MLPEnsemble):
    """PETS's probabilistic ensemble (Chua et al., 2018): bootstrapped
    :class:`GaussianMLPDynamics` members trained on the Gaussian negative log-likelihood,
    rolled out with trajectory sampling.

    Propagation (``propagation``) decides how the model rolls candidates out:

    - ``"ts"`` (planning): TS-infinity, PETS's estimator. :meth:`imagine_particles` rolls
      every candidate out with ``particles`` particles (P, PETS's and mbrl-lib's 20); particle
      ``p`` is bound to member ``p % members`` for the whole horizon and each of its steps is a
      draw from that member's Gaussian. :class:`~tdm_mbrl.envs.ModelBasedEnv` scores each
      particle's own trajectory and the planners rank a candidate by the mean return of its
      particles (the model :attr:`samples`). The noise comes from the generator(s) it is
      given, the planner's one per env. :meth:`imagine` itself gives one particle per row,
      row ``n`` on member ``n % members``, with noise from the global torch RNG.
    - ``"mean"`` (open-loop accuracy): every member rolls out its own mean prediction and
      the rollouts are averaged, an estimate of the expected state free of sampling noise.

    One-step predictions (:meth:`predict_next`) are the members' mean prediction, averaged.

    Example:
        >>> import torch
        >>> ens = ProbabilisticEnsemble(members=2, obs_dim=3, action_dim=1, hidden=16, layers=1,
        ...                             propagation="ts", particles=4)
        >>> ens.imagine(torch.zeros(1, 1, 3), torch.zeros(1, 0, 1), torch.zeros(6, 5, 1)).shape
        torch.Size([6, 5, 3])
        >>> g = torch.Generator().manual_seed(0)
        >>> ens.imagine_particles(torch.zeros(1, 1, 3), torch.zeros(1, 0, 1),
        ...                       torch.zeros(6, 5, 1), generator=g).shape  # (N, P, H, O)
        torch.Size([6, 4, 5, 3])
    """

    member_class = GaussianMLPDynamics
    PROPAGATIONS = ("mean", "ts")

    def __init__(
        self,
        members: int = 5,
        obs_dim: int = 3,
        action_dim: int = 1,
        hidden: int = 200,
        layers: int = 4,
        normalizer: Normalizer | None = None,
        propagation: str = "mean",
        particles: int = 20,
    ) -> None:
        super().__init__(members, obs_dim, action_dim, hidden, layers, normalizer)
        self.propagation = propagation
        if isinstance(particles, bool) or int(particles) != particles or particles < 1:
            raise ValueError(f"particles must be an integer >= 1, got {particles!r}")
        self.particles = int(particles)  # per candidate, with propagation "ts"

    @property
    def propagation(self) -> str:
        return self._propagation

    @propagation.setter
    def propagation(self, value: str) -> None:
        if value not in self.PROPAGATIONS:
            raise ValueError(f"propagation must be one of {self.PROPAGATIONS}, got {value!r}")
        self._propagation = value

    @property
    def samples(self) -> bool:
        """True when planning samples particles (``propagation == "ts"``): a
        :class:`~tdm_mbrl.envs.ModelBasedEnv` then rolls candidates out with
        :meth:`imagine_particles`."""
        return self.propagation == "ts"

    def config_dict(self) -> dict[str, Any]:
        # Checkpoints written before ``particles`` existed load with its default.
        return super().config_dict() | {
            "propagation": self.propagation,
            "particles": self.particles,
        }

    def _member_config(self, cfg: Any) -> Any:
        if getattr(cfg, "loss", "gaussian_nll") != "gaussian_nll":
            raise ValueError(
                f"a ProbabilisticEnsemble trains on loss='gaussian_nll', got loss={cfg.loss!r}"
            )
        return cfg

    @torch.no_grad()
    def imagine_particles(
        self,
        obs: Tensor,
        action: Tensor,
        actions: Tensor,
        mask: Tensor | None = None,
        *,
        generator: torch.Generator | Sequence[torch.Generator] | None = None,
    ) -> Tensor:
        """Roll every candidate out with ``particles`` TS-infinity particles.

        Args:
            obs, action, actions, mask: as in :meth:`imagine` (the members are Markov: only
                ``obs[:, -1]`` matters).
            generator: where the standard normal noise comes from: one generator per history
                (a sequence of ``B``: history ``b``'s noise, ``(N, P, H, O)``, is drawn from
                generator ``b``, so it is the same whether ``b`` is rolled out alone or with
                others), one generator for all, or None (the global torch RNG).
        Returns:
            ``(N, P, H, O)`` or ``(B, N, P, H, O)`` like ``actions`` with a particle dimension
            before the horizon; particle ``p`` follows member ``p % members``.
        """
        self.check_history(obs, action, actions)
        b = obs.shape[0]
        grouped = actions if actions.dim() == 4 else actions.view(b, -1, *actions.shape[1:])
        _, n, h, a = grouped.shape  # (B, N, H, A)
        p = self.particles
        noise = _standard_normal(b, (n, p, h, self.obs_dim), generator, obs)  # (B, N, P, H, O)
        out = self._ts_rollout(obs[:, -1], grouped[:, :, None].expand(b, n, p, h, a), noise)
        return out if actions.dim() == 4 else out.reshape(-1, p, h, self.obs_dim)

    def _ts_rollout(self, x0: Tensor, actions: Tensor, noise: Tensor) -> Tensor:
        """TS-infinity from ``x0`` ``(B, O)``: ``actions`` ``(B, N, P, H, A)`` and standard normal
        ``noise`` ``(B, N, P, H, O)`` give ``(B, N, P, H, O)``; particle ``p`` follows member
        ``p % members`` for the whole horizon."""
        b, n, p, h, _ = actions.shape
        e_count = len(self.members)
        out = actions.new_empty(b, n, p, h, self.obs_dim)
        for e, member in enumerate(self.members):  # particles p = e, e + E, e + 2E, ...
            acts, eps = actions[:, :, e::e_count], noise[:, :, e::e_count]  # (B, N, P_e, ...)
            if acts.shape[2] == 0:
                continue
            x = x0[:, None, None].expand(b, n, acts.shape[2], self.obs_dim)
            for k in range(h):
                x = member.sample_next(x, acts[..., k, :], noise=eps[..., k, :])  # (B, N, P_e, O)
                out[:, :, e::e_count, k] = x
        return out

    def _imagine(self, obs: Tensor, action: Tensor, actions: Tensor, mask: Tensor) -> Tensor:
        b, n, h, _ = actions.shape
        x0 = obs[:, -1]  # (B, O): Markov members see only the current state
        if self.propagation == "mean":
            rollouts = []
            for member in self.members:
                x, steps = x0[:, None].expand(b, n, self.obs_dim), []
                for k in range(h):
                    x = member.predict_next(x, actions[:, :, k])  # (B, N, O)
                    steps.append(x)
                rollouts.append(torch.stack(steps, dim=2))  # (B, N, H, O)
            return torch.stack(rollouts).mean(0)
        # One particle per row: the N rows are the particles of one candidate, n on n % E.
        noise = _standard_normal(b, (n, h, self.obs_dim), None, obs)  # (B, N, H, O)
        return self._ts_rollout(x0, actions[:, None], noise[:, None])[:, 0]


def _standard_normal(
    b: int,
    shape: tuple[int, ...],
    generator: torch.Generator | Sequence[torch.Generator] | None,
    like: Tensor,
) -> Tensor:
    """``(b, *shape)`` standard normal noise on ``like``'s device and dtype: from one generator
    (or the global RNG, for None) in one draw, or from a sequence of ``b`` generators, entry
    ``i`` from generator ``i``."""
    kw = {"device": like.device, "dtype": like.dtype}
    if generator is None or isinstance(generator, torch.Generator):
        return torch.randn((b, *shape), generator=generator, **kw)
    generators = list(generator)
    if len(generators) != b:
        raise ValueError(f"got {len(generators)} generators for {b} histories; give one each")
    return torch.stack([torch.randn(shape, generator=g, **kw) for g in generators])


def _copy_normalizer(normalizer: Normalizer) -> Normalizer:
    copy = Normalizer(normalizer.obs_mean.shape[0], normalizer.act_mean.shape[0])
    copy.load_state_dict(normalizer.state_dict())
    return copy
