"""Task descriptions: the one registry of the gym envs this project knows.

A :class:`Task` is everything the project knows about an environment besides its dynamics:
the gym id and keyword arguments, dimensions, action bounds, whether actions are discrete,
the trajectory length of random datasets, observation names for plots, the exact reward and
termination, and the rule that says whether a closed-loop episode succeeded. There is no
second table of envs anywhere: data collection, planners, plots and reports all read it here.

The reward and termination functions are pure batched torch functions of
``(obs, action, next_obs)``, equal to Gymnasium's on recorded transitions, so imagined
trajectories are scored exactly as the real env would score them.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

from tdm_mbrl.envs.pendulum import PendulumDynamics, PendulumParams, pendulum_cost

if TYPE_CHECKING:
    from tensordict import TensorDict

    from tdm_mbrl.dynamics import DynamicsModel


@dataclass(frozen=True, eq=False)
class Task:
    """One environment: gym id and kwargs, dimensions, bounds, reward, termination, success.

    Batched functions take tensors with any leading dimensions, ``(..., O)`` and ``(..., A)``,
    and return ``(...,)``. Discrete tasks (Acrobot) are seen by models and planners as a
    continuous action vector in ``[0, 1]^n`` (one-hot for real actions);
    :meth:`to_env_action` maps it to the gym action with an argmax.

    :meth:`success` judges one real episode, a TensorDict of steps in TorchRL's keys
    (``observation``, ``action``, ``("next", "observation")``, ``("next", "reward")``,
    ``("next", "terminated")``); :attr:`success_rule` says the rule in words.

    Example:
        >>> import torch
        >>> task = get_task("Pendulum-v1")
        >>> obs = torch.tensor([[1.0, 0.0, 0.0]])  # upright, at rest
        >>> task.reward_fn(obs, torch.zeros(1, 1), obs).abs()
        tensor([0.])
        >>> task.horizon, task.max_episode_steps, task.obs_names
        (200, 200, ('cos θ', 'sin θ', 'θ̇'))
        >>> env = task.make_unwrapped_env()  # no TimeLimit: the caller stops at task.horizon
        >>> env.observation_space.shape == (task.obs_dim,)
        True
        >>> env.close()
    """

    env_id: str
    obs_dim: int
    action_dim: int
    action_low: Tensor  # (A,)
    action_high: Tensor  # (A,)
    dt: float
    max_episode_steps: int  # gym's TimeLimit of a real episode
    horizon: int  # steps per trajectory of the random datasets (data collection's default)
    obs_names: tuple[str, ...]  # (O,) axis labels for plots
    discrete: bool = False  # gym's action space is Discrete(action_dim), seen one-hot here
    env_kwargs: dict[str, Any] = field(default_factory=dict)  # passed to gym.make
    # Observation dims the dynamics do not depend on (HalfCheetah's x): models see only
    # their change, never their value (Normalizer.norm_input), so they never extrapolate in it.
    invariant_obs: tuple[int, ...] = ()
    # Reward of every step after a termination inside an imagined horizon (an ended
    # episode earns nothing more).
    terminal_reward: float = 0.0

    def __post_init__(self) -> None:
        if len(self.obs_names) != self.obs_dim:
            raise ValueError(
                f"{self.env_id}: {len(self.obs_names)} obs_names for obs_dim {self.obs_dim}"
            )
        if self.horizon < 1:
            raise ValueError(f"{self.env_id}: horizon must be >= 1, got {self.horizon}")

    def reward_fn(self, obs: Tensor, action: Tensor, next_obs: Tensor) -> Tensor:
        """Gymnasium's reward of the transition ``obs --action--> next_obs``, shape ``(...,)``."""
        raise NotImplementedError

    def termination_fn(self, obs: Tensor, action: Tensor, next_obs: Tensor) -> Tensor:
        """Whether ``next_obs`` ends the episode, bool ``(...,)``. Default: never."""
        return torch.zeros(next_obs.shape[:-1], dtype=torch.bool, device=next_obs.device)

    #: Whether :meth:`reward_fn` and :meth:`termination_fn` are Gymnasium's exact functions.
    #: A task built from an env's spaces alone (:class:`GymTask`) knows neither: a model
    #: learns them (``WorldModelConfig(reward=True, termination=True)``).
    known_reward: ClassVar[bool] = True

    def success(self, episode: TensorDict) -> bool | None:
        """Whether one real episode ``[T]`` (TorchRL keys, see the class doc) succeeded;
        ``None`` where the task has no success rule."""
        raise NotImplementedError

    def exact_dynamics(self) -> DynamicsModel | None:
        """The env's own dynamics as a :class:`DynamicsModel` (the reference a learned model
        is compared with in the closed loop), or ``None`` where the project has none."""
        return None

    @property
    def success_rule(self) -> str:
        """The rule :meth:`success` applies, in words (for reports)."""
        raise NotImplementedError

    #: What :meth:`progress` measures, for plot labels.
    progress_label: ClassVar[str] = "obs[0]"

    @property
    def progress_goal(self) -> float | None:
        """The :meth:`progress` value that means the goal is reached (a plot's reference line)."""
        return None

    def progress(self, episode: TensorDict) -> Tensor:
        """One scalar per visited state x_0..x_T of a real episode that shows how it went,
        ``(T + 1,)``: ``obs[0]`` unless the task says otherwise (see :attr:`progress_label`)."""
        return _visited(episode)[:, 0]

    def make_env(self, **overrides: Any) -> gym.Env:
        """``gym.make`` with this task's keyword arguments (``overrides`` win)."""
        return gym.make(self.env_id, **{**self.env_kwargs, **overrides})

    def make_unwrapped_env(self, **overrides: Any) -> gym.Env:
        """:meth:`make_env` without gym's wrappers (time limit, order and passive checks).

        The wrappers cost more than a Pendulum step, so data collection steps the bare env.
        It never truncates: the caller enforces the horizon (:attr:`horizon` for datasets,
        :attr:`max_episode_steps` for real episodes).
        """
        return self.make_env(**overrides).unwrapped

    def to_env_action(self, action: Any) -> Any:
        """Model-space action ``(..., A)`` to the gym action: argmax (discrete) or clip."""
        action = np.asarray(action, dtype=np.float32)
        if action.shape[-1:] != (self.action_dim,):
            raise ValueError(
                f"{self.env_id}: action has shape {action.shape}, expected (..., {self.action_dim})"
            )
        if self.discrete:
            index = np.argmax(action, axis=-1)
            return int(index) if index.ndim == 0 else index
        return np.clip(action, self.action_low.numpy(), self.action_high.numpy())

    def from_env_action(self, action: Any) -> np.ndarray:
        """Gym action to the model-space action, float32 ``(..., A)`` (one-hot if discrete)."""
        if self.discrete:
            index = np.asarray(action, dtype=np.int64)
            if index.size and (index.min() < 0 or index.max() >= self.action_dim):
                raise ValueError(f"{self.env_id}: action {action} outside 0..{self.action_dim - 1}")
            return np.eye(self.action_dim, dtype=np.float32)[index]
        action = np.asarray(action, dtype=np.float32)
        if action.shape[-1:] != (self.action_dim,):
            raise ValueError(
                f"{self.env_id}: action has shape {action.shape}, expected (..., {self.action_dim})"
            )
        return action


