from __future__ import annotations

import json
import os
import re
import sys
import time

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict import MemoryMappedTensor, TensorDict
from tensordict.nn import TensorDictModule

import tdm_mbrl.data as data
from tdm_mbrl.data import (
    check_dataset,
    collect,
    dataset_meta,
    gym_kwargs,
    known_env_ids,
    load_dataset,
    split_dataset,
)

KEYS = {
    "observation",
    "action",
    ("next", "observation"),
    ("next", "reward"),
    ("next", "terminated"),
    ("next", "truncated"),
    ("next", "done"),
    "mask",
    "episode",
    "reset_seed",
    "step",
}
DIMS = {"Pendulum-v1": (3, 1), "Acrobot-v1": (6, 3), "HalfCheetah-v5": (18, 6)}


def small(env_id="Pendulum-v1", n=4, horizon=6, **kw):
    kw.setdefault("progress", False)
    kw.setdefault("num_workers", 1)
    return collect(env_id, n, horizon=horizon, **kw)


def leaf_keys(td):
    return set(td.keys(include_nested=True, leaves_only=True))


def swing_up(obs):
    """Acrobot torque along the second joint's velocity: reaches the goal in ~100 steps."""
    return np.where(obs[:, 5] > 0, 2, 0)


class FailAfter:
    """A numpy policy that raises after ``calls`` calls (None: never), to interrupt a run."""

    def __init__(self, calls=None):
        self.calls = calls

    def __call__(self, obs):
        if self.calls is not None:
            if self.calls == 0:
                raise RuntimeError("interrupted")
            self.calls -= 1
        return np.clip(-2.0 * obs[:, 1:2] - 0.5 * obs[:, 2:3], -2, 2)


@pytest.mark.parametrize("env_id", ["Pendulum-v1", "Acrobot-v1", "HalfCheetah-v5"])
def test_keys_shapes_dtypes(env_id):
    n, horizon = 3, 5
    td = small(env_id, n, horizon, seed=7)
    obs_dim, act_dim = DIMS[env_id]
    assert leaf_keys(td) == KEYS
    assert td.batch_size == (n, horizon)
    assert td["observation"].shape == (n, horizon, obs_dim)
    assert td["next", "observation"].shape == (n, horizon, obs_dim)
    assert td["action"].shape == (n, horizon, act_dim)
    for key in ["observation", "action", ("next", "observation"), ("next", "reward")]:
        assert td[key].dtype == torch.float32, key
    for key in ["terminated", "truncated", "done"]:
        assert td["next", key].shape == (n, horizon, 1)
        assert td["next", key].dtype == torch.bool
    assert td["next", "reward"].shape == (n, horizon, 1)
    for key in ["episode", "reset_seed", "step"]:
        assert td[key].shape == (n, horizon) and td[key].dtype == torch.int64
    assert td["mask"].dtype == torch.bool and td["mask"].all()
    assert (td["episode"] == torch.arange(n)[:, None]).all()
    assert (td["reset_seed"] == 7 + torch.arange(n)[:, None]).all()
    assert (td["step"] == torch.arange(horizon)).all()
    # consecutive steps chain: x_{t+1} is the next step's observation
    assert torch.equal(td["next", "observation"][:, :-1], td["observation"][:, 1:])
    truncated = td["next", "truncated"][..., 0]
    assert truncated[:, -1].all() and not truncated[:, :-1].any()
    assert torch.equal(td["next", "done"], td["next", "terminated"] | td["next", "truncated"])
    check_dataset(td)


def test_default_horizons_and_halfcheetah_x_position():
    assert set(known_env_ids()) == set(DIMS)
    td = collect("Pendulum-v1", 1, num_workers=1, progress=False)
    assert td.batch_size == (1, 200)
    hc = small("HalfCheetah-v5", 2, 30)
    # obs[0] is the x position, so the reward is a function of (obs, action, next_obs)
    dx = hc["next", "observation"][..., 0] - hc["observation"][..., 0]
    reward = dx / 0.05 - 0.1 * hc["action"].square().sum(-1)
    assert torch.allclose(hc["next", "reward"][..., 0], reward, atol=1e-3)
    assert dx.abs().max() > 1e-3


