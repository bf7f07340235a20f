"""Planning with a learned value and a policy prior: the objective and the extra candidates.

The reference problem is discrete-time LQR (a double integrator with quadratic cost), whose
optimal value ``V(x) = -x'Px`` and feedback ``u = -Kx`` come from the Riccati equation: a
one-step plan that adds ``V(x_1)`` must act like the infinite-horizon optimum.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torch import Tensor

from tdm_mbrl.controllers import make_planner
from tdm_mbrl.controllers.cem import CEM
from tdm_mbrl.controllers.mppi import MPPI
from tdm_mbrl.controllers.optim import CEMOptimizer, MPPIOptimizer
from tdm_mbrl.controllers.policy import ObjectiveSettings
from tdm_mbrl.controllers.value import ActorPrior, SACValue
from tdm_mbrl.dynamics import DynamicsModel
from tdm_mbrl.envs import ModelBasedEnv, PendulumDynamics
from tdm_mbrl.envs.tasks import Task

# ------------------------------------------------------------------ the linear system

DT = 0.1
A_MAT = torch.tensor([[1.0, DT], [0.0, 1.0]], dtype=torch.float64)
B_MAT = torch.tensor([[0.0], [DT]], dtype=torch.float64)
Q_W, R_W = 1.0, 0.1  # cost x'x + 0.1 u'u


def riccati(a: Tensor, b: Tensor, q: Tensor, r: Tensor, iterations: int = 2000):
    """P and K of the discrete-time LQR by value iteration on the Riccati equation."""
    p = q.clone()
    for _ in range(iterations):
        k = torch.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
        p = q + a.T @ p @ (a - b @ k)
    return p, k


P_MAT, K_MAT = riccati(A_MAT, B_MAT, Q_W * torch.eye(2, dtype=torch.float64), R_W * torch.eye(1))
P32, K32 = P_MAT.float(), K_MAT.float()


def lqr_value(x: Tensor) -> Tensor:
    """The optimal return from x, ``-x'Px``: ``(..., 2) -> (...)``."""
    return -torch.einsum("...i,ij,...j->...", x, P32.to(x), x)


def lqr_prior(obs: Tensor, noise: Tensor) -> Tensor:
    """The optimal feedback ``-Kx``, plus the noise a stochastic policy would add."""
    return -obs @ K32.T.to(obs) + 0.3 * noise


class LinearDynamics(DynamicsModel):
    """``x' = A x + B u``, Markov."""

    def __init__(self, a: Tensor, b: Tensor) -> None:
        super().__init__()
        self.register_buffer("a", a.float())
        self.register_buffer("b", b.float())
        self.obs_dim, self.action_dim, self.context_length = a.shape[0], b.shape[1], 1

    def predict_next(self, obs, action, mask=None):
        return obs @ self.a.T + action @ self.b.T


@dataclass(frozen=True, eq=False)
class QuadraticTask(Task):
    """Reward ``-(q x'x + r u'u)`` of the state before the step (as Pendulum's)."""

    q: float = Q_W
    r: float = R_W

    def reward_fn(self, obs, action, next_obs):
        return -(self.q * obs.square().sum(-1) + self.r * action.square().sum(-1))


def task_kwargs(obs_dim: int, low: float, high: float) -> dict:
    return dict(
        obs_dim=obs_dim,
        action_dim=1,
        action_low=torch.tensor([low]),
        action_high=torch.tensor([high]),
        dt=DT,
        max_episode_steps=100,
        horizon=100,
        obs_names=tuple(f"x{i}" for i in range(obs_dim)),
    )


def lqr_env() -> ModelBasedEnv:
    task = QuadraticTask(env_id="LinearQuadratic", **task_kwargs(2, -10.0, 10.0))
    return ModelBasedEnv(LinearDynamics(A_MAT, B_MAT), task)


X0 = np.array([1.0, 0.0], dtype=np.float32)
U_STAR = float(-(K32 @ torch.from_numpy(X0))[0])  # -2.585: the LQR action at X0


