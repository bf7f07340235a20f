"""Batched planning: B envs x N candidates in one pass give each env its serial actions."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torch import Tensor

from tdm_mbrl import TransformerWorldModel, WorldModelConfig
from tdm_mbrl.controllers import CEM, MPPI, CasadiPendulumMPC, RandomPolicy, run_closed_loop
from tdm_mbrl.controllers.optim import CEMOptimizer, MPPIOptimizer
from tdm_mbrl.envs import ModelBasedEnv, PendulumDynamics

ENV = "Pendulum-v1"
H, A = 6, 2
OPTIMIZERS = {"mppi": MPPIOptimizer, "cem": CEMOptimizer}
SETTINGS = {
    "mppi": dict(horizon=H, num_samples=64, iterations=2, temperature=0.5),
    "cem": dict(horizon=H, num_samples=64, num_elites=8, iterations=3),
}


def targets(b: int) -> Tensor:
    """A different best plan for every problem, ``(B, H, A)``."""
    return torch.linspace(-0.8, 0.8, b * H * A).reshape(b, H, A)


def batched_objective(target: Tensor):
    return lambda a: -((a - target[:, None]) ** 2).sum(dim=(-2, -1))  # (B, N)


@pytest.mark.parametrize("name", sorted(OPTIMIZERS))
def test_batched_optimizer_equals_one_optimizer_per_seed(name):
    seeds, target = [3, 5, 7], targets(3)
    batched = OPTIMIZERS[name](A, -1.0, 1.0, batch_size=3, **SETTINGS[name])
    batched.reset(seeds=seeds)
    serial = [OPTIMIZERS[name](A, -1.0, 1.0, seed=s, **SETTINGS[name]) for s in seeds]
    for step in range(3):  # warm starts carry over between calls
        moved = target + 0.1 * step
        plans = batched.optimize(batched_objective(moved))
        assert plans.shape == (3, H, A)
        for b, opt in enumerate(serial):
            one = opt.optimize(lambda a, t=moved[b]: -((a - t) ** 2).sum(dim=(1, 2)))
            torch.testing.assert_close(plans[b], one, atol=1e-6, rtol=1e-6)
    # Seeds matter: problem 0 with another seed plans otherwise.
    other = OPTIMIZERS[name](A, -1.0, 1.0, seed=4, **SETTINGS[name])
    first = OPTIMIZERS[name](A, -1.0, 1.0, seed=3, **SETTINGS[name])
    objective = lambda a: -((a - target[0]) ** 2).sum(dim=(1, 2))  # noqa: E731
    assert not torch.equal(first.optimize(objective), other.optimize(objective))


@pytest.mark.parametrize("name", sorted(OPTIMIZERS))
def test_partial_reset_restarts_only_the_chosen_problems(name):
    target = targets(2)
    opt = OPTIMIZERS[name](A, -1.0, 1.0, batch_size=2, **SETTINGS[name])
    opt.optimize(batched_objective(target))
    warm = opt.mean
    opt.reset(envs=torch.tensor([True, False]))
    mean = opt.mean
    torch.testing.assert_close(mean[0], torch.zeros(H, A))  # restarted
    torch.testing.assert_close(mean[1], warm[1])  # untouched
    # The restarted problem now plans exactly like a fresh optimizer.
    fresh = OPTIMIZERS[name](A, -1.0, 1.0, **SETTINGS[name])
    plans = opt.optimize(batched_objective(target))
    one = fresh.optimize(lambda a: -((a - target[0]) ** 2).sum(dim=(1, 2)))
    torch.testing.assert_close(plans[0], one, atol=1e-6, rtol=1e-6)


def test_batched_optimizer_refuses_wrong_shapes():
    opt = MPPIOptimizer(A, -1.0, 1.0, batch_size=2, **SETTINGS["mppi"])
    with pytest.raises(ValueError, match=r"objective must return shape \(2, 64\)"):
        opt.optimize(lambda a: a.sum(dim=(-2, -1)).flatten())
    with pytest.raises(ValueError, match="one seed per problem"):
        opt.reset(seeds=[1, 2, 3])
    with pytest.raises(ValueError, match="bool mask of 2"):
        opt.reset(envs=[True])
    with pytest.raises(ValueError, match="batch_size"):
        opt.resize(0)


def learned_env() -> ModelBasedEnv:
    # Untrained but deterministic: the point is that its rollouts depend on real history.
    torch.manual_seed(0)
    config = WorldModelConfig(
        obs_dim=3, action_dim=1, context_length=12, n_layer=1, n_head=2, n_embd=16
    )
    return ModelBasedEnv(TransformerWorldModel(config).eval(), ENV, real_context=4)


def planners() -> dict:
    exact = ModelBasedEnv(PendulumDynamics(), ENV)
    return {
        "mppi_exact": lambda: MPPI(exact, horizon=8, num_samples=48),
        "cem_exact": lambda: CEM(exact, horizon=8, num_samples=32, num_elites=4),
        "mppi_learned": lambda: MPPI(learned_env(), horizon=8, num_samples=48),
        "random": lambda: RandomPolicy(ENV, seed=2),
    }


@pytest.mark.parametrize("name", sorted(planners()))
def test_batched_closed_loop_equals_serial(name):
    # Five seeds on three envs: a full batch, then an uneven one of two.
    make = planners()[name]
    serial = run_closed_loop(ENV, make(), "0-4", max_steps=12, progress=False)
    batched = run_closed_loop(ENV, make(), "0-4", max_steps=12, progress=False, num_envs=3)
    np.testing.assert_allclose(batched.returns, serial.returns, rtol=1e-5, atol=1e-4)
    for i in range(5):
        np.testing.assert_allclose(
            batched.episode(i)["action"].numpy(),
            serial.episode(i)["action"].numpy(),
            atol=1e-4,
        )
    # Different starts really give different episodes: the comparison is not trivial.
    assert len({round(r, 3) for r in serial.returns}) == 5
    assert len(batched.latencies_ms) == 5


def test_per_env_seeds_of_a_batched_policy_equal_serial_runs_with_those_seeds():
    env = ModelBasedEnv(PendulumDynamics(), ENV)
    obs = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.5]], dtype=np.float32)
    batched = MPPI(env, horizon=8, num_samples=48)
    batched.reset(seeds=[11, 12])
    actions = batched.act(obs)
    for k, seed in enumerate([11, 12]):
        one = MPPI(env, horizon=8, num_samples=48, seed=seed)
        np.testing.assert_allclose(actions[k], one.act(obs[k]), atol=1e-6)
    with pytest.raises(ValueError, match="gave 2 seeds for a batch of 3"):
        batched.reset(seeds=[1, 2])
        batched.act(np.zeros((3, 3), dtype=np.float32))


def test_controller_of_one_env_runs_its_episodes_in_turn():
    # CasADi plans one env at a time; num_envs changes nothing for it.
    a = run_closed_loop(ENV, CasadiPendulumMPC(horizon=10), "0-2", max_steps=4, progress=False)
    b = run_closed_loop(
        ENV, CasadiPendulumMPC(horizon=10), "0-2", max_steps=4, progress=False, num_envs=3
    )
    np.testing.assert_allclose(a.returns, b.returns)


def test_is_init_of_one_env_resets_only_that_env():
    policy = MPPI(ModelBasedEnv(PendulumDynamics(), ENV, context_length=4), horizon=5)
    obs = torch.tensor([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    td = lambda init: TensorDict(  # noqa: E731
        {"observation": obs, "is_init": torch.tensor(init).reshape(2, 1)}, batch_size=[2]
    )
    policy(td([True, True]))
    for _ in range(3):
        policy(td([False, False]))
    assert bool(policy._state["history_mask"].all())
    policy(td([True, False]))
    mask = policy._state["history_mask"]
    assert not bool(mask[0].any()) and bool(mask[1].all())
    # The restarted env plans like a fresh policy on that observation.
    fresh = MPPI(ModelBasedEnv(PendulumDynamics(), ENV, context_length=4), horizon=5)
    expected = fresh(td([True, True]))["action"][0]
    np.testing.assert_allclose(policy.last_plan[0, 0].numpy(), expected.numpy(), atol=1e-6)


def test_torchrl_batched_env_rollout_with_one_planner():
    # A TorchRL SerialEnv of two GymEnvs: one MPPI plans both in one pass, and env 0 gets
    # the actions a planner on env 0 alone gets from the same seeded start.
    from torchrl.envs import GymEnv, InitTracker, SerialEnv, TransformedEnv

    def planner() -> MPPI:
        return MPPI(ModelBasedEnv(PendulumDynamics(), ENV), horizon=8, num_samples=32)

    both = TransformedEnv(SerialEnv(2, lambda: GymEnv(ENV)), InitTracker())
    both.set_seed(0)
    td = both.rollout(6, policy=planner())
    one = TransformedEnv(GymEnv(ENV), InitTracker())
    one.set_seed(0)
    alone = one.rollout(6, policy=planner())
    assert td["action"].shape == (2, 6, 1) and bool((td["action"].abs() <= 2.0).all())
    torch.testing.assert_close(td["observation"][0, 0], alone["observation"][0])
    torch.testing.assert_close(td["action"][0], alone["action"], atol=1e-5, rtol=1e-5)
    assert not torch.allclose(td["action"][0], td["action"][1])  # two different starts


def test_per_env_seeds_survive_the_is_init_of_a_torchrl_rollout():
    from torchrl.envs import GymEnv, InitTracker, SerialEnv, TransformedEnv

    env = TransformedEnv(SerialEnv(2, lambda: GymEnv(ENV)), InitTracker())
    actions = []
    for seeds in ([5, 6], [5, 6], [7, 8]):
        policy = MPPI(ModelBasedEnv(PendulumDynamics(), ENV), horizon=6, num_samples=16)
        policy.reset(seeds=seeds)
        env.set_seed(0)
        actions.append(env.rollout(3, policy=policy)["action"])
    torch.testing.assert_close(actions[0], actions[1])  # the seeds were used, repeatably
    assert not torch.allclose(actions[0], actions[2])  # and other seeds plan otherwise
