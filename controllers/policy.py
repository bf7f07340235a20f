"""Planning policies: TensorDict modules that plan through a :class:`ModelBasedEnv`.

A policy reads ``"observation"`` and writes ``"action"``, so it drops into
``torchrl.envs.GymEnv(...).rollout(policy=...)``; :meth:`act` does the same on numpy arrays
for a plain Gymnasium loop. Between calls it keeps the real context (the last observations and
the actions it sent) in the model-based env's state, so a transformer world model sees the
true history, not its own predictions.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor

from tdm_mbrl.controllers.optim import CEMOptimizer, MPPIOptimizer, SamplingSettings
from tdm_mbrl.envs.model_based import STATE_KEYS, ModelBasedEnv
from tdm_mbrl.envs.tasks import Task, get_task

#: A value function on observations, ``V((..., O)) -> (...)`` (e.g.
#: :class:`~tdm_mbrl.controllers.value.SACValue`).
Value = Callable[[Tensor], Tensor]
#: A policy prior, ``prior(observation (R, O), noise (R, A)) -> action (R, A)``: ``noise`` is
#: standard normal (zero for the prior's own, deterministic sequence), for a stochastic policy
#: to draw its action from (e.g. :class:`~tdm_mbrl.controllers.value.ActorPrior`).
Prior = Callable[[Tensor, Tensor], Tensor]


@dataclass
class ObjectiveSettings:
    """What a planner maximizes besides the imagined rewards: the discount and the number of
    policy-prior candidates. The value function and the prior are callables, given to the
    planner (:class:`~tdm_mbrl.controllers.MPPI`, :class:`~tdm_mbrl.controllers.CEM`) beside
    these; the defaults are today's plain sum of rewards.

    Example:
        >>> ObjectiveSettings(gamma=0.99, prior_samples=8)
        ObjectiveSettings(gamma=0.99, prior_samples=8)
    """

    # discount of the imagined rewards and the terminal value; None: the agent's own discount
    # where the value is an agent's critics (SACAgent.planner: V is in the units of rewards
    # discounted that way), else 1 (the plain sum)
    gamma: float | None = None
    # candidates (of num_samples) that are the prior's sequences, where a prior is given: the
    # first is its deterministic sequence, the others drawn with noise (TD-MPC2: 24 of 512)
    prior_samples: int = 1

    def __post_init__(self) -> None:
        if self.gamma is not None and not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"gamma must be in (0, 1] or None, got {self.gamma}")
        if self.prior_samples < 0:
            raise ValueError(f"prior_samples must be >= 0, got {self.prior_samples}")
        self.gamma = None if self.gamma is None else float(self.gamma)
        self.prior_samples = int(self.prior_samples)


def _one_hot_argmax(action: Tensor) -> Tensor:
    # Discrete tasks are planned in a relaxed one-hot space; the model was trained on one-hots.
    return torch.nn.functional.one_hot(action.argmax(-1), action.shape[-1]).to(action.dtype)


def _identity(action: Tensor) -> Tensor:
    return action


class _ActionPolicy(TensorDictModuleBase):
    """Shared plumbing: ``"observation"`` in, ``"action"`` out, plus :meth:`act`, for one env
    or ``K`` envs at once.

    The first call after a full :meth:`reset` fixes the number of envs ``K`` of the episodes
    that start there (``(O,)`` observations: one env); the policy keeps one context, warm
    start and generator per env.
    """

    batched = True  # act((K, O)) controls K envs at once; run_closed_loop relies on it

    def __init__(self, obs_dim: int, action_dim: int, device: torch.device) -> None:
        super().__init__()
        self.in_keys = ["observation"]
        self.out_keys = ["action"]
        self.obs_dim, self.action_dim = int(obs_dim), int(action_dim)
        self._device = torch.device(device)
        self._num_envs: int | None = None  # K of the current episodes; None: not started
        self._seeds: list[int] | None = None

    def reset(
        self, envs: Tensor | Sequence[bool] | None = None, seeds: Sequence[int] | None = None
    ) -> None:
        """Start new episodes: for every env, or for the envs where the ``(K,)`` bool mask
        ``envs`` is True (the others go on).

        ``seeds`` (a full reset only) gives the random seed of each of the next ``K`` envs;
        by default every env uses the policy's ``seed``, as a policy on one env does.
        """
        if envs is None:
            self._num_envs = None
            self._seeds = None if seeds is None else [int(s) for s in seeds]
            return
        if seeds is not None:
            raise ValueError("seeds are given with a full reset (envs=None), not a partial one")
        if self._num_envs is None:
            return  # nothing started yet: the next call starts every env fresh anyway
        mask = torch.as_tensor(envs, dtype=torch.bool, device=self._device).reshape(-1)
        if mask.numel() != self._num_envs:
            raise ValueError(
                f"envs mask has {mask.numel()} entries; the episodes run {self._num_envs} envs"
            )
        if bool(mask.all()):
            self.reset(seeds=self._seeds)  # every env restarts, with the seeds it had
        elif bool(mask.any()):
            self._reset_envs(mask)

    def _start(self, num_envs: int, seeds: list[int]) -> None:
        """Set up ``num_envs`` fresh episodes with these seeds (the first call after reset)."""
        raise NotImplementedError

    def _reset_envs(self, mask: Tensor) -> None:
        """Restart the episodes of the envs in ``mask`` (``(K,)`` bool) before the next call."""
        raise NotImplementedError

    def _act(self, obs: Tensor) -> Tensor:
        """``(K, O)`` float32 observations on the policy's device -> ``(K, A)`` actions."""
        raise NotImplementedError

    def _batch_obs(self, obs: Tensor | np.ndarray) -> Tensor:
        """``(O,)`` or ``(K, O)`` observations as a ``(K, O)`` float32 tensor, checked."""
        obs = torch.as_tensor(obs, dtype=torch.float32, device=self._device)
        if obs.ndim == 1 and obs.shape[0] == self.obs_dim:
            obs = obs[None]
        if obs.ndim != 2 or obs.shape[1] != self.obs_dim:
            raise ValueError(
                f"{type(self).__name__} expected an observation ({self.obs_dim},) or a batch "
                f"(K, {self.obs_dim}), got shape {tuple(obs.shape)}"
            )
        if not bool(torch.isfinite(obs).all()):
            raise ValueError(f"observation contains NaN or inf: {obs}")
        k = obs.shape[0]
        if self._num_envs is None:
            seeds = self._seeds if self._seeds is not None else [self.seed] * k
            if len(seeds) != k:
                raise ValueError(f"reset() gave {len(seeds)} seeds for a batch of {k} envs")
            self._start(k, seeds)
            self._num_envs = k
        elif k != self._num_envs:
            raise ValueError(
                f"got observations of {k} envs; these episodes started with {self._num_envs} "
                "(call reset() to start episodes on another number of envs)"
            )
        return obs

    @property
    def seed(self) -> int:
        """The seed every env uses unless :meth:`reset` was given others."""
        raise NotImplementedError

    @torch.no_grad()
    def act(self, obs: np.ndarray | Tensor) -> np.ndarray:
        """Actions as a float32 numpy array: ``(A,)`` for an ``(O,)`` observation, ``(K, A)``
        for a batch ``(K, O)`` of envs."""
        batch = self._batch_obs(obs)
        action = self._act(batch).cpu().numpy()
        return action[0] if np.ndim(obs) == 1 else action

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        # TorchRL's InitTracker marks episode starts; honour it so rollouts need no manual
        # reset: every env whose "is_init" is True starts a new episode.
        is_init = tensordict.get("is_init", None)
        if is_init is not None and bool(is_init.any()):
            if self._num_envs is None or bool(is_init.all()):
                self.reset(seeds=self._seeds)  # keeps the per-env seeds reset() was given
            else:
                self.reset(envs=is_init.reshape(-1))
        obs = tensordict.get("observation").reshape(-1, self.obs_dim)
        action = self._act(self._batch_obs(obs))  # (K, A)
        tensordict.set("action", action.reshape(*tensordict.batch_size, self.action_dim))
        return tensordict