def _visited(episode: TensorDict) -> Tensor:
    """Every observation of an episode, x_0..x_T, ``(T + 1, O)``; ``(0, O)`` when it has no steps."""
    obs, next_obs = episode["observation"], episode["next", "observation"]
    if obs.ndim != 2:
        raise ValueError(f"expected one episode, observation (T, O); got shape {tuple(obs.shape)}")
    return torch.cat([obs[:1], next_obs], dim=0)


def _bounds(low: list[float], high: list[float]) -> dict[str, Tensor]:
    return {
        "action_low": torch.tensor(low, dtype=torch.float32),
        "action_high": torch.tensor(high, dtype=torch.float32),
    }


@dataclass(frozen=True, eq=False)
class PendulumTask(Task):
    """Pendulum-v1: obs ``[cos th, sin th, thdot]``, torque in ``[-2, 2]``, never terminates.

    Success: upright at the end, ``cos th > upright_cos`` on each of the last ``upright_steps``
    observations the episode visited.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> task = get_task("Pendulum-v1")
        >>> up = torch.tensor([1.0, 0.0, 0.0]).expand(30, 3)  # 30 steps held upright
        >>> episode = TensorDict(
        ...     {"observation": up, "action": torch.zeros(30, 1), ("next", "observation"): up},
        ...     batch_size=[30],
        ... )
        >>> task.success(episode)
        True
    """

    params: PendulumParams = PendulumParams()
    upright_cos: float = 0.95
    upright_steps: int = 20
    progress_label: ClassVar[str] = "cos θ (1 = upright)"

    @property
    def progress_goal(self) -> float:
        return 1.0

    @property
    def success_rule(self) -> str:
        return (
            f"cos(theta) > {self.upright_cos:g} on each of the last {self.upright_steps} steps"
            " (upright at the end)"
        )

    def success(self, episode: TensorDict) -> bool:
        visited = _visited(episode)
        if visited.shape[0] == 0:
            return False
        return bool((visited[-self.upright_steps :, 0] > self.upright_cos).all())

    def exact_dynamics(self) -> PendulumDynamics:
        """Example:
        >>> get_task("Pendulum-v1").exact_dynamics().context_length
        1
        """
        return PendulumDynamics(self.params)

    def reward_fn(self, obs: Tensor, action: Tensor, next_obs: Tensor) -> Tensor:
        # Gymnasium scores the state *before* the step and the clipped torque.
        th = torch.atan2(obs[..., 1], obs[..., 0])
        u = action[..., 0].clamp(-self.params.max_torque, self.params.max_torque)
        return -pendulum_cost(th, obs[..., 2], u, self.params)


