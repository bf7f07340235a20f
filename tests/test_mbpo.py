"""The MBPO-style agent's pieces, and a tiny-budget run of examples/mbpo.py in-process."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from tdm_mbrl.args import parse_args
from tdm_mbrl.controllers import make_planner
from tdm_mbrl.controllers.mbpo import (
    AGENT_FORMAT,
    TRANSITION_KEYS,
    EpisodeAssembler,
    SACAgent,
    SACSettings,
    agent_model_config,
    branch_rollouts,
    evaluate_returns,
    make_sac,
)
from tdm_mbrl.controllers.optim import MPPISettings
from tdm_mbrl.controllers.policy import ObjectiveSettings
from tdm_mbrl.controllers.value import SACValue
from tdm_mbrl.data import EpisodeStore
from tdm_mbrl.envs import ModelBasedEnv, get_task
from tdm_mbrl.envs.pendulum import PendulumDynamics
from tdm_mbrl.envs.real import rollout
from tdm_mbrl.envs.tasks import PendulumTask
from tdm_mbrl.seeds import parse_seeds
from tdm_mbrl.train import TrainConfig
from tdm_mbrl.world_model import WorldModelConfig


def collector_batch(ids: list[int], done: list[bool]) -> TensorDict:
    n = len(ids)
    return TensorDict(
        {
            "observation": torch.arange(n, dtype=torch.float32)[:, None].expand(n, 3),
            "action": torch.zeros(n, 1),
            ("next", "observation"): torch.zeros(n, 3),
            ("next", "done"): torch.tensor(done)[:, None],
            ("collector", "traj_ids"): torch.tensor(ids),
        },
        [n],
    )


def test_episode_assembler_keeps_episodes_whole_across_batches():
    asm = EpisodeAssembler()
    first = asm.add(collector_batch([0, 0, 0, 1], [False, False, True, False]))
    assert first["episode"].tolist() == [0, 0, 0] and asm.pending_steps == 1
    second = asm.add(collector_batch([1, 1, 2], [False, True, False]))
    assert second["episode"].tolist() == [1, 1, 1] and asm.pending_steps == 1
    # The held-back step of episode 1 comes first, in order.
    assert second["observation"][:, 0].tolist() == [3.0, 0.0, 1.0]
    store = EpisodeStore.in_memory(3, 1)
    store.extend(first)
    store.extend(second)
    assert store.lengths.tolist() == [3, 3]


@dataclasses.dataclass(frozen=True, eq=False)
class _EndsOnPush(PendulumTask):
    """Pendulum whose episode ends on a positive torque."""

    def termination_fn(self, obs, action, next_obs):
        return action[..., 0] > 0


class _Script:
    """Torque -1 except +1 at step ``push`` of every branch."""

    def __init__(self, push: int) -> None:
        self.push, self.t = push, 0

    def __call__(self, td):
        sign = 1.0 if self.t == self.push else -1.0
        self.t += 1
        return td.set("action", torch.full((*td.batch_size, 1), sign))


@pytest.mark.parametrize("push, kept", [(0, 1), (2, 3), (99, 5)])
def test_branch_rollouts_stop_at_the_first_termination(push, kept):
    base = get_task("Pendulum-v1")
    task = _EndsOnPush(**{f.name: getattr(base, f.name) for f in dataclasses.fields(base)})
    store = EpisodeStore.in_memory(3, 1)
    store.extend(rollout("Pendulum-v1", "random", "0-2", max_steps=30))
    env = ModelBasedEnv(PendulumDynamics(), task, context_length=4, batch_size=[6])
    out, cut = branch_rollouts(env, store, _Script(push), 6, 5, torch.Generator().manual_seed(0))
    assert out.batch_size == (6 * kept,) and cut == 0
    assert set(TRANSITION_KEYS) <= set(out.keys(include_nested=True))
    assert int(out["next", "done"].sum()) == (6 if push < 5 else 0)


class _DivergesAboveOne(PendulumDynamics):
    """The exact pendulum, except that a torque above 1 gives a NaN prediction."""

    def predict_next(self, obs, action, mask=None):
        exact = super().predict_next(obs, action, mask)
        return torch.where(action.abs() > 1, math.nan, exact)


class _PushAt:
    """Torque 0.5, except 1.5 (a NaN prediction) at step ``at`` of branches ``rows``."""

    def __init__(self, at: int, rows: slice) -> None:
        self.at, self.rows, self.t = at, rows, 0

    def __call__(self, td):
        action = torch.full((*td.batch_size, 1), 0.5)
        if self.t == self.at:
            action[self.rows] = 1.5
        self.t += 1
        return td.set("action", action)


def test_branch_rollouts_drop_what_a_nonfinite_prediction_cut():
    store = EpisodeStore.in_memory(3, 1)
    store.extend(rollout("Pendulum-v1", "random", "0-2", max_steps=30))
    env = ModelBasedEnv(
        _DivergesAboveOne(), "Pendulum-v1", context_length=4, batch_size=[6], nonfinite="truncate"
    )
    gen = torch.Generator().manual_seed(0)
    out, cut = branch_rollouts(env, store, _PushAt(2, slice(0, 4)), 6, 5, gen)
    # Four branches lose their third step and the rest; the other two keep all five.
    assert cut == 4 and out.batch_size == (4 * 2 + 2 * 5,)
    # Nothing of a cut step is stored: no terminal transition, no reward, no NaN.
    assert not out["next", "done"].any() and not out["next", "terminated"].any()
    assert torch.isfinite(out["next", "observation"]).all()
    assert (out["action"] == 0.5).all()


def test_branch_rollouts_start_from_real_states_with_their_history():
    store = EpisodeStore.in_memory(3, 1)
    store.extend(rollout("Pendulum-v1", "random", "0-1", max_steps=30))
    env = ModelBasedEnv(PendulumDynamics(), "Pendulum-v1", context_length=4, batch_size=[16])
    actor, _, _ = make_sac("Pendulum-v1", hidden=16)
    out = branch_rollouts(env, store, actor, 16, 1, torch.Generator().manual_seed(1)).transitions
    real = store.steps["observation"]
    # Every branch starts at a stored real state, and the exact dynamics step it exactly.
    assert all(bool((real == o).all(-1).any()) for o in out["observation"])
    exact = PendulumDynamics().predict_next(out["observation"][:, None], out["action"][:, None])
    torch.testing.assert_close(out["next", "observation"], exact[:, 0])


def test_make_sac_refuses_discrete_actions():
    with pytest.raises(ValueError, match="Box action"):
        make_sac("Acrobot-v1")


def test_mbpo_builds_the_world_model_configs_it_always_built(load_script):
    """The defaults and ``--preset quick`` (once ``--quick``) build the values of the
    hand-written parser they replaced: per training seed, the model, its first fit and its
    refits, and the collector's reset seed."""
    example = load_script("examples", "mbpo")
    task = get_task("Pendulum-v1")
    for argv, model, first, refit in (
        ([], WorldModelConfig(obs_dim=3, action_dim=1, context_length=16, n_layer=2, n_head=4,
                              n_embd=64, reward=False, termination=False), 1000, 200),
        (["--preset", "quick"], WorldModelConfig(obs_dim=3, action_dim=1, context_length=8,
                                                 n_layer=1, n_head=4, n_embd=32), 20, 5),
    ):  # fmt: skip
        args = parse_args(example.Args, argv, presets=example.PRESETS)
        assert agent_model_config(args.model, task) == model
        for seed in (0, 1):  # the example sets the training seed on both fits
            assert dataclasses.replace(args.first_fit, seed=seed) == TrainConfig(
                **TrainConfig.schedule(first), seed=seed, progress=False, batch_size=64
            )
            assert dataclasses.replace(args.refit, seed=seed) == TrainConfig(
                **TrainConfig.schedule(refit), seed=seed, progress=False, batch_size=64,
                fit_normalizer=False,
            )  # fmt: skip
    args = parse_args(example.Args, [], presets=example.PRESETS)
    sac = args.sac
    assert (sac.hidden, sac.lr, sac.gamma, sac.tau, sac.batch_size, sac.utd) == (
        128, 1e-3, 0.99, 0.005, 256, 5
    )  # fmt: skip
    assert (args.real_steps, args.eval_seeds, args.seeds, args.branches) == (
        5000,
        "0-49",
        "0-2",
        1000,
    )
    # A task without a known reward always gets both heads.
    hopper = get_task("Hopper-v5")
    model = agent_model_config(args.model, hopper)
    assert (model.obs_dim, model.reward, model.termination) == (hopper.obs_dim, True, True)