class PlanningPolicy(_ActionPolicy):
    """Receding-horizon control through a :class:`ModelBasedEnv` with a sampling optimizer.

    At every call the policy updates its real context (``env.reset`` at an episode start, then
    ``env.observe(state, last_action, observation)``), maximizes the sum of imagined rewards
    ``env.imagine(state, actions)[("next", "reward")]`` over ``(K, N, H, A)`` candidate
    sequences, ``N`` for each of the ``K`` envs it controls, in one batched pass, and returns
    the first action of each env's plan. Where the env's model samples (PETS's ensemble with
    trajectory sampling, ``env.particles``), a candidate's score is the mean of that sum over
    its particles.

    With a learned value (TD-MPC's and LOOP's short horizon and terminal value) the objective
    is ``sum_{k<H} gamma^k r_k + gamma^H V(x_H)``: a predicted termination ends the sum (the
    env scores the steps after it ``task.terminal_reward``, 0 for every built-in task, and no
    value is added). With a policy prior, ``prior_samples`` of the ``N`` candidates are the
    prior's own sequences, rolled from the current state through the env once per call
    (TD-MPC2's policy trajectories): the optimizer scores and weights them with its samples,
    and its warm start is unchanged. The defaults (``gamma=1``, no value, no prior) are the
    plain sum of rewards. Every env has its own warm start and its own seeded generators, the
    optimizer's for the candidates and the policy's for the model's noise (seeded from the
    same per-env seed, on a stream of its own), so env ``k`` of a batched run gets exactly
    the actions of a run on that env alone with the same seed (up to float rounding), and
    the global torch seed changes nothing. On a discrete task the optimizer searches
    the continuous relaxation ``[0, 1]^A`` and every candidate step is scored as the one-hot
    of its argmax. Use :class:`MPPI` or :class:`CEM` rather than this class directly.

    Call :meth:`reset` at every episode start (:func:`run_closed_loop` does), or put TorchRL's
    ``InitTracker`` on the env: a true ``"is_init"`` entry resets that env's episode.

    Args:
        env: the model-based env (learned or exact dynamics) that scores candidates.
        settings: the optimizer's settings (:attr:`Settings`: ``MPPISettings`` for MPPI,
            ``CEMSettings`` for CEM); None: their defaults.
        value: ``V((..., O)) -> (...)``, the value of the state the horizon ends in, or None.
        prior: ``prior(observation, noise) -> action`` (see :data:`Prior`), or None: with a
            prior, ``prior_samples`` candidates are its deterministic sequence and
            ``prior_samples - 1`` drawn with noise from the env's own generator (at most
            ``num_samples - 1``).
        **overrides: fields of ``settings`` (``horizon=10``) or of :class:`ObjectiveSettings`
            (``gamma``, ``prior_samples``) to replace; any other name is a ``TypeError``.

    Example:
        >>> from tdm_mbrl.envs.model_based import ModelBasedEnv
        >>> from tdm_mbrl.envs.pendulum import PendulumDynamics
        >>> from tdm_mbrl.controllers.mppi import MPPI
        >>> policy = MPPI(ModelBasedEnv(PendulumDynamics(), "Pendulum-v1"), horizon=10,
        ...               num_samples=32)
        >>> policy.act(np.array([1.0, 0.0, 0.0], dtype=np.float32)).shape
        (1,)
        >>> policy.reset()  # three envs at once from here on
        >>> policy.act(np.zeros((3, 3), dtype=np.float32)).shape
        (3, 1)
    """

    #: The optimizer's settings dataclass and the optimizer it configures (MPPI's, CEM's).
    Settings: ClassVar[type[SamplingSettings]]
    Optimizer: ClassVar[type[MPPIOptimizer] | type[CEMOptimizer]]

    def __init__(
        self,
        env: ModelBasedEnv,
        settings: SamplingSettings | None = None,
        *,
        value: Value | None = None,
        prior: Prior | None = None,
        **overrides: Any,
    ) -> None:
        settings, objective = split_settings(self.Settings, settings, overrides)
        optimizer = self.Optimizer.for_task(
            env.task, device=env.device, **dataclasses.asdict(settings)
        )
        if value is not None and not callable(value):
            raise ValueError(f"value must be a callable on observations, got {value!r}")
        if prior is not None and not callable(prior):
            raise ValueError(f"prior must be a callable (observation, noise), got {prior!r}")
        if prior is not None and objective.prior_samples >= optimizer.num_samples:
            raise ValueError(
                f"prior_samples={objective.prior_samples} leaves no room for samples: give at "
                f"most num_samples - 1 = {optimizer.num_samples - 1}"
            )
        task = env.task
        super().__init__(task.obs_dim, task.action_dim, env.device)
        self.env = env
        self.task = task
        self.optimizer = optimizer
        self.horizon = optimizer.horizon
        self.gamma = 1.0 if objective.gamma is None else objective.gamma
        self.value = value
        self.prior = prior
        self.prior_samples = objective.prior_samples if prior is not None else 0
        self._postprocess = _one_hot_argmax if task.discrete else _identity
        self._state: TensorDictBase | None = None
        self._last_action: Tensor | None = None
        self._fresh: Tensor | None = None  # (K,) envs whose episode restarts at the next call
        self.last_plan: Tensor | None = None
        # One generator per env for the model's sampling noise, and the seed of each env; and
        # one per env for the prior's noise, on a stream of its own.
        self._noise_generators: list[torch.Generator] = []
        self._noise_seeds: list[int] = []
        self._prior_generators: list[torch.Generator] = []
        self._prior_seeds: list[int] = []

    @property
    def seed(self) -> int:
        return self.optimizer.seed

    def state_dict(self, *args: Any, **kwargs: Any) -> dict[str, Any]:  # type: ignore[override]
        """Everything the next action depends on besides the env's model and the value and
        prior callables (which are saved with their owners): the episodes' envs and seeds,
        the optimizer's warm starts and generators, the noise and prior generators and the
        real context, so a planner restored mid-episode acts as this one would
        (:class:`~tdm_mbrl.resume.LoopCheckpoint`). A planner has no weights of its own."""

        def plain(x: Any) -> Any:
            if isinstance(x, TensorDictBase):
                return {"tensordict": x.to_dict(), "batch_size": list(x.batch_size)}
            return None if x is None else x.detach().cpu().clone()

        return {
            "num_envs": self._num_envs,
            "seeds": self._seeds,
            "optimizer": self.optimizer.state_dict(),
            "noise_seeds": list(self._noise_seeds),
            "prior_seeds": list(self._prior_seeds),
            "noise": [g.get_state() for g in self._noise_generators],
            "prior": [g.get_state() for g in self._prior_generators],
            "context": plain(self._state),
            "last_action": plain(self._last_action),
            "fresh": plain(self._fresh),
            "last_plan": plain(self.last_plan),
            "plan_horizon": self.env._plan_horizon,  # what the env's real context follows
        }

    def load_state_dict(self, state: Mapping[str, Any], *args: Any, **kwargs: Any) -> None:  # type: ignore[override]
        """Continue from :meth:`state_dict`."""
        dev = self._device

        def tensor(x: Any) -> Any:
            if isinstance(x, Mapping):
                return TensorDict(x["tensordict"], batch_size=x["batch_size"], device=dev)
            return None if x is None else x.to(dev)

        self._num_envs, self._seeds = state["num_envs"], state["seeds"]
        self.optimizer.load_state_dict(state["optimizer"])
        self._noise_seeds, self._prior_seeds = state["noise_seeds"], state["prior_seeds"]
        self._noise_generators, self._prior_generators = [], []
        for gens, saved in ((self._noise_generators, "noise"), (self._prior_generators, "prior")):
            for s in state[saved]:
                gens.append(torch.Generator(device=dev))
                gens[-1].set_state(s)
        self._state, self._last_action = tensor(state["context"]), tensor(state["last_action"])
        self._fresh, self.last_plan = tensor(state["fresh"]), tensor(state["last_plan"])
        self.env._plan_horizon = state["plan_horizon"]

    def reset(
        self, envs: Tensor | Sequence[bool] | None = None, seeds: Sequence[int] | None = None
    ) -> None:
        """Forget the context and the warm start of every env (or of the envs in the mask
        ``envs``); the next call starts their new episodes. ``seeds``: see
        :meth:`_ActionPolicy.reset`."""
        if envs is None:
            self._state = None
            self._last_action = None
            self._fresh = None
            self.last_plan = None
        super().reset(envs, seeds)

    def _start(self, num_envs: int, seeds: list[int]) -> None:
        self.optimizer.resize(num_envs, seeds=seeds)
        self._seed_noise(seeds)

    def _seed_noise(self, seeds: list[int]) -> None:
        """One fresh model-noise and prior-noise generator per env, from the envs' planner
        seeds."""
        self._noise_seeds = [noise_seed(s) for s in seeds]
        self._prior_seeds = [noise_seed(s, stream=2) for s in seeds]
        self._noise_generators = [
            torch.Generator(device=self._device).manual_seed(s) for s in self._noise_seeds
        ]
        self._prior_generators = [
            torch.Generator(device=self._device).manual_seed(s) for s in self._prior_seeds
        ]

    def _reset_envs(self, mask: Tensor) -> None:
        self.optimizer.reset(envs=mask)
        for k in mask.nonzero().flatten().tolist():
            self._noise_generators[k].manual_seed(self._noise_seeds[k])
            self._prior_generators[k].manual_seed(self._prior_seeds[k])
        self._fresh = mask if self._fresh is None else self._fresh | mask

    def settings(self) -> dict[str, Any]:
        """The optimizer's settings, for reports and benchmark JSON, plus ``gamma``,
        ``value`` (whether there is one) and ``prior_samples`` where the objective is not the
        plain sum of rewards."""
        out = self.optimizer.settings()
        if self.gamma != 1.0 or self.value is not None or self.prior is not None:
            out |= {
                "gamma": self.gamma,
                "value": self.value is not None,
                "prior_samples": self.prior_samples,
            }
        return out

    def objective(
        self,
        state: TensorDictBase,
        actions: Tensor,
        generator: torch.Generator | Sequence[torch.Generator] | None = None,
    ) -> Tensor:
        """Imagined return of each candidate from ``state``: ``(N, H, A)`` candidates from a
        state of batch ``[]``, ``[1]`` or ``[N]`` give ``(N,)``; ``(K, N, H, A)`` from a state
        of batch ``[K]`` give ``(K, N)``.

        The return is ``sum_{k<H} gamma^k r_k``, plus ``gamma^H V(x_H)`` where the policy has
        a value and no termination was predicted within the horizon. Where the env's model
        samples, it is the mean over the candidate's
        :attr:`~tdm_mbrl.envs.ModelBasedEnv.particles` of each particle's own return (its own
        rewards, termination and terminal value), the model's noise drawn from ``generator``
        (see :meth:`ModelBasedEnv.imagine`; :meth:`plan` passes the policy's per-env
        generators)."""
        # The env makes termination absorbing (later steps earn task.terminal_reward) and scores
        # non-finite predictions -inf, so the plain sum is the imagined return of a trajectory.
        # Discrete tasks: relaxed candidates are scored by the one-hot action they stand for, so
        # the model only ever sees the one-hots it was trained on.
        imagined = self.env.imagine(state, self._postprocess(actions), generator=generator)
        reward = imagined.get(("next", "reward"))  # (*rows, H, 1), rows (*lead) or (*lead, P)
        h = reward.shape[-2]
        if self.gamma == 1.0:  # the plain sum, exactly as without a discount
            returns = reward.sum(dim=(-2, -1))  # (*rows)
        else:
            discounts = self.gamma ** torch.arange(h, device=reward.device, dtype=reward.dtype)
            returns = (reward[..., 0] * discounts).sum(dim=-1)
        if self.value is not None:
            last = imagined[..., -1]  # (*rows): the step that reaches x_H
            x_h = last.get(("next", "observation"))  # (*rows, O)
            value = torch.as_tensor(self.value(x_h), device=returns.device)
            if value.shape != returns.shape:
                raise ValueError(
                    f"value must map observations {tuple(x_h.shape)} to {tuple(returns.shape)}, "
                    f"got {tuple(value.shape)}"
                )
            # An ended episode has no future: a termination anywhere in the horizon (absorbing,
            # so it shows at the last step) drops the value, NaN or not.
            ended = last.get(("next", "terminated"))[..., 0]
            returns = returns + torch.where(ended, 0.0, self.gamma**h * value.to(returns.dtype))
        # One score per candidate: the mean over its particles (a deterministic model has one).
        return returns.reshape(*actions.shape[:-2], -1).mean(dim=-1)

    @torch.no_grad()
    def prior_candidates(self, state: TensorDictBase) -> Tensor:
        """The prior's ``(K, M, H, A)`` action sequences from a state of batch ``[K]`` (or
        ``[]``), ``M = prior_samples``: each rolls the prior ``H`` steps from env ``k``'s
        state through the model-based env (its deterministic prediction, also for a model
        that samples), candidate 0 on zero noise, the others on standard normal noise drawn
        from env ``k``'s prior generator. Actions are clamped to the bounds, a non-finite one
        replaced by the fresh-plan action."""
        if self.prior is None or self.prior_samples == 0:
            raise ValueError("this planner has no prior (give prior= and prior_samples >= 1)")
        td = state if state.batch_dims else state.unsqueeze(0)
        k, m, h, a = td.batch_size[0], self.prior_samples, self.horizon, self.action_dim
        if len(self._prior_generators) != k:  # planned without act(): the policy's seed
            self._seed_noise([self.seed] * k)
        noise = torch.zeros(k, m, h, a, device=self._device)
        for b, gen in enumerate(self._prior_generators):  # env b's noise from its own stream
            noise[b, 1:] = torch.randn(m - 1, h, a, generator=gen, device=self._device)
        # M copies of every env's state, env-major: row b * M + j is candidate j of env b.
        td = td.select(*STATE_KEYS, strict=False).unsqueeze(1).expand(k, m).reshape(k * m)
        td = td.clone()
        opt = self.optimizer
        steps = []
        for t in range(h):
            action = self.prior(td.get("observation"), noise[:, :, t].reshape(k * m, a))
            action = torch.where(torch.isfinite(action), action, opt.initial_action)
            action = action.clamp(opt.low, opt.high)  # (K*M, A)
            steps.append(action)
            if t < h - 1:  # the last action needs no next state
                td.set("action", self._postprocess(action))
                # The env's own step rather than TorchRL's step(), which asserts the env's
                # batch size: these K * M rows run on an env of any batch.
                td = self.env._step(td).select(*STATE_KEYS)
        return torch.stack(steps, dim=1).view(k, m, h, a)

    @torch.no_grad()
    def plan(self, state: TensorDictBase) -> Tensor:
        """Optimize from a model-based-env state of batch ``[K]`` and return the ``(K, H, A)``
        plans (the optimizer must have ``batch_size == K``); the model's noise, if it samples,
        comes from env ``k``'s generator. With a prior, its :meth:`prior_candidates` are
        rolled once and join every iteration's candidates."""
        k = state.batch_size[0] if state.batch_dims else 1
        if len(self._noise_generators) != k:  # planned without act(): the policy's seed
            self._seed_noise([self.seed] * k)
        generators = self._noise_generators
        candidates = None
        if self.prior is not None and self.prior_samples > 0:
            candidates = self.prior_candidates(state)  # (K, M, H, A)
            if self.optimizer.batch_size is None:
                candidates = candidates[0]
        return self.optimizer.optimize(
            lambda actions: self.objective(state, actions, generators), candidates=candidates
        )

    def _update_state(self, obs: Tensor) -> TensorDictBase:
        def fresh() -> TensorDictBase:  # the state of episodes starting at obs
            return self.env.reset(TensorDict({"observation": obs}, batch_size=[obs.shape[0]]))

        if self._state is None or self._last_action is None:
            return fresh()
        state = self.env.observe(self._state, self._last_action, obs)
        if self._fresh is not None:  # envs whose episode restarted since the last call
            state = state.clone()
            state[self._fresh] = fresh()[self._fresh]
            self._fresh = None
        return state

    def _act(self, obs: Tensor) -> Tensor:
        self._state = self._update_state(obs)
        plan = self.plan(self._state)  # (K, H, A)
        self.last_plan = plan[0] if plan.shape[0] == 1 else plan
        action = self._postprocess(plan[:, 0])  # (K, A)
        self._last_action = action
        return action


