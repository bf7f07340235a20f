from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
import torch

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
        get_task("CartPole-v1")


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
    import dataclasses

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
