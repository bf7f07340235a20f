"""HistoryTransform: ModelBasedEnv's real context kept on a real TorchRL GymEnv."""

from __future__ import annotations

import doctest

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs import GymEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs
from torchrl.modules.planners import MPPIPlanner

from tdm_mbrl.envs import ModelBasedEnv, PendulumDynamics
from tdm_mbrl.envs import history as history_module
from tdm_mbrl.envs.history import HistoryTransform
from tdm_mbrl.envs.model_based import HISTORY_KEYS


def real_env(context_length: int = 4) -> TransformedEnv:
    env = TransformedEnv(GymEnv("Pendulum-v1"), HistoryTransform(context_length))
    env.set_seed(0)
    return env


def test_history_holds_the_previous_real_steps_left_padded():
    env = real_env(context_length=4)
    check_env_specs(env)
    td = env.rollout(7, break_when_any_done=False)
    obs, act = td["observation"], td["action"]
    for t in range(7):
        mask = td["history_mask"][t]
        assert mask.tolist() == [False] * max(0, 3 - t) + [True] * min(3, t)
        for j in range(min(3, t)):  # entry -1 is step t-1, entry -2 is t-2, ...
            assert torch.equal(td["history_observation"][t, -1 - j], obs[t - 1 - j])
            assert torch.equal(td["history_action"][t, -1 - j], act[t - 1 - j])
        assert not td["history_observation"][t][~mask].any()  # padding is zeros


def test_history_equals_model_based_env_observe():
    # The planners' own context bookkeeping (ModelBasedEnv.observe) and the transform agree.
    model_env = ModelBasedEnv(PendulumDynamics(), "Pendulum-v1", context_length=5)
    td = real_env(context_length=5).rollout(8)
    state = model_env.reset(TensorDict({"observation": td["observation"][0]}, []))
    for t in range(1, 8):
        state = model_env.observe(state, td["action"][t - 1], td["observation"][t])
        for key in HISTORY_KEYS:
            assert torch.equal(state[key], td[key][t]), (key, t)


def test_partial_reset_clears_only_the_envs_being_reset():
    env = real_env(context_length=3)  # the transform reads its dimensions from its env
    transform = env.transform
    hist = {
        "history_observation": torch.ones(2, 2, 3),
        "history_action": torch.ones(2, 2, 1),
        "history_mask": torch.ones(2, 2, dtype=torch.bool),
    }
    before = TensorDict({**hist, "_reset": torch.tensor([[True], [False]])}, [2])
    after = transform._reset(before, TensorDict({"observation": torch.zeros(2, 3)}, [2]))
    assert not after["history_mask"][0].any() and not after["history_observation"][0].any()
    assert after["history_mask"][1].all() and (after["history_observation"][1] == 1).all()


def test_torchrl_mppi_planner_plans_from_the_real_history(monkeypatch):
    model_env = ModelBasedEnv(PendulumDynamics(), "Pendulum-v1", context_length=4)
    seen: list[int] = []
    context = ModelBasedEnv._context

    def record(self, state):
        out = context(self, state)
        seen.append(int(out[3].sum()))  # real history entries the imagined step sees
        return out

    monkeypatch.setattr(ModelBasedEnv, "_context", record)
    advantage = TensorDictModule(
        lambda r: r.flip(-2).cumsum(-2).flip(-2), in_keys=[("next", "reward")],
        out_keys=["advantage"],
    )  # fmt: skip
    planner = MPPIPlanner(
        model_env, advantage, temperature=1.0, planning_horizon=3, optim_steps=1,
        num_candidates=8, top_k=4,
    )  # fmt: skip
    td = real_env(context_length=4).rollout(4, policy=planner)
    assert td["history_mask"][-1].sum() == 3
    # The first imagined step of the planner's last call starts from 3 real history entries.
    assert max(seen) >= 3 * 8  # 3 entries for each of the 8 candidates


def test_bad_context_length_and_docstring():
    with pytest.raises(ValueError, match="context_length must be >= 2"):
        HistoryTransform(1)
    result = doctest.testmod(history_module)
    assert result.attempted > 0 and result.failed == 0


@pytest.mark.parametrize("context_length,window", [(4, 6), (6, 3)])
def test_state_from_window_equals_observing_the_window(context_length, window):
    from tdm_mbrl.controllers import RandomPolicy
    from tdm_mbrl.data import MASK_KEY, EpisodeStore
    from tdm_mbrl.envs import rollout

    steps = rollout("Pendulum-v1", RandomPolicy("Pendulum-v1"), [0, 1], max_steps=9)
    store = EpisodeStore.in_memory(3, 1)
    store.extend(steps)
    store.extend(steps[steps["episode"] == 0][:2])  # a 2-step episode: left-padded windows
    env = ModelBasedEnv(PendulumDynamics(), "Pendulum-v1", context_length=context_length)
    w = store.sample_windows(40, window, torch.Generator().manual_seed(0))
    state = env.state_from_window(w)
    assert state.batch_size == (40,)
    for b in range(40):
        real = w[b][w[MASK_KEY][b]]  # the window's real steps, oldest first
        ref = env.reset(TensorDict({"observation": real["observation"][0]}, []))
        for i in range(1, real.batch_size[0]):
            ref = env.observe(ref, real["action"][i - 1], real["observation"][i])
        for key in ("observation", *HISTORY_KEYS):
            assert torch.equal(state[key][b], ref[key]), (key, b)
    # Imagined rollouts start from that real history.
    assert env.imagine(state[:1], torch.zeros(5, 3, 1))["next", "reward"].shape == (5, 3, 1)


def test_state_from_window_refuses_bad_windows():
    env = ModelBasedEnv(PendulumDynamics(), "Pendulum-v1", context_length=4)
    w = TensorDict({"observation": torch.zeros(2, 3, 3), "action": torch.zeros(2, 3, 1)}, [2, 3])
    w.set(("collector", "mask"), torch.tensor([[True, True, False], [True, True, True]]))
    with pytest.raises(ValueError, match="last step of every window must be real"):
        env.state_from_window(w)
    with pytest.raises(ValueError, match="time dimension"):
        env.state_from_window(TensorDict({"observation": torch.zeros(3)}, []))