class RandomPolicy(_ActionPolicy):
    """Uniform random actions within the task's bounds (a random one-hot for discrete tasks).

    Same interface as the planners, for baselines. :meth:`reset` restarts the random stream,
    so every episode sees the same action sequence for a given seed; on ``K`` envs at once
    each env has its own generator (seeded with ``seed`` unless :meth:`reset` says otherwise).

    Example:
        >>> policy = RandomPolicy("Pendulum-v1", seed=0)
        >>> a = policy.act(np.zeros(3, dtype=np.float32))
        >>> a.shape, bool(abs(a[0]) <= 2.0)
        ((1,), True)
    """

    def __init__(
        self, task: Task | str, seed: int = 0, device: torch.device | str | None = None
    ) -> None:
        task = get_task(task) if isinstance(task, str) else task
        device = torch.device(device) if device is not None else torch.device("cpu")
        super().__init__(task.obs_dim, task.action_dim, device)
        self.task = task
        self._seed = int(seed)
        self._low = task.action_low.to(device=device, dtype=torch.float32)  # (A,)
        self._range = task.action_high.to(device=device, dtype=torch.float32) - self._low
        self._generators: list[torch.Generator] = []
        self._env_seeds: list[int] = []
        self._draw = self._draw_discrete if task.discrete else self._draw_uniform

    @property
    def seed(self) -> int:
        return self._seed

    def _start(self, num_envs: int, seeds: list[int]) -> None:
        self._env_seeds = seeds
        self._generators = [torch.Generator(device=self._device).manual_seed(s) for s in seeds]

    def _reset_envs(self, mask: Tensor) -> None:
        for k in mask.nonzero().flatten().tolist():
            self._generators[k].manual_seed(self._env_seeds[k])

    def _draw_uniform(self, gen: torch.Generator) -> Tensor:
        u = torch.rand(self.action_dim, generator=gen, device=self._device)
        return self._low + u * self._range

    def _draw_discrete(self, gen: torch.Generator) -> Tensor:
        i = torch.randint(self.action_dim, (1,), generator=gen, device=self._device)
        return torch.nn.functional.one_hot(i[0], self.action_dim).float()

    def _act(self, obs: Tensor) -> Tensor:
        return torch.stack([self._draw(g) for g in self._generators])  # (K, A)