def test_riccati_solution_is_the_lqr_fixed_point():
    # P solves the Bellman equation of the cost: one step of it gives P back.
    q, r = Q_W * torch.eye(2, dtype=torch.float64), R_W * torch.eye(1, dtype=torch.float64)
    gain = torch.linalg.solve(r + B_MAT.T @ P_MAT @ B_MAT, B_MAT.T @ P_MAT @ A_MAT)
    closed = A_MAT - B_MAT @ gain
    again = q + gain.T @ r @ gain + closed.T @ P_MAT @ closed
    torch.testing.assert_close(again, P_MAT)
    assert U_STAR == pytest.approx(-2.585, abs=1e-3)


PLANNERS = {
    "mppi": lambda env, **kw: MPPI(
        env, num_samples=1000, temperature=1e-3, noise_sigma=1.0, iterations=3, **kw
    ),
    "cem": lambda env, **kw: CEM(
        env, num_samples=200, num_elites=10, noise_sigma=2.0, iterations=4, **kw
    ),
}


@pytest.mark.parametrize("horizon", [1, 2])
@pytest.mark.parametrize("name", PLANNERS)
def test_short_plan_with_the_lqr_value_takes_the_lqr_action(name, horizon):
    with_value = PLANNERS[name](lqr_env(), horizon=horizon, value=lqr_value)
    action = with_value.act(X0)
    assert float(action[0]) == pytest.approx(U_STAR, abs=2e-2)
    # Without the value the short plan sees only the immediate cost and acts far off.
    without = PLANNERS[name](lqr_env(), horizon=horizon)
    assert abs(float(without.act(X0)[0]) - U_STAR) > 0.5


def test_the_value_term_is_gamma_to_the_horizon_times_the_value():
    env = lqr_env()
    plain = MPPI(env, horizon=3, num_samples=8)
    valued = MPPI(env, horizon=3, num_samples=8, gamma=0.9, value=lqr_value)
    state = env.reset(TensorDict({"observation": torch.from_numpy(X0)}, []))
    actions = torch.randn(8, 3, 1, generator=torch.Generator().manual_seed(0))
    imagined = env.imagine(state, actions)
    rewards = imagined["next", "reward"][..., 0]  # (8, 3)
    expected = (rewards * torch.tensor([1.0, 0.9, 0.81])).sum(-1) + 0.729 * lqr_value(
        imagined["next", "observation"][:, -1]
    )
    torch.testing.assert_close(valued.objective(state, actions), expected)
    torch.testing.assert_close(plain.objective(state, actions), rewards.sum(-1))


# ------------------------------------------------------------------ hand-computed objectives


class Integrator(DynamicsModel):
    """``x' = x + u`` in one dimension; with ``particles`` it samples: particle ``p``'s
    trajectory is the deterministic one shifted by ``p``."""

    def __init__(self, particles: int | None = None) -> None:
        super().__init__()
        self.obs_dim = self.action_dim = self.context_length = 1
        self.samples = particles is not None
        self.particles = particles or 1

    def predict_next(self, obs, action, mask=None):
        return obs + action

    def imagine_particles(self, obs, action, actions, mask=None, *, generator=None):
        start = obs[:, -1]  # (B, 1)
        start = start[:, None] if actions.dim() == 4 else start  # (B, 1, 1) or (B|N, 1)
        path = start[..., None, :] + actions.cumsum(dim=-2)  # (..., H, 1)
        shift = torch.arange(self.particles, dtype=path.dtype)[:, None, None]  # (P, 1, 1)
        return path.unsqueeze(-3) + shift  # (..., P, H, 1)


@dataclass(frozen=True, eq=False)
class ReachTask(Task):
    """Reward ``x'`` (the position reached); the episode ends once ``x' >= goal``."""

    goal: float = 100.0

    def reward_fn(self, obs, action, next_obs):
        return next_obs[..., 0]

    def termination_fn(self, obs, action, next_obs):
        return next_obs[..., 0] >= self.goal


def reach_planner(goal: float = 100.0, particles: int | None = None, **kw) -> MPPI:
    task = ReachTask(env_id="Reach", goal=goal, **task_kwargs(1, -1.0, 1.0))
    return MPPI(ModelBasedEnv(Integrator(particles), task), num_samples=4, **kw)


def ten_x(x: Tensor) -> Tensor:
    return 10.0 * x[..., 0]


ONES = torch.ones(1, 3, 1)  # one candidate: u = 1, 1, 1 from x = 0 reaches 1, 2, 3


