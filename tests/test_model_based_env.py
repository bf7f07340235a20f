from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs.utils import check_env_specs
from torchrl.modules.planners import CEMPlanner, MPPIPlanner

from tdm_mbrl.dynamics import DynamicsModel
from tdm_mbrl.envs.model_based import HISTORY_KEYS, ModelBasedEnv
from tdm_mbrl.envs.pendulum import PendulumDynamics


@pytest.fixture(autouse=True)
def _seed_and_threads():
    torch.manual_seed(0)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


class WindowMean(DynamicsModel):
    """Non-Markov toy model: x_{t+1} = mean of the real observations in the window + 0.1 u_t.

    Its prediction depends on every real step of the window and on the mask, so any error in
    how the env builds, pads or shifts the context changes the result.
    """

    def __init__(self, obs_dim: int = 3, action_dim: int = 1, context_length: int = 4) -> None:
        super().__init__()
        self.obs_dim, self.action_dim, self.context_length = obs_dim, action_dim, context_length

    def predict_next(self, obs, action, mask=None):
        self.check_inputs(obs, action)
        if obs.shape[1] > self.context_length:
            raise ValueError("window longer than context_length")
        if mask is None:
            mask = torch.ones(obs.shape[:2], dtype=torch.bool)
        m = mask.unsqueeze(-1).to(obs.dtype)
        mean = (obs * m).cumsum(1) / m.cumsum(1).clamp(min=1)
        return mean + 0.1 * action.mean(-1, keepdim=True)


class GoalIfThirdAction(DynamicsModel):
    """Acrobot toy: upright (goal) after a step whose third action entry is > 0.5, else hanging."""

    def __init__(self) -> None:
        super().__init__()
        self.obs_dim, self.action_dim, self.context_length = 6, 3, 1

    def predict_next(self, obs, action, mask=None):
        up = torch.tensor([-1.0, 0.0, 1.0, 0.0, 0.0, 0.0])  # th1 = pi, th2 = 0: height 2
        down = torch.tensor([1.0, 0.0, 1.0, 0.0, 0.0, 0.0])
        return torch.where(action[..., 2:3] > 0.5, up, down)


class NaNAboveOne(DynamicsModel):
    """Pendulum-shaped model that returns NaN for |u| > 1 (a diverging learned model)."""

    def __init__(self) -> None:
        super().__init__()
        self.obs_dim, self.action_dim, self.context_length = 3, 1, 2

    def predict_next(self, obs, action, mask=None):
        return torch.where(action.abs() > 1, math.nan, obs)


def pendulum_obs(th: float, thdot: float = 0.0) -> torch.Tensor:
    return torch.tensor([math.cos(th), math.sin(th), thdot], dtype=torch.float32)


def state_of(env: ModelBasedEnv, obs: torch.Tensor) -> TensorDict:
    return env.reset(TensorDict({"observation": obs}, batch_size=obs.shape[:-1]))


class Replay:
    """Policy that writes precomputed actions ``(*B, H, A)`` one step at a time."""

    def __init__(self, actions: torch.Tensor) -> None:
        self.actions, self.t = actions, 0

    def __call__(self, td):
        td.set("action", self.actions[..., self.t, :])
        self.t += 1
        return td


def rollout(env, state, actions):
    return env.rollout(
        actions.shape[-2],
        Replay(actions),
        auto_reset=False,
        tensordict=state.clone(),
        break_when_any_done=False,
    )


def transformer(context_length: int = 6):
    wm = pytest.importorskip("tdm_mbrl.world_model")
    cfg = wm.WorldModelConfig(obs_dim=3, action_dim=1, context_length=context_length)
    return wm.TransformerWorldModel(cfg).eval()


