"""The MBPO-style agent's pieces, and a tiny-budget run of examples/mbpo.py in-process."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch
from tensordict import TensorDict

from tdm_mbrl.args import parse_args
from tdm_mbrl.controllers.mbpo import TRANSITION_KEYS, EpisodeAssembler, branch_rollouts, make_sac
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
    out = branch_rollouts(env, store, _Script(push), 6, 5, torch.Generator().manual_seed(0))
    assert out.batch_size == (6 * kept,)
    assert set(TRANSITION_KEYS) <= set(out.keys(include_nested=True))
    assert int(out["next", "done"].sum()) == (6 if push < 5 else 0)


def test_branch_rollouts_start_from_real_states_with_their_history():
    store = EpisodeStore.in_memory(3, 1)
    store.extend(rollout("Pendulum-v1", "random", "0-1", max_steps=30))
    env = ModelBasedEnv(PendulumDynamics(), "Pendulum-v1", context_length=4, batch_size=[16])
    actor, _, _ = make_sac("Pendulum-v1", hidden=16)
    out = branch_rollouts(env, store, actor, 16, 1, torch.Generator().manual_seed(1))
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
        for seed in (0, 1):
            assert example.world_model_configs(args, task, seed) == (
                model,
                TrainConfig(**TrainConfig.schedule(first), seed=seed, progress=False, batch_size=64),
                TrainConfig(**TrainConfig.schedule(refit), seed=seed, progress=False,
                            batch_size=64, fit_normalizer=False),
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
    model, _, _ = example.world_model_configs(args, hopper, 0)
    assert (model.obs_dim, model.reward, model.termination) == (hopper.obs_dim, True, True)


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
    # The default TorchRL CSV logger: one per training seed, with the agent's losses and
    # returns next to the model fits' losses.
    for seed in (f"seed{k}" for k in range(n)):
        scalars = out / "logs" / seed / "scalars"
        for name in ("eval/return.csv", "sac/loss_actor.csv", "train_loss.csv"):
            assert (scalars / name).stat().st_size > 0, (seed, name)