def from_zero(policy: MPPI):
    return policy.env.reset(TensorDict({"observation": torch.zeros(1)}, []))


def test_gamma_discounts_the_rewards_and_the_value():
    cases = {  # rewards 1, 2, 3, then the value of x_3 = 3 is 30
        (1.0, None): 1 + 2 + 3,
        (0.5, None): 1 + 0.5 * 2 + 0.25 * 3,
        (1.0, ten_x): 1 + 2 + 3 + 30,
        (0.5, ten_x): 1 + 0.5 * 2 + 0.25 * 3 + 0.125 * 30,
    }
    for (gamma, value), expected in cases.items():
        policy = reach_planner(horizon=3, gamma=gamma, value=value)
        got = policy.objective(from_zero(policy), ONES)
        assert got.tolist() == [pytest.approx(expected)], (gamma, value)


def test_a_predicted_termination_ends_the_sum():
    # x' >= 2 at the second step: its reward counts, nothing after it does, and no value.
    for gamma, expected in ((1.0, 1 + 2), (0.5, 1 + 0.5 * 2)):
        policy = reach_planner(goal=2.0, horizon=3, gamma=gamma, value=ten_x)
        assert policy.objective(from_zero(policy), ONES).tolist() == [pytest.approx(expected)]
    # Ending at the last step drops the value too.
    policy = reach_planner(goal=3.0, horizon=3, value=ten_x)
    assert policy.objective(from_zero(policy), ONES).tolist() == [pytest.approx(6.0)]


def test_particles_each_get_their_own_return_and_value_then_the_mean():
    # Particle p reaches 1 + p, 2 + p. Gamma 0.5, V = 10 x: p=0 -> 1 + 1 + 5 = 7,
    # p=1 -> 2 + 1.5 + 7.5 = 11. With the goal at 2.5 particle 1 ends at its second step:
    # 2 + 1.5 = 3.5 and no value.
    twos = torch.ones(1, 2, 1)
    for goal, expected in ((100.0, (7 + 11) / 2), (2.5, (7 + 3.5) / 2)):
        policy = reach_planner(goal=goal, particles=2, horizon=2, gamma=0.5, value=ten_x)
        assert policy.env.particles == 2
        assert policy.objective(from_zero(policy), twos).tolist() == [pytest.approx(expected)]


def test_the_value_objective_is_batched_over_envs():
    policy = reach_planner(goal=2.5, horizon=3, gamma=0.5, value=ten_x)
    starts = torch.tensor([[0.0], [1.0], [-3.0]])
    state = policy.env.reset(TensorDict({"observation": starts}, [3]))
    actions = torch.rand(3, 4, 3, 1, generator=torch.Generator().manual_seed(0)) * 2 - 1
    batched = policy.objective(state, actions)  # (3, 4)
    alone = torch.stack([policy.objective(state[k], actions[k]) for k in range(3)])
    torch.testing.assert_close(batched, alone)


def test_a_value_of_the_wrong_shape_is_refused():
    policy = reach_planner(horizon=2, value=lambda x: x)  # (..., O) instead of (...)
    with pytest.raises(ValueError, match="value must map observations"):
        policy.objective(from_zero(policy), torch.ones(2, 2, 1))


# ------------------------------------------------------------------ the policy prior


def rolled_lqr_sequence(x0: np.ndarray, horizon: int) -> Tensor:
    """The deterministic prior's sequence from x0, by hand: u = -Kx, x' = Ax + Bu."""
    x, out = torch.from_numpy(x0).float(), []
    for _ in range(horizon):
        u = -(K32 @ x)
        out.append(u)
        x = A_MAT.float() @ x + B_MAT.float() @ u
    return torch.stack(out)  # (H, 1)


@pytest.mark.parametrize("name", ["mppi", "cem"])
def test_with_an_optimal_prior_the_plan_is_its_sequence(name):
    # Few samples cannot find the optimum of 5 steps; the prior proposes it, and it wins.
    def deterministic(obs, noise):
        return lqr_prior(obs, torch.zeros_like(noise))

    make = {
        "mppi": lambda **kw: MPPI(lqr_env(), num_samples=16, temperature=1e-6, **kw),
        "cem": lambda **kw: CEM(lqr_env(), num_samples=16, num_elites=2, return_best=True, **kw),
    }[name]
    expected = rolled_lqr_sequence(X0, 5)
    policy = make(horizon=5, value=lqr_value, prior=deterministic)
    action = policy.act(X0)
    torch.testing.assert_close(policy.last_plan, expected, atol=1e-4, rtol=0)
    assert float(action[0]) == pytest.approx(U_STAR, abs=1e-4)
    without = make(horizon=5, value=lqr_value)
    assert abs(float(without.act(X0)[0]) - U_STAR) > 0.05


