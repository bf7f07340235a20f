"""MPPI and CEM: the optimizers on toy objectives, the policies on the exact pendulum."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torch import Tensor

from tdm_mbrl.controllers import make_planner
from tdm_mbrl.controllers.cem import CEM
from tdm_mbrl.controllers.closed_loop import run_closed_loop
from tdm_mbrl.controllers.mppi import MPPI
from tdm_mbrl.controllers.optim import CEMOptimizer, CEMSettings, MPPIOptimizer, MPPISettings
from tdm_mbrl.dynamics import DynamicsModel
from tdm_mbrl.envs import ModelBasedEnv, PendulumDynamics

H, A = 10, 1


BASE = dict(horizon=H, action_dim=A, low=-1.0, high=1.0, num_samples=128, seed=0)


def make_mppi(**kw) -> MPPIOptimizer:
    return MPPIOptimizer(**{**BASE, "temperature": 0.05, "noise_sigma": 0.5, **kw})


def make_cem(**kw) -> CEMOptimizer:
    return CEMOptimizer(**{**BASE, "num_elites": 16, "iterations": 3, **kw})


OPTIMIZERS = {"mppi": make_mppi, "cem": make_cem}


def double_integrator_return(actions: Tensor) -> Tensor:
    """1-D double integrator from x=1, v=0: drive it to rest at the origin. ``(N,H,1) -> (N,)``."""
    dt = 0.1
    x = torch.ones(actions.shape[0])
    v = torch.zeros(actions.shape[0])
    total = torch.zeros(actions.shape[0])
    for k in range(actions.shape[1]):
        v = v + dt * actions[:, k, 0]
        x = x + dt * v
        total = total - (x**2 + 0.1 * v**2 + 0.01 * actions[:, k, 0] ** 2)
    return total


def plan_return(objective, plan: Tensor) -> float:
    return float(objective(plan.unsqueeze(0))[0])


@pytest.mark.parametrize("name", OPTIMIZERS)
def test_more_iterations_give_a_better_plan(name):
    scores = []
    for iterations in (1, 8):
        opt = OPTIMIZERS[name](iterations=iterations)
        scores.append(plan_return(double_integrator_return, opt.optimize(double_integrator_return)))
    zero = plan_return(double_integrator_return, torch.zeros(H, A))
    assert scores[0] > zero  # one iteration already beats doing nothing
    assert scores[1] > scores[0] + 0.05 * abs(scores[0])


@pytest.mark.parametrize("name", OPTIMIZERS)
def test_warm_start_beats_a_cold_start_on_a_moving_target(name):
    target = torch.linspace(0.5, 0.9, H + 20).unsqueeze(-1)  # (H+20, 1)
    errors = {}
    for warm in (True, False):
        # Small steps: a cold start cannot reach the target in one call, a warm one accumulates.
        opt = OPTIMIZERS[name](iterations=1, noise_sigma=0.2)
        errors[warm] = []
        for t in range(20):
            if not warm:
                opt.reset()
            window = target[t : t + H]  # the receding window shifts like the plan does
            plan = opt.optimize(lambda a, w=window: -((a - w) ** 2).sum(dim=(1, 2)))
            errors[warm].append(float(((plan - window) ** 2).sum()))
    assert np.mean(errors[True][-10:]) < 0.5 * np.mean(errors[False][-10:])


@pytest.mark.parametrize("name", OPTIMIZERS)
def test_bounds_hold_for_samples_and_plan(name):
    low, high = torch.tensor([-1.0, 0.5]), torch.tensor([0.5, 3.0])
    seen = []

    def objective(a: Tensor) -> Tensor:
        seen.append(a.clone())
        return (a * torch.tensor([1.0, -1.0])).sum(dim=(1, 2)) * 10  # push a0 up, a1 down

    opt = OPTIMIZERS[name](action_dim=2, low=low, high=high, noise_sigma=2.0, iterations=4)
    for _ in range(3):
        plan = opt.optimize(objective)
        assert bool((plan >= low).all() and (plan <= high).all())
    samples = torch.stack(seen)
    assert bool((samples >= low).all() and (samples <= high).all())
    # The optimum sits on the bounds (0.5, 0.5); the plan moves well towards it from its start
    # (0, and 1.75 mid-range since zero is out of bounds).
    assert float(plan[:, 0].mean()) > 0.15 and float(plan[:, 1].mean()) < 1.2


@pytest.mark.parametrize("name", OPTIMIZERS)
def test_same_seed_same_plan_different_seed_different(name):
    plans = [OPTIMIZERS[name](seed=s).optimize(double_integrator_return) for s in (3, 3, 4)]
    assert torch.equal(plans[0], plans[1])
    assert not torch.allclose(plans[0], plans[2])


@pytest.mark.parametrize("name", OPTIMIZERS)
def test_reset_restarts_warm_start_and_random_stream(name):
    opt = OPTIMIZERS[name]()
    first = opt.optimize(double_integrator_return)
    opt.optimize(double_integrator_return)
    opt.reset()
    assert torch.equal(opt.mean, torch.zeros(H, A))
    assert torch.equal(opt.optimize(double_integrator_return), first)


@pytest.mark.parametrize("name", OPTIMIZERS)
def test_plan_shifts_by_one_step_after_optimize(name):
    opt = OPTIMIZERS[name](low=0.5, high=2.0)  # zero is out of bounds: new steps start mid-range
    plan = opt.optimize(lambda a: -((a - 1.7) ** 2).sum(dim=(1, 2)))
    mean = opt.mean
    assert torch.equal(mean[:-1], plan[1:])
    assert torch.equal(mean[-1], torch.tensor([1.25]))


@pytest.mark.parametrize("name", OPTIMIZERS)
def test_nan_and_inf_scores_never_enter_the_plan(name):
    def objective(a: Tensor) -> Tensor:
        r = a.sum(dim=(1, 2))  # wants large actions ...
        r = torch.where(a.mean(dim=(1, 2)) > 0.2, torch.nan, r)  # ... but they diverge
        r[1::7] = torch.inf  # and some rollouts blow up the other way
        return r

    opt = OPTIMIZERS[name](noise_sigma=1.0)
    for _ in range(3):
        plan = opt.optimize(objective)
        assert bool(torch.isfinite(plan).all())
        # Invalid candidates carry no weight, so the plan stays in the valid region.
        assert float(plan.mean()) <= 0.2 + 1e-5


@pytest.mark.parametrize("name", OPTIMIZERS)
def test_all_invalid_scores_keep_a_finite_plan(name):
    opt = OPTIMIZERS[name]()
    plan = opt.optimize(lambda a: torch.full((a.shape[0],), torch.nan))
    assert bool(torch.isfinite(plan).all())
    assert bool((plan.abs() <= 1.0).all())


def test_wrong_objective_shape_and_bad_arguments_raise():
    opt = make_mppi()
    with pytest.raises(ValueError, match="objective must return shape"):
        opt.optimize(lambda a: a.sum(dim=2))
    with pytest.raises(ValueError, match="low must be below high"):
        make_mppi(low=1.0, high=-1.0)
    with pytest.raises(ValueError, match="noise_sigma"):
        make_mppi(noise_sigma=[0.5, 0.5])
    with pytest.raises(ValueError, match="num_elites"):
        make_cem(num_elites=1000)


def test_cem_return_best_gives_the_best_sample_seen():
    seen_best = []

    def objective(a: Tensor) -> Tensor:
        r = double_integrator_return(a)
        seen_best.append(float(r.max()))
        return r

    plan = make_cem(return_best=True).optimize(objective)
    assert plan_return(double_integrator_return, plan) == pytest.approx(max(seen_best), rel=1e-5)


# ------------------------------------------------------------------ policies


def pendulum_env() -> ModelBasedEnv:
    return ModelBasedEnv(PendulumDynamics(), "Pendulum-v1")


POLICIES = {
    "mppi": lambda **kw: MPPI(
        pendulum_env(), horizon=15, num_samples=64, temperature=0.2, noise_sigma=2.0, **kw
    ),
    "cem": lambda **kw: CEM(
        pendulum_env(), horizon=15, num_samples=64, num_elites=8, iterations=2, **kw
    ),
}
HANGING = np.array([-1.0, 0.0, 0.0], dtype=np.float32)  # th = pi, at rest


@pytest.mark.parametrize("name", POLICIES)
def test_policy_writes_a_bounded_float32_action(name):
    policy = POLICIES[name]()
    policy.reset()
    td = policy(TensorDict({"observation": torch.from_numpy(HANGING)}, batch_size=[]))
    action = td["action"]
    assert action.shape == (1,) and action.dtype == torch.float32
    assert float(action.abs().max()) <= 2.0
    # A batch of one keeps its batch dimension.
    td1 = policy(TensorDict({"observation": torch.from_numpy(HANGING)[None]}, batch_size=[1]))
    assert td1["action"].shape == (1, 1)
    a = policy.act(HANGING)
    assert isinstance(a, np.ndarray) and a.shape == (1,) and a.dtype == np.float32


@pytest.mark.parametrize("name", POLICIES)
def test_policy_same_seed_same_actions(name):
    runs = []
    for seed in (0, 0, 1):
        policy = POLICIES[name](seed=seed)
        policy.reset()
        runs.append(np.stack([policy.act(HANGING) for _ in range(3)]))
    np.testing.assert_array_equal(runs[0], runs[1])
    assert not np.array_equal(runs[0], runs[2])


def test_policy_keeps_the_real_context():
    policy = POLICIES["mppi"]()
    policy.reset()
    first = policy.act(HANGING)
    second_obs = np.array([-0.99, 0.1, 0.5], dtype=np.float32)
    policy.act(second_obs)
    state = policy._state[0]  # the one env's state
    # The real transition (first obs, the action sent) is now the newest history entry.
    assert bool(state["history_mask"][-1])
    np.testing.assert_allclose(state["history_observation"][-1].numpy(), HANGING)
    np.testing.assert_allclose(state["history_action"][-1].numpy(), first)
    np.testing.assert_allclose(state["observation"].numpy(), second_obs)
    policy.reset()
    policy.act(HANGING)
    assert not bool(policy._state["history_mask"].any())


def test_policy_rejects_bad_shapes_a_changed_batch_and_nan_observations():
    policy = POLICIES["mppi"]()
    with pytest.raises(ValueError, match=r"expected an observation \(3,\) or a batch"):
        policy.act(np.zeros((2, 4), dtype=np.float32))
    policy.act(np.zeros((2, 3), dtype=np.float32))  # two envs from here on
    with pytest.raises(ValueError, match="these episodes started with 2"):
        policy.act(np.zeros((3, 3), dtype=np.float32))
    policy.reset()
    with pytest.raises(ValueError, match="NaN"):
        policy.act(np.array([np.nan, 0.0, 0.0], dtype=np.float32))


def test_planner_defaults_are_the_tuned_pendulum_settings():
    assert MPPI(pendulum_env()).settings() == {
        "horizon": 20,
        "num_samples": 200,
        "iterations": 1,
        "momentum": 0.0,
        "seed": 0,
        "temperature": 0.2,
        "noise_sigma": [2.0],  # half the action range
    }
    assert CEM(pendulum_env()).settings() == {
        "horizon": 20,
        "num_samples": 100,
        "iterations": 2,
        "momentum": 0.1,
        "seed": 0,
        "num_elites": 10,
        "min_std": 0.05,
        "return_best": False,
        "noise_sigma": [1.0],  # a quarter of the action range
    }


@pytest.mark.parametrize("name", POLICIES)
def test_make_planner_builds_the_named_planner(name):
    settings = dict(horizon=15, num_samples=64, seed=2)
    settings.update(temperature=0.2) if name == "mppi" else settings.update(num_elites=8)
    policy = make_planner(name, pendulum_env(), **settings)
    assert type(policy) is {"mppi": MPPI, "cem": CEM}[name]
    direct = POLICIES[name](seed=2)
    policy.reset(), direct.reset()
    np.testing.assert_array_equal(policy.act(HANGING), direct.act(HANGING))
    with pytest.raises(ValueError, match="unknown planner 'ilqr'"):
        make_planner("ilqr", pendulum_env())
    with pytest.raises(TypeError, match="unknown planner setting\(s\) colour; the settings are "):
        make_planner(name, pendulum_env(), colour="red")


@pytest.mark.parametrize("name", POLICIES)
def test_make_planner_takes_a_settings_instance(name):
    settings = (
        MPPISettings(horizon=15, num_samples=64, temperature=0.2, noise_sigma=2.0)
        if name == "mppi"
        else CEMSettings(horizon=15, num_samples=64, num_elites=8, iterations=2)
    )
    policy = make_planner(settings, pendulum_env(), seed=2)  # keywords override the instance
    assert type(policy) is {"mppi": MPPI, "cem": CEM}[name]
    direct = POLICIES[name](seed=2)
    assert policy.settings() == direct.settings()
    policy.reset(), direct.reset()
    np.testing.assert_array_equal(policy.act(HANGING), direct.act(HANGING))


def test_mppi_swings_the_exact_pendulum_up():
    policy = MPPI(pendulum_env(), horizon=20, num_samples=100, temperature=0.2, noise_sigma=2.0)
    res = run_closed_loop("Pendulum-v1", policy, [0], progress=False)
    obs = res.episode(0)["observation"].numpy()
    assert bool((obs[-30:, 0] > 0.99).all())  # upright (cos th ~ 1) for the last 1.5 s
    assert res.returns[0] > -300


class _ZeroDelta(DynamicsModel):
    def __init__(self, obs_dim: int, action_dim: int) -> None:
        super().__init__()
        self.obs_dim, self.action_dim, self.context_length = obs_dim, action_dim, 1

    def predict_next(self, obs, action, mask=None):
        return obs


def test_discrete_task_gets_a_one_hot_action():
    policy = MPPI(ModelBasedEnv(_ZeroDelta(6, 3), "Acrobot-v1"), horizon=5, num_samples=16)
    a = policy.act(np.zeros(6, dtype=np.float32))
    assert sorted(a.tolist()) == [0.0, 0.0, 1.0]


def test_gym_env_rollout_with_the_policy():
    from torchrl.envs import GymEnv

    env = GymEnv("Pendulum-v1")
    env.set_seed(0)
    policy = POLICIES["mppi"]()
    policy.reset()
    td = env.rollout(20, policy=policy)
    assert td["action"].shape == (20, 1)
    assert float(td["action"].abs().max()) <= 2.0
    assert bool(torch.isfinite(td["next", "reward"]).all())
    # The policy kept the real context across the rollout.
    state = policy._state[0]  # the one env's state
    assert bool(state["history_mask"].all())
    np.testing.assert_allclose(state["observation"].numpy(), td["observation"][-1].numpy())
    np.testing.assert_allclose(
        state["history_observation"][-1].numpy(), td["observation"][-2].numpy()
    )
    np.testing.assert_allclose(state["history_action"][-1].numpy(), td["action"][-2].numpy())


def test_init_tracker_starts_a_fresh_context():
    from torchrl.envs import GymEnv, InitTracker, TransformedEnv

    env = TransformedEnv(GymEnv("Pendulum-v1"), InitTracker())
    policy = POLICIES["cem"]()
    env.rollout(3, policy=policy)
    assert bool(policy._state["history_mask"].all())
    env.rollout(1, policy=policy)  # is_init on the first step resets the policy
    assert not bool(policy._state["history_mask"].any())


class _RecordActions(_ZeroDelta):
    """Zero-delta dynamics that remember every action batch they were asked to imagine."""

    def __init__(self, obs_dim: int, action_dim: int) -> None:
        super().__init__(obs_dim, action_dim)
        self.seen: list[torch.Tensor] = []

    def predict_next(self, obs, action, mask=None):
        self.seen.append(action.clone())
        return obs


def test_discrete_candidates_are_scored_as_one_hots():
    model = _RecordActions(6, 3)
    policy = CEM(ModelBasedEnv(model, "Acrobot-v1"), horizon=4, num_samples=16, num_elites=4)
    policy.act(np.zeros(6, dtype=np.float32))
    seen = torch.cat([a.reshape(-1, 3) for a in model.seen])
    assert seen.shape[0] > 0
    # Every action the model saw is an exact one-hot, never a relaxed vector.
    assert bool(((seen == 0) | (seen == 1)).all()) and bool((seen.sum(-1) == 1).all())
