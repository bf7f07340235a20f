"""Planning policies: TensorDict modules that plan through a :class:`ModelBasedEnv`.

A policy reads ``"observation"`` and writes ``"action"``, so it drops into
``torchrl.envs.GymEnv(...).rollout(policy=...)``; :meth:`act` does the same on numpy arrays
for a plain Gymnasium loop. Between calls it keeps the real context (the last observations and
the actions it sent) in the model-based env's state, so a transformer world model sees the
true history, not its own predictions.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor

from tdm_mbrl.controllers.optim import CEMOptimizer, MPPIOptimizer

if TYPE_CHECKING:
    from tdm_mbrl.envs.model_based import ModelBasedEnv
    from tdm_mbrl.envs.tasks import Task


def _one_hot_argmax(action: Tensor) -> Tensor:
    # Discrete tasks are planned in a relaxed one-hot space; the model was trained on one-hots.
    return torch.nn.functional.one_hot(action.argmax(-1), action.shape[-1]).to(action.dtype)


def _identity(action: Tensor) -> Tensor:
    return action


class _ActionPolicy(TensorDictModuleBase):
    """Shared TensorDict plumbing: ``"observation"`` in, ``"action"`` out, plus :meth:`act`."""

    def __init__(self, obs_dim: int, action_dim: int, device: torch.device) -> None:
        super().__init__()
        self.in_keys = ["observation"]
        self.out_keys = ["action"]
        self.obs_dim, self.action_dim = int(obs_dim), int(action_dim)
        self._device = torch.device(device)

    def reset(self) -> None:
        """Start a new episode."""
        raise NotImplementedError

    def _act(self, obs: Tensor) -> Tensor:
        """``(O,)`` float32 observation on the policy's device -> ``(A,)`` action."""
        raise NotImplementedError

    def _flat_obs(self, obs: Tensor | np.ndarray) -> Tensor:
        obs = torch.as_tensor(obs, dtype=torch.float32, device=self._device)
        if obs.numel() != self.obs_dim:
            raise ValueError(
                f"{type(self).__name__} controls one environment: expected an observation with "
                f"{self.obs_dim} entries, got shape {tuple(obs.shape)}; use one controller per env"
            )
        if not bool(torch.isfinite(obs).all()):
            raise ValueError(f"observation contains NaN or inf: {obs}")
        return obs.reshape(self.obs_dim)

    @torch.no_grad()
    def act(self, obs: np.ndarray | Tensor) -> np.ndarray:
        """Action for one observation, as a float32 numpy array of shape ``(A,)``."""
        return self._act(self._flat_obs(obs)).cpu().numpy()

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        # TorchRL's InitTracker marks episode starts; honour it so rollouts need no manual reset.
        is_init = tensordict.get("is_init", None)
        if is_init is not None and bool(is_init.any()):
            self.reset()
        obs = tensordict.get("observation")
        action = self._act(self._flat_obs(obs))  # (A,)
        tensordict.set("action", action.reshape(*tensordict.batch_size, self.action_dim))
        return tensordict


