from __future__ import annotations

import dataclasses
import doctest
from collections.abc import Callable

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from tdm_mbrl.envs import tasks as tasks_module
from tdm_mbrl.envs.tasks import KNOWN_ENV_IDS, Task, get_task


def record(
    task: Task, policy: Callable[[np.ndarray, np.random.Generator], np.ndarray], steps: int
) -> dict[str, torch.Tensor]:
    """Run the real gym env; return model-space transitions and Gymnasium's reward/termination."""
    env = task.make_env()
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    rows: dict[str, list] = {k: [] for k in ("obs", "action", "next_obs", "reward", "terminated")}
    for _ in range(steps):
        action = policy(obs, rng)  # model space
        next_obs, reward, terminated, truncated, _ = env.step(task.to_env_action(action))
        for key, value in zip(rows, (obs, action, next_obs, reward, terminated), strict=True):
            rows[key].append(np.asarray(value))
        obs = next_obs
        if terminated or truncated:
            obs, _ = env.reset()
    env.close()
    # float64 keeps HalfCheetah's x position exact; Pendulum/Acrobot observations are float32.
    return {k: torch.as_tensor(np.stack(v)).double() for k, v in rows.items()}


def uniform(task: Task, scale: float = 1.0):
    low, high = task.action_low.numpy() * scale, task.action_high.numpy() * scale
    return lambda obs, rng: rng.uniform(low, high).astype(np.float32)


def check_reward(task: Task, data: dict[str, torch.Tensor]) -> None:
    reward = task.reward_fn(data["obs"], data["action"], data["next_obs"])
    assert reward.shape == data["reward"].shape
    torch.testing.assert_close(reward, data["reward"], rtol=1e-5, atol=1e-5)


def test_pendulum_reward_matches_gymnasium_including_clipped_torque():
    task = get_task("Pendulum-v1")
    # Torques beyond +-2 check that the reward uses the clipped torque, as Gymnasium does.
    data = record(task, uniform(task, scale=1.5), steps=400)
    assert (data["action"].abs() > 2).any()
    check_reward(task, data)
    # The clip is inside reward_fn, not in to_env_action only.
    obs = data["obs"][:5]
    big = torch.full((5, 1), 10.0, dtype=torch.float64)
    two = torch.full((5, 1), 2.0, dtype=torch.float64)
    torch.testing.assert_close(task.reward_fn(obs, big, obs), task.reward_fn(obs, two, obs))


def test_acrobot_reward_and_termination_match_gymnasium():
    task = get_task("Acrobot-v1")

    def pump(obs, rng):
        # Torque along the second joint's velocity pumps energy: the goal in ~100 steps.
        action = np.zeros(3, dtype=np.float32)
        action[2 if obs[5] > 0 else 0] = 1.0
        return action if rng.random() > 0.1 else task.from_env_action(rng.integers(3))

    random_data = record(task, lambda obs, rng: rng.random(3).astype(np.float32), steps=300)
    pump_data = record(task, pump, steps=600)
    assert pump_data["terminated"].sum() >= 2  # the test must see real terminations
    for data in (random_data, pump_data):
        check_reward(task, data)
        done = task.termination_fn(data["obs"], data["action"], data["next_obs"])
        assert done.dtype == torch.bool
        assert torch.equal(done, data["terminated"].bool())


def test_acrobot_termination_threshold():
    task = get_task("Acrobot-v1")

    def obs_at(th1: float, th2: float) -> torch.Tensor:
        th1_, th2_ = torch.tensor(th1), torch.tensor(th2)
        return torch.stack([th1_.cos(), th1_.sin(), th2_.cos(), th2_.sin(), th1_ * 0, th1_ * 0])

    upright = obs_at(np.pi, 0.0)  # tip height 2
    hanging = obs_at(0.0, 0.0)  # tip height -2
    bent = obs_at(np.pi, np.pi / 2)  # tip height exactly 1: not above the line
    next_obs = torch.stack([upright, hanging, bent])
    done = task.termination_fn(next_obs, torch.zeros(3, 3), next_obs)
    assert done.tolist() == [True, False, False]
    assert task.reward_fn(next_obs, torch.zeros(3, 3), next_obs).tolist() == [0.0, -1.0, -1.0]


def test_half_cheetah_reward_matches_gymnasium_and_obs0_is_x():
    task = get_task("HalfCheetah-v5")
    env = task.make_env()
    obs, _ = env.reset(seed=1)
    assert obs.shape == (18,) and obs[0] == env.unwrapped.data.qpos[0]
    env.close()
    data = record(task, uniform(task), steps=300)
    check_reward(task, data)
    assert not task.termination_fn(data["obs"], data["action"], data["next_obs"]).any()