@dataclass(frozen=True, eq=False)
class AcrobotTask(Task):
    """Acrobot-v1: obs ``[cos th1, sin th1, cos th2, sin th2, dth1, dth2]``, 3 torques.

    Reward -1 per step, 0 on the step that reaches the goal height
    ``-cos th1 - cos(th1 + th2) > 1``, which also terminates the episode.

    Gymnasium's reward is flat until the goal is reached, so a planner whose horizon falls
    short of the goal sees no difference between candidates. ``height_weight > 0`` adds
    ``height_weight * tip_height(next_obs)`` to every step's reward: a shaped planning
    objective. The closed-loop return is still scored by the real env with Gymnasium's reward.

    Example:
        >>> import dataclasses, torch
        >>> task = dataclasses.replace(get_task("Acrobot-v1"), height_weight=0.5)
        >>> hanging = torch.tensor([[1.0, 0.0, 1.0, 0.0, 0.0, 0.0]])
        >>> task.reward_fn(hanging, torch.zeros(1, 3), hanging)  # -1 + 0.5 * (-2)
        tensor([-2.])
    """

    goal_height: float = 1.0
    height_weight: float = 0.0
    progress_label: ClassVar[str] = "tip height"

    @property
    def progress_goal(self) -> float:
        return self.goal_height

    def progress(self, episode: TensorDict) -> Tensor:
        return self.tip_height(_visited(episode))

    @property
    def success_rule(self) -> str:
        return "the tip reached the goal height (the episode terminated)"

    def success(self, episode: TensorDict) -> bool:
        """Whether the last observation is above the goal height (the terminating step)."""
        visited = _visited(episode)
        if visited.shape[0] == 0:
            return False
        return bool(self.tip_height(visited[-1]) > self.goal_height)

    @staticmethod
    def tip_height(obs: Tensor) -> Tensor:
        """Height of the free end, ``-cos th1 - cos(th1 + th2)`` in ``[-2, 2]``, ``(...,)``."""
        c1, s1, c2, s2 = (obs[..., i] for i in range(4))
        # cos(th1 + th2) expanded, so no angle has to be recovered from the observation.
        return -c1 - (c1 * c2 - s1 * s2)

    def termination_fn(self, obs: Tensor, action: Tensor, next_obs: Tensor) -> Tensor:
        return self.tip_height(next_obs) > self.goal_height

    def reward_fn(self, obs: Tensor, action: Tensor, next_obs: Tensor) -> Tensor:
        done = self.termination_fn(obs, action, next_obs)
        reward = torch.where(done, 0.0, -1.0).to(next_obs.dtype)
        if self.height_weight:
            reward = reward + self.height_weight * self.tip_height(next_obs)
        return reward