class PlanningPolicy(_ActionPolicy):
    """Receding-horizon control through a :class:`ModelBasedEnv` with a sampling optimizer.

    At every call the policy updates its real context (``env.reset`` on the first call after
    :meth:`reset`, then ``env.observe(state, last_action, observation)``), maximizes the sum of
    imagined rewards ``env.imagine(state, actions)[("next", "reward")]`` over ``(N, H, A)``
    candidate sequences, and returns the first action of the plan. On a discrete task the
    optimizer searches the continuous relaxation ``[0, 1]^A`` and every candidate step is
    scored as the one-hot of its argmax. Use :class:`MPPI` or
    :class:`CEM` rather than this class directly.

    Call :meth:`reset` at every episode start (:func:`run_closed_loop` does), or put TorchRL's
    ``InitTracker`` on the env: a true ``"is_init"`` entry resets the policy by itself.

    Args:
        env: the model-based env (learned or exact dynamics) that scores candidates.
        optimizer: an :class:`MPPIOptimizer` or :class:`CEMOptimizer` on ``env``'s device.

    Example:
        >>> from tdm_mbrl.envs.model_based import ModelBasedEnv
        >>> from tdm_mbrl.envs.pendulum import PendulumDynamics
        >>> from tdm_mbrl.controllers.mppi import MPPI
        >>> policy = MPPI(ModelBasedEnv(PendulumDynamics(), "Pendulum-v1"), horizon=10,
        ...               num_samples=32)
        >>> policy.act(np.array([1.0, 0.0, 0.0], dtype=np.float32)).shape
        (1,)
    """

    def __init__(self, env: ModelBasedEnv, optimizer: MPPIOptimizer | CEMOptimizer) -> None:
        task = env.task
        super().__init__(task.obs_dim, task.action_dim, env.device)
        if optimizer.action_dim != task.action_dim:
            raise ValueError(
                f"optimizer plans {optimizer.action_dim}-dim actions, the task has "
                f"{task.action_dim}"
            )
        self.env = env
        self.task = task
        self.optimizer = optimizer
        self.horizon = optimizer.horizon
        self._postprocess = _one_hot_argmax if task.discrete else _identity
        self._state: TensorDictBase | None = None
        self._last_action: Tensor | None = None
        self.last_plan: Tensor | None = None

    def reset(self) -> None:
        """Forget the context and the warm start; the next call starts a new episode."""
        self._state = None
        self._last_action = None
        self.last_plan = None
        self.optimizer.reset()

    def settings(self) -> dict[str, Any]:
        """The optimizer's settings, for reports and benchmark JSON."""
        return self.optimizer.settings()

    def objective(self, state: TensorDictBase, actions: Tensor) -> Tensor:
        """Imagined return of each ``(N, H, A)`` candidate from ``state``, shape ``(N,)``."""
        # The env makes termination absorbing (later steps earn task.terminal_reward) and scores
        # non-finite predictions -inf, so the plain sum is the imagined return.
        # Discrete tasks: relaxed candidates are scored by the one-hot action they stand for, so
        # the model only ever sees the one-hots it was trained on.
        actions = self._postprocess(actions)
        reward = self.env.imagine(state, actions).get(("next", "reward"))  # (N, H, 1)
        return reward.sum(dim=(1, 2))  # (N,)

    @torch.no_grad()
    def plan(self, state: TensorDictBase) -> Tensor:
        """Optimize from a model-based-env state and return the ``(H, A)`` plan."""
        return self.optimizer.optimize(lambda actions: self.objective(state, actions))

    def _update_state(self, obs: Tensor) -> TensorDictBase:
        if self._state is None or self._last_action is None:
            return self.env.reset(TensorDict({"observation": obs}, batch_size=[]))
        return self.env.observe(self._state, self._last_action, obs)

    def _act(self, obs: Tensor) -> Tensor:
        self._state = self._update_state(obs)
        plan = self.plan(self._state)  # (H, A)
        self.last_plan = plan
        action = self._postprocess(plan[0])  # (A,)
        self._last_action = action
        return action


class RandomPolicy(_ActionPolicy):
    """Uniform random actions within the task's bounds (a random one-hot for discrete tasks).

    Same interface as the planners, for baselines. :meth:`reset` restarts the random stream, so
    every episode sees the same action sequence for a given seed.

    Example:
        >>> policy = RandomPolicy("Pendulum-v1", seed=0)
        >>> a = policy.act(np.zeros(3, dtype=np.float32))
        >>> a.shape, bool(abs(a[0]) <= 2.0)
        ((1,), True)
    """

    def __init__(
        self, task: Task | str, seed: int = 0, device: torch.device | str | None = None
    ) -> None:
        from tdm_mbrl.envs.tasks import get_task

        task = get_task(task) if isinstance(task, str) else task
        device = torch.device(device) if device is not None else torch.device("cpu")
        super().__init__(task.obs_dim, task.action_dim, device)
        self.task = task
        self.seed = int(seed)
        self._low = task.action_low.to(device=device, dtype=torch.float32)  # (A,)
        self._range = task.action_high.to(device=device, dtype=torch.float32) - self._low
        self._generator = torch.Generator(device=device)
        self._draw = self._draw_discrete if task.discrete else self._draw_uniform
        self.reset()

    def reset(self) -> None:
        self._generator.manual_seed(self.seed)

    def _draw_uniform(self) -> Tensor:
        u = torch.rand(self.action_dim, generator=self._generator, device=self._device)
        return self._low + u * self._range

    def _draw_discrete(self) -> Tensor:
        i = torch.randint(self.action_dim, (1,), generator=self._generator, device=self._device)
        return torch.nn.functional.one_hot(i[0], self.action_dim).float()

    def _act(self, obs: Tensor) -> Tensor:
        return self._draw()


def make_planner(kind: str, env: ModelBasedEnv, **settings: Any) -> PlanningPolicy:
    """The planning policy named ``kind`` on ``env``: ``"mppi"`` or ``"cem"``.

    ``settings`` are the planner's keyword arguments (see
    :class:`~tdm_mbrl.controllers.optim.MPPISettings` and
    :class:`~tdm_mbrl.controllers.optim.CEMSettings`), for scripts that pick a planner by name.

    Example:
        >>> from tdm_mbrl.envs.model_based import ModelBasedEnv
        >>> from tdm_mbrl.envs.pendulum import PendulumDynamics
        >>> env = ModelBasedEnv(PendulumDynamics(), "Pendulum-v1")
        >>> type(make_planner("cem", env, horizon=10, num_samples=32, num_elites=4)).__name__
        'CEM'
    """
    # Imported here: the planner modules import this one.
    from tdm_mbrl.controllers.cem import CEM
    from tdm_mbrl.controllers.mppi import MPPI

    planners: dict[str, type[PlanningPolicy]] = {"mppi": MPPI, "cem": CEM}
    if kind not in planners:
        raise ValueError(f"unknown planner {kind!r}; use one of {sorted(planners)}")
    return planners[kind](env, **settings)