@pytest.mark.parametrize("env_id", KNOWN_ENV_IDS)
def test_task_fields_match_the_gym_env(env_id):
    task = get_task(env_id)
    env = task.make_env()
    assert task.env_id == env_id
    assert task.dt == pytest.approx(env.unwrapped.dt)
    assert task.max_episode_steps == env.spec.max_episode_steps
    assert env.observation_space.shape == (task.obs_dim,)
    assert task.action_low.shape == task.action_high.shape == (task.action_dim,)
    if task.discrete:
        assert env.action_space.n == task.action_dim
        assert task.action_low.tolist() == [0.0] * 3 and task.action_high.tolist() == [1.0] * 3
    else:
        np.testing.assert_allclose(task.action_low.numpy(), env.action_space.low)
        np.testing.assert_allclose(task.action_high.numpy(), env.action_space.high)
    env.close()


def test_rewards_are_batched_over_leading_dims():
    for env_id in KNOWN_ENV_IDS:
        task = get_task(env_id)
        obs = torch.randn(4, 5, task.obs_dim)
        action = torch.rand(4, 5, task.action_dim)
        assert task.reward_fn(obs, action, obs).shape == (4, 5)
        assert task.termination_fn(obs, action, obs).shape == (4, 5)


def test_unknown_id_lists_known_ids():
    with pytest.raises(ValueError, match="Pendulum-v1.*Acrobot-v1.*HalfCheetah-v5"):
        get_task("NoSuchEnv-v0")


def test_discrete_action_conversion_round_trip():
    task = get_task("Acrobot-v1")
    assert task.to_env_action(np.array([0.2, 0.7, 0.1])) == 1
    assert isinstance(task.to_env_action(np.array([0.2, 0.7, 0.1])), int)
    np.testing.assert_array_equal(task.from_env_action(2), [0.0, 0.0, 1.0])
    assert task.from_env_action(0).dtype == np.float32
    batch = task.from_env_action(np.array([0, 2, 1]))
    assert batch.shape == (3, 3)
    np.testing.assert_array_equal(task.to_env_action(batch), [0, 2, 1])
    with pytest.raises(ValueError, match="outside"):
        task.from_env_action(3)


def test_continuous_action_conversion_clips_and_checks_shape():
    task = get_task("Pendulum-v1")
    np.testing.assert_array_equal(task.to_env_action(np.array([3.0])), [2.0])
    np.testing.assert_array_equal(task.to_env_action(np.array([-0.5])), [-0.5])
    assert task.from_env_action(np.array([0.3])).dtype == np.float32
    with pytest.raises(ValueError, match="expected"):
        task.to_env_action(np.zeros(2))