def noise_seed(seed: int, stream: int = 1) -> int:
    """The seed of an env's noise generator, derived from its planner seed: a stream of its
    own, unrelated to the optimizer's (seeded with ``seed`` itself). ``stream`` 1 is the
    model's noise, 2 the policy prior's.

    Example:
        >>> noise_seed(0) == noise_seed(0) != noise_seed(1)
        True
        >>> noise_seed(0, stream=2) != noise_seed(0)
        True
    """
    sequence = np.random.SeedSequence(entropy=int(seed) % 2**64, spawn_key=(int(stream),))
    return int(sequence.generate_state(1, np.uint64)[0])


def split_settings(
    cls: type[SamplingSettings],
    settings: SamplingSettings | None,
    overrides: Mapping[str, Any],
) -> tuple[SamplingSettings, ObjectiveSettings]:
    """A planner's optimizer settings (``settings``, default ``cls()``) and objective with
    ``overrides`` applied: each keyword names a field of ``cls`` or of
    :class:`ObjectiveSettings`; any other is a ``TypeError`` that lists the fields.

    Example:
        >>> from tdm_mbrl.controllers.optim import MPPISettings
        >>> s, o = split_settings(MPPISettings, None, {"horizon": 5, "gamma": 0.9})
        >>> s.horizon, s.temperature, o.gamma
        (5, 0.2, 0.9)
    """
    settings = cls() if settings is None else settings
    if not isinstance(settings, cls):
        raise TypeError(f"settings must be a {cls.__name__}, got {type(settings).__name__}")
    own = {f.name for f in dataclasses.fields(cls)}
    goal = {f.name for f in dataclasses.fields(ObjectiveSettings)}
    unknown = sorted(set(overrides) - own - goal)
    if unknown:
        raise TypeError(
            f"unknown planner setting(s) {', '.join(unknown)}; the settings are "
            f"{', '.join(sorted(own | goal))}"
        )
    settings = dataclasses.replace(settings, **{k: v for k, v in overrides.items() if k in own})
    objective = ObjectiveSettings(**{k: v for k, v in overrides.items() if k in goal})
    return settings, objective