@pytest.mark.parametrize(
    "env_id, policy, horizon",
    [("Pendulum-v1", "random", 8), ("HalfCheetah-v5", "ou", 8), ("Acrobot-v1", swing_up, 300)],
)
def test_matches_a_plain_gymnasium_loop(env_id, policy, horizon):
    # The collector steps the unwrapped env: the data must equal what gym.make gives.
    td = small(env_id, 2, horizon, seed=3, policy=policy)
    env = gym.make(env_id, **gym_kwargs(env_id))
    for i in range(2):
        obs, _ = env.reset(seed=3 + i)
        assert np.allclose(td["observation"][i, 0].numpy(), obs, atol=1e-6)
        for t in range(int(td["mask"][i].sum())):
            action = td["action"][i, t].numpy()
            if env_id == "Acrobot-v1":
                action = int(action.argmax())
            obs, reward, terminated, *_ = env.step(action)
            assert np.allclose(td["next", "observation"][i, t].numpy(), obs, atol=1e-5)
            assert np.isclose(td["next", "reward"][i, t, 0].item(), reward, atol=1e-5)
            assert td["next", "terminated"][i, t, 0].item() == terminated
        assert env_id != "Acrobot-v1" or terminated  # the comparison covered the last step


def test_acrobot_actions_are_one_hot():
    td = small("Acrobot-v1", 4, 50)
    action = td["action"]
    assert ((action == 0) | (action == 1)).all()
    assert (action.sum(-1) == 1).all()
    counts = action.sum((0, 1))
    assert (counts > 30).all(), counts  # uniform over the 3 actions
    ou = small("Acrobot-v1", 2, 50, policy="ou")
    assert (ou["action"].sum(-1) == 1).all()


def test_same_seed_same_data_any_workers_or_chunks():
    a = small(n=6, horizon=10, seed=5)
    b = small(n=6, horizon=10, seed=5, num_workers=2, chunk_size=2)
    c = small(n=6, horizon=10, seed=6)
    assert (a == b).all()
    assert not torch.equal(a["observation"], c["observation"])
    # trajectory i only depends on (seed, i)
    d = small(n=3, horizon=10, seed=5)
    assert (a[:3] == d).all()


def test_ou_policy_is_correlated_and_bounded():
    rand = small("HalfCheetah-v5", 2, 100)["action"]
    ou = small("HalfCheetah-v5", 2, 100, policy="ou")["action"]
    assert ou.abs().max() <= 1.0 and rand.abs().max() <= 1.0

    def lag1(a):
        a = a - a.mean(1, keepdim=True)
        return ((a[:, 1:] * a[:, :-1]).mean() / (a * a).mean()).item()

    assert lag1(ou) > 0.6 and abs(lag1(rand)) < 0.2
    assert ou.std() > 0.3  # the noise still covers the range


def test_callable_and_tensordict_policies():
    def big(obs):
        return 10 * np.ones((obs.shape[0], 1))

    td = small(policy=big)
    assert (td["action"] == 2.0).all()  # clipped to the bounds and stored clipped

    torch.manual_seed(0)
    module = TensorDictModule(torch.nn.Linear(3, 1), in_keys=["observation"], out_keys=["action"])
    td = small(policy=module)
    with torch.no_grad():
        expected = module.module(td["observation"]).clamp(-2, 2)
    assert torch.allclose(td["action"], expected, atol=1e-6)

    class Stateful:
        resets = 0

        def reset(self):
            self.resets += 1

        def __call__(self, obs):
            return np.zeros((obs.shape[0], 1))

    policy = Stateful()
    small(n=5, policy=policy, chunk_size=2)  # batches of 2, 2 and 1 envs
    assert policy.resets == 3

    with pytest.raises(ValueError, match="shape"):
        small(policy=lambda obs: np.zeros((obs.shape[0], 2)))
    with pytest.raises(ValueError, match="unknown policy"):
        small(policy="greedy")


def test_early_termination_is_padded_and_masked():
    td = small("Acrobot-v1", 3, 300, policy=swing_up)
    mask = td["mask"]
    lengths = mask.sum(-1)
    assert (lengths < 300).all()  # every episode reached the goal
    for i, length in enumerate(lengths.tolist()):
        assert mask[i, :length].all() and not mask[i, length:].any()
        term = td["next", "terminated"][i, :, 0]
        assert term[length - 1] and not term[: length - 1].any()
        assert td["next", "done"][i, length - 1 :].all()
        assert not td["next", "truncated"][i].any()
        final = td["next", "observation"][i, length - 1]
        assert not torch.equal(final, td["observation"][i, length - 1])
        assert (td["observation"][i, length:] == final).all()
        assert (td["next", "observation"][i, length:] == final).all()
        assert (td["action"][i, length:] == 0).all()
        assert (td["next", "reward"][i, length:] == 0).all()
        assert (td["next", "reward"][i, : length - 1] == -1).all()


