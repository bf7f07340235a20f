"""A TorchRL env whose dynamics are any :class:`~tdm_mbrl.dynamics.DynamicsModel`.

The env state is the current observation plus a fixed-size window of the real (or imagined)
past, stored as ordinary TensorDict entries. TorchRL's planners expand a state to ``N``
candidates and roll it out with :meth:`~torchrl.envs.EnvBase.rollout`; fixed shapes make that
work unchanged. Controllers that own their optimizer use the fast batched :meth:`imagine`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.data import Binary, Bounded, Categorical, Composite, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase

from tdm_mbrl.data import MASK_KEY
from tdm_mbrl.dynamics import DynamicsModel
from tdm_mbrl.envs.tasks import Task, get_task

#: Entries of a ``ModelBasedEnv`` state, per batch element.
OBSERVATION_KEY = "observation"
HISTORY_KEYS = ("history_observation", "history_action", "history_mask")
#: What a non-finite prediction does (see :class:`ModelBasedEnv`).
NONFINITE = ("-inf", "truncate", "raise")
#: Where the reward comes from (see :class:`ModelBasedEnv`).
REWARDS = ("auto", "task", "model")
STATE_KEYS = (OBSERVATION_KEY, *HISTORY_KEYS)


class ModelBasedEnv(ModelBasedEnvBase):
    """TorchRL env that steps a dynamics model and scores steps with the task reward.

    The state (per batch element) holds the context window of ``L = context_length`` steps:

    - ``"observation"`` ``(O,)``: the current x_t;
    - ``"history_observation"`` ``(L-1, O)``: x_{t-L+1..t-1}, left padded at episode start;
    - ``"history_action"`` ``(L-1, A)``: the actions taken after each of those observations;
    - ``"history_mask"`` ``(L-1,)`` bool: True for real entries, False for padding.

    A step feeds the model the window ``history + (x_t, u_t)`` (its last
    ``model.context_length`` steps) and keeps the last prediction as x_{t+1}. The reward is
    ``task.reward_fn(x_t, u_t, x_{t+1})``, or the model's learned reward head where the task
    has no known reward (a :class:`~tdm_mbrl.envs.tasks.GymTask`) or ``reward="model"`` says
    so; termination then comes from the model's termination head where it has one.
    What a prediction that is not finite does is
    ``nonfinite``'s choice: by default it scores ``-inf``, so ranking planners drop that
    candidate instead of crashing. Steps do not track gradients unless ``grad=True``.

    Args:
        model: any :class:`DynamicsModel`, learned or analytic. It is moved to ``device``.
        task: a :class:`Task` or a gym id for :func:`get_task`.
        context_length: ``L``, steps kept in the state; defaults to ``model.context_length``.
            At least 2, so the history entries are never empty.
        device: where the env and the model live; defaults to the model's device.
        real_context: how many real steps (the current one included) :meth:`observe` keeps
            valid; older entries are masked out. Keeping fewer real steps than the model's
            window leaves room for imagined steps, so a plan of ``H`` steps with
            ``real_context + H - 1 <= model.context_length`` never slides the window and runs
            entirely on the model's KV cache; a plan that does not fit re-encodes the whole
            window at every step beyond it (16x slower for MPPI's 20 steps on the default
            context-48 model). ``None`` (the default) keeps plans on the cache: the value is
            chosen from the planner's horizon at its first plan (see :attr:`real_context`).
        batch_size: the env's batch (e.g. ``(B,)``: B imagined episodes at once, as an RL
            agent's training env); empty by default, which accepts states of any batch.
        nonfinite: what a non-finite prediction in :meth:`step` does (:meth:`imagine`, the
            planners' path, always scores it ``-inf``). ``"-inf"``: its reward is ``-inf``
            (right for ranking candidates; it poisons value targets). ``"truncate"``: the
            step ends the episode as truncated (``("next", "truncated")`` True, not
            terminated), with reward 0 and the current observation as the next one, so
            everything stays finite; such a step is not a transition of the model and must
            not be learned from (:func:`~tdm_mbrl.controllers.mbpo.branch_rollouts` drops it
            and counts the branches it cut). A terminal transition would teach an agent that
            the states where the model diverges end the episode with a good reward.
            ``"raise"``: a ValueError.
        grad: let :meth:`step` keep gradients through the model (e.g. to backpropagate an
            imagined return); :meth:`imagine`, the planners' path, never does.
        reward: ``"auto"`` (the task's reward where it is known, else the model's learned
            one), ``"task"`` or ``"model"`` (the learned reward and, where the model has a
            termination head, the learned termination).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tdm_mbrl.envs.pendulum import PendulumDynamics
        >>> env = ModelBasedEnv(PendulumDynamics(), "Pendulum-v1")
        >>> state = env.reset(TensorDict({"observation": torch.tensor([1.0, 0.0, 0.0])}, []))
        >>> env.rollout(5, auto_reset=False, tensordict=state)["next", "reward"].shape
        torch.Size([5, 1])
        >>> env.imagine(state, torch.zeros(8, 5, 1))["next", "reward"].shape
        torch.Size([8, 5, 1])
    """

    def __init__(
        self,
        model: DynamicsModel,
        task: Task | str,
        context_length: int | None = None,
        device: torch.device | str | None = None,
        real_context: int | None = None,
        batch_size: Sequence[int] | torch.Size = (),
        nonfinite: str = "-inf",
        grad: bool = False,
        reward: str = "auto",
    ) -> None:
        task = get_task(task) if isinstance(task, str) else task
        if reward not in REWARDS:
            raise ValueError(f"reward must be one of {', '.join(REWARDS)}; got {reward!r}")
        learned = reward == "model" or (reward == "auto" and not task.known_reward)
        heads = model.heads
        if learned and (heads is None or not heads.has_reward):
            raise ValueError(
                f"{task.env_id} has no known reward, so the model must learn it, but "
                f"{type(model).__name__} has no reward head (WorldModelConfig(reward=True))"
                if not task.known_reward
                else f"reward='model' needs a model with a reward head; {type(model).__name__} has none"
            )
        if not task.known_reward and (heads is None or not heads.has_termination):
            raise ValueError(
                f"{task.env_id} has no known termination; the model needs a termination head "
                "(WorldModelConfig(termination=True))"
            )
        if nonfinite not in NONFINITE:
            raise ValueError(f"nonfinite must be one of {', '.join(NONFINITE)}; got {nonfinite!r}")
        if (model.obs_dim, model.action_dim) != (task.obs_dim, task.action_dim):
            raise ValueError(
                f"model has obs_dim={model.obs_dim}, action_dim={model.action_dim}; "
                f"task {task.env_id} has obs_dim={task.obs_dim}, action_dim={task.action_dim}"
            )
        if context_length is not None and context_length < 1:
            raise ValueError(f"context_length must be >= 1, got {context_length}")
        device = torch.device(device) if device is not None else model.device
        batch = torch.Size(batch_size)
        super().__init__(model, device=device, batch_size=batch)
        self.task = task
        self.nonfinite, self.grad = nonfinite, bool(grad)
        self.learned_reward = learned
        self.learned_termination = learned and heads is not None and heads.has_termination
        self.context_length = max(2, context_length or model.context_length)
        # The model never sees more steps than it was built for; the state may keep more.
        self.model_window = max(1, min(self.context_length, model.context_length))
        if real_context is not None and not 1 <= real_context <= self.context_length:
            raise ValueError(
                f"real_context must be in [1, context_length={self.context_length}], got {real_context}"
            )
        self._real_context = real_context  # None: chosen from the plan horizon
        self._plan_horizon: int | None = None  # the longest plan imagine() was asked for
        obs_dim, act_dim, k = task.obs_dim, task.action_dim, self.context_length - 1
        self.observation_spec = Composite(
            observation=Unbounded((*batch, obs_dim), device=device),
            history_observation=Unbounded((*batch, k, obs_dim), device=device),
            history_action=Unbounded((*batch, k, act_dim), device=device),
            history_mask=Binary(n=k, shape=(*batch, k), device=device, dtype=torch.bool),
            shape=batch,
        )
        low, high = (
            b.to(device).expand(*batch, act_dim) for b in (task.action_low, task.action_high)
        )
        self.action_spec = Bounded(low, high, (*batch, act_dim), device=device)
        self.reward_spec = Unbounded((*batch, 1), device=device)
        flag = Categorical(2, (*batch, 1), device=device, dtype=torch.bool)
        self.done_spec = Composite(
            done=flag, terminated=flag.clone(), truncated=flag.clone(), shape=batch
        )
        self._gym_env: Any = None
        self._next_seed: int | None = 0

    @property
    def model(self) -> DynamicsModel:
        return self.world_model

    @property
    def real_context(self) -> int:
        """Real steps (the current one included) that :meth:`observe` keeps valid.

        The constructor's ``real_context`` when one was given. Otherwise it is chosen so that
        plans run on the model's KV cache: after the first :meth:`imagine` of ``H`` steps (a
        planner's first plan) it is ``model.context_length - H + 1`` (within ``[1,
        context_length]``; the longest ``H`` asked for counts); before any plan, and for a
        Markov model (``context_length`` 1, which reads no history), ``context_length``.

        Example:
            >>> from tdm_mbrl.world_model import TransformerWorldModel, WorldModelConfig
            >>> model = TransformerWorldModel(WorldModelConfig(3, 1, context_length=16))
            >>> env = ModelBasedEnv(model, "Pendulum-v1")
            >>> state = env.reset(TensorDict({"observation": torch.zeros(3)}, []))
            >>> before = env.real_context
            >>> _ = env.imagine(state, torch.zeros(4, 10, 1))  # a plan of 10 steps
            >>> before, env.real_context  # 7 real + 10 imagined - 1 = 16 steps: on the cache
            (16, 7)
        """
        if self._real_context is not None:
            return self._real_context
        if self._plan_horizon is None or self.model.context_length <= 1:
            return self.context_length
        fits = self.model.context_length - self._plan_horizon + 1
        return max(1, min(self.context_length, fits))

    @real_context.setter
    def real_context(self, value: int | None) -> None:
        if value is not None and not 1 <= value <= self.context_length:
            raise ValueError(
                f"real_context must be in [1, context_length={self.context_length}] or None, "
                f"got {value}"
            )
        self._real_context = value

    # ----------------------------------------------------------------- state handling
    def _context(self, state: TensorDictBase) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """``obs (*B, O)``, ``hist_obs (*B, L-1, O)``, ``hist_act (*B, L-1, A)``, ``mask``.

        Missing history entries mean a fresh episode (all padding).
        """
        batch = state.batch_size
        obs = state.get(OBSERVATION_KEY, None)
        if obs is None:
            raise ValueError(f"state has no {OBSERVATION_KEY!r} entry: {list(state.keys())}")
        obs = self._check(obs, (*batch, self.task.obs_dim), OBSERVATION_KEY)
        present = [key in state.keys() for key in HISTORY_KEYS]
        if not any(present):
            return (obs, *self._fresh_history(batch))
        if not all(present):
            raise ValueError(f"state must hold all of {HISTORY_KEYS} or none of them")
        k = self.context_length - 1
        hist_obs = self._check(
            state.get("history_observation"), (*batch, k, self.task.obs_dim), "history_observation"
        )
        hist_act = self._check(
            state.get("history_action"), (*batch, k, self.task.action_dim), "history_action"
        )
        mask = self._check(state.get("history_mask"), (*batch, k), "history_mask", torch.bool)
        return obs, hist_obs, hist_act, mask

    def _check(
        self, x: Any, shape: tuple[int, ...], name: str, dtype: torch.dtype = torch.float32
    ) -> Tensor:
        x = torch.as_tensor(x, device=self.device)
        if x.shape != torch.Size(shape):
            raise ValueError(
                f"{name} has shape {tuple(x.shape)}, expected {tuple(shape)} "
                f"(batch dims first; context_length={self.context_length})"
            )
        return x.to(dtype)

    def _fresh_history(self, batch: torch.Size) -> tuple[Tensor, Tensor, Tensor]:
        k, dev = self.context_length - 1, self.device
        return (
            torch.zeros(*batch, k, self.task.obs_dim, device=dev),
            torch.zeros(*batch, k, self.task.action_dim, device=dev),
            torch.zeros(*batch, k, dtype=torch.bool, device=dev),
        )

    @staticmethod
    def _window(
        obs: Tensor, action: Tensor | None, hist_obs: Tensor, hist_act: Tensor, mask: Tensor
    ) -> tuple[Tensor, Tensor, Tensor]:
        """The ``L``-step window ``history + (x_t, u_t)``: ``(*B, L, O)``, ``(*B, L, A)``, mask.

        Without ``action`` the actions stay the ``L-1`` real ones (``DynamicsModel.imagine``'s
        history convention).
        """
        if action is not None:
            hist_act = torch.cat([hist_act, action.unsqueeze(-2)], dim=-2)
        return (
            torch.cat([hist_obs, obs.unsqueeze(-2)], dim=-2),
            hist_act,
            torch.cat([mask, mask.new_ones(*mask.shape[:-1], 1)], dim=-1),
        )

    @staticmethod
    def _drop_oldest(window: tuple[Tensor, Tensor, Tensor]) -> tuple[Tensor, Tensor, Tensor]:
        """From an ``L``-step window to the ``L-1``-step history of the next state."""
        return window[0][..., 1:, :], window[1][..., 1:, :], window[2][..., 1:]

    def _push(
        self, obs: Tensor, action: Tensor, hist_obs: Tensor, hist_act: Tensor, mask: Tensor
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Shift the context by one step: (x_t, u_t) becomes the newest history entry."""
        return self._drop_oldest(self._window(obs, action, hist_obs, hist_act, mask))

    def _state(
        self, obs: Tensor, hist: tuple[Tensor, Tensor, Tensor], batch: torch.Size
    ) -> TensorDict:
        return TensorDict(
            dict(zip(STATE_KEYS, (obs, *hist), strict=True)), batch_size=batch, device=self.device
        )

    def _score(self, obs: Tensor, action: Tensor, next_obs: Tensor) -> tuple[Tensor, Tensor]:
        """Reward and termination ``(...,)`` (the task's or the learned ones); non-finite
        predictions score ``-inf``."""
        model = self.model
        if self.learned_reward:
            reward = model.predict_reward(obs, action, next_obs)
        else:
            reward = self.task.reward_fn(obs, action, next_obs)
        if self.learned_termination:
            terminated = model.predict_terminated(obs, action, next_obs)
        else:
            terminated = self.task.termination_fn(obs, action, next_obs)
        bad = ~torch.isfinite(next_obs).all(-1) | torch.isnan(reward)
        reward = reward.masked_fill(bad, -math.inf)
        return reward, terminated

    def _settle(
        self, obs: Tensor, action: Tensor, next_obs: Tensor
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """``next_obs``, reward, termination and truncation of a step, non-finite predictions
        handled as ``nonfinite`` says."""
        bad = ~torch.isfinite(next_obs).all(-1)  # (*B,)
        if self.nonfinite == "raise" and bool(bad.any()):
            raise ValueError(
                f"the model predicted a non-finite next observation for {int(bad.sum())} of "
                f"{bad.numel()} states (ModelBasedEnv(nonfinite='raise'))"
            )
        truncate = self.nonfinite == "truncate"
        if truncate:
            next_obs = torch.where(bad.unsqueeze(-1), obs, next_obs)
        reward, terminated = self._score(obs, action, next_obs)
        if not truncate:
            return next_obs, reward, terminated, torch.zeros_like(terminated)
        bad = bad | ~torch.isfinite(reward)  # a learned reward can fail on its own
        reward = reward.masked_fill(bad, 0.0)
        return next_obs, reward, terminated & ~bad, bad

    # ------------------------------------------------------------------ TorchRL API
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        if tensordict is not None and OBSERVATION_KEY in tensordict.keys():
            batch = tensordict.batch_size
            obs, *hist = self._context(tensordict)
        else:
            batch = tensordict.batch_size if tensordict is not None else self.batch_size
            reset = tensordict.get("_reset", None) if tensordict is not None else None
            obs = self._sample_starts(batch, reset)
            hist = self._fresh_history(batch)
        out = self._state(obs, tuple(hist), batch)
        done = torch.zeros(*batch, 1, dtype=torch.bool, device=self.device)
        out.set("done", done)
        out.set("terminated", done.clone())
        out.set("truncated", done.clone())
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        with torch.set_grad_enabled(self.grad):
            return self._model_step(tensordict)

    def _model_step(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.batch_size
        obs, hist_obs, hist_act, mask = self._context(tensordict)
        action = self._check(tensordict.get("action"), (*batch, self.task.action_dim), "action")
        window = self._window(obs, action, hist_obs, hist_act, mask)  # (*B, L, ...)
        w = self.model_window
        window_obs, window_act = (x[..., -w:, :].reshape(-1, w, x.shape[-1]) for x in window[:2])
        next_obs = self.model.predict_next(
            window_obs, window_act, window[2][..., -w:].reshape(-1, w)
        )[:, -1].reshape(obs.shape)  # (*B, O)
        hist = self._drop_oldest(window)
        next_obs, reward, terminated, truncated = self._settle(obs, action, next_obs)
        out = self._state(next_obs, hist, batch)
        out.set("reward", reward.unsqueeze(-1))
        out.set("terminated", terminated.unsqueeze(-1))
        out.set("truncated", truncated.unsqueeze(-1))
        out.set("done", (terminated | truncated).unsqueeze(-1))
        return out

    def _set_seed(self, seed: int | None) -> None:
        # Seeds the next gym reset that draws a start state; later draws continue its RNG.
        self._next_seed = seed

    def _sample_starts(self, batch: torch.Size, reset: Tensor | None) -> Tensor:
        """Start observations from the task's gym env, ``(*batch, O)``.

        With a partial ``"_reset"`` mask only those entries are drawn (the rest are zeros and
        are discarded by TorchRL).
        """
        n = math.prod(batch)
        needed = (
            torch.ones(n, dtype=torch.bool) if reset is None else reset.reshape(n, -1).any(-1).cpu()
        )
        obs = torch.zeros(n, self.task.obs_dim)
        if self._gym_env is None:
            self._gym_env = self.task.make_env()
        for i in needed.nonzero().flatten().tolist():
            start, _ = self._gym_env.reset(seed=self._next_seed)
            self._next_seed = None
            obs[i] = torch.as_tensor(start, dtype=torch.float32)
        return obs.reshape(*batch, self.task.obs_dim).to(self.device)

    def close(self, *, raise_if_closed: bool = True) -> None:
        """Close the gym env used to draw start states (if one was made)."""
        if self._gym_env is not None:
            self._gym_env.close()
            self._gym_env = None
        super().close(raise_if_closed=raise_if_closed)

    # ------------------------------------------------------------- controller API
    def observe(self, state: TensorDictBase, action: Any, next_observation: Any) -> TensorDict:
        """Push a real transition into the context: the state after ``action`` was taken.

        Args:
            state: batch ``[]`` or ``[N]`` state with ``"observation"`` (history optional).
            action: ``(*B, A)`` the model-space action applied to the real env.
            next_observation: ``(*B, O)`` what the real env returned.
        Returns:
            a new state whose ``"observation"`` is ``next_observation``.
        """
        batch = state.batch_size
        obs, *hist = self._context(state)
        action = self._check(action, (*batch, self.task.action_dim), "action")
        next_obs = self._check(next_observation, (*batch, self.task.obs_dim), "next_observation")
        if not (torch.isfinite(action).all() and torch.isfinite(next_obs).all()):
            raise ValueError("observe() got a non-finite action or observation")
        hist_obs, hist_act, mask = self._push(obs, action, *hist)
        keep = self.real_context - 1
        if keep < mask.shape[-1]:
            mask = mask.clone()
            mask[..., : mask.shape[-1] - keep] = False
        return self._state(next_obs, (hist_obs, hist_act, mask), batch)

    def state_from_window(self, window: TensorDictBase) -> TensorDict:
        """The state at the last step of real windows ``[*B, T]`` (e.g. from
        ``EpisodeStore.sample_windows``): ``"observation"`` is that step's x_t and the history
        holds the ``T - 1`` steps before it, with their actions, in the window's mask (TorchRL's
        ``("collector", "mask")``, :data:`~tdm_mbrl.data.MASK_KEY`; all real without one). Histories longer than
        ``context_length - 1`` keep the newest entries; shorter ones are left padded. Pass the
        result to :meth:`reset` (or use it as a state) to imagine from real history, e.g. to
        branch model rollouts from replay-buffer states.

        Example:
            >>> from tdm_mbrl.envs.pendulum import PendulumDynamics
            >>> env = ModelBasedEnv(PendulumDynamics(), "Pendulum-v1", context_length=4)
            >>> w = TensorDict({"observation": torch.randn(2, 6, 3),
            ...                 "action": torch.randn(2, 6, 1)}, [2, 6])
            >>> s = env.state_from_window(w)
            >>> s["history_observation"].shape, bool((s["observation"] == w["observation"][:, -1]).all())
            (torch.Size([2, 3, 3]), True)
        """
        if window.batch_dims < 1:
            raise ValueError(f"windows need a time dimension [*B, T], got {window.batch_size}")
        *batch, t = window.batch_size
        obs = self._check(
            window.get(OBSERVATION_KEY), (*batch, t, self.task.obs_dim), "observation"
        )
        act = self._check(window.get("action"), (*batch, t, self.task.action_dim), "action")
        mask = window.get(MASK_KEY, None)
        mask = torch.ones(*batch, t, dtype=torch.bool) if mask is None else mask.bool()
        if not bool(mask[..., -1].all()):
            raise ValueError("the last step of every window must be real (mask True)")
        k = self.context_length - 1
        hist = [x[..., :-1, :][..., -k:, :] for x in (obs, act)] + [mask[..., :-1][..., -k:]]
        pad = k - hist[2].shape[-1]
        if pad:  # left padding, as at an episode start
            d = len(batch)  # the time dimension of every history entry
            fresh = self._fresh_history(torch.Size(batch))
            hist = [
                torch.cat([f.narrow(d, 0, pad), h.to(f.device, f.dtype)], dim=d)
                for f, h in zip(fresh, hist, strict=True)
            ]
        # Padding holds zeros, as in a fresh history (a store's windows repeat the first step).
        real = hist[2].unsqueeze(-1)
        hist = [torch.where(real, hist[0], 0.0), torch.where(real, hist[1], 0.0), hist[2]]
        hist = [h.to(self.device) for h in hist]
        return self._state(obs[..., -1, :].to(self.device), tuple(hist), torch.Size(batch))

    @property
    def particles(self) -> int | None:
        """``P``, the particles :meth:`imagine` rolls every candidate out with, where the model
        samples its rollouts (a model whose ``samples`` is True, such as
        :class:`~tdm_mbrl.baselines.ProbabilisticEnsemble` with ``propagation="ts"``, and
        which provides ``particles`` and ``imagine_particles``); None where rollouts are
        deterministic (one trajectory per candidate)."""
        model = self.model
        return int(model.particles) if getattr(model, "samples", False) else None

    @torch.no_grad()
    def imagine(
        self,
        state: TensorDictBase,
        actions: Tensor,
        generator: torch.Generator | Sequence[torch.Generator] | None = None,
    ) -> TensorDict:
        """Roll candidate action sequences ``H`` steps from ``state`` with ``model.imagine``.

        Args:
            state: with ``(N, H, A)`` actions, batch ``[]`` or ``[1]`` (one context shared by
                all candidates) or ``[N]``; with ``(B, N, H, A)`` actions, batch ``[B]``: ``N``
                candidates for each of ``B`` envs, planned in one pass.
            actions: the candidates u_t..u_{t+H-1}, ``(N, H, A)`` or ``(B, N, H, A)``.
            generator: the noise of a model that samples (see :attr:`particles`): one
                generator per env of the state (a sequence of ``B``, env ``b``'s particles drawn
                from generator ``b``: a planner's per-env generators), one for all, or None
                (the global torch RNG). Deterministic models ignore it.
        Returns:
            TensorDict ``[N, H]`` (or ``[B, N, H]``) with ``"observation"``, ``"action"``, and
            ``("next", ...)`` ``"observation"`` ``(..., O)``, ``"reward"``, ``"terminated"``,
            ``"done"`` ``(..., 1)``. Termination is absorbing: from the first terminated step
            on, ``terminated`` stays True and every later step earns ``task.terminal_reward``
            (0 for Acrobot, as in TorchRL's planners which zero rewards after ``done``).
            Where the model samples, every candidate is rolled out by its :attr:`particles`
            ``P`` and the TensorDict has a particle dimension before the horizon,
            ``[N, P, H]`` (or ``[B, N, P, H]``): every particle's own trajectory, rewards and
            termination.
        """
        actions = torch.as_tensor(actions, device=self.device, dtype=torch.float32)
        a = self.task.action_dim
        if actions.ndim not in (3, 4) or actions.shape[-1] != a:
            raise ValueError(
                f"actions has shape {tuple(actions.shape)}, expected (N, H, {a}) or (B, N, H, {a})"
            )
        *lead, h, _ = actions.shape
        if state.batch_dims == 0:
            state = state.unsqueeze(0)
        if actions.ndim == 4:
            if tuple(state.batch_size) != (lead[0],):
                raise ValueError(
                    f"state has batch size {tuple(state.batch_size)}; (B, N, H, A) actions "
                    f"need one state per env, [{lead[0]}]"
                )
        elif state.batch_dims != 1 or state.batch_size[0] not in (1, lead[0]):
            raise ValueError(
                f"state has batch size {tuple(state.batch_size)}; expected [], [1] or [{lead[0]}]"
            )
        obs, hist_obs, hist_act, mask = self._context(state)  # (B, O), (B, L-1, ...)
        if self._real_context is None:  # the plan horizon sets real_context (see there)
            self._plan_horizon = max(self._plan_horizon or 0, h)
        w = self.model_window
        window_obs, window_act, window_mask = self._window(obs, None, hist_obs, hist_act, mask)
        obs_hist, mask_hist = window_obs[:, -w:], window_mask[:, -w:]  # (B, w, O), (B, w)
        act_hist = window_act[:, self.context_length - w :]  # (B, w-1, A)
        particles = self.particles
        if particles is None:
            next_obs = self.model.imagine(obs_hist, act_hist, actions, mask_hist)  # (*lead, H, O)
        else:  # (*lead, P, H, O): every particle's own trajectory
            next_obs = self.model.imagine_particles(
                obs_hist, act_hist, actions, mask_hist, generator=generator
            )
            actions = actions.unsqueeze(-3).expand(*lead, particles, h, a)
        rows = next_obs.shape[:-2]  # (*lead) or (*lead, P)
        # x_t for every candidate (and particle): (B, 1, .., 1, O), with B == 1 or B == N for
        # (N, H, A) candidates, broadcast to (*rows, 1, O)
        start = obs.reshape(obs.shape[0], *[1] * len(rows), -1).expand(*rows, 1, -1)
        prev_obs = torch.cat([start, next_obs[..., :-1, :]], dim=-2)
        reward, terminated = self._score(prev_obs, actions, next_obs)  # (*rows, H)
        steps_done = terminated.to(torch.int64).cumsum(dim=-1)
        reward = torch.where(
            steps_done > terminated.to(torch.int64), self.task.terminal_reward, reward
        )
        terminated = (steps_done > 0).unsqueeze(-1)
        return TensorDict(
            {
                "observation": prev_obs,
                "action": actions,
                "next": {
                    "observation": next_obs,
                    "reward": reward.unsqueeze(-1),
                    "terminated": terminated,
                    "done": terminated.clone(),
                },
            },
            batch_size=[*rows, h],
            device=self.device,
        )


__all__ = ["HISTORY_KEYS", "STATE_KEYS", "ModelBasedEnv"]
