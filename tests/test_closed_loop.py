"""run_closed_loop: identical seeded starts, result shapes, latency and the random baseline."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict, TensorDictBase

from tdm_mbrl.controllers.closed_loop import ClosedLoopResult, run_closed_loop, seed_list
from tdm_mbrl.controllers.policy import RandomPolicy
from tdm_mbrl.envs import get_task

ENV = "Pendulum-v1"


class ConstantController:
    """Always the same torque; counts a 'solver failure' every third step."""

    def __init__(self, torque: float) -> None:
        self.torque = torque
        self.failures = 0
        self._t = 0

    def reset(self) -> None:
        self.failures = 0
        self._t = 0

    def act(self, obs: np.ndarray) -> np.ndarray:
        self._t += 1
        self.failures += self._t % 3 == 0
        return np.array([self.torque], dtype=np.float32)


class TensorDictOnly:
    """A policy with only the TensorDict interface (no ``act``)."""

    in_keys = ["observation"]
    out_keys = ["action"]

    def __init__(self) -> None:
        self.resets = 0

    def reset(self) -> None:
        self.resets += 1

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        td.set("action", -td["observation"][..., 2:3])  # damp the velocity
        return td


def test_every_controller_gets_identical_starts():
    seeds = [0, 1, 2]
    a = run_closed_loop(ENV, RandomPolicy(ENV, seed=0), seeds, max_steps=3, progress=False)
    b = run_closed_loop(ENV, ConstantController(1.0), seeds, max_steps=3, progress=False)
    env = get_task(ENV).make_env()
    starts = []
    for i, seed in enumerate(seeds):
        expected, _ = env.reset(seed=seed)
        np.testing.assert_array_equal(a.episode(i)["observation"][0].numpy(), expected)
        np.testing.assert_array_equal(b.episode(i)["observation"][0].numpy(), expected)
        assert (a.episode(i)["reset_seed"] == seed).all()
        starts.append(expected)
    assert not np.allclose(starts[0], starts[1])  # different seeds, different starts


def test_result_shapes_and_summary():
    res = run_closed_loop(ENV, ConstantController(0.5), "0-3", max_steps=7, progress=False)
    assert isinstance(res, ClosedLoopResult)
    assert res.returns.shape == (4,) and res.seeds.tolist() == [0, 1, 2, 3]
    assert res.episodes.batch_size == (28,)
    for i, lat in enumerate(res.latencies_ms):
        ep = res.episode(i)
        assert ep["observation"].shape == (7, 3) and ep["next", "observation"].shape == (7, 3)
        assert ep["action"].shape == (7, 1) and ep["next", "reward"].shape == (7, 1)
        assert ep["next", "truncated"][-1].item() and not ep["next", "terminated"].any()
        assert lat.shape == (7,) and bool((lat > 0).all())
    np.testing.assert_allclose(
        res.returns, [res.episode(i)["next", "reward"].double().sum().item() for i in range(4)]
    )
    s = res.summary()
    assert set(s) >= {"mean", "median", "std", "min", "ms_per_step", "returns", "failures"}
    assert s["mean"] == pytest.approx(res.returns.mean())
    assert s["min"] == pytest.approx(res.returns.min())
    assert s["ms_per_step"] == pytest.approx(np.median(np.concatenate(res.latencies_ms)))
    assert s["returns"] == pytest.approx(res.returns.tolist())
    assert s["episode_steps"] == [7] * 4
    assert s["success_rate"] == 0.0  # 7 steps from a random start: never upright at the end


def test_success_rate_follows_the_task_rule():
    # Two 25-step episodes: one held upright (cos θ = 1), one hanging (cos θ = -1).
    obs = torch.tensor([[1.0, 0.0, 0.0]] * 25 + [[-1.0, 0.0, 0.0]] * 25)
    episodes = TensorDict(
        {
            "observation": obs,
            "action": torch.zeros(50, 1),
            ("next", "observation"): obs,
            ("next", "reward"): torch.zeros(50, 1),
            "episode": torch.arange(2).repeat_interleave(25),
        },
        batch_size=[50],
    )
    res = ClosedLoopResult(ENV, np.array([3, 4]), np.zeros(2), [np.ones(25)] * 2, episodes=episodes)
    assert res.summary()["success_rate"] == 0.5 and res.summary()["episode_steps"] == [25, 25]
    assert get_task(ENV).progress(res.episode(0)).tolist() == [1.0] * 26  # cos θ of x_0..x_T


def test_random_policy_matches_a_manual_loop():
    task = get_task(ENV)
    seeds = [5, 6]
    res = run_closed_loop(ENV, RandomPolicy(ENV, seed=3), seeds, max_steps=25, progress=False)
    policy = RandomPolicy(ENV, seed=3)
    env = task.make_env()
    for i, (seed, ret) in enumerate(zip(seeds, res.returns, strict=True)):
        ep = res.episode(i)
        obs, _ = env.reset(seed=seed)
        policy.reset()
        total, actions = 0.0, []
        for _ in range(25):
            a = policy.act(obs)
            actions.append(a)
            obs, r, terminated, truncated, _ = env.step(task.to_env_action(a))
            total += float(r)
        assert ret == pytest.approx(total, rel=1e-6)  # rewards are stored as float32
        np.testing.assert_array_equal(ep["action"].numpy(), np.stack(actions))
        np.testing.assert_array_equal(ep["next", "observation"][-1].numpy(), obs)


def test_random_policy_is_uniform_within_bounds_and_seeded():
    p = RandomPolicy(ENV, seed=0)
    actions = np.stack([p.act(np.zeros(3, np.float32)) for _ in range(400)])
    assert actions.min() >= -2.0 and actions.max() <= 2.0
    assert actions.min() < -1.8 and actions.max() > 1.8  # covers the whole range
    p.reset()
    np.testing.assert_array_equal(p.act(np.zeros(3, np.float32)), actions[0])
    assert not np.array_equal(RandomPolicy(ENV, seed=1).act(np.zeros(3, np.float32)), actions[0])
    td = p(TensorDict({"observation": torch.zeros(3)}, batch_size=[]))
    assert td["action"].shape == (1,)


def test_full_episode_runs_to_the_time_limit():
    res = run_closed_loop(ENV, RandomPolicy(ENV), [0], progress=False)
    assert res.episode(0).batch_size == (200,)
    assert -2000 < res.returns[0] < 0


def test_failures_are_counted_per_episode():
    res = run_closed_loop(ENV, ConstantController(0.0), [0, 1], max_steps=10, progress=False)
    assert res.failures is not None and res.failures.tolist() == [3, 3]
    assert res.summary()["failures"] == 6
    no_failures = run_closed_loop(ENV, RandomPolicy(ENV), [0], max_steps=2, progress=False)
    assert no_failures.failures is None and "failures" not in no_failures.summary()


def test_tensordict_only_controller_and_reset_per_episode():
    controller = TensorDictOnly()
    res = run_closed_loop(ENV, controller, "0-2", max_steps=4, progress=False)
    assert controller.resets == 3
    ep = res.episode(0)
    torch.testing.assert_close(ep["action"][0], -ep["observation"][0, 2:3])


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="not a registered Gymnasium env"):
        run_closed_loop("NoSuchEnv-v0", RandomPolicy(ENV), [0], progress=False)
    with pytest.raises(ValueError, match="max_steps"):
        run_closed_loop(ENV, RandomPolicy(ENV), [0], max_steps=0, progress=False)
    with pytest.raises(ValueError):
        seed_list("a-b")
    assert seed_list("0-2,7") == [0, 1, 2, 7] and seed_list(4) == [4]