def test_prior_candidates_are_the_rolled_actor_and_are_scored():
    policy = MPPI(
        lqr_env(), horizon=4, num_samples=10, iterations=2, prior=lqr_prior, prior_samples=3
    )
    scored: list[Tensor] = []
    objective = policy.objective
    policy.objective = lambda state, actions, gen=None: (  # type: ignore[method-assign]
        scored.append(actions.clone()) or objective(state, actions, gen)
    )
    state = policy.env.reset(TensorDict({"observation": torch.from_numpy(X0)[None]}, [1]))
    candidates = policy.prior_candidates(state)  # (1, 3, 4, 1)
    # Candidate 0 is the deterministic sequence; the others are drawn with noise.
    torch.testing.assert_close(candidates[0, 0], rolled_lqr_sequence(X0, 4), atol=1e-5, rtol=0)
    assert not torch.allclose(candidates[0, 1], candidates[0, 0])
    policy.reset()
    policy.act(X0)
    assert len(scored) == 2  # two iterations, the same three prior sequences in both
    for actions in scored:
        assert actions.shape == (1, 10, 4, 1)
        torch.testing.assert_close(actions[0, -3:], candidates[0])


@pytest.mark.parametrize("name", ["mppi", "cem"])
def test_optimizer_candidates_are_ranked_with_the_samples_and_leave_the_samples_alone(name):
    make = {"mppi": MPPIOptimizer, "cem": CEMOptimizer}[name]
    kw = dict(horizon=3, action_dim=1, low=-1.0, high=1.0, num_samples=8, seed=0)
    kw |= {"temperature": 1e-6} if name == "mppi" else {"num_elites": 1, "momentum": 0.0}
    target = torch.full((3, 1), 0.7)

    def objective(a):
        seen.append(a.clone())
        return -((a - target) ** 2).sum(dim=(-2, -1))

    seen: list[Tensor] = []
    plain = make(**kw).optimize(objective)
    without = seen[0]  # the first iteration's samples
    seen.clear()
    best = target[None]  # the exact optimum, proposed: it takes the plan
    with_candidate = make(**kw).optimize(objective, candidates=best)
    torch.testing.assert_close(seen[0][:-1], without[:-1])  # the same samples otherwise
    for samples in seen:  # every iteration scores it
        torch.testing.assert_close(samples[-1], target)
    torch.testing.assert_close(with_candidate, target, atol=1e-5, rtol=0)
    assert not torch.allclose(plain, target, atol=1e-2)
    # Out-of-bound and non-finite candidates are clamped and replaced.
    bad = torch.tensor([[[5.0], [float("nan")], [-5.0]]])
    make(**kw).optimize(objective, candidates=bad)
    assert seen[-1][-1].flatten().tolist() == [1.0, 0.0, -1.0]
    for wrong in (torch.zeros(3, 1), torch.zeros(8, 3, 1), torch.zeros(1, 2, 1)):
        with pytest.raises(ValueError, match="candidates"):
            make(**kw).optimize(objective, candidates=wrong)


@pytest.mark.parametrize("name", ["mppi", "cem"])
def test_value_and_prior_planning_batched_equals_alone(name):
    make = {
        "mppi": lambda **kw: MPPI(lqr_env(), num_samples=32, **kw),
        "cem": lambda **kw: CEM(lqr_env(), num_samples=32, num_elites=4, **kw),
    }[name]
    kw = dict(horizon=4, gamma=0.95, value=lqr_value, prior=lqr_prior, prior_samples=4)
    seeds = [3, 4, 5]
    starts = np.array([[1.0, 0.0], [-0.5, 0.5], [0.2, -1.0]], dtype=np.float32)
    batched = make(**kw)
    batched.reset(seeds=seeds)
    together = []
    obs = starts
    for _ in range(3):
        together.append(batched.act(obs))
        obs = obs * 0.9
    for k, seed in enumerate(seeds):
        alone = make(**kw, seed=seed)
        obs = starts[k]
        for t in range(3):
            np.testing.assert_allclose(alone.act(obs), together[t][k], atol=1e-5)
            obs = obs * 0.9
    # The same seed plans the same actions; another seed other ones.
    again = make(**kw)
    again.reset(seeds=seeds)
    np.testing.assert_array_equal(again.act(starts), together[0])
    other = make(**kw)
    other.reset(seeds=[6, 7, 8])
    assert not np.array_equal(other.act(starts), together[0])