def test_resume_after_interrupted_callable_policy(tmp_path):
    path = tmp_path / "ds"
    expected = small(n=7, horizon=5, policy=FailAfter())
    with pytest.raises(RuntimeError, match="interrupted"):
        # chunks of 2 trajectories in lockstep: 5 steps each, so the third chunk fails
        small(n=7, horizon=5, policy=FailAfter(12), path=path, chunk_size=2)
    assert dataset_meta(path)["completed"] == 4
    with pytest.raises(ValueError, match="incomplete"):
        load_dataset(path)
    resumed = small(n=7, horizon=5, policy=FailAfter(), path=path, chunk_size=3)
    assert (resumed == expected).all()
    loaded = load_dataset(path)
    assert isinstance(loaded["observation"], MemoryMappedTensor)
    assert (loaded == expected).all()


def test_resume_after_interrupted_builtin_policy(tmp_path, monkeypatch):
    path = tmp_path / "ds"
    expected = small(n=9, horizon=5, seed=2)
    original, calls = data._run_task, []

    def crash_on_fourth_task(*args, **kwargs):
        calls.append(args)
        if len(calls) == 4:
            raise KeyboardInterrupt
        return original(*args, **kwargs)

    monkeypatch.setattr(data, "_run_task", crash_on_fourth_task)
    with pytest.raises(KeyboardInterrupt):
        small(n=9, horizon=5, seed=2, path=path, chunk_size=2)
    completed = dataset_meta(path)["completed"]
    assert 0 < completed < 9
    monkeypatch.setattr(data, "_run_task", original)
    resumed = small(n=9, horizon=5, seed=2, path=path, num_workers=2)
    assert (resumed == expected).all()

    # a complete dataset is returned as is, nothing is collected again
    monkeypatch.setattr(data, "_run_task", crash_on_fourth_task)
    calls.clear()
    again = small(n=9, horizon=5, seed=2, path=path)
    assert not calls and (again == expected).all()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="patches a forked worker")
def test_worker_failure_is_reported(monkeypatch):
    parent, original = os.getpid(), data._run_task

    def fail_in_worker(*args, **kwargs):
        if os.getpid() != parent:
            raise ValueError("worker boom")
        time.sleep(0.05)  # leaves tasks for the worker
        return original(*args, **kwargs)

    monkeypatch.setattr(data, "_run_task", fail_in_worker)
    with pytest.raises(RuntimeError, match="worker boom"):
        small(n=16, horizon=5, num_workers=2)


def test_existing_path_with_other_arguments_raises(tmp_path):
    path = tmp_path / "ds"
    small(n=3, horizon=4, path=path)
    for change, field in [
        (dict(env_id="Acrobot-v1"), "env_id"),
        (dict(n=4), "num_trajectories"),
        (dict(horizon=5), "horizon"),
        (dict(seed=1), "seed"),
        (dict(policy="ou"), "policy"),
    ]:
        with pytest.raises(ValueError, match=field):
            small(**{"n": 3, "horizon": 4, "path": path, **change})
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("hello")
    with pytest.raises(ValueError, match="not a tdm_mbrl dataset"):
        small(path=other)


def test_meta_json(tmp_path):
    small("HalfCheetah-v5", 2, 4, path=tmp_path / "ds", policy="ou", seed=3)
    meta = dataset_meta(tmp_path / "ds")
    assert meta["env_id"] == "HalfCheetah-v5" and meta["num_trajectories"] == 2
    assert meta["horizon"] == 4 and meta["policy"] == "ou" and meta["seed"] == 3
    assert (meta["obs_dim"], meta["action_dim"]) == (18, 6)
    assert meta["completed"] == 2 and meta["created"]
    assert meta["policy_params"] == {"theta": data.OU_THETA, "sigma": data.OU_SIGMA}
    for package in ["gymnasium", "mujoco", "torch", "numpy", "tdm_mbrl"]:
        assert meta["versions"][package], package


def test_unknown_env_and_bad_arguments():
    with pytest.raises(ValueError, match="Pendulum-v1.*Acrobot-v1.*HalfCheetah-v5"):
        collect("CartPole-v1", 2)
    for kwargs in [dict(n=0), dict(horizon=0), dict(seed=-1), dict(num_workers=0)]:
        with pytest.raises(ValueError):
            small(**kwargs)