@dataclass(frozen=True, eq=False)
class HalfCheetahTask(Task):
    """HalfCheetah-v5 with the x position kept as ``obs[0]`` (18 dims), so the reward is exact.

    reward = forward_reward_weight * (x' - x) / dt - ctrl_cost_weight * sum(a^2).
    Gymnasium uses the action as given (MuJoCo clamps it internally), so the control cost
    here does not clip either. With float32 observations the velocity term carries the float32
    rounding of x (about 1e-7 * |x| / dt); use float64 observations where that matters.
    """

    forward_reward_weight: float = 1.0
    ctrl_cost_weight: float = 0.1
    success_return: float = 0.0
    progress_label: ClassVar[str] = "x position (m)"

    @property
    def success_rule(self) -> str:
        return (
            f"episode return > {self.success_return:g}"
            " (net forward progress after the control cost)"
        )

    def success(self, episode: TensorDict) -> bool:
        """Whether the episode's return (sum of ``("next", "reward")``) is above ``success_return``."""
        _visited(episode)  # checks that it is one episode
        return bool(episode["next", "reward"].double().sum() > self.success_return)

    def reward_fn(self, obs: Tensor, action: Tensor, next_obs: Tensor) -> Tensor:
        x_velocity = (next_obs[..., 0] - obs[..., 0]) / self.dt
        ctrl_cost = self.ctrl_cost_weight * action.to(next_obs.dtype).square().sum(-1)
        return self.forward_reward_weight * x_velocity - ctrl_cost


@dataclass(frozen=True, eq=False)
class GymTask(Task):
    """Any registered Gymnasium env with a ``Box`` action space and a ``Box`` or ``Discrete``
    observation space, described from its spaces alone (:func:`get_task` builds it).

    Its reward and termination are unknown (:attr:`known_reward` is False): a world model with
    reward and termination heads predicts them, and :class:`~tdm_mbrl.envs.ModelBasedEnv`
    uses those. A ``Discrete(n)`` observation is seen one-hot, ``(n,)``. It has no success
    rule (:meth:`success` is ``None``).

    Example:
        >>> task = get_task("InvertedPendulum-v5")
        >>> task.obs_dim, task.action_dim, task.known_reward, task.max_episode_steps
        (4, 1, False, 1000)
    """

    known_reward: ClassVar[bool] = False
    discrete_obs: bool = False  # gym's observation space is Discrete(obs_dim), seen one-hot

    @property
    def success_rule(self) -> str:
        return "none (this env has no known success rule)"

    def success(self, episode: TensorDict) -> bool | None:
        _visited(episode)  # checks that it is one episode
        return None

    def reward_fn(self, obs: Tensor, action: Tensor, next_obs: Tensor) -> Tensor:
        raise ValueError(
            f"{self.env_id} has no known reward function; give the world model a reward head "
            "(WorldModelConfig(reward=True)) and ModelBasedEnv uses it"
        )

    def termination_fn(self, obs: Tensor, action: Tensor, next_obs: Tensor) -> Tensor:
        raise ValueError(
            f"{self.env_id} has no known termination function; give the world model a "
            "termination head (WorldModelConfig(termination=True)) and ModelBasedEnv uses it"
        )

    def _one_hot(self, env: gym.Env) -> gym.Env:
        if not self.discrete_obs:
            return env
        eye = np.eye(self.obs_dim, dtype=np.float32)
        space = gym.spaces.Box(0.0, 1.0, (self.obs_dim,), np.float32)
        return gym.wrappers.TransformObservation(env, lambda o: eye[int(o)], space)

    def make_env(self, **overrides: Any) -> gym.Env:
        return self._one_hot(gym.make(self.env_id, **{**self.env_kwargs, **overrides}))

    def make_unwrapped_env(self, **overrides: Any) -> gym.Env:
        env = gym.make(self.env_id, **{**self.env_kwargs, **overrides}).unwrapped
        return self._one_hot(env)