# --------------------------------------------------------------------- specs
@pytest.mark.parametrize(
    "make",
    [
        lambda: ModelBasedEnv(PendulumDynamics(), "Pendulum-v1"),
        lambda: ModelBasedEnv(WindowMean(), "Pendulum-v1"),
        lambda: ModelBasedEnv(WindowMean(6, 3), "Acrobot-v1", context_length=3),
        lambda: ModelBasedEnv(transformer(), "Pendulum-v1"),
    ],
    ids=["pendulum", "window-mean", "acrobot", "transformer"],
)
def test_check_env_specs(make):
    env = make()
    assert not env.batch_locked
    check_env_specs(env, seed=0)
    # Also from a given batched state, without auto reset.
    check_env_specs(env, tensordict=env.reset(TensorDict(batch_size=[4])))


def test_specs_hold_the_context_window():
    env = ModelBasedEnv(WindowMean(context_length=5), "Pendulum-v1")
    assert env.context_length == 5
    spec = env.observation_spec
    assert spec["observation"].shape == (3,)
    assert spec["history_observation"].shape == (4, 3)
    assert spec["history_action"].shape == (4, 1)
    assert spec["history_mask"].shape == (4,) and spec["history_mask"].dtype == torch.bool
    assert env.action_spec.space.low.tolist() == [-2.0]
    assert env.action_spec.space.high.tolist() == [2.0]
    # A Markov model still gets one history entry, so no spec is empty.
    assert ModelBasedEnv(PendulumDynamics(), "Pendulum-v1").context_length == 2
    assert ModelBasedEnv(PendulumDynamics(), "Pendulum-v1", context_length=7).context_length == 7


# ----------------------------------------------------------------- exactness
def test_rollout_through_exact_dynamics_matches_gymnasium():
    gym_env = gym.make("Pendulum-v1")
    obs0, _ = gym_env.reset(seed=3)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-2.5, 2.5, size=(80, 1)).astype(np.float32)  # some get clipped
    rewards, observations = [], []
    for a in actions:
        obs, reward, *_ = gym_env.step(a)
        rewards.append(reward)
        observations.append(obs)
    env = ModelBasedEnv(PendulumDynamics(), "Pendulum-v1")
    td = rollout(env, state_of(env, torch.as_tensor(obs0)), torch.as_tensor(actions))
    torch.testing.assert_close(
        td["next", "reward"].squeeze(-1).double(), torch.tensor(rewards), rtol=1e-5, atol=2e-5
    )
    torch.testing.assert_close(
        td["next", "observation"], torch.as_tensor(np.stack(observations)), rtol=0, atol=2e-5
    )


def partly_filled_state(env: ModelBasedEnv, real_steps: int, batch: tuple[int, ...] = ()):
    """A state after ``real_steps`` real transitions (history partly padded)."""
    gen = torch.Generator().manual_seed(1)
    state = state_of(env, torch.randn(*batch, 3, generator=gen))
    for _ in range(real_steps):
        action = torch.rand(*batch, 1, generator=gen) * 4 - 2
        state = env.observe(state, action, torch.randn(*batch, 3, generator=gen))
    return state


@pytest.mark.parametrize(
    "model_name, context_length, real_steps",
    [
        ("window-mean", None, 2),  # L=4: history of 3, 2 real entries
        ("window-mean", None, 0),  # fresh episode: all padding
        ("window-mean", 7, 5),  # env keeps more history than the model reads
        ("pendulum", None, 1),
        ("transformer", None, 3),  # history plus horizon longer than the model's window
    ],
)
def test_imagine_equals_rollout(model_name, context_length, real_steps):
    model = {
        "window-mean": WindowMean,
        "pendulum": PendulumDynamics,
        "transformer": lambda: transformer(context_length=5),
    }[model_name]()
    env = ModelBasedEnv(model, "Pendulum-v1", context_length=context_length)
    n, h = 5, 6
    actions = torch.rand(n, h, 1) * 4 - 2  # (N, H, A)
    state = partly_filled_state(env, real_steps)
    mask = state["history_mask"]
    assert mask.sum() == min(real_steps, env.context_length - 1)
    imagined = env.imagine(state, actions)
    assert imagined.batch_size == (n, h)
    assert imagined["next", "reward"].shape == (n, h, 1)
    assert imagined["next", "terminated"].shape == (n, h, 1)
    rolled = rollout(env, state.expand(n).clone(), actions)
    tol = {"rtol": 1e-5, "atol": 1e-5}
    torch.testing.assert_close(
        imagined["next", "observation"], rolled["next", "observation"], **tol
    )
    torch.testing.assert_close(imagined["next", "reward"], rolled["next", "reward"], **tol)
    # A per-candidate state (batch [N]) gives the same as a shared one.
    per_candidate = env.imagine(state.expand(n).clone(), actions)
    torch.testing.assert_close(per_candidate["next", "reward"], imagined["next", "reward"], **tol)
    # The history matters for the non-Markov model: dropping it changes the prediction.
    if model_name == "window-mean" and real_steps > 0:
        fresh = env.imagine(state.exclude(*HISTORY_KEYS), actions)
        assert not torch.allclose(fresh["next", "observation"], imagined["next", "observation"])


