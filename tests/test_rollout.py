"""The one real-env loop (rollout) and collect, its process-pool form."""

from __future__ import annotations

import os
import sys
import time

import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModule

import tdm_mbrl.envs.real as ro
from tdm_mbrl.data import EpisodeStore, load_dataset
from tdm_mbrl.envs import collect, get_task, rollout
from tdm_mbrl.envs.real import data_reset_seed
from tdm_mbrl.envs.tasks import KNOWN_ENV_IDS

KEYS = {
    "observation",
    "action",
    ("next", "observation"),
    ("next", "reward"),
    ("next", "terminated"),
    ("next", "truncated"),
    ("next", "done"),
    "episode",
    "reset_seed",
    "step",
}


def small(env_id="Pendulum-v1", n=4, horizon=6, **kw):
    kw.setdefault("progress", False)
    kw.setdefault("num_workers", 1)
    return collect(env_id, n, horizon=horizon, **kw)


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


@pytest.mark.parametrize("env_id", KNOWN_ENV_IDS)
def test_rollout_keys_shapes_and_chaining(env_id):
    task = get_task(env_id)
    td = rollout(task, "random", seeds=[7, 8], max_steps=5)
    assert set(td.keys(include_nested=True, leaves_only=True)) == KEYS
    assert td.batch_size == (10,)
    assert td["observation"].shape == (10, task.obs_dim)
    assert td["action"].shape == (10, task.action_dim)
    assert td["next", "reward"].shape == (10, 1)
    assert td["episode"].tolist() == [0] * 5 + [1] * 5
    assert td["reset_seed"].tolist() == [7] * 5 + [8] * 5
    assert td["step"].tolist() == list(range(5)) * 2
    ep0 = td[td["episode"] == 0]
    assert torch.equal(ep0["next", "observation"][:-1], ep0["observation"][1:])
    trunc = td["next", "truncated"][:, 0]
    assert trunc.tolist() == [False] * 4 + [True] + [False] * 4 + [True]
    assert torch.equal(td["next", "done"], td["next", "terminated"] | td["next", "truncated"])


@pytest.mark.parametrize(
    "env_id, policy, horizon",
    [("Pendulum-v1", "random", 8), ("HalfCheetah-v5", "ou", 8), ("Acrobot-v1", swing_up, 300)],
)
def test_collect_matches_a_plain_gymnasium_loop(env_id, policy, horizon):
    # The loop steps the unwrapped env: the data must equal what gym.make gives.
    store = small(env_id, 2, horizon, seed=3, policy=policy)
    env = get_task(env_id).make_env()
    for i in range(2):
        ep = store.subset([i]).steps
        # Data resets lie far above every evaluation seed (0-99, 1000+ for tuning).
        assert ep["reset_seed"][0].item() == data_reset_seed(3, i) > 10**9
        obs, _ = env.reset(seed=data_reset_seed(3, i))
        assert np.allclose(ep["observation"][0].numpy(), obs, atol=1e-6)
        for t in range(ep.batch_size[0]):
            action = ep["action"][t].numpy()
            obs, reward, terminated, *_ = env.step(
                int(action.argmax()) if env_id == "Acrobot-v1" else action
            )
            assert np.allclose(ep["next", "observation"][t].numpy(), obs, atol=1e-5)
            assert np.isclose(ep["next", "reward"][t, 0].item(), reward, atol=1e-5)
            assert ep["next", "terminated"][t, 0].item() == terminated
        assert env_id != "Acrobot-v1" or terminated  # whole episodes, cut at termination


def test_terminating_episodes_are_stored_whole_with_their_length():
    store = small("Acrobot-v1", 3, 300, policy=swing_up)
    assert (store.lengths < 300).all()
    steps = store.steps
    for i, (start, length) in enumerate(zip(store.starts, store.lengths, strict=True)):
        ep = steps[int(start) : int(start + length)]
        assert (ep["episode"] == i).all()
        term = ep["next", "terminated"][:, 0]
        assert term[-1] and not term[:-1].any() and not ep["next", "truncated"].any()
    padded = store.episodes()
    mask = padded["collector", "mask"]
    assert mask.sum(-1).tolist() == store.lengths.tolist()


def test_same_seed_same_data_any_workers_or_chunks():
    a = small(n=6, horizon=10, seed=5).steps
    b = small(n=6, horizon=10, seed=5, num_workers=2, chunk_size=2).steps
    c = small(n=6, horizon=10, seed=6).steps
    assert (a == b).all()
    assert not torch.equal(a["observation"], c["observation"])
    d = small(n=3, horizon=10, seed=5).steps  # trajectory i depends only on (seed, i)
    assert (a[:30] == d).all()