def test_split_is_disjoint_and_deterministic():
    td = small(n=40, horizon=3)
    train, val, test = split_dataset(td, seed=1)
    assert [p.batch_size[0] for p in (train, val, test)] == [36, 2, 2]
    ids = [set(p["episode"][:, 0].tolist()) for p in (train, val, test)]
    assert ids[0].isdisjoint(ids[1]) and ids[0].isdisjoint(ids[2]) and ids[1].isdisjoint(ids[2])
    assert set.union(*ids) == set(range(40))
    again = split_dataset(td, seed=1)
    assert all((a == b).all() for a, b in zip(again, (train, val, test), strict=True))
    other = split_dataset(td, seed=2)
    assert set(other[1]["episode"][:, 0].tolist()) != ids[1]
    # every positive fraction gets a trajectory, even on tiny datasets
    assert [p.batch_size[0] for p in split_dataset(td[:5])] == [3, 1, 1]
    for bad in [(0.5, 0.4), (1.2, -0.1, -0.1), (float("nan"), 0.5, 0.5)]:
        with pytest.raises(ValueError, match="fractions"):
            split_dataset(td, bad)
    with pytest.raises(ValueError, match="non-empty"):
        split_dataset(td[:2])


@pytest.mark.parametrize("key", ["observation", "action", ("next", "observation")])
def test_check_dataset_names_the_bad_key(key):
    td = small(n=3, horizon=4).clone()
    td[key][1, 2, 0] = float("nan")
    with pytest.raises(ValueError, match=re.escape(repr(key)) + ".*trajectory 1"):
        check_dataset(td)
    td[key][1, 2, 0] = float("inf")
    with pytest.raises(ValueError, match="NaN/inf"):
        check_dataset(td)
    with pytest.raises(ValueError, match="missing"):
        check_dataset(TensorDict({"observation": torch.zeros(2, 3, 1)}, batch_size=[2, 3]))


def test_corrupt_or_missing_dataset_gives_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        load_dataset(tmp_path / "nothing")
    path = tmp_path / "ds"
    small(n=3, horizon=4, path=path)
    obs = path / "data" / "observation.memmap"
    size = obs.stat().st_size
    with open(obs, "r+b") as f:
        f.truncate(size // 2)
    with pytest.raises(ValueError, match="corrupt.*observation"):
        load_dataset(path)
    with pytest.raises(ValueError, match="corrupt"):
        small(n=3, horizon=4, path=path)  # resuming does not silently zero-fill
    obs.unlink()
    with pytest.raises(ValueError, match="missing"):
        load_dataset(path)
    (path / "progress.json").write_text("{not json")
    with pytest.raises(ValueError, match="progress.json"):
        load_dataset(path)
    (path / "meta.json").unlink()
    with pytest.raises(ValueError, match="meta.json"):
        load_dataset(path)


def test_progress_json_is_written_after_each_chunk(tmp_path, monkeypatch):
    path, seen = tmp_path / "ds", []
    original = data._write_json

    def spy(file, obj):
        original(file, obj)
        if file.name == "progress.json":
            seen.append(json.loads(file.read_text())["completed"])

    monkeypatch.setattr(data, "_write_json", spy)
    small(n=10, horizon=3, path=path, chunk_size=4)
    assert seen == [0, 4, 8, 10]


def test_episodes_to_dataset_chunks_pads_and_trains():
    from tdm_mbrl.data import episodes_to_dataset

    rng = np.random.default_rng(0)
    eps = [
        {
            "observations": rng.normal(size=(t + 1, 3)),
            "actions": rng.normal(size=(t, 1)),
            "rewards": rng.normal(size=t),
        }
        for t in (10, 4)
    ]
    td = episodes_to_dataset(eps, horizon=4, terminated=[False, True], first_episode=7)
    assert td.batch_size == (4, 4)  # 10 steps -> 3 rows (last one half padded), 4 -> 1
    assert td["mask"].sum().item() == 14
    assert td["episode"][:, 0].tolist() == [7, 7, 7, 8]
    # Consecutive rows continue the episode: row 1 starts where row 0 ended.
    np.testing.assert_allclose(td["observation"][1, 0].numpy(), eps[0]["observations"][4])
    np.testing.assert_allclose(td["next", "observation"][0, -1].numpy(), eps[0]["observations"][4])
    # The padded tail repeats the last observation, as collect pads.
    np.testing.assert_allclose(td["observation"][2, 2:].numpy(), eps[0]["observations"][[10, 10]])
    assert td["next", "truncated"][2, 1].item() and not td["next", "terminated"][2, 1].item()
    assert td["next", "terminated"][3, -1].item() and td["next", "done"][3, -1].item()
    check_dataset(td)
    bad = dict(eps[0], actions=np.full((10, 1), np.nan))
    with pytest.raises(ValueError, match="episode 0: actions contain NaN"):
        episodes_to_dataset([bad], horizon=4)
    with pytest.raises(ValueError, match="expected observations"):
        episodes_to_dataset([dict(eps[0], rewards=np.zeros(3))], horizon=4)