# ------------------------------------------------------------------ defaults and settings


@pytest.mark.parametrize("name", ["mppi", "cem"])
def test_defaults_are_the_plain_sum_of_rewards_bit_for_bit(name):
    def make(**kw):
        env = ModelBasedEnv(PendulumDynamics(), "Pendulum-v1")
        extra = {"num_elites": 4} if name == "cem" else {}
        return make_planner(name, env, horizon=8, num_samples=16, **extra, **kw)

    hanging = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.5]], dtype=np.float32)
    default = make()
    explicit = make(gamma=1.0, value=None, prior=None)
    unused = make(prior=lambda obs, noise: obs[..., :1], prior_samples=0)
    for policy in (default, explicit, unused):
        policy.reset(seeds=[0, 1])
    for _ in range(3):
        a = default.act(hanging)
        np.testing.assert_array_equal(explicit.act(hanging), a)
        np.testing.assert_array_equal(unused.act(hanging), a)
    state = default.env.reset(TensorDict({"observation": torch.from_numpy(hanging[0])}, []))
    actions = torch.randn(16, 8, 1)
    rewards = default.env.imagine(state, actions)["next", "reward"]
    assert torch.equal(default.objective(state, actions), rewards.sum(dim=(-2, -1)))
    assert "gamma" not in default.settings()
    assert make(gamma=0.9).settings()["gamma"] == 0.9


def test_objective_settings_are_checked():
    with pytest.raises(ValueError, match="gamma"):
        ObjectiveSettings(gamma=0.0)
    with pytest.raises(ValueError, match="prior_samples"):
        ObjectiveSettings(prior_samples=-1)
    with pytest.raises(ValueError, match="prior_samples=16 leaves no room"):
        MPPI(lqr_env(), num_samples=16, prior=lqr_prior, prior_samples=16)
    with pytest.raises(ValueError, match="value must be a callable"):
        MPPI(lqr_env(), value=3.0)  # type: ignore[arg-type]


# ------------------------------------------------------------------ the SAC adapters


def test_sac_value_and_prior_plan_on_the_pendulum():
    from tdm_mbrl.controllers.mbpo import make_sac

    actor, _, loss = make_sac("Pendulum-v1", hidden=16)
    obs = torch.randn(5, 3, generator=torch.Generator().manual_seed(0))
    # The value is the critics' minimum at the actor's deterministic action: what TorchRL's
    # actor itself returns under ExplorationType.DETERMINISTIC (not ActorPrior's own).
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        mode = actor(TensorDict({"observation": obs}, [5]))["action"]
    torch.testing.assert_close(ActorPrior(actor)(obs), mode)
    td = TensorDict({"observation": obs, "action": mode}, [5])
    qs = []
    for i in range(2):
        with loss.qvalue_network_params[i].to_module(loss.qvalue_network):
            qs.append(loss.qvalue_network(td.clone())["state_action_value"][..., 0])
    qs = torch.stack(qs)
    torch.testing.assert_close(SACValue(loss)(obs), qs.min(0).values)
    torch.testing.assert_close(SACValue(loss, "mean")(obs), qs.mean(0))
    with pytest.raises(ValueError, match="reduce"):
        SACValue(loss, "max")

    def planner(seed: int = 0) -> MPPI:
        env = ModelBasedEnv(PendulumDynamics(), "Pendulum-v1")
        return MPPI(
            env,
            horizon=5,
            num_samples=16,
            gamma=0.99,
            value=SACValue(loss),
            prior=ActorPrior(actor),
            prior_samples=4,
            seed=seed,
        )

    hanging = np.array([-1.0, 0.0, 0.0], dtype=np.float32)
    a = planner().act(hanging)
    assert a.shape == (1,) and abs(float(a[0])) <= 2.0
    np.testing.assert_array_equal(planner().act(hanging), a)