def test_imagine_termination_is_absorbing_and_matches_planner_masking():
    env = ModelBasedEnv(GoalIfThirdAction(), "Acrobot-v1")
    actions = torch.zeros(3, 4, 3)
    actions[0, 1, 2] = 1.0  # goal on step 1
    actions[1, 1:, 2] = 1.0  # goal on steps 1.. (stays up)
    actions[2, 3, 2] = 1.0  # goal on the last step
    state = state_of(env, torch.tensor([1.0, 0.0, 1.0, 0.0, 0.0, 0.0]))
    imagined = env.imagine(state, actions)
    reward = imagined["next", "reward"].squeeze(-1)
    assert reward.tolist() == [[-1, 0, 0, 0], [-1, 0, 0, 0], [-1, -1, -1, 0]]
    terminated = imagined["next", "terminated"].squeeze(-1)
    assert terminated.tolist() == [[0, 1, 1, 1], [0, 1, 1, 1], [0, 0, 0, 1]]
    # A TorchRL rollout keeps going after done (a partial reset draws a gym start); the
    # planners zero the rewards after the first done, which is what imagine reports.
    rolled = rollout(env, state.expand(3).clone(), actions)
    done = rolled["next", "done"].squeeze(-1).long()
    after_done = done.cumsum(-1) > done
    masked = torch.where(after_done, 0.0, rolled["next", "reward"].squeeze(-1))
    torch.testing.assert_close(masked, reward)


# ------------------------------------------------------------------ planners
def pendulum_closed_loop(env: ModelBasedEnv, policy, th0: float, steps: int):
    """(return, final angle) of ``policy`` driving the env from angle ``th0`` at rest."""
    td = env.rollout(steps, policy, auto_reset=False, tensordict=state_of(env, pendulum_obs(th0)))
    final = td["next", "observation"][-1]
    return td["next", "reward"].sum().item(), math.atan2(final[1], final[0])


def check_planner_stabilizes(env: ModelBasedEnv, planner) -> None:
    # Falling to the right (th > 0): the planned action must push back with negative torque.
    action = planner(state_of(env, pendulum_obs(0.25)))["action"]
    assert action.shape == (1,) and -2 <= action.item() < 0
    planned, final_th = pendulum_closed_loop(env, planner, 0.25, steps=20)
    random_returns = [pendulum_closed_loop(env, None, 0.25, steps=20)[0] for _ in range(3)]
    assert planned > max(random_returns)
    assert planned > -1.0 and abs(final_th) < 0.1  # caught at the top (random: about -70)


def test_torchrl_cem_planner_runs_unchanged_and_beats_random():
    env = ModelBasedEnv(PendulumDynamics(), "Pendulum-v1")
    planner = CEMPlanner(env, planning_horizon=12, optim_steps=4, num_candidates=48, top_k=6)
    check_planner_stabilizes(env, planner)