# ------------------------------------------------------------------ the examples' shared rules


def test_agent_model_config_takes_the_tasks_dims_and_heads_where_the_reward_is_unknown():
    base = WorldModelConfig(obs_dim=1, action_dim=1, n_layer=1, n_embd=32)
    pendulum, hopper = get_task("Pendulum-v1"), get_task("Hopper-v5")
    cfg = agent_model_config(base, pendulum)
    assert (cfg.obs_dim, cfg.action_dim, cfg.reward, cfg.termination) == (3, 1, False, False)
    assert dataclasses.replace(cfg, obs_dim=1) == base  # nothing else changes
    cfg = agent_model_config(base, hopper)
    dims = (hopper.obs_dim, hopper.action_dim)
    assert (cfg.obs_dim, cfg.action_dim, cfg.reward, cfg.termination) == (*dims, True, True)
    # Asked for, the heads are kept on a task with a known reward; the input is not mutated.
    cfg = agent_model_config(dataclasses.replace(base, reward=True), pendulum)
    assert (cfg.reward, cfg.termination, base.reward) == (True, False, False)


def test_agent_env_imagines_the_models_reward_where_it_has_a_head():
    from tdm_mbrl import TransformerWorldModel
    from tdm_mbrl.controllers.mbpo import agent_env

    small = WorldModelConfig(obs_dim=3, action_dim=1, context_length=4, n_layer=1, n_embd=16)
    for heads, learned in (({}, False), ({"termination": True}, False), ({"reward": True}, True)):
        model = TransformerWorldModel(dataclasses.replace(small, **heads))
        env = agent_env(model, "Pendulum-v1", batch_size=[2], nonfinite="truncate")
        assert env.batch_size == (2,) and env.learned_reward is learned, heads