def test_ou_policy_is_correlated_and_bounded():
    rand = small("HalfCheetah-v5", 2, 100).episodes()["action"]
    ou = small("HalfCheetah-v5", 2, 100, policy="ou").episodes()["action"]
    assert ou.abs().max() <= 1.0 and rand.abs().max() <= 1.0

    def lag1(a):
        a = a - a.mean(1, keepdim=True)
        return ((a[:, 1:] * a[:, :-1]).mean() / (a * a).mean()).item()

    assert lag1(ou) > 0.6 and abs(lag1(rand)) < 0.2


def test_callable_and_tensordict_policies():
    store = small(policy=lambda obs: 10 * np.ones((obs.shape[0], 1)))
    assert (store.steps["action"] == 2.0).all()  # clipped to the bounds and stored clipped

    torch.manual_seed(0)
    module = TensorDictModule(torch.nn.Linear(3, 1), in_keys=["observation"], out_keys=["action"])
    steps = small(policy=module).steps
    with torch.no_grad():
        expected = module.module(steps["observation"]).clamp(-2, 2)
    assert torch.allclose(steps["action"], expected, atol=1e-6)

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


def test_resume_after_interrupted_callable_policy(tmp_path):
    path = tmp_path / "ds"
    expected = small(n=7, horizon=5, policy=FailAfter()).steps
    with pytest.raises(RuntimeError, match="interrupted"):
        # chunks of 2 trajectories in lockstep: 5 steps each, so the third chunk fails
        small(n=7, horizon=5, policy=FailAfter(12), path=path, chunk_size=2)
    assert EpisodeStore.open(path).num_episodes == 4
    with pytest.raises(ValueError, match="incomplete"):
        load_dataset(path)
    resumed = small(n=7, horizon=5, policy=FailAfter(), path=path, chunk_size=3)
    assert (resumed.steps == expected).all()
    assert (load_dataset(path).steps == expected).all()


def test_resume_after_interrupted_builtin_policy(tmp_path, monkeypatch):
    path = tmp_path / "ds"
    expected = small(n=9, horizon=5, seed=2).steps
    original, calls = ro._run_task, []

    def crash_on_fourth_task(*args, **kwargs):
        calls.append(args)
        if len(calls) == 4:
            raise KeyboardInterrupt
        return original(*args, **kwargs)

    monkeypatch.setattr(ro, "_run_task", crash_on_fourth_task)
    with pytest.raises(KeyboardInterrupt):
        small(n=9, horizon=5, seed=2, path=path, chunk_size=2)
    assert 0 < EpisodeStore.open(path).num_episodes < 9
    monkeypatch.setattr(ro, "_run_task", original)
    resumed = small(n=9, horizon=5, seed=2, path=path, num_workers=2)
    assert (resumed.steps == expected).all()
    monkeypatch.setattr(ro, "_run_task", crash_on_fourth_task)
    calls.clear()
    again = small(n=9, horizon=5, seed=2, path=path)  # complete: nothing is collected
    assert not calls and (again.steps == expected).all()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="patches a forked worker")
def test_worker_failure_is_reported(monkeypatch):
    parent, original = os.getpid(), ro._run_task

    def fail_in_worker(*args, **kwargs):
        if os.getpid() != parent:
            raise ValueError("worker boom")
        time.sleep(0.05)  # leaves tasks for the worker
        return original(*args, **kwargs)

    monkeypatch.setattr(ro, "_run_task", fail_in_worker)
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


def test_meta_records_identity_and_versions(tmp_path):
    store = small("HalfCheetah-v5", 2, 4, path=tmp_path / "ds", policy="ou", seed=3)
    ident = store.meta["identity"]
    assert ident["env_id"] == "HalfCheetah-v5" and ident["num_trajectories"] == 2
    assert ident["horizon"] == 4 and ident["policy"] == "ou" and ident["seed"] == 3
    assert ident["policy_params"] == {"theta": ro.OU_THETA, "sigma": ro.OU_SIGMA}
    assert (store.obs_dim, store.action_dim) == (18, 6)
    for package in ["gymnasium", "mujoco", "torch", "numpy", "tdm-mbrl"]:
        assert store.meta["versions"][package], package


def test_unknown_env_and_bad_arguments():
    with pytest.raises(ValueError, match="Pendulum-v1.*Acrobot-v1.*HalfCheetah-v5"):
        collect("NoSuchEnv-v0", 2)
    with pytest.raises(ValueError, match="only 1-D Box action spaces"):
        collect("CartPole-v1", 2)
    for kwargs in [dict(n=0), dict(horizon=0), dict(seed=-1), dict(num_workers=0)]:
        with pytest.raises(ValueError):
            small(**kwargs)