def reward_to_go_advantage() -> TensorDictModule:
    """MPPI's advantage: reward-to-go ``(..., N, H, 1)``, shifted by the best candidate.

    MPPIPlanner weights candidates by ``exp(temperature * advantage[..., :1, :])``; the shift
    keeps the best weight at exp(0) = 1, so the weights never all underflow.
    """

    def advantage(reward):
        to_go = reward.flip(-2).cumsum(-2).flip(-2)
        return to_go - to_go[..., :1, :].amax(dim=-3, keepdim=True)

    return TensorDictModule(advantage, in_keys=[("next", "reward")], out_keys=["advantage"])


def test_torchrl_mppi_planner_runs_unchanged():
    env = ModelBasedEnv(PendulumDynamics(), "Pendulum-v1")
    planner = MPPIPlanner(
        env,
        reward_to_go_advantage(),
        temperature=1.0,
        planning_horizon=12,
        optim_steps=4,
        num_candidates=48,
        top_k=12,
    )
    check_planner_stabilizes(env, planner)


def test_cem_planner_on_batched_states_and_discrete_task():
    # Batch [2] of states: TorchRL expands to [2, N] candidates.
    env = ModelBasedEnv(PendulumDynamics(), "Pendulum-v1")
    planner = CEMPlanner(env, planning_horizon=8, optim_steps=3, num_candidates=32, top_k=4)
    state = state_of(env, torch.stack([pendulum_obs(0.4), pendulum_obs(-0.4)]))
    action = planner(state)["action"]
    assert action.shape == (2, 1)
    assert action[0].item() < 0 < action[1].item()
    # Acrobot: terminations inside the planning rollouts trigger TorchRL's partial resets.
    env = ModelBasedEnv(GoalIfThirdAction(), "Acrobot-v1")
    planner = CEMPlanner(env, planning_horizon=5, optim_steps=3, num_candidates=32, top_k=4)
    action = planner(state_of(env, torch.tensor([1.0, 0.0, 1.0, 0.0, 0.0, 0.0])))["action"]
    assert env.task.to_env_action(action.numpy()) == 2


# --------------------------------------------------------------- batch, reset
@pytest.mark.parametrize("batch", [(), (4,)])
def test_reset_step_rollout_on_any_batch(batch):
    env = ModelBasedEnv(WindowMean(), "Pendulum-v1")
    state = env.reset(TensorDict(batch_size=batch))  # starts drawn from the gym env
    assert state["observation"].shape == (*batch, 3)
    assert not state["history_mask"].any()
    td = env.rollout(3, auto_reset=False, tensordict=state)
    assert td.batch_size == (*batch, 3)
    assert td["next", "reward"].shape == (*batch, 3, 1)
    assert td["next", "history_mask"][..., -1, :].sum(-1).eq(3).all()


def test_reset_from_gym_is_seeded():
    env = ModelBasedEnv(PendulumDynamics(), "Pendulum-v1")
    env.set_seed(7)
    first = env.reset(TensorDict(batch_size=[3]))["observation"]
    env.set_seed(7)
    again = env.reset(TensorDict(batch_size=[3]))["observation"]
    torch.testing.assert_close(first, again)
    expected, _ = gym.make("Pendulum-v1").reset(seed=7)
    torch.testing.assert_close(first[0], torch.as_tensor(expected))
    assert not torch.equal(first[0], first[1])


def test_reset_keeps_a_given_history():
    env = ModelBasedEnv(WindowMean(), "Pendulum-v1")
    state = partly_filled_state(env, real_steps=2)
    again = env.reset(state.clone())
    for key in ("observation", *HISTORY_KEYS):
        assert torch.equal(again[key], state[key])