def _make(env_id: str, env_kwargs: dict[str, Any]) -> gym.Env:
    """``gym.make``, with its failures as one-line ValueErrors."""
    try:
        return gym.make(env_id, **env_kwargs)
    except gym.error.Error as err:
        raise ValueError(f"cannot make {env_id!r}: {err}") from None
    except TypeError as err:  # a keyword argument the env does not take
        first = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise ValueError(f"cannot make {env_id!r} with env_kwargs {env_kwargs}: {first}") from None


def _from_spaces(env_id: str, env_kwargs: dict[str, Any], env: gym.Env | None = None) -> GymTask:
    """A :class:`GymTask` from a registered env's spaces (of ``env`` when it is made already,
    which this closes), or a one-line ValueError."""
    env = _make(env_id, env_kwargs) if env is None else env
    try:
        obs_space, act_space = env.observation_space, env.action_space
        if not isinstance(act_space, gym.spaces.Box) or len(act_space.shape) != 1:
            raise ValueError(
                f"{env_id} has action space {act_space}; only 1-D Box action spaces are supported"
            )
        if isinstance(obs_space, gym.spaces.Discrete):
            obs_dim, discrete_obs = int(obs_space.n), True
        elif isinstance(obs_space, gym.spaces.Box) and len(obs_space.shape) == 1:
            obs_dim, discrete_obs = int(obs_space.shape[0]), False
        else:
            raise ValueError(
                f"{env_id} has observation space {obs_space}; only 1-D Box or Discrete "
                "observation spaces are supported"
            )
        low, high = (np.asarray(b, np.float32) for b in (act_space.low, act_space.high))
        if not (np.isfinite(low).all() and np.isfinite(high).all()):
            raise ValueError(f"{env_id} has unbounded actions {act_space}; planners need bounds")
        steps = (env.spec.max_episode_steps if env.spec else None) or 1000
        dt = float(getattr(env.unwrapped, "dt", 1.0))
    finally:
        env.close()
    return GymTask(
        env_id=env_id,
        obs_dim=obs_dim,
        action_dim=int(act_space.shape[0]),
        action_low=torch.from_numpy(low),
        action_high=torch.from_numpy(high),
        dt=dt,
        max_episode_steps=int(steps),
        horizon=int(steps),
        obs_names=tuple(f"obs[{i}]" for i in range(obs_dim)),
        env_kwargs=dict(env_kwargs),
        discrete_obs=discrete_obs,
    )


def _pendulum() -> Task:
    p = PendulumParams()
    return PendulumTask(
        env_id="Pendulum-v1",
        obs_dim=3,
        action_dim=1,
        **_bounds([-p.max_torque], [p.max_torque]),
        dt=p.dt,
        max_episode_steps=200,
        horizon=200,
        obs_names=("cos θ", "sin θ", "θ̇"),
        params=p,
    )


