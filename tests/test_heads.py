"""Learned reward and termination heads, and a ModelBasedEnv that scores with them."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from tdm_mbrl import TransformerWorldModel, WorldModelConfig, WorldModelLoss, train_world_model
from tdm_mbrl.data import EpisodeStore
from tdm_mbrl.dynamics import DynamicsModel
from tdm_mbrl.envs import ModelBasedEnv, get_task
from tdm_mbrl.envs.pendulum import PendulumDynamics
from tdm_mbrl.evaluate import head_errors
from tdm_mbrl.train import TrainConfig


def toy_store(episodes: int = 60, horizon: int = 40, seed: int = 0) -> EpisodeStore:
    """x' = x + 0.2 u, reward -x^2 - 0.1 u^2, terminated once |x'| > 1 (episodes end there)."""
    rng = np.random.default_rng(seed)
    store = EpisodeStore.in_memory(1, 1, {"env_id": "toy"})
    for e in range(episodes):
        x, rows = rng.uniform(-0.5, 0.5), []
        for _ in range(horizon):
            u = rng.uniform(-1, 1)
            nx = x + 0.2 * u
            term = abs(nx) > 1.0
            rows.append((x, u, nx, -(x**2) - 0.1 * u**2, term))
            x = nx
            if term:
                break
        obs, act, nxt, rew, term = (np.array(c, np.float32) for c in zip(*rows, strict=True))
        n = len(rows)
        store.extend(
            TensorDict(
                {
                    "observation": torch.from_numpy(obs)[:, None],
                    "action": torch.from_numpy(act)[:, None],
                    ("next", "observation"): torch.from_numpy(nxt)[:, None],
                    ("next", "reward"): torch.from_numpy(rew)[:, None],
                    ("next", "terminated"): torch.from_numpy(term.astype(bool))[:, None],
                    "episode": torch.full((n,), e),
                },
                [n],
            )
        )
    return store


def small_model(**heads) -> TransformerWorldModel:
    cfg = WorldModelConfig(1, 1, context_length=4, n_layer=1, n_head=2, n_embd=16, **heads)
    return TransformerWorldModel(cfg)


@pytest.mark.slow  # a learning or benchmark run: the default suite keeps to 90 s
def test_heads_learn_a_toy_reward_and_termination():
    torch.manual_seed(0)
    store = toy_store()
    model = small_model(reward=True, termination=True)
    cfg = TrainConfig(**TrainConfig.schedule(300), batch_size=64, lr=5e-3, progress=False)
    train_world_model(model, store, cfg, val_data=store)
    # 200 test episodes: about 100 terminal steps, so the recall is not a count of a handful.
    err = head_errors(model.eval(), toy_store(200, seed=1).steps)
    assert err["terminal_fraction"] > 0.005  # the test set has terminations to find
    assert err["reward_mse"] < 0.05 * err["reward_var"]
    # Fewer errors than "never terminates" makes by a clear margin, and most terminations found.
    assert err["termination_accuracy"] > 1 - 0.6 * err["terminal_fraction"]
    assert err["termination_recall"] > 0.4


def test_loss_keys_and_missing_targets():
    model = small_model(reward=True, termination=True)
    loss = WorldModelLoss(model)
    assert loss.out_keys == ["loss_world_model", "loss_reward", "loss_termination"]
    assert ("next", "reward") in loss.in_keys and ("next", "terminated") in loss.in_keys
    windows = toy_store(4).sample_windows(8, 4, torch.Generator().manual_seed(0))
    out = loss(windows)
    assert all(torch.isfinite(out[k]) for k in loss.out_keys)
    del windows["next", "reward"]
    with pytest.raises(ValueError, match="reward head but the batch has no"):
        loss(windows)
    assert WorldModelLoss(small_model()).out_keys == ["loss_world_model"]


def test_checkpoint_round_trip_and_heads_in_the_config(tmp_path):
    assert small_model().config_dict()["reward"] is False
    model = small_model(reward=True)
    model.heads.reward_mean.fill_(-3.0)
    model.save(tmp_path / "m.pt")
    back = DynamicsModel.load(tmp_path / "m.pt")
    x, u = torch.randn(5, 1), torch.randn(5, 1)
    torch.testing.assert_close(back.predict_reward(x, u, x), model.predict_reward(x, u, x))
    with pytest.raises(ValueError, match="no termination head"):
        back.predict_terminated(x, u, x)


def test_model_based_env_with_learned_reward_passes_specs():
    task = get_task("InvertedPendulum-v5")  # no built-in task: reward and termination learned
    model = TransformerWorldModel(
        WorldModelConfig(
            4, 1, context_length=4, n_layer=1, n_embd=16, n_head=2, reward=True, termination=True
        )  # fmt: skip
    )
    env = ModelBasedEnv(model, task, batch_size=[3])
    assert env.learned_reward and env.learned_termination
    check_env_specs(env)
    state = env.reset()
    td = env.imagine(state, torch.rand(3, 5, 7, 1) * 6 - 3)
    expected = model.predict_reward(td["observation"], td["action"], td["next", "observation"])
    # Steps after an imagined termination earn nothing; every other step is the head's.
    ended = td["next", "terminated"][..., 0]
    live = ~torch.cat([torch.zeros(3, 5, 1, dtype=torch.bool), ended[..., :-1]], -1)
    torch.testing.assert_close(td["next", "reward"][..., 0][live], expected[live])
    no_heads = TransformerWorldModel(WorldModelConfig(4, 1, n_layer=1, n_embd=16, n_head=2))
    with pytest.raises(ValueError, match="no known reward.*no reward head"):
        ModelBasedEnv(no_heads, task)
    reward_only = TransformerWorldModel(
        WorldModelConfig(4, 1, n_layer=1, n_embd=16, n_head=2, reward=True)
    )
    with pytest.raises(ValueError, match="no known termination; the model needs a termination"):
        ModelBasedEnv(reward_only, task)


def test_reward_model_overrides_a_known_task_reward():
    model = small_model(reward=True)
    with pytest.raises(ValueError, match="obs_dim"):
        ModelBasedEnv(model, "Pendulum-v1", reward="model")
    env = ModelBasedEnv(PendulumDynamics(), "Pendulum-v1")
    assert not env.learned_reward
    with pytest.raises(ValueError, match="reward='model' needs a model with a reward head"):
        ModelBasedEnv(PendulumDynamics(), "Pendulum-v1", reward="model")
    with pytest.raises(ValueError, match="reward must be one of"):
        ModelBasedEnv(PendulumDynamics(), "Pendulum-v1", reward="exact")


def test_a_termination_head_on_too_few_terminal_steps_warns():
    """One terminal step in 49,746 trained a head that never fires, and it was switched on
    silently."""
    few, enough = toy_store(20, 10), toy_store(200, 40)  # 2 and 74 terminal steps
    cfg = TrainConfig(steps=1, batch_size=4, warmup_steps=0, progress=False)
    with pytest.warns(UserWarning, match="termination head sees only 2 terminal steps") as seen:
        train_world_model(small_model(termination=True), few, cfg, val_data=few)
    (message,) = [str(w.message) for w in seen if "termination head" in str(w.message)]
    assert "only 2 terminal steps in the 197 training steps (fewer than 50)" in message
    assert "collect more trajectories, or use another collection policy" in message
    for model, store in ((small_model(termination=True), enough), (small_model(reward=True), few)):
        with warnings.catch_warnings(record=True) as seen:
            warnings.simplefilter("always")
            train_world_model(model, store, cfg, val_data=store)
        assert not [w for w in seen if "termination head" in str(w.message)]