# ---------------------------------------------------------------------- observe
def test_observe_shifts_the_context():
    env = ModelBasedEnv(WindowMean(context_length=4), "Pendulum-v1")  # history of 3
    xs = [torch.full((3,), float(i)) for i in range(6)]
    us = [torch.full((1,), 10.0 + i) for i in range(5)]
    state = state_of(env, xs[0])
    state = env.observe(state, us[0], xs[1])
    assert torch.equal(state["observation"], xs[1])
    assert state["history_mask"].tolist() == [False, False, True]
    assert torch.equal(state["history_observation"][-1], xs[0])
    assert torch.equal(state["history_action"][-1], us[0])
    for i in range(1, 5):
        state = env.observe(state, us[i], xs[i + 1])
    # Five real steps into a history of three: the two oldest are gone.
    assert state["history_mask"].all()
    assert state["history_observation"][:, 0].tolist() == [2.0, 3.0, 4.0]
    assert state["history_action"][:, 0].tolist() == [12.0, 13.0, 14.0]
    assert torch.equal(state["observation"], xs[5])


def test_observe_equals_step_shift_and_works_batched():
    env = ModelBasedEnv(WindowMean(), "Pendulum-v1")
    state = partly_filled_state(env, real_steps=2, batch=(3,))
    action = torch.rand(3, 1)
    stepped = env.step(state.clone().set("action", action))["next"]
    observed = env.observe(state, action, stepped["observation"])
    for key in ("observation", *HISTORY_KEYS):
        assert torch.equal(observed[key], stepped[key])


# ---------------------------------------------------------------------- errors
def test_wrong_shapes_give_clear_errors():
    env = ModelBasedEnv(WindowMean(), "Pendulum-v1")
    state = state_of(env, pendulum_obs(0.0))
    with pytest.raises(ValueError, match="observation has shape"):
        env.reset(TensorDict({"observation": torch.zeros(2)}, []))
    with pytest.raises(ValueError, match=r"expected \(N, H, 1\)"):
        env.imagine(state, torch.zeros(4, 5))
    with pytest.raises(ValueError, match=r"expected \(N, H, 1\)"):
        env.imagine(state, torch.zeros(4, 5, 2))
    with pytest.raises(ValueError, match="batch size"):
        env.imagine(state.expand(3).clone(), torch.zeros(4, 5, 1))
    with pytest.raises(ValueError, match="action has shape"):
        env.observe(state, torch.zeros(2), pendulum_obs(0.1))
    with pytest.raises(ValueError, match="history_observation has shape"):
        env.imagine(state.set("history_observation", torch.zeros(2, 3)), torch.zeros(1, 2, 1))
    with pytest.raises(ValueError, match="all of"):
        env.imagine(state.exclude("history_mask"), torch.zeros(1, 2, 1))
    with pytest.raises(ValueError, match="non-finite"):
        env.observe(state_of(env, pendulum_obs(0.0)), torch.zeros(1), torch.full((3,), math.nan))
    with pytest.raises(ValueError, match="obs_dim"):
        ModelBasedEnv(PendulumDynamics(), "Acrobot-v1")
    with pytest.raises(ValueError, match="not a registered Gymnasium env"):
        ModelBasedEnv(PendulumDynamics(), "Pendulum-v0")
    with pytest.raises(ValueError, match="context_length"):
        ModelBasedEnv(PendulumDynamics(), "Pendulum-v1", context_length=0)


def test_nan_predictions_score_minus_inf_without_crashing():
    env = ModelBasedEnv(NaNAboveOne(), "Pendulum-v1")
    actions = torch.tensor([[[0.5], [0.5]], [[1.5], [0.5]]])  # second candidate diverges
    state = state_of(env, pendulum_obs(0.2))
    imagined = env.imagine(state, actions)["next", "reward"].squeeze(-1)
    assert torch.isfinite(imagined[0]).all()
    assert imagined[1].eq(-math.inf).all()  # the NaN state stays NaN
    rolled = rollout(env, state.expand(2).clone(), actions)["next", "reward"].squeeze(-1)
    torch.testing.assert_close(rolled, imagined)
    # CEM ranks the diverging candidates last and returns a finite action.
    planner = CEMPlanner(env, planning_horizon=3, optim_steps=2, num_candidates=16, top_k=4)
    assert torch.isfinite(planner(state)["action"]).all()


