"""Control models for open-loop evaluation: constant, zero-delta, Markov MLP dynamics, a
deterministic bootstrap ensemble of MLPs and PETS's probabilistic ensemble.

Every class follows the :class:`~tdm_mbrl.dynamics.DynamicsModel` protocol, so the evaluation,
``ModelBasedEnv`` and the planners treat them exactly like the transformer, and saves and loads
through its one checkpoint format (``model.save(path)``, ``DynamicsModel.load(path)``). :class:`MLPDynamics`
has the same trainable interface as the transformer (``predict_delta``, ``normalizer``,
``configure_optimizers``) and is trained by the same ``train_world_model`` loop. The ensembles
are vectorized (:class:`EnsembleLinear`, mbrl-lib's design): every member runs in one batched
forward and all train in one backward, each on its own bootstrap resample.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import Tensor, nn

from tdm_mbrl.data import MASK_KEY, EpisodeStore
from tdm_mbrl.dynamics import DynamicsModel
from tdm_mbrl.normalizer import Normalizer
from tdm_mbrl.train import train_world_model, validation_split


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


class EnsembleLinear(nn.Module):
    """``E`` independent affine maps applied in one batched matmul: ``(E, M, in) -> (E, M, out)``.

    The weight is one ``(E, in, out)`` parameter and the bias one ``(E, out)``, so the whole
    ensemble is a single ``baddbmm`` per layer. Every member is initialised as ``nn.Linear``
    initialises itself (uniform in ``±1/sqrt(in)``, weight and bias).

    Example:
        >>> import torch
        >>> layer = EnsembleLinear(3, 4, 2)
        >>> layer(torch.randn(3, 5, 4)).shape
        torch.Size([3, 5, 2])
        >>> layer(torch.randn(2, 5, 4), members=2).shape  # the first two members only
        torch.Size([2, 5, 2])
    """

    def __init__(self, members: int, in_features: int, out_features: int) -> None:
        super().__init__()
        self.members, self.in_features, self.out_features = members, in_features, out_features
        self.weight = nn.Parameter(torch.empty(members, in_features, out_features))
        self.bias = nn.Parameter(torch.empty(members, out_features))
        bound = 1.0 / in_features**0.5
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: Tensor, members: int | None = None) -> Tensor:
        """``x (e, M, in)`` -> ``(e, M, out)``, slice ``i`` through member ``i``; ``members``
        (``e``) uses only the first ``e`` members (a view of the weights, no copy)."""
        e = self.members if members is None else members
        return torch.baddbmm(self.bias[:e, None], x, self.weight[:e])

    def extra_repr(self) -> str:
        return f"members={self.members}, in={self.in_features}, out={self.out_features}"


class MLPEnsemble(DynamicsModel):
    """A deterministic bootstrap ensemble of :class:`MLPDynamics`: predicts the mean of its
    members. Not PETS's control: see :class:`ProbabilisticEnsemble` for that.

    The members are vectorized: each layer is one :class:`EnsembleLinear` holding every
    member's weights, so all ``E`` members run in one batched forward and train in one
    backward (:meth:`fit`). They share one normalizer, fitted on the training data as a single
    model's is. :meth:`member` gives member ``i`` as a standalone :class:`MLPDynamics` and
    :meth:`from_members` stacks standalone members into an ensemble.

    Example:
        >>> import torch
        >>> ens = MLPEnsemble(members=3, obs_dim=3, action_dim=1, hidden=16, layers=1)
        >>> obs, act = torch.randn(2, 4, 3), torch.randn(2, 4, 1)
        >>> ens.predict_next(obs, act).shape
        torch.Size([2, 4, 3])
        >>> ens.predict_delta(obs, act).shape  # every member's own prediction, (E, B, T, O)
        torch.Size([3, 2, 4, 3])
        >>> alone = [ens.member(i).predict_next(obs, act) for i in range(3)]
        >>> torch.allclose(torch.stack(alone).mean(0), ens.predict_next(obs, act), atol=1e-6)
        True
    """

    member_class: type[MLPDynamics] = MLPDynamics
    #: Network outputs per observation dimension: a mean (2 with a log-variance).
    _outputs = 1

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
        if layers < 1:
            raise ValueError(f"layers must be >= 1, got {layers}")
        super().__init__()
        self.num_members = int(members)
        self.obs_dim, self.action_dim, self.context_length = obs_dim, action_dim, 1
        self.hidden, self.layers = hidden, layers
        self.normalizer = normalizer if normalizer is not None else Normalizer(obs_dim, action_dim)
        # The indices of MLPDynamics.net (Linear at even j, SiLU between), so that member i's
        # net.{j}.weight is this net.{j}.weight[i], transposed.
        dims = [obs_dim + action_dim] + [hidden] * layers + [self._outputs * obs_dim]
        mods: list[nn.Module] = []
        for d_in, d_out in zip(dims[:-1], dims[1:], strict=True):
            mods += [EnsembleLinear(members, d_in, d_out), nn.SiLU()]
        self.net = nn.Sequential(*mods[:-1])

    # ------------------------------------------------------------------ forward
    def _outputs_of(
        self, obs: Tensor, action: Tensor, per_member: bool = False, members: int | None = None
    ) -> Tensor:
        """The members' raw network outputs ``(e, *S, outputs * O)``.

        ``obs (*S, O)`` and ``action (*S, A)`` go to every member alike; with ``per_member``
        slice ``i`` of ``obs (e, *S, O)`` goes to member ``i`` only (``action`` is broadcast
        to it). ``members`` (``e``) runs only the first ``e`` members (default: all).
        """
        e = self.num_members if members is None else members
        n = self.normalizer
        if per_member:
            action = action.expand(*obs.shape[:-1], action.shape[-1])
        z = torch.cat([n.norm_input(obs), n.norm_act(action)], dim=-1)
        if per_member:
            lead, z = z.shape[1:-1], z.reshape(e, -1, z.shape[-1])
        else:  # one copy of the inputs, read by every member (stride 0, no copy)
            lead, z = z.shape[:-1], z.reshape(1, -1, z.shape[-1]).expand(e, -1, -1)
        for layer in self.net:
            z = layer(z, e) if isinstance(layer, EnsembleLinear) else layer(z)
        return z.reshape(e, *lead, z.shape[-1])

    def predict_delta(self, obs: Tensor, action: Tensor, mask: Tensor | None = None) -> Tensor:
        """Every member's normalized delta, ``(E, B, T, O)``: the leading dimension is the
        member, the rest as a single model's (``WorldModelLoss`` scores each member)."""
        self.check_inputs(obs, action)
        return self._outputs_of(obs, action)

    def predict_next(self, obs: Tensor, action: Tensor, mask: Tensor | None = None) -> Tensor:
        """The members' mean prediction of x_{t+1}, shape of ``obs``."""
        delta = self.normalizer.denorm_delta(self.predict_delta(obs, action, mask))  # (E, ..., O)
        return (obs + delta).mean(0)

    def _member_step(self, x: Tensor, action: Tensor, members: int | None = None) -> Tensor:
        """One deterministic step of every member from its own state ``x (e, *S, O)``."""
        return x + self.normalizer.denorm_delta(self._outputs_of(x, action, True, members))

    def _imagine(self, obs: Tensor, action: Tensor, actions: Tensor, mask: Tensor) -> Tensor:
        """Each member rolls out its own mean prediction; the rollouts are averaged."""
        b, n, h, _ = actions.shape
        e = self.num_members
        x = obs[:, -1][None, :, None].expand(e, b, n, self.obs_dim)  # (E, B, N, O)
        steps = []
        for k in range(h):
            x = self._member_step(x, actions[:, :, k], e)  # (E, B, N, O)
            steps.append(x)
        return torch.stack(steps, dim=3).mean(0)  # (B, N, H, O)

    # ------------------------------------------------------------------ members
    def member(self, i: int) -> MLPDynamics:
        """Member ``i`` as a standalone model (a copy: its weights, the shared normalizer)."""
        if not -self.num_members <= i < self.num_members:
            raise IndexError(f"member {i} of an ensemble of {self.num_members}")
        m = self.member_class(
            self.obs_dim,
            self.action_dim,
            self.hidden,
            self.layers,
            _copy_normalizer(self.normalizer),
        )
        with torch.no_grad():
            for name, param in self.named_parameters():
                # EnsembleLinear's (E, in, out) is nn.Linear's (out, in) per member.
                value = param[i].T if name.endswith("weight") else param[i]
                m.get_parameter(name).copy_(value)
        return m.to(self.device)

    @classmethod
    def from_members(cls, members: Sequence[MLPDynamics], **kwargs: Any) -> MLPEnsemble:
        """An ensemble of standalone members (``kwargs``: the rest of the constructor).

        The ensemble takes member 0's normalizer; another member whose normalizer differs is
        rescaled into it (its first layer absorbs the input statistics and its last layer the
        delta statistics, a log-variance its bounds' shift), so that every member predicts
        what it predicted alone, up to float rounding.
        """
        first = members[0]
        ens = cls(
            len(members), first.obs_dim, first.action_dim, first.hidden, first.layers, **kwargs
        )
        ens.load_state_dict(_stack_members(members))
        return ens.to(first.device)

    def config_dict(self) -> dict[str, Any]:
        return {
            "members": self.num_members,
            "obs_dim": self.obs_dim,
            "action_dim": self.action_dim,
            "hidden": self.hidden,
            "layers": self.layers,
        }

    # ------------------------------------------------------------------ training
    def decayed_parameters(self) -> set[int]:
        """The members' weight matrices only, as for a single member: the stacked biases and
        log-variance bounds are 2-d but are not matrices."""
        return {id(m.weight) for m in self.net if isinstance(m, EnsembleLinear)}

    @torch.no_grad()
    def clip_grad_norm_(self, max_norm: float) -> Tensor:
        """Clip each member's gradient to norm ``max_norm`` on its own, as
        ``torch.nn.utils.clip_grad_norm_`` clips a member trained alone (``train_world_model``
        calls this instead of clipping the whole ensemble's norm, which would couple the
        members); returns the members' norms before clipping, ``(E,)``."""
        e = self.num_members
        grads = [p.grad for p in self.parameters() if p.grad is not None]
        if not grads:
            return torch.zeros(e)
        norms = torch.stack([g.reshape(e, -1).square().sum(1) for g in grads]).sum(0).sqrt()
        scale = (max_norm / (norms + 1e-6)).clamp(max=1.0)  # clip_grad_norm_'s coefficient
        for g in grads:
            g.mul_(scale.view(e, *[1] * (g.dim() - 1)))
        return norms

    def bootstrap_counts(self, num_episodes: int, seed: int = 0) -> Tensor:
        """``(E, num_episodes)``: how often member ``i``'s bootstrap resample (``n`` episodes
        drawn with replacement, generator seeded ``seed * E + i``) holds each episode."""
        e, counts = self.num_members, []
        for i in range(e):
            g = torch.Generator().manual_seed(int(seed) * e + i)
            draw = torch.randint(num_episodes, (num_episodes,), generator=g)
            counts.append(torch.bincount(draw, minlength=num_episodes))
        return torch.stack(counts).float()

    def fit(
        self,
        data: Any,
        cfg: Any,
        val_data: Any | None = None,
        bootstrap: bool = True,
        logger: Any = None,
    ) -> dict:
        """Train every member at once with ``train_world_model``; returns its history.

        ``data`` and ``val_data`` are what ``train_world_model`` takes (an ``EpisodeStore``,
        a view of one, or a replay buffer); without ``val_data`` the held-out episodes are
        split off first, as ``train_world_model`` splits them. The ensemble trains as one
        model: one optimizer, one loop, one batch of windows per step for all members, and the
        loss ``loss_world_model`` is the sum over members of each member's own loss, so that
        member ``i``'s gradient is the one it would get alone (each member's gradient is
        clipped to ``cfg.grad_clip`` on its own, too). Logged losses are these sums.

        With ``bootstrap`` (an ``EpisodeStore`` only) member ``i`` trains on its own bootstrap
        resample of the training episodes (:meth:`bootstrap_counts`, seed
        ``cfg.seed * members + i``: ensembles of different training seeds share no member
        seed). The resample is applied as weights: every step of a window from episode ``j``
        weighs ``c_ij``, the number of times the resample drew ``j``, in member ``i``'s loss,
        a weighted mean over the batch's steps. That is the loss of the batch the resample
        would give with window ``w`` repeated ``c_ij`` times: windows are drawn uniformly over
        (episode, start) pairs of the training split, and a resample draws an (episode copy,
        start) pair uniformly, so member ``i`` sees its resample's windows in its resample's
        proportions and never learns from an episode its resample left out (weight 0). It
        costs no more than one member's sampling and keeps one batch for all members, which
        per-member batches would not. The validation loss (the sum of the members' MSEs on
        the held-out windows, unweighted) decides ``cfg.keep="best"`` for the ensemble as a
        whole.
        """
        cfg = self._member_config(cfg)
        if getattr(cfg, "kstep", 0):
            raise ValueError("an ensemble trains on one-step losses; set kstep=0")
        weights = None
        if bootstrap:
            if not isinstance(data, EpisodeStore):
                raise ValueError(
                    "bootstrap resamples episodes: pass an EpisodeStore or bootstrap=False"
                )
            if val_data is None:
                data, val_data = validation_split(data, cfg)
            weights = _EpisodeWeights(data, self.bootstrap_counts(data.num_episodes, cfg.seed))
        return train_world_model(
            self, data, cfg, val_data=val_data, logger=logger, window_weights=weights
        )

    def _member_config(self, cfg: Any) -> Any:
        return cfg