def _acrobot() -> Task:
    return AcrobotTask(
        env_id="Acrobot-v1",
        obs_dim=6,
        action_dim=3,
        **_bounds([0.0] * 3, [1.0] * 3),
        dt=0.2,
        max_episode_steps=500,
        horizon=500,
        obs_names=("cos θ1", "sin θ1", "cos θ2", "sin θ2", "θ̇1", "θ̇2"),
        discrete=True,
    )


def _half_cheetah() -> Task:
    return HalfCheetahTask(
        env_id="HalfCheetah-v5",
        obs_dim=18,
        action_dim=6,
        **_bounds([-1.0] * 6, [1.0] * 6),
        dt=0.05,  # frame_skip 5 x timestep 0.01
        max_episode_steps=1000,
        horizon=200,
        invariant_obs=(0,),  # nothing depends on where the cheetah is
        # qpos (9) then qvel (9); the x position is kept (the exact reward reads its change).
        obs_names=(
            "x",
            "z",
            "θ torso",
            "θ bthigh",
            "θ bshin",
            "θ bfoot",
            "θ fthigh",
            "θ fshin",
            "θ ffoot",
            "ẋ",
            "ż",
            "θ̇ torso",
            "θ̇ bthigh",
            "θ̇ bshin",
            "θ̇ bfoot",
            "θ̇ fthigh",
            "θ̇ fshin",
            "θ̇ ffoot",
        ),
        env_kwargs={"exclude_current_positions_from_observation": False},
    )


_TASKS = {"Pendulum-v1": _pendulum, "Acrobot-v1": _acrobot, "HalfCheetah-v5": _half_cheetah}
KNOWN_ENV_IDS: tuple[str, ...] = tuple(_TASKS)


def get_task(env_id: str, env_kwargs: dict[str, Any] | None = None) -> Task:
    """The :class:`Task` for a gym id.

    The built-in tasks (:data:`KNOWN_ENV_IDS`) know their reward, termination and success;
    any other registered Gymnasium env with a 1-D ``Box`` action space and a 1-D ``Box`` or
    ``Discrete`` observation space becomes a :class:`GymTask`, whose reward and termination a
    model learns. ``env_kwargs`` go to ``gym.make`` (over a built-in task's own); kwargs that
    change a built-in task's observation layout (HalfCheetah-v5 without its x position) give a
    :class:`GymTask` instead, since the exact reward reads that layout. An id that Gymnasium
    does not know raises a one-line ``ValueError``.

    Example:
        >>> get_task("Acrobot-v1").action_dim
        3
        >>> get_task("Pendulum-v1", {"g": 9.81}).env_kwargs
        {'g': 9.81}
    """
    if not isinstance(env_id, str):
        raise ValueError(f"env id must be a string, got {type(env_id).__name__}")
    if env_kwargs is not None and not isinstance(env_kwargs, dict):
        raise ValueError(f"env_kwargs must be a dict, got {type(env_kwargs).__name__}")
    kwargs = dict(env_kwargs or {})
    if env_id in _TASKS:
        task = _TASKS[env_id]()
        if not kwargs:
            return task
        task = dataclasses.replace(task, env_kwargs={**task.env_kwargs, **kwargs})
        env = _make(env_id, task.env_kwargs)  # refuse kwargs the env does not take, now
        if env.observation_space.shape != (task.obs_dim,):
            # The built-in reward reads the observation's layout; with another layout the
            # env is not that task any more, and its reward and termination are learned.
            return _from_spaces(env_id, task.env_kwargs, env)
        env.close()
        return task
    if env_id not in gym.registry:
        raise ValueError(
            f"unknown env id {env_id!r}: not a built-in task ({', '.join(KNOWN_ENV_IDS)}) and "
            "not a registered Gymnasium env"
        )
    return _from_spaces(env_id, kwargs)


__all__ = [
    "KNOWN_ENV_IDS",
    "AcrobotTask",
    "GymTask",
    "HalfCheetahTask",
    "PendulumTask",
    "Task",
    "get_task",
]