def test_real_context_leaves_room_for_a_cached_plan():
    env = ModelBasedEnv(transformer(context_length=12), "Pendulum-v1", real_context=4)
    state = partly_filled_state(env, real_steps=8)
    assert state["history_mask"].sum() == 3  # only the last real steps stay valid
    n, h = 5, 6
    actions = torch.rand(n, h, 1) * 4 - 2
    imagined = env.imagine(state, actions)
    rolled = rollout(env, state.expand(n).clone(), actions)
    tol = {"rtol": 1e-5, "atol": 1e-5}
    torch.testing.assert_close(
        imagined["next", "observation"], rolled["next", "observation"], **tol
    )
    torch.testing.assert_close(imagined["next", "reward"], rolled["next", "reward"], **tol)
    with pytest.raises(ValueError, match="real_context"):
        ModelBasedEnv(transformer(context_length=12), "Pendulum-v1", real_context=13)


def test_default_real_context_keeps_a_planners_plans_on_the_kv_cache(monkeypatch):
    """The default env leaves room for the plan: after the first plan of H steps, observe()
    keeps ``context_length - H + 1`` real steps, and no later plan re-encodes the window."""
    env = ModelBasedEnv(transformer(context_length=12), "Pendulum-v1")
    assert env.real_context == 12  # nothing planned yet: the whole context
    n, h = 4, 6
    env.imagine(state_of(env, pendulum_obs(0.3)), torch.zeros(n, h, 1))  # the first plan
    assert env.real_context == 12 - h + 1
    state = partly_filled_state(env, real_steps=10)
    assert int(state["history_mask"].sum()) == 12 - h  # + the current step: 7 real steps
    # A given real_context stays as given (the main job's real_context=8), and a Markov
    # model, which reads no history, keeps its whole (2-step) context.
    fixed = ModelBasedEnv(transformer(context_length=12), "Pendulum-v1", real_context=8)
    fixed.imagine(state_of(fixed, pendulum_obs(0.3)), torch.zeros(n, h, 1))
    markov = ModelBasedEnv(PendulumDynamics(), "Pendulum-v1")
    markov.imagine(state_of(markov, pendulum_obs(0.3)), torch.zeros(n, h, 1))
    assert (fixed.real_context, markov.real_context) == (8, 2)
    with pytest.raises(ValueError, match="real_context must be in"):
        fixed.real_context = 13

    def re_encode(*args, **kwargs):
        raise AssertionError("the plan left the KV cache (re-encoding rollout)")

    monkeypatch.setattr(DynamicsModel, "_imagine", re_encode)
    imagined = env.imagine(state, torch.rand(n, h, 1) * 4 - 2)
    assert torch.isfinite(imagined["next", "observation"]).all()


# ------------------------------------------------------------ as an RL env
def test_batched_env_passes_specs_and_draws_a_start_per_env():
    env = ModelBasedEnv(PendulumDynamics(), "Pendulum-v1", batch_size=(4,))
    check_env_specs(env)
    env.set_seed(0)
    td = env.rollout(3)
    assert td.batch_size == (4, 3)
    starts = td["observation"][:, 0]
    assert len({tuple(x.tolist()) for x in starts}) == 4  # four different gym resets