def test_evaluate_returns_are_the_closed_loop_returns_of_each_seed():
    from tdm_mbrl.controllers import run_closed_loop

    actor, _, _ = make_sac("Pendulum-v1", hidden=16)
    got = evaluate_returns("Pendulum-v1", actor, [3, 4, 5], max_steps=6)
    serial = run_closed_loop("Pendulum-v1", actor, [3, 4, 5], max_steps=6, progress=False)
    assert len(got) == 3 and all(isinstance(r, float) for r in got)
    assert got == pytest.approx([float(r) for r in serial.returns], abs=1e-4)
    assert evaluate_returns(get_task("Pendulum-v1"), actor, "3-5", max_steps=6) == got


def _filled_agent(seed: int) -> SACAgent:
    """An agent with a few updates behind it (its weights are no initial draw)."""
    from torchrl.data import LazyTensorStorage, ReplayBuffer

    torch.manual_seed(seed)
    agent = SACAgent("Pendulum-v1", SACSettings(hidden=16, batch_size=8, utd=1))
    rb = ReplayBuffer(storage=LazyTensorStorage(32))
    g = torch.Generator().manual_seed(seed)
    rb.extend(
        TensorDict(
            {
                "observation": torch.randn(32, 3, generator=g),
                "action": torch.rand(32, 1, generator=g) * 4 - 2,
                ("next", "observation"): torch.randn(32, 3, generator=g),
                ("next", "reward"): -torch.rand(32, 1, generator=g),
                ("next", "terminated"): torch.zeros(32, 1, dtype=torch.bool),
                ("next", "done"): torch.zeros(32, 1, dtype=torch.bool),
            },
            [32],
        )
    )
    agent.update(rb, rb, steps=3)
    return agent


def test_sac_agent_save_load_round_trip(tmp_path):
    agent = _filled_agent(0)
    path = tmp_path / "models" / "agent.pt"
    agent.save(path, seed=0)
    assert [p.name for p in path.parent.iterdir()] == ["agent.pt"]  # no temporary file left
    blob = torch.load(path, weights_only=True)  # plain tensors and values: no code
    assert blob["format"] == AGENT_FORMAT and blob["settings"]["hidden"] == 16
    again = SACAgent.load(path)
    assert again.settings == agent.settings and again.checkpoint_extra == {"seed": 0}
    for key, value in agent.loss.state_dict().items():
        assert torch.equal(again.loss.state_dict()[key], value), key
    obs = torch.randn(6, 3, generator=torch.Generator().manual_seed(1))
    with set_exploration_type(ExplorationType.DETERMINISTIC):  # the actor follows the loss
        td = TensorDict({"observation": obs}, [6])
        torch.testing.assert_close(again.actor(td.clone())["action"], agent.actor(td)["action"])
    torch.testing.assert_close(SACValue(again.loss)(obs), SACValue(agent.loss)(obs))
    # The same plans from the same settings.
    env = ModelBasedEnv(PendulumDynamics(), "Pendulum-v1")
    settings, objective = MPPISettings(horizon=3, num_samples=16), ObjectiveSettings(0.99, 2)
    hanging = np.array([-1.0, 0.0, 0.0], dtype=np.float32)
    np.testing.assert_array_equal(
        again.planner(settings, env, objective).act(hanging),
        agent.planner(settings, env, objective).act(hanging),
    )
    # Saving again replaces the file; another agent's weights are not these.
    _filled_agent(1).save(path)
    other = SACAgent.load(path, "Pendulum-v1", agent.settings)
    assert not torch.equal(SACValue(other.loss)(obs), SACValue(agent.loss)(obs))


