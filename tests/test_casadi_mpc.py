from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict import TensorDict

from tdm_mbrl.controllers.casadi_mpc import CasadiPendulumMPC
from tdm_mbrl.envs.pendulum import PendulumParams, angle_normalize, pendulum_step


def real_step(th: float, thdot: float, u: float) -> tuple[float, float]:
    return pendulum_step(th, thdot, u, sin=math.sin, clip=np.clip, params=PendulumParams())


def test_actions_within_bounds_and_status_reported() -> None:
    env = gym.make("Pendulum-v1")
    obs, _ = env.reset(seed=3)
    mpc = CasadiPendulumMPC()
    for _ in range(30):
        action = mpc.act(obs)
        assert action.shape == (1,) and action.dtype == np.float32
        assert abs(float(action[0])) <= 2.0
        assert np.all(np.abs(mpc.planned_actions) <= 2.0 + 1e-8)
        obs, *_ = env.step(action)
    assert mpc.last_status == "Solve_Succeeded"
    assert len(mpc.stats) == 30 and all(s["success"] for s in mpc.stats)
    assert mpc.failures == 0
    mpc.reset()
    assert mpc.stats == [] and mpc.last_status is None


def test_plan_satisfies_the_real_dynamics() -> None:
    env = gym.make("Pendulum-v1")
    obs, _ = env.reset(seed=1)
    mpc = CasadiPendulumMPC()
    for _ in range(40):
        action = mpc.act(obs)
        x, u = mpc.predicted_states, mpc.planned_actions
        th0, w0 = env.unwrapped.state
        assert x[0, 0] == pytest.approx(angle_normalize(th0), abs=1e-6)
        # The first predicted state is the real clipped step of the current state.
        assert x[1] == pytest.approx(real_step(th0, w0, u[0]), abs=1e-6)
        # Every step of the plan obeys the exact dynamics (clips included).
        for k in range(mpc.horizon):
            assert x[k + 1] == pytest.approx(real_step(*x[k], u[k]), abs=1e-6)
        obs, *_ = env.step(action)
        th1, w1 = env.unwrapped.state
        assert angle_normalize(x[1, 0] - th1) == pytest.approx(0.0, abs=1e-5)
        assert x[1, 1] == pytest.approx(w1, abs=1e-5)


def test_failure_without_plan_plays_safe_action() -> None:
    env = gym.make("Pendulum-v1")
    obs, _ = env.reset(seed=0)
    mpc = CasadiPendulumMPC(max_iter=0)
    for step in range(5):
        action = mpc.act(obs)
        assert mpc.last_status == "Maximum_Iterations_Exceeded"
        assert mpc.failures == step + 1 and mpc.stats[-1]["fallback"]
        assert abs(float(action[0])) <= 2.0 and np.isfinite(action).all()
        obs, *_ = env.step(action)
    # Far from the top the safe action pumps energy with full torque.
    assert math.cos(env.unwrapped.state[0]) < 0.9
    assert abs(float(mpc.act(obs)[0])) == pytest.approx(2.0)


def test_failure_falls_back_to_shifted_last_good_plan() -> None:
    env = gym.make("Pendulum-v1")
    obs, _ = env.reset(seed=0)
    mpc = CasadiPendulumMPC(horizon=30, restarts="first")
    obs, *_ = env.step(mpc.act(obs))
    good_plan = mpc.planned_actions.copy()
    # A real IPOPT failure: the same NLP with an iteration limit of zero.
    mpc.solver = CasadiPendulumMPC(horizon=30, max_iter=0).solver
    for k in (1, 2, 3):
        action = mpc.act(obs)
        assert mpc.last_status == "Maximum_Iterations_Exceeded"
        assert mpc.failures == k
        assert float(action[0]) == pytest.approx(good_plan[k], abs=1e-6)
        assert mpc.planned_actions[: 30 - k] == pytest.approx(good_plan[k:], abs=1e-9)
        obs, *_ = env.step(action)


@pytest.mark.parametrize("start", ["seed34", "bottom_at_rest"])
def test_swings_up_from_hanging_start(start: str) -> None:
    env = gym.make("Pendulum-v1")
    obs, _ = env.reset(seed=34)  # th = -3.12, thdot = 0.74
    if start == "bottom_at_rest":  # the symmetric, hardest start
        env.unwrapped.state = np.array([math.pi, 0.0])
        obs = env.unwrapped._get_obs()
    assert abs(angle_normalize(env.unwrapped.state[0])) > 3.0
    mpc = CasadiPendulumMPC()
    angles, total = [], 0.0
    for _ in range(200):
        obs, reward, *_ = env.step(mpc.act(obs))
        angles.append(math.atan2(obs[1], obs[0]))
        total += reward
    assert np.max(np.abs(angles[-50:])) < 0.2
    assert total > -320.0
    assert mpc.failures == 0


def test_unavoidable_overspeed_start_still_solves() -> None:
    # thdot = 8 with gravity accelerating: no torque keeps |thdot| <= 8, so a hard speed bound
    # would make the NLP infeasible; the soft bound still gives a converged plan.
    mpc = CasadiPendulumMPC(horizon=30)
    action = mpc.act(np.array([math.cos(1.5), math.sin(1.5), 8.0]))
    assert mpc.last_status == "Solve_Succeeded" and mpc.failures == 0
    assert float(action[0]) == pytest.approx(-2.0, abs=1e-6)  # brakes as hard as it can


def test_same_start_same_actions() -> None:
    env = gym.make("Pendulum-v1")
    runs = []
    for _ in range(2):
        obs, _ = env.reset(seed=5)
        mpc, actions = CasadiPendulumMPC(horizon=30), []
        for _ in range(10):
            actions.append(mpc.act(obs))
            obs, *_ = env.step(actions[-1])
        runs.append(np.concatenate(actions))
    np.testing.assert_array_equal(runs[0], runs[1])


def test_bad_observations_raise() -> None:
    mpc = CasadiPendulumMPC(horizon=10)
    with pytest.raises(ValueError, match="NaN"):
        mpc.act(np.array([1.0, 0.0, np.nan]))
    with pytest.raises(ValueError, match="3 entries"):
        mpc.act(np.zeros(4))
    with pytest.raises(ValueError, match="restarts"):
        CasadiPendulumMPC(restarts="sometimes")  # type: ignore[arg-type]


def test_tensordict_policy_and_torchrl_rollout() -> None:
    from torchrl.envs import GymEnv

    mpc = CasadiPendulumMPC(horizon=30)
    assert mpc.in_keys == ["observation"] and mpc.out_keys == ["action"]
    td = mpc(TensorDict({"observation": torch.tensor([-1.0, 0.0, 0.0])}, batch_size=[]))
    assert td["action"].shape == (1,) and td["action"].dtype == torch.float32

    env = GymEnv("Pendulum-v1")
    env.set_seed(0)
    mpc.reset()
    rollout = env.rollout(30, policy=mpc)
    assert rollout["action"].shape == (30, 1)
    assert rollout["action"].abs().max() <= 2.0
    assert mpc.failures == 0 and len(mpc.stats) == 30