@pytest.mark.parametrize("nonfinite", ["-inf", "truncate", "raise"])
def test_nonfinite_predictions_do_what_was_chosen(nonfinite):
    env = ModelBasedEnv(NaNAboveOne(), "Pendulum-v1", nonfinite=nonfinite)
    state = state_of(env, torch.stack([pendulum_obs(0.3), pendulum_obs(-0.3)]))
    state.set("action", torch.tensor([[0.5], [2.0]]))  # the second prediction is NaN
    if nonfinite == "raise":
        with pytest.raises(ValueError, match="non-finite next observation for 1 of 2"):
            env.step(state)
        return
    nxt = env.step(state)["next"]
    reward, terminated = nxt["reward"][:, 0], nxt["terminated"][:, 0]
    truncated, done = nxt["truncated"][:, 0], nxt["done"][:, 0]
    assert torch.isfinite(reward[0]) and not terminated[0] and not truncated[0] and not done[0]
    if nonfinite == "-inf":
        assert reward[1] == -math.inf and not truncated[1]
    else:  # the episode is cut, not ended: no terminal transition, finite values throughout
        assert truncated[1] and done[1] and not terminated[1] and reward[1] == 0.0
        assert torch.equal(nxt["observation"][1], state["observation"][1])
    with pytest.raises(ValueError, match="nonfinite must be one of"):
        ModelBasedEnv(NaNAboveOne(), "Pendulum-v1", nonfinite="nan")


def test_grad_option_keeps_gradients_through_the_model():
    model = transformer(context_length=4)
    for grad in (False, True):
        env = ModelBasedEnv(model, "Pendulum-v1", grad=grad)
        state = state_of(env, pendulum_obs(0.5)[None])
        state.set("action", torch.zeros(1, 1, requires_grad=True))
        out = env.step(state)["next"]
        assert out["observation"].requires_grad == grad
        if grad:  # (Pendulum's reward scores the state before the step, so use x_{t+1})
            out["observation"].square().sum().backward()
            assert state["action"].grad.abs().sum() > 0 and model.head.weight.grad is not None


def test_imagine_rolls_a_sampling_model_out_by_particles_seeded_per_env():
    from tdm_mbrl.baselines import ProbabilisticEnsemble

    exact = ModelBasedEnv(PendulumDynamics(), "Pendulum-v1")
    state = state_of(exact, pendulum_obs(0.3))
    actions = torch.rand(4, 5, 1) * 4 - 2  # (N, H, A)
    # A deterministic model has no particles and ignores the generator.
    assert exact.particles is None
    plain = exact.imagine(state, actions)
    seeded = exact.imagine(state, actions, generator=torch.Generator().manual_seed(0))
    assert plain.batch_size == seeded.batch_size == (4, 5)
    torch.testing.assert_close(seeded["next", "reward"], plain["next", "reward"], rtol=0, atol=0)
    ens = ProbabilisticEnsemble(members=2, obs_dim=3, action_dim=1, hidden=8, layers=1,
                                particles=3).eval()  # fmt: skip
    env = ModelBasedEnv(ens, "Pendulum-v1")
    assert env.particles is None and env.imagine(state, actions).batch_size == (4, 5)  # "mean"
    ens.propagation = "ts"
    assert env.particles == 3
    one = env.imagine(state, actions, generator=torch.Generator().manual_seed(0))
    assert one.batch_size == (4, 3, 5)  # (N, P, H)
    # Every particle starts at x_t and carries its candidate's actions.
    assert bool((one["observation"][:, :, 0] == state["observation"]).all())
    assert bool((one["action"] == actions[:, None]).all())
    # B envs at once, one generator each: env b gets what it gets alone with its generator.
    starts = torch.stack([pendulum_obs(0.3), pendulum_obs(2.5, 1.0)])
    cands = torch.rand(2, 4, 5, 1) * 4 - 2  # (B, N, H, A)
    gens = [torch.Generator().manual_seed(s) for s in (7, 8)]
    batched = env.imagine(state_of(env, starts), cands, generator=gens)
    assert batched.batch_size == (2, 4, 3, 5)  # (B, N, P, H)
    for b, seed in enumerate((7, 8)):
        alone = env.imagine(
            state_of(env, starts[b]), cands[b], generator=torch.Generator().manual_seed(seed)
        )
        torch.testing.assert_close(batched[b]["next", "reward"], alone["next", "reward"])
    with pytest.raises(ValueError, match="3 generators for 2 histories"):
        env.imagine(state_of(env, starts), cands, generator=gens + gens[:1])