class _EpisodeWeights:
    """Per-step member weights ``(B, T, E)`` of training windows from their ``"episode"``: the
    bootstrap counts of the training episodes (``counts (E, n)``, column ``j`` for episode
    ``j`` of ``store``)."""

    def __init__(self, store: EpisodeStore, counts: Tensor) -> None:
        # The episode ids the windows carry, read where each episode starts.
        ids = store._steps(store.starts, ("episode",)).get("episode").reshape(-1).long()
        table = counts.new_zeros(counts.shape[0], int(ids.max()) + 1 if ids.numel() else 1)
        table[:, ids] = counts
        self.table = table.T.contiguous()  # (episode id, E)

    def __call__(self, windows: TensorDictBase) -> Tensor:
        episode = windows.get("episode").reshape(windows.batch_size).long()
        if self.table.device != episode.device:
            self.table = self.table.to(episode.device)
        return self.table[episode]  # (B, T, E)


def _stack_members(members: Sequence[MLPDynamics]) -> dict[str, Tensor]:
    """The stacked ensemble state_dict of standalone members, in member 0's normalizer.

    Member ``e`` with statistics (m_e, s_e) for inputs and (dm_e, ds_e) for deltas reads the
    shared inputs z = (x - m) / s as z_e = z * r + q, r = s / s_e, q = (m - m_e) / s_e, so its
    first layer becomes ``(W * r, b + W q)``. The shared normalized delta of its prediction d_e
    is d_e * g + (dm_e - dm) / ds with g = ds_e / ds, so its last layer's mean rows are scaled
    by g and shifted, and its log-variance rows and both bounds shift by 2 log g (the soft
    clamp commutes with a shift of the value and the bounds alike).
    """
    first = members[0]
    norm = first.normalizer
    o = first.obs_dim
    gaussian = isinstance(first, GaussianMLPDynamics)
    out: dict[str, Tensor] = {
        f"normalizer.{k}": v.detach().clone() for k, v in norm.state_dict().items()
    }
    linear = [j for j, mod in enumerate(first.net) if isinstance(mod, nn.Linear)]
    stacked: dict[str, list[Tensor]] = {}
    for m in members:
        if type(m) is not type(first) or m.config_dict() != first.config_dict():
            raise ValueError("ensemble members must be of one kind and one config")
        n = m.normalizer
        if not torch.equal(n.obs_keep, norm.obs_keep):
            raise ValueError("ensemble members must hide the same invariant observation dims")
        ws = [m.net[j].weight.detach().double() for j in linear]
        bs = [m.net[j].bias.detach().double() for j in linear]
        r = torch.cat([norm.obs_std / n.obs_std, norm.act_std / n.act_std]).double()
        q = torch.cat([n.obs_keep * (norm.obs_mean - n.obs_mean) / n.obs_std,
                       (norm.act_mean - n.act_mean) / n.act_std]).double()  # fmt: skip
        bs[0] = bs[0] + ws[0] @ q
        ws[0] = ws[0] * r
        g = (n.delta_std / norm.delta_std).double()
        shift = ((n.delta_mean - norm.delta_mean) / norm.delta_std).double()
        w, b = ws[-1].clone(), bs[-1].clone()
        w[:o], b[:o] = ws[-1][:o] * g[:, None], bs[-1][:o] * g + shift
        if gaussian:
            c = 2.0 * torch.log(g)
            b[o:] = bs[-1][o:] + c
            stacked.setdefault("max_logvar", []).append(m.max_logvar.detach().double() + c)
            stacked.setdefault("min_logvar", []).append(m.min_logvar.detach().double() + c)
        ws[-1], bs[-1] = w, b
        for j, wj, bj in zip(linear, ws, bs, strict=True):
            stacked.setdefault(f"net.{j}.weight", []).append(wj.T)
            stacked.setdefault(f"net.{j}.bias", []).append(bj)
    dtype = first.net[0].weight.dtype
    out.update({k: torch.stack(v).to(dtype) for k, v in stacked.items()})
    return out