def test_value_and_prior_through_a_sampling_ensemble_on_a_batched_env():
    from tdm_mbrl.baselines import ProbabilisticEnsemble

    torch.manual_seed(0)
    ens = ProbabilisticEnsemble(members=3, obs_dim=3, action_dim=1, hidden=16, layers=1)
    ens.propagation, ens.particles = "ts", 4
    ens.eval()

    def planner(batch: list[int], seed: int = 0) -> MPPI:
        env = ModelBasedEnv(ens, "Pendulum-v1", batch_size=batch)
        value = lambda x: 10.0 * x[..., 0]  # noqa: E731 - upright is worth more
        prior = lambda obs, noise: -obs[..., 2:3] + 0.5 * noise  # noqa: E731
        return MPPI(env, horizon=4, num_samples=12, gamma=0.9, value=value, prior=prior,
                    prior_samples=3, seed=seed)  # fmt: skip

    obs = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.5]], dtype=np.float32)
    batched = planner([2])  # TorchRL batch of the env: the prior's 2 x 3 rows still run
    batched.reset(seeds=[1, 2])
    together = np.stack([batched.act(obs) for _ in range(2)])
    for k, seed in enumerate([1, 2]):
        torch.manual_seed(50 + k)  # the global stream does not matter
        alone = planner([], seed=seed)
        one = np.stack([alone.act(obs[k]) for _ in range(2)])
        np.testing.assert_allclose(together[:, k], one, atol=1e-5, rtol=0)


# ------------------------------------------------------------------ the example


@pytest.mark.slow
def test_plan_with_value_example_quick(tmp_path, capsys, load_script):
    from tdm_mbrl.args import parse_args

    example = load_script("examples", "plan_with_value")
    out = tmp_path / "pwv"
    argv = ["--preset", "quick", "--out-dir", str(out), "--threads", "1"]
    threads = torch.get_num_threads()
    try:
        result = example.main(parse_args(example.Args, argv, presets=example.PRESETS))
    finally:
        torch.set_num_threads(threads)  # the example sets its own; later tests keep theirs
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert line["seeds"] == [0, 1]
    for name in ("planner", "actor"):  # both evaluated at every point, with a CI over seeds
        assert [p["steps"] for p in line["eval_returns"][name]] == [20, 60]
        assert all(np.isfinite(p["ci95"]) for p in line["eval_returns"][name])
    for seed in (0, 1):
        run = json.loads((out / "results" / f"seed{seed}.json").read_text())
        config = run["provenance"]["config"]
        assert run["seed"] == seed and config["objective"]["gamma"] is None  # the agent's
        assert run["planner_settings"]["gamma"] == config["sac"]["gamma"] == 0.99
        assert run["planner_settings"]["value"] and run["planner_settings"]["prior_samples"] == 2
        assert len(run["curve"][0]["planner"]["returns"]) == 2  # eval seeds 0-1
        # The trained pair, for benchmarks/value_ablation.py (tests/test_value_ablation.py).
        assert run["models"] == {
            "world_model": f"models/seed{seed}.pt",
            "agent": f"models/seed{seed}_agent.pt",
        }
        assert all((out / path).stat().st_size > 0 for path in run["models"].values())
    assert result["runs"][0]["train_reset_seeds"] == "from 10000 on"
    assert (out / "learning_curve.png").stat().st_size > 0
    # The seeds together: a record with its own table, sentences and figures, assembled again
    # (not rerun) by the same command.
    summary = json.loads((out / "summary.json").read_text())
    assert summary["parts"] == ["results/seed0.json", "results/seed1.json"]
    table = summary["tables"][0]
    assert table["columns"][1:] == ["20", "60"] and table["rows"][0][0] == "MPPI + value + prior"
    assert any("above its own actor's" in n for n in table["notes"])
    assert summary["provenance"]["command"] and summary["provenance"]["measured"]
    again = example.main(parse_args(example.Args, argv, presets=example.PRESETS))
    assert json.loads((out / "summary.json").read_text())["tables"] == summary["tables"]
    assert again["runs"][0]["curve"] == result["runs"][0]["curve"]
