"""A bootstrap ensemble of causal transformer world models, for open-loop scoring and planning.

:class:`TransformerEnsemble` holds ``E`` :class:`~tdm_mbrl.world_model.TransformerWorldModel`
members of one :class:`~tdm_mbrl.world_model.WorldModelConfig`, each with its own initial
weights and its own bootstrap resample of the training episodes, and follows the
:class:`~tdm_mbrl.dynamics.DynamicsModel` protocol: the planners, ``ModelBasedEnv``, the
open-loop evaluation, the checkpoint format and the train-or-load cache take it as they take
any model. It reuses the MLP ensembles' bootstrap (:meth:`MLPEnsemble.bootstrap_counts
<tdm_mbrl.baselines.MLPEnsemble.bootstrap_counts>` and their per-window episode weights) and
``train_world_model``'s ``window_weights``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor, nn

from tdm_mbrl.baselines import MLPEnsemble, _EpisodeWeights
from tdm_mbrl.data import EpisodeStore
from tdm_mbrl.dynamics import DynamicsModel
from tdm_mbrl.normalizer import Normalizer
from tdm_mbrl.seeds import member_seed
from tdm_mbrl.train import TrainConfig, train_world_model, validation_split
from tdm_mbrl.world_model import TransformerWorldModel, WorldModelConfig

if TYPE_CHECKING:
    from torchrl.record.loggers import Logger

__all__ = ["TransformerEnsemble"]


class TransformerEnsemble(DynamicsModel):
    """``E`` bootstrapped :class:`~tdm_mbrl.world_model.TransformerWorldModel` members of one
    config: their mean for one-step predictions and open-loop scoring, trajectory sampling for
    planning.

    - Initialization: member ``i`` is built from its own seed
      (:func:`~tdm_mbrl.seeds.member_seed` of ``seed`` with ``seed``, else a seed drawn from
      the global torch RNG), kept in :attr:`init_seeds`.
    - Training (:meth:`fit`): member ``i`` trains on its own bootstrap resample of the
      training episodes (:meth:`bootstrap_counts`, as :class:`~tdm_mbrl.baselines.MLPEnsemble`
      draws it), applied as per-window episode weights through ``train_world_model``'s
      ``window_weights``, with its own training seed.
    - Planning (:meth:`imagine`): candidate ``c`` follows member ``c % E`` for the whole
      horizon (trajectory sampling with one particle per candidate, the rollouts are
      deterministic). Each member decodes only its own candidates on its own KV cache, so a
      plan costs about what one model's costs, whatever ``E``.
    - Open-loop scoring: :meth:`imagine_members` gives every member's own rollout of every
      candidate, ``(E, ..., H, O)``; :mod:`tdm_mbrl.evaluate` scores the mean over members, as
      it scores :class:`~tdm_mbrl.baselines.MLPEnsemble`'s averaged rollouts.

    Vectorized where it pays: the members run and train one after another. On this project's
    CPUs stacking them does not pay (measured for the MLP members:
    ``benchmarks/results/ensemble_cost/pendulum.json`` times 5 vectorized members against one
    at a large batch), and a transformer's matmuls are already large. On a
    GPU, where one member leaves the device idle, the members' forward (and training) would
    want ``torch.func.stack_module_state`` with ``functional_call`` under ``vmap``; the
    routing of :meth:`imagine` stays as it is.

    Learned reward and termination heads are not supported (their losses would not be
    weighted by the resample); give the model-based env the task's reward.

    Example:
        >>> import torch
        >>> cfg = WorldModelConfig(obs_dim=3, action_dim=1, context_length=8, n_layer=1,
        ...                        n_head=2, n_embd=16)
        >>> ens = TransformerEnsemble(cfg, members=2, seed=0)
        >>> obs, act = torch.randn(4, 3, 3), torch.randn(4, 2, 1)
        >>> actions = torch.randn(4, 6, 5, 1)  # (B, N, H, A): candidate c on member c % 2
        >>> ens.imagine(obs, act, actions).shape
        torch.Size([4, 6, 5, 3])
        >>> alone = ens.member(1).imagine(obs, act, actions[:, 1::2])  # member 1's candidates
        >>> torch.allclose(ens.imagine(obs, act, actions)[:, 1::2], alone)
        True
        >>> ens.imagine_members(obs, act, actions).shape  # every member's own rollout
        torch.Size([2, 4, 6, 5, 3])
    """

    # The MLP ensembles' bootstrap draw, shared so that both kinds resample alike (member i's
    # generator seeded seed * E + i); it reads only ``num_members``.
    bootstrap_counts = MLPEnsemble.bootstrap_counts
    #: The rollouts are deterministic: ``ModelBasedEnv`` rolls one trajectory per candidate.
    samples = False

    def __init__(self, config: WorldModelConfig, members: int = 5, seed: int | None = None) -> None:
        if isinstance(members, bool) or int(members) != members or members < 1:
            raise ValueError(
                f"an ensemble needs an integer number of members >= 1, got {members!r}"
            )
        if config.reward or config.termination:
            raise ValueError(
                "a TransformerEnsemble has no learned reward or termination heads (their losses "
                "would not follow the bootstrap resample); use the task's reward and termination"
            )
        super().__init__()
        e = int(members)
        self.num_members = e
        self.config = config
        self.obs_dim, self.action_dim = config.obs_dim, config.action_dim
        self.context_length = config.context_length
        if seed is None:  # from the global RNG, so torch.manual_seed before still decides them
            self.init_seeds = [int(s) for s in torch.randint(2**62, (e,))]
        else:
            self.init_seeds = [member_seed(seed, e, i) for i in range(e)]
        built = []
        for s in self.init_seeds:
            # Each member's init from its own seed alone, leaving the global RNG as it was.
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(s)
                built.append(TransformerWorldModel(config))
        self.members = nn.ModuleList(built)

    # ------------------------------------------------------------------ members
    def member(self, i: int) -> TransformerWorldModel:
        """Member ``i`` itself (it shares the ensemble's weights; ``copy.deepcopy`` it for an
        independent model)."""
        if not -self.num_members <= i < self.num_members:
            raise IndexError(f"member {i} of an ensemble of {self.num_members}")
        return self.members[i]

    @classmethod
    def from_members(cls, members: Sequence[TransformerWorldModel]) -> TransformerEnsemble:
        """An ensemble holding copies of standalone members of one config (weights and
        normalizers as they are)."""
        if not members:
            raise ValueError("from_members needs at least one member")
        first = members[0]
        for m in members:
            if not isinstance(m, TransformerWorldModel) or m.config_dict() != first.config_dict():
                raise ValueError("ensemble members must be TransformerWorldModels of one config")
        ens = cls(first.config, members=len(members), seed=0)
        for mine, theirs in zip(ens.members, members, strict=True):
            mine.load_state_dict(theirs.state_dict())
        return ens.to(first.device)

    @property
    def normalizer(self) -> Normalizer:
        """Member 0's normalizer. :meth:`fit` fits every member's on the same training split, so
        they are equal (it is what the evaluation reads for the data's scale)."""
        return self.members[0].normalizer

    # ------------------------------------------------------------------ prediction
    def predict_next(self, obs: Tensor, action: Tensor, mask: Tensor | None = None) -> Tensor:
        """The members' mean prediction of x_{t+1}, ``(B, T, O)``."""
        return torch.stack([m.predict_next(obs, action, mask) for m in self.members]).mean(0)

    @torch.no_grad()
    def imagine_members(
        self, obs: Tensor, action: Tensor, actions: Tensor, mask: Tensor | None = None
    ) -> Tensor:
        """Every member's own rollout of every candidate (inputs as in :meth:`imagine`):
        ``(E, *actions.shape[:-1], O)``, member ``i``'s in row ``i``. The open-loop evaluation
        scores their mean over members."""
        return torch.stack([m.imagine(obs, action, actions, mask) for m in self.members])

    def _rollout(
        self, obs: Tensor, action: Tensor, actions: Tensor, mask: Tensor, reference: bool
    ) -> Tensor:
        """Trajectory sampling: the protocol's :meth:`DynamicsModel.imagine` with candidate ``c``
        (``(B, N, H, A)``: index ``c`` of ``N``, in every env alike; ``(N, H, A)``: row ``c``)
        rolled out by member ``c % E`` alone, on that member's KV cache. With ``reference``
        every member takes its generic re-encoding rollout."""
        if actions.dim() == 3 and obs.shape[0] > 1:
            # One history per row (B == N): row n and its history go to member n % E.
            return self._route(obs, action, actions, mask, reference, per_row=True)
        if actions.dim() == 3:  # one shared history: its N rows are the candidates
            return self._route(obs, action, actions[None], mask, reference)[0]
        return self._route(obs, action, actions, mask, reference)

    def _imagine(self, obs: Tensor, action: Tensor, actions: Tensor, mask: Tensor) -> Tensor:
        return self._route(obs, action, actions, mask, reference=False)

    def _route(
        self,
        obs: Tensor,
        action: Tensor,
        actions: Tensor,
        mask: Tensor,
        reference: bool,
        per_row: bool = False,
    ) -> Tensor:
        """Candidates ``(B, N, H, A)`` (or, ``per_row``, rows ``(N, H, A)`` with their own
        histories ``(N, T, O)``) split by member, ``c`` on ``c % E``; every member rolls out its
        share only and the results are put back in the candidates' order."""
        e = self.num_members
        dim = 0 if per_row else 1  # the candidates' dimension
        out = obs.new_empty(*actions.shape[:-1], self.obs_dim)  # (B, N, H, O) or (N, H, O)
        for i, m in enumerate(self.members):
            index = [slice(None)] * dim + [slice(i, None, e)]  # candidates i, i + E, ...
            part = actions[tuple(index)]
            if part.shape[dim] == 0:  # fewer candidates than members
                continue
            rows = slice(i, None, e) if per_row else slice(None)  # per row: its own history
            out[tuple(index)] = m.imagine(
                obs[rows], action[rows], part.contiguous(), mask[rows], reference=reference
            )
        return out

    # ------------------------------------------------------------------ checkpoints
    def config_dict(self) -> dict[str, Any]:
        # The member's own config (so a member checkpoint's config reads the same); the init
        # seeds are not config: the weights travel in the state_dict.
        return {"members": self.num_members, "model": self.members[0].config_dict()}

    @classmethod
    def from_config_dict(cls, config: dict[str, Any]) -> TransformerEnsemble:
        if config.keys() != {"members", "model"}:
            raise TypeError(
                f"a TransformerEnsemble config holds 'members' and 'model'; got {sorted(config)}"
            )
        config = dict(config)
        model = config.pop("model")
        return cls(WorldModelConfig(**model), members=config["members"])

    # ------------------------------------------------------------------ training
    def fit(
        self,
        data: EpisodeStore | Any,
        cfg: TrainConfig,
        val_data: EpisodeStore | Any | None = None,
        bootstrap: bool = True,
        logger: Logger | None = None,
    ) -> dict[str, Any]:
        """Train the members one after another with ``train_world_model``; returns the runs'
        history.

        ``data`` and ``val_data`` are what ``train_world_model`` takes; without ``val_data``
        a store's held-out episodes are split off once, with ``cfg.seed``, so every member
        validates on the same episodes. Member ``i`` trains with ``cfg`` and its own seed,
        :func:`~tdm_mbrl.seeds.member_seed` of ``cfg.seed`` (its windows and validation
        draws; no single model and no other ensemble trains with it), each its full
        ``cfg.steps``; its
        ``checkpoint_dir`` and ``log_dir`` are ``member{i}`` folders of ``cfg``'s, and
        ``logger`` is given to every member's run.

        With ``bootstrap`` (an ``EpisodeStore`` only) member ``i`` trains on its bootstrap
        resample (:meth:`bootstrap_counts`, seed ``cfg.seed``, the draw of ``MLPEnsemble.fit``):
        every step of a window from episode ``j`` weighs ``c_ij``, the times the resample drew
        ``j``, in its loss, a weighted mean over the batch's steps, so it learns from its
        resample's windows in its resample's proportions and never from an episode the
        resample left out. Every member's normalizer is fitted on the whole training split,
        as a single model's is. Validation is unweighted; ``cfg.keep`` holds per member.

        Returns:
            ``members``, every member's ``train_world_model`` history, and for the plots the
            members' mean ``train_loss`` and ``val_loss`` at each step, with ``steps``,
            ``seconds`` (all members) and ``kept``.
        """
        if cfg.kstep:
            raise ValueError("an ensemble trains on one-step losses; set kstep=0")
        if isinstance(data, EpisodeStore) and val_data is None:
            data, val_data = validation_split(data, cfg)
        counts = None
        if bootstrap:
            if not isinstance(data, EpisodeStore):
                raise ValueError(
                    "bootstrap resamples episodes: pass an EpisodeStore or bootstrap=False"
                )
            counts = self.bootstrap_counts(data.num_episodes, cfg.seed)  # (E, n)
        e = self.num_members
        histories = []
        for i, member in enumerate(self.members):
            member_cfg = dataclasses.replace(
                cfg,
                seed=member_seed(cfg.seed, e, i),
                checkpoint_dir=_member_dir(cfg.checkpoint_dir, i),
                log_dir=_member_dir(cfg.log_dir, i),
            )
            # The loss weighs the member's steps by its resample's counts, (B, T, 1).
            weights = None if counts is None else _EpisodeWeights(data, counts[i : i + 1])
            history = train_world_model(
                member, data, member_cfg, val_data, logger, window_weights=weights
            )
            histories.append(history)
        return {
            "members": histories,
            "train_loss": _mean_curve([h["train_loss"] for h in histories]),
            "val_loss": _mean_curve([h["val_loss"] for h in histories]),
            # Members stop at their own steps under early stopping: the most any member took
            # (the mean curves end with the member that stopped first).
            "steps": max((h.get("steps") or 0) for h in histories),
            "seconds": sum(h.get("seconds", 0.0) for h in histories),
            "kept": cfg.keep,
        }


def _member_dir(folder: str | None, i: int) -> str | None:
    return None if folder is None else str(Path(folder) / f"member{i}")


def _mean_curve(curves: list[list[tuple[int, float]]]) -> list[tuple[int, float]]:
    """The members' mean loss at each step that every member logged."""
    by_step: dict[int, list[float]] = {}
    for curve in curves:
        for step, value in curve:
            by_step.setdefault(int(step), []).append(float(value))
    return [(s, sum(v) / len(v)) for s, v in sorted(by_step.items()) if len(v) == len(curves)]