def test_sac_agent_load_refuses_other_envs_settings_and_files(tmp_path):
    path = tmp_path / "agent.pt"
    SACAgent("Pendulum-v1", SACSettings(hidden=16)).save(path)
    with pytest.raises(ValueError, match="not MountainCarContinuous-v0"):
        SACAgent.load(path, "MountainCarContinuous-v0")
    with pytest.raises(ValueError, match="do not fit these settings"):
        SACAgent.load(path, settings=SACSettings(hidden=32))
    torch.save({"format": "something else"}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a SACAgent file"):
        SACAgent.load(tmp_path / "other.pt")
    old = torch.load(path, weights_only=True) | {"format": "tdm_mbrl.sac_agent/0"}
    torch.save(old, tmp_path / "old.pt")
    with pytest.raises(ValueError, match="format 'tdm_mbrl.sac_agent/0'.*train the agent again"):
        SACAgent.load(tmp_path / "old.pt")


def test_sac_agent_planner_switches_the_value_and_the_prior():
    agent = SACAgent("Pendulum-v1", SACSettings(hidden=16))
    env = ModelBasedEnv(PendulumDynamics(), "Pendulum-v1")
    settings, objective = MPPISettings(horizon=4, num_samples=16, seed=3), ObjectiveSettings(0.9, 3)
    for value, prior in ((None, False), (None, True), ("min", False), ("mean", True)):
        planner = agent.planner(settings, env, objective, value=value, prior=prior)
        got = planner.settings()
        assert (got["horizon"], got["seed"], got["gamma"]) == (4, 3, 0.9)
        assert got["value"] is (value is not None) and got["prior_samples"] == (3 if prior else 0)
        if value is not None:
            assert planner.value.reduce == value and planner.value.loss is agent.loss
        if prior:
            assert planner.prior.actor is agent.actor
    with pytest.raises(ValueError, match="value must be one of"):
        agent.planner(settings, env, value="max")


@pytest.mark.parametrize("objective", [None, ObjectiveSettings(prior_samples=2)])
def test_sac_agent_planner_discounts_as_its_critics_do(objective):
    agent = SACAgent("Pendulum-v1", SACSettings(hidden=16, gamma=0.95))
    env = ModelBasedEnv(PendulumDynamics(), "Pendulum-v1")
    planner = agent.planner(MPPISettings(horizon=3, num_samples=8), env, objective)
    assert planner.gamma == 0.95 == agent.loss.value_estimator.gamma
    # Without an agent, an unset discount is the plain sum of rewards.
    plain = make_planner(MPPISettings(horizon=3, num_samples=8), env, gamma=None)
    assert plain.gamma == 1.0


# Under -m slow: the example end to end takes seconds of SACLoss overhead per seed; its
# pieces (make_sac, SACAgent, branch_rollouts, EpisodeAssembler) are tested above.
@pytest.mark.slow
@pytest.mark.parametrize("seeds", ["0", "0-1"])
def test_mbpo_example_quick(tmp_path, capsys, load_script, seeds):
    example = load_script("examples", "mbpo")
    out = tmp_path / "mbpo"
    argv = ["--preset", "quick", "--out-dir", str(out), "--seeds", seeds]
    result = example.main(parse_args(example.Args, argv, presets=example.PRESETS))
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert line["real_steps"] == [100, 200, 300] == result["real_steps"]
    assert {"steps", "mean", "ci95"} <= set(line["eval_returns"][0])
    assert len(line["eval_returns"][0]) == 3 and line["ms_per_action"] > 0
    n = len(parse_seeds(seeds))
    assert len(result["eval_returns"][-1]["per_seed"]) == n
    assert (out / "learning_curve.png").stat().st_size > 0
    assert json.loads((out / "results.json").read_text())["anchors"][0]["env"] == "Pendulum-v1"
    record = json.loads((out / "results.json").read_text())
    assert record["tables"][0]["columns"] == ["real env steps", "100", "200", "300"]
    assert record["tables"][-1]["topics"] == ["seeds"] and record["provenance"]["measured"]
    # The default TorchRL CSV logger: one per training seed, with the agent's losses and
    # returns next to the model fits' losses.
    for seed in (f"seed{k}" for k in range(n)):
        scalars = out / "logs" / seed / "scalars"
        for name in ("eval/return.csv", "sac/loss_actor.csv", "train_loss.csv"):
            assert (scalars / name).stat().st_size > 0, (seed, name)