class ProbabilisticEnsemble(MLPEnsemble):
    """PETS's probabilistic ensemble (Chua et al., 2018): bootstrapped
    :class:`GaussianMLPDynamics` members trained on the Gaussian negative log-likelihood,
    rolled out with trajectory sampling, vectorized as :class:`MLPEnsemble` is (its bounds
    ``max_logvar``/``min_logvar`` are ``(E, O)``, member ``i``'s in row ``i``).

    The defaults are mbrl-lib's PETS member (4 hidden layers of 200, SiLU, log-variance
    soft-bounded to [-10, 0.5], bounds penalty 0.01); mbrl-lib's ensemble has 7 members
    (``members=7``).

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
    VAR_BOUNDS_WEIGHT = GaussianMLPDynamics.VAR_BOUNDS_WEIGHT
    #: Initial (min, max) log-variance bounds of PETS and mbrl-lib, in normalized units.
    LOGVAR_BOUNDS = (-10.0, 0.5)
    _outputs = 2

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
        # Initial bounds of PETS (in normalized units), one row per member; both are learned.
        low, high = self.LOGVAR_BOUNDS
        self.max_logvar = nn.Parameter(torch.full((members, obs_dim), high))
        self.min_logvar = nn.Parameter(torch.full((members, obs_dim), low))
        self.propagation = propagation
        if isinstance(particles, bool) or int(particles) != particles or particles < 1:
            raise ValueError(f"particles must be an integer >= 1, got {particles!r}")
        self.particles = int(particles)  # per candidate, with propagation "ts"

    @classmethod
    def mbrl_lib(cls, obs_dim: int, action_dim: int, **overrides: Any) -> ProbabilisticEnsemble:
        """mbrl-lib's PETS ensemble (``conf/dynamics_model/gaussian_mlp_ensemble.yaml``): 7
        members of 4 hidden layers of 200 with SiLU, log-variance soft-bounded to
        :data:`LOGVAR_BOUNDS` [-10, 0.5] with the bounds' penalty 0.01. Train it with
        :meth:`TrainConfig.mbrl_lib_pets <tdm_mbrl.train.TrainConfig.mbrl_lib_pets>`.

        Where it differs from mbrl-lib's: the bounds are learned per member (mbrl-lib shares
        one row between members), and there are no elites: mbrl-lib plans with its 5 members
        of lowest validation loss, this ensemble with all of them.

        Example:
            >>> ens = ProbabilisticEnsemble.mbrl_lib(3, 1)
            >>> ens.num_members, ens.hidden, ens.layers, type(ens.net[1]).__name__
            (7, 200, 4, 'SiLU')
        """
        settings = {"members": 7, "hidden": 200, "layers": 4} | overrides
        return cls(obs_dim=obs_dim, action_dim=action_dim, **settings)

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

    def _dist_of(
        self, obs: Tensor, action: Tensor, per_member: bool = False, members: int | None = None
    ) -> tuple[Tensor, Tensor]:
        """Mean and bounded log-variance ``(e, *S, O)`` each (inputs as in ``_outputs_of``)."""
        out = self._outputs_of(obs, action, per_member, members)
        e = out.shape[0]
        mean, logvar = out.chunk(2, dim=-1)
        shape = (e, *[1] * (out.dim() - 2), self.obs_dim)  # bounds broadcast over *S
        hi, lo = self.max_logvar[:e].view(shape), self.min_logvar[:e].view(shape)
        logvar = hi - nn.functional.softplus(hi - logvar)  # PETS's soft clamp, per member
        logvar = lo + nn.functional.softplus(logvar - lo)
        return mean, logvar

    def predict_delta_dist(
        self, obs: Tensor, action: Tensor, mask: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """Every member's mean and bounded log-variance of the normalized delta,
        ``(E, B, T, O)`` each."""
        self.check_inputs(obs, action)
        return self._dist_of(obs, action)

    def predict_delta(self, obs: Tensor, action: Tensor, mask: Tensor | None = None) -> Tensor:
        """Every member's mean normalized delta, ``(E, B, T, O)``."""
        return self.predict_delta_dist(obs, action, mask)[0]

    def _member_step(self, x: Tensor, action: Tensor, members: int | None = None) -> Tensor:
        return x + self.normalizer.denorm_delta(self._dist_of(x, action, True, members)[0])

    def var_bounds_penalty(self) -> Tensor:
        """PETS's regularizer that pulls the log-variance bounds together: the sum of every
        member's own penalty."""
        return self.VAR_BOUNDS_WEIGHT * (self.max_logvar.sum() - self.min_logvar.sum())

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
        ``p % members`` for the whole horizon.

        The particles are laid out as ``(S, e)`` slots, ``p = s * e + i`` on member ``i``, with
        ``e = min(E, P)`` members in use and ``P`` padded up to ``S * e`` by particles whose
        results are dropped, so every member steps its particles in one batched forward.
        """
        b, n, p, h, a = actions.shape
        e = min(self.num_members, p)
        s = -(-p // e)  # slots per member
        pad = s * e - p
        if pad:  # padding particles: zero actions and noise, dropped below
            actions = torch.cat([actions, actions.new_zeros(b, n, pad, h, a)], dim=2)
            noise = torch.cat([noise, noise.new_zeros(b, n, pad, h, self.obs_dim)], dim=2)

        def members_first(t: Tensor) -> Tensor:  # (B, N, S*e, H, D) -> (e, B, N, S, H, D)
            return t.reshape(b, n, s, e, h, t.shape[-1]).permute(3, 0, 1, 2, 4, 5)

        acts, eps = members_first(actions), members_first(noise)
        x = x0[None, :, None, None].expand(e, b, n, s, self.obs_dim)  # (e, B, N, S, O)
        steps = []
        for k in range(h):
            mean, logvar = self._dist_of(x, acts[..., k, :], True, e)  # (e, B, N, S, O) each
            x = x + self.normalizer.denorm_delta(mean + (0.5 * logvar).exp() * eps[..., k, :])
            steps.append(x)
        out = torch.stack(steps, dim=4)  # (e, B, N, S, H, O)
        out = out.permute(1, 2, 3, 0, 4, 5).reshape(b, n, s * e, h, self.obs_dim)
        return out[:, :, :p]

    def _imagine(self, obs: Tensor, action: Tensor, actions: Tensor, mask: Tensor) -> Tensor:
        if self.propagation == "mean":
            return super()._imagine(obs, action, actions, mask)
        # One particle per row: the N rows are the particles of one candidate, n on n % E.
        b, n, h, _ = actions.shape
        noise = _standard_normal(b, (n, h, self.obs_dim), None, obs)  # (B, N, H, O)
        return self._ts_rollout(obs[:, -1], actions[:, None], noise[:, None])[:, 0]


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
