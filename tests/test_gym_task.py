"""Any Gymnasium env as a task: built from its spaces, terminating episodes, the CLI end to end."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
import torch

from tdm_mbrl.__main__ import main as cli
from tdm_mbrl.data import EpisodeStore
from tdm_mbrl.envs import get_task
from tdm_mbrl.envs.real import collect, rollout
from tdm_mbrl.envs.tasks import GymTask


class _Ring(gym.Env):
    """A walk on a ring of 5 cells, moved by a Box action: a Discrete observation space."""

    observation_space = gym.spaces.Discrete(5)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.cell = int(self.np_random.integers(5))
        return self.cell, {}

    def step(self, action):
        self.cell = (self.cell + (1 if action[0] > 0 else -1)) % 5
        return self.cell, float(self.cell == 0), False, False, {}


gym.register("TdmRing-v0", entry_point=_Ring, max_episode_steps=7)


def test_a_mujoco_env_without_a_builtin_task():
    task = get_task("InvertedPendulum-v5")
    assert isinstance(task, GymTask) and not task.known_reward
    assert (task.obs_dim, task.action_dim, task.max_episode_steps) == (4, 1, 1000)
    torch.testing.assert_close(task.action_low, torch.tensor([-3.0]))
    obs = torch.zeros(2, 4)
    with pytest.raises(ValueError, match="no known reward function.*reward head"):
        task.reward_fn(obs, torch.zeros(2, 1), obs)
    with pytest.raises(ValueError, match="no known termination"):
        task.termination_fn(obs, torch.zeros(2, 1), obs)


def test_unsupported_and_unknown_envs_are_named():
    with pytest.raises(ValueError, match="CartPole-v1 has action space Discrete"):
        get_task("CartPole-v1")
    with pytest.raises(ValueError, match="not a registered Gymnasium env"):
        get_task("NoSuchEnv-v0")
    with pytest.raises(ValueError, match="cannot make 'Pendulum-v1' with env_kwargs"):
        get_task("Pendulum-v1", {"no_such_argument": 1})
    assert get_task("Pendulum-v1", {"g": 3.0}).make_env().unwrapped.g == 3.0
    # Without x in the observation the exact reward cannot be computed: a learned-reward task.
    no_x = get_task("HalfCheetah-v5", {"exclude_current_positions_from_observation": True})
    assert isinstance(no_x, GymTask) and no_x.obs_dim == 17 and not no_x.known_reward


def test_discrete_observations_are_one_hot():
    task = get_task("TdmRing-v0")
    assert task.obs_dim == 5 and task.max_episode_steps == 7 and task.discrete_obs
    td = rollout(task, "random", "0-2")
    obs = td["observation"]
    assert obs.shape == (21, 5) and bool((obs.sum(-1) == 1).all())
    # The next observation is the cell one step along the ring.
    step = torch.where(td["action"][:, 0] > 0, 1, -1)
    torch.testing.assert_close(td["next", "observation"].argmax(-1), (obs.argmax(-1) + step) % 5)


def test_terminating_episodes_are_stored_whole():
    store = collect("InvertedPendulum-v5", 12, horizon=50, num_workers=1, progress=False)
    lengths = store.lengths
    assert lengths.min() < 50  # random torques topple the pole: episodes end early
    steps = store.steps
    term = steps["next", "terminated"][:, 0]
    ends = np.cumsum(lengths) - 1
    # A terminated flag only on an episode's last step, and on every early end.
    assert set(np.flatnonzero(term.numpy())) <= set(ends)
    assert all(bool(term[e]) for e, n in zip(ends, lengths, strict=True) if n < 50)
    windows = store.sample_windows(64, 8, torch.Generator().manual_seed(0))
    real = windows["collector", "mask"]
    for ep, m in zip(windows["episode"], real, strict=True):
        assert ep[m].unique().numel() == 1  # a window never crosses an episode


@pytest.mark.slow  # the CLI end to end is in the default run on Pendulum-v1 (test_examples)
def test_cli_end_to_end_on_an_env_without_a_task(tmp_path, capsys):
    data, out = tmp_path / "data", tmp_path / "model"
    assert cli(["collect", "--env", "InvertedPendulum-v5", "--num-trajectories", "80",
                "--horizon", "60", "--out", str(data)]) == 0  # fmt: skip
    assert EpisodeStore.open(data).meta["identity"]["env_id"] == "InvertedPendulum-v5"
    assert cli(["train", "--data", str(data), "--out", str(out), "--train.steps", "150",
                "--model.context-length", "8", "--model.n-layer", "1",
                "--model.n-embd", "32"]) == 0  # fmt: skip
    checkpoint = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["checkpoint"]
    assert cli(["evaluate", "--data", str(data), "--checkpoint", checkpoint]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    models = report["models"]
    assert models["transformer"]["mse_10"] < 0.2 * models["constant"]["mse_10"]
    assert report["heads"]["reward_mse"] < report["heads"]["reward_var"]
    assert "termination_accuracy" in report["heads"]


def test_cli_names_a_bad_env(capsys):
    assert cli(["collect", "--env", "NoSuchEnv-v0", "--out", "unused"]) == 2
    assert "not a registered Gymnasium env" in capsys.readouterr().err
    assert cli(["collect", "--env-kwargs", "[1]", "--out", "unused"]) == 2
    assert "--env-kwargs must be a JSON object" in capsys.readouterr().err


def test_closed_loop_on_a_task_without_a_success_rule():
    from tdm_mbrl.controllers import RandomPolicy, run_closed_loop

    task = get_task("InvertedPendulum-v5")
    res = run_closed_loop(task, RandomPolicy(task), "0-2", max_steps=20, progress=False)
    summary = res.summary()
    assert summary["success_rate"] is None and res.task is task
    assert len(summary["returns"]) == 3 and max(summary["episode_steps"]) <= 20


def test_half_cheetah_v4_steps_like_v5_without_x():
    # The HalfCheetah learning curve ran on v4 (the anchors' version) as a GymTask: it must
    # be the same env as v5 with v5's default observation (no x position).
    v4, v5 = gym.make("HalfCheetah-v4"), gym.make("HalfCheetah-v5")
    o4, o5 = v4.reset(seed=3)[0], v5.reset(seed=3)[0]
    np.testing.assert_array_equal(o4, o5)
    rng = np.random.default_rng(0)
    for _ in range(100):
        a = rng.uniform(-1, 1, 6).astype(np.float32)
        (o4, r4, *_), (o5, r5, *_) = v4.step(a), v5.step(a)
        np.testing.assert_array_equal(o4, o5)
        assert r4 == r5