def test_acrobot_height_shaping_adds_tip_height_and_keeps_termination():
    exact = get_task("Acrobot-v1")
    shaped = dataclasses.replace(exact, height_weight=0.5)
    hanging = torch.tensor([1.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    up = torch.tensor([-1.0, 0.0, 1.0, 0.0, 0.0, 0.0])  # both links straight up: height 2
    obs = torch.stack([hanging, up])
    a = torch.zeros(2, 3)
    torch.testing.assert_close(exact.tip_height(obs), torch.tensor([-2.0, 2.0]))
    torch.testing.assert_close(exact.reward_fn(obs, a, obs), torch.tensor([-1.0, 0.0]))
    torch.testing.assert_close(shaped.reward_fn(obs, a, obs), torch.tensor([-2.0, 1.0]))
    assert shaped.termination_fn(obs, a, obs).tolist() == [False, True]


# ---------------------------------------------------------------------------- registry fields
HORIZONS = {"Pendulum-v1": 200, "Acrobot-v1": 500, "HalfCheetah-v5": 200}


def episode(visited: torch.Tensor, reward=None, terminated=None, action_dim: int = 1) -> TensorDict:
    """An episode TensorDict [T] in TorchRL's keys from the observations it visited, (T+1, O)."""
    t = visited.shape[0] - 1
    reward = torch.full((t, 1), -1.0) if reward is None else torch.as_tensor(reward).reshape(t, 1)
    if terminated is None:
        terminated = torch.zeros(t, 1, dtype=torch.bool)
    return TensorDict(
        {
            "observation": visited[:-1],
            "action": torch.zeros(t, action_dim),
            ("next", "observation"): visited[1:],
            ("next", "reward"): reward.float(),
            ("next", "terminated"): torch.as_tensor(terminated).reshape(t, 1),
        },
        batch_size=[t],
    )


def test_known_ids_and_horizons():
    assert KNOWN_ENV_IDS == ("Pendulum-v1", "Acrobot-v1", "HalfCheetah-v5")
    for env_id, horizon in HORIZONS.items():
        task = get_task(env_id)
        assert task.horizon == horizon
        assert task.horizon <= task.max_episode_steps


@pytest.mark.parametrize("env_id", KNOWN_ENV_IDS)
def test_obs_names_label_every_observation_dim(env_id):
    task = get_task(env_id)
    assert isinstance(task.obs_names, tuple)
    assert len(task.obs_names) == task.obs_dim
    assert len(set(task.obs_names)) == task.obs_dim
    assert all(isinstance(n, str) and n for n in task.obs_names)
    with pytest.raises(ValueError, match="obs_names"):
        dataclasses.replace(task, obs_names=task.obs_names[:-1])
    with pytest.raises(ValueError, match="horizon"):
        dataclasses.replace(task, horizon=0)


def test_obs_names_describe_the_observations():
    assert get_task("Pendulum-v1").obs_names == ("cos θ", "sin θ", "θ̇")
    assert get_task("Acrobot-v1").obs_names[:2] == ("cos θ1", "sin θ1")
    cheetah = get_task("HalfCheetah-v5").obs_names
    assert cheetah[0] == "x" and cheetah[9] == "ẋ"  # qpos (9) then qvel (9)


@pytest.mark.parametrize("env_id", KNOWN_ENV_IDS)
def test_unwrapped_env_has_the_task_kwargs_and_no_time_limit(env_id):
    task = get_task(env_id)
    env = task.make_unwrapped_env()
    assert env is env.unwrapped
    obs, _ = env.reset(seed=0)
    assert obs.shape == (task.obs_dim,)  # HalfCheetah: the kwargs keep the x position
    for _ in range(task.max_episode_steps + 5):  # past gym's TimeLimit: never truncated
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        assert not truncated
        if terminated:
            break
    env.close()


# ---------------------------------------------------------------------------- success rules
def pendulum_obs(th: torch.Tensor) -> torch.Tensor:
    return torch.stack([th.cos(), th.sin(), torch.zeros_like(th)], dim=-1)


def test_pendulum_success_is_upright_over_the_last_20_steps():
    task = get_task("Pendulum-v1")
    swing_up = torch.cat([torch.linspace(np.pi, 0.0, 50), torch.zeros(150)])  # 199 steps
    assert task.success(episode(pendulum_obs(swing_up)))
    assert not task.success(episode(pendulum_obs(torch.full((201,), np.pi))))  # hanging
    # Upright most of the time, but one of the last 20 observations is off by 0.5 rad.
    wobble = torch.zeros(201)
    wobble[-10] = 0.5
    assert not task.success(episode(pendulum_obs(wobble)))
    # The window counts observations, x_0 included: 19 steps all upright succeed.
    assert task.success(episode(pendulum_obs(torch.zeros(20))))
    assert not task.success(episode(pendulum_obs(torch.tensor([np.pi, 0.0, 0.0]))))


def acrobot_obs(th1: torch.Tensor, th2: torch.Tensor) -> torch.Tensor:
    zero = torch.zeros_like(th1)
    return torch.stack([th1.cos(), th1.sin(), th2.cos(), th2.sin(), zero, zero], dim=-1)


def test_acrobot_success_is_reaching_the_goal_height():
    task = get_task("Acrobot-v1")
    th1 = torch.linspace(0.0, np.pi, 31)  # hanging -> straight up: tip height -2 -> 2
    up = acrobot_obs(th1, torch.zeros(31))
    done = torch.zeros(30, dtype=torch.bool)
    done[-1] = True
    reward = torch.where(done, 0.0, -1.0)
    assert task.success(episode(up, reward, done, action_dim=3))
    hanging = acrobot_obs(torch.zeros(501), torch.zeros(501))
    assert not task.success(episode(hanging, action_dim=3))  # ran out of time
    # The shaped planning objective does not change what success means.
    shaped = dataclasses.replace(task, height_weight=0.5)
    assert shaped.success(episode(up, reward, done, action_dim=3))


def test_acrobot_success_agrees_with_gymnasium_termination():
    task = get_task("Acrobot-v1")
    env = task.make_env()
    obs, _ = env.reset(seed=0)
    visited, terminated = [obs], []
    for _ in range(task.max_episode_steps):
        # Torque along the second joint's velocity pumps energy: the goal in ~100 steps.
        obs, _, term, trunc, _ = env.step(2 if obs[5] > 0 else 0)
        visited.append(obs)
        terminated.append(term)
        if term or trunc:
            break
    env.close()
    ep = episode(torch.as_tensor(np.stack(visited)), terminated=terminated, action_dim=3)
    assert terminated[-1] and task.success(ep)
    assert not task.success(ep[:-1])  # one step short of the goal


def test_half_cheetah_success_is_a_positive_return():
    task = get_task("HalfCheetah-v5")
    visited = torch.zeros(201, 18)
    visited[:, 0] = torch.linspace(0.0, 5.0, 201)  # x moves forward
    forward = torch.full((200,), 0.3)
    forward[:10] = -1.0  # a bad start, then net progress: return 50
    assert task.success(episode(visited, forward, action_dim=6))
    assert not task.success(episode(visited, torch.full((200,), -0.01), action_dim=6))
    assert not task.success(episode(visited, torch.zeros(200), action_dim=6))  # not above 0


@pytest.mark.parametrize("env_id", KNOWN_ENV_IDS)
def test_success_needs_one_episode_and_states_its_rule(env_id):
    task = get_task(env_id)
    assert task.success_rule
    batch = torch.zeros(2, 5, task.obs_dim)
    two = TensorDict(
        {
            "observation": batch,
            ("next", "observation"): batch,
            ("next", "reward"): torch.zeros(2, 5, 1),
        },
        batch_size=[2, 5],
    )
    with pytest.raises(ValueError, match="one episode"):
        task.success(two)


def test_docstring_examples_run():
    results = doctest.testmod(tasks_module, optionflags=doctest.ELLIPSIS)
    assert results.attempted > 0 and results.failed == 0
