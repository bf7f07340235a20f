"""MBPO-style: a TorchRL SAC agent learns inside a transformer world model.

For each training seed:

1. a TorchRL ``Collector`` steps the real ``GymEnv`` (random actions first, then the agent);
   its steps go to a ``ReplayBuffer`` of real transitions and, as whole episodes, to the
   ``EpisodeStore`` the world model trains on;
2. ``train_world_model`` (``WorldModelLoss``) refits the ``TransformerWorldModel`` on a
   schedule;
3. short imagined rollouts in a batched ``ModelBasedEnv``, branched from real states with
   their real history, fill a replay buffer of model transitions;
4. TorchRL's ``SACLoss`` trains the actor and critics on model transitions mixed with a few
   real ones;
5. every ``eval_every`` real steps the deterministic actor runs on the real env from reset
   seeds that training never uses.

It writes ``results.json`` and ``learning_curve.png`` (mean and 95 % CI over the seeds, with
published anchors) and prints one line of JSON last.

    python examples/mbpo.py --env Pendulum-v1      # defaults: 3 seeds, 5000 real steps each
    python examples/mbpo.py --preset quick         # smoke run, well under a minute

The world model's settings are the library's: ``--model.*`` (WorldModelConfig; its dimensions,
and a reward and termination head where the task has no known reward, come from the env),
``--first-fit.*`` and ``--refit.*`` (TrainConfig of the first fit and of each refit; their
``seed`` is the training seed). The agent's own are ``--sac.*``.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torchrl.collectors import Collector
from torchrl.envs import DoubleToFloat, GymEnv, TransformedEnv
from torchrl.envs.utils import ExplorationType
from torchrl.record.loggers import get_logger
from tqdm.auto import tqdm

from tdm_mbrl import train_world_model
from tdm_mbrl.args import parse_args
from tdm_mbrl.controllers.agent_tables import mbpo_tables
from tdm_mbrl.controllers.mbpo import (
    AgentLoopSettings,
    EpisodeAssembler,
    action_timer,
    agent_env,
    agent_model_config,
    branch_rollouts,
    evaluate_returns,
    published_anchors,
    transitions,
)
from tdm_mbrl.envs import get_task
from tdm_mbrl.plots import plot_learning_curve
from tdm_mbrl.provenance import measured_files, provenance
from tdm_mbrl.records import json_safe, write_record
from tdm_mbrl.resume import LoopCheckpoint, ResumeError, rng_state, set_rng_state
from tdm_mbrl.seeds import TRAIN_SEED_OFFSET, TRAIN_SEED_STRIDE, parse_seeds, train_seed_start
from tdm_mbrl.stats import mean_ci95


@dataclass
class Args(AgentLoopSettings):
    """A TorchRL SAC agent that learns inside a transformer world model (MBPO-style)."""

    out_dir: str = "outputs/mbpo"
    """where results.json and learning_curve.png go"""
    frames_per_batch: int = 50
    """real steps per collector batch (an update round)"""
    logger: str = "csv"
    """a TorchRL logger per training seed under <out-dir>/logs: csv, tensorboard, wandb,
    mlflow or '' for none; it gets the model fits' losses, the SAC losses and the returns"""


def quick() -> Args:
    """The smoke run: tiny budgets."""
    return Args().smoke(
        20, 5, eval_seeds="0", real_steps=300, init_random_steps=100, eval_every=100,
        refit_every=100, branches=32, rollout_horizon=3,
    )  # fmt: skip


PRESETS = {"quick": quick}


def make_env(task, seed: int) -> TransformedEnv:
    env = TransformedEnv(GymEnv(task.env_id, **task.env_kwargs), DoubleToFloat())
    env.set_seed(seed)
    return env


def gym_rng(env: TransformedEnv) -> str:
    """The state of the gym env's own random stream (what its resets draw from), as JSON."""
    return json.dumps(env.base_env._env.unwrapped.np_random.bit_generator.state)


#: The settings a seed's checkpoint may differ in (set to these values before comparing):
#: none changes the loop's results, and the step budget may grow.
RESUME_IGNORES = {
    "seeds": "",
    "threads": 0,
    "out_dir": "",
    "checkpoint_every": 0,
    "real_steps": 0,
    "logger": "",
}


def train_seed(args: Args, task, seed: int, eval_seeds: list[int]) -> dict:
    # One TorchRL logger per training seed, made before seeding so that it changes no draw.
    logger = None
    if args.logger:
        log_dir = str(Path(args.out_dir) / "logs")
        logger = get_logger(args.logger, logger_name=log_dir, experiment_name=f"seed{seed}")
    p = args.parts(task, seed)
    agent, model, first_fit, refit, store, real_rb, model_rb, gen = p
    actor = agent.actor
    # A non-finite prediction cuts its branch (nothing is stored).
    model_env = agent_env(model, task, batch_size=[args.branches], nonfinite="truncate")
    assembler = EpisodeAssembler()
    parts = p.state()
    loop = {"steps": 0, "fitted": False, "last_refit": 0, "curve": [], "cut_branches": 0,
            "next_checkpoint": args.checkpoint_every, "checkpoints": [], "resumed_at": []}  # fmt: skip
    ckpt = LoopCheckpoint.for_seed(args.out_dir, seed, args, RESUME_IGNORES)
    env = make_env(task, train_seed_start(seed))
    loop = ckpt.resume(parts, loop, args.real_steps)
    if loop["resumed_at"]:
        # A checkpoint is taken between episodes, once the collector has reset its env for
        # the next one; a fresh env replays the resets of the episodes played so far (the
        # collector makes the last one), so the next episode starts where it would have.
        for _ in range(store.num_episodes):
            env.reset()
    rng = rng_state()  # what the collector's construction might draw must change nothing
    collector = Collector(
        env,
        actor,
        frames_per_batch=args.frames_per_batch,
        total_frames=args.real_steps,
        init_random_frames=args.init_random_steps,
        exploration_type=ExplorationType.RANDOM,
        auto_register_policy_transforms=False,  # the actor is Markov: it needs no transforms
    )
    if loop["resumed_at"]:
        collector.load_state_dict(loop["collector"])  # frames so far, trajectory ids
        if gym_rng(env) != loop["gym_rng"]:
            raise ResumeError(
                f"cannot resume from {ckpt.path}: {task.env_id} draws random numbers outside "
                "its resets, so its episodes cannot be replayed exactly; start the seed over"
            )
    set_rng_state(rng)

    def checkpoint() -> None:
        loop.update(collector=collector.state_dict(), gym_rng=gym_rng(env))
        loop["checkpoints"].append({"steps": loop["steps"], **ckpt.save(parts, loop)})
        loop["next_checkpoint"] = loop["steps"] + args.checkpoint_every

    bar = tqdm(total=args.real_steps, initial=loop["steps"], desc=f"{task.env_id} seed {seed}",
               unit="step")  # fmt: skip
    due = False  # a checkpoint waits for the end of an episode
    for batch in collector:
        n = batch.numel()
        loop["steps"] += n
        steps = loop["steps"]
        bar.update(n)
        real_rb.extend(transitions(batch))
        finished = assembler.add(batch)
        if finished.numel():
            store.extend(finished)
        if steps >= args.init_random_steps and store.num_episodes >= 1:
            if not loop["fitted"] or steps - loop["last_refit"] >= args.refit_every:
                cfg = refit if loop["fitted"] else first_fit  # later refits keep the normalizer
                train_world_model(model, store, cfg, val_data=store, logger=logger)
                model.eval()
                loop["fitted"], loop["last_refit"] = True, steps
            branches = branch_rollouts(
                model_env, store, actor, args.branches, args.rollout_horizon, gen
            )
            model_rb.extend(branches.transitions)
            loop["cut_branches"] += branches.cut
            losses = agent.update(real_rb, model_rb, n)
            if logger is not None:
                for key, value in losses.items():
                    logger.log_scalar(f"sac/{key}", value, step=steps)
                logger.log_scalar("model/cut_branches", loop["cut_branches"], step=steps)
            collector.update_policy_weights_()
        if steps % args.eval_every == 0 or steps == args.real_steps:
            returns = evaluate_returns(task, actor, eval_seeds)
            loop["curve"].append({"steps": steps, "mean": float(np.mean(returns)),
                                  "returns": returns, "cut_branches": loop["cut_branches"]})  # fmt: skip
            if logger is not None:
                logger.log_scalar("eval/return", loop["curve"][-1]["mean"], step=steps)
            bar.set_postfix(eval=f"{loop['curve'][-1]['mean']:.1f}")
            due = True
        due = due or bool(args.checkpoint_every and steps >= loop["next_checkpoint"])
        if due and assembler.pending_steps == 0:
            checkpoint()
            due = False
    bar.close()
    collector.shutdown()
    return {
        "seed": seed,
        "curve": loop["curve"],
        "cut_branches": loop["cut_branches"],
        "checkpoints": loop["checkpoints"],
        "resumed_at": loop["resumed_at"],
        "ms_per_action": action_timer(actor, task),
    }


def main(args: Args) -> dict:
    torch.set_num_threads(args.threads)
    task = get_task(args.env)
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    eval_seeds, seeds = parse_seeds(args.eval_seeds), parse_seeds(args.seeds)
    t0 = time.perf_counter()
    runs = [train_seed(args, task, s, eval_seeds) for s in seeds]
    points = [p["steps"] for p in runs[0]["curve"]]
    eval_returns = []
    for i, at in enumerate(points):
        per_seed = [r["curve"][i]["mean"] for r in runs]
        mean, half = mean_ci95(per_seed)
        eval_returns.append({"steps": at, "mean": mean, "ci95": half, "per_seed": per_seed})
    # Evaluation episodes run to the env's time limit.
    anchors = published_anchors(task.env_id, episode_steps=task.max_episode_steps)
    plot_learning_curve(
        {
            "MBPO-style SAC in the transformer world model": {
                "steps": points,
                "mean": [e["mean"] for e in eval_returns],
                "ci95": [e["ci95"] for e in eval_returns],
                "per_seed": [e["per_seed"] for e in eval_returns],
            }
        },
        out / "learning_curve.png",
        anchors=anchors,
        env_id=task.env_id,
    )
    result = {
        "env": task.env_id,
        "seeds": seeds,
        "eval_seeds": args.eval_seeds,
        "train_reset_seeds": f"from {TRAIN_SEED_OFFSET} + {TRAIN_SEED_STRIDE} * seed on",
        "real_steps": points,
        "eval_returns": eval_returns,
        "ms_per_action": float(np.median([r["ms_per_action"] for r in runs])),
        "anchors": anchors,
        "threads": torch.get_num_threads(),
        "wall_s": time.perf_counter() - t0,
        "args": dataclasses.asdict(args),
        "runs": runs,
    }
    model = agent_model_config(args.model, task)
    tables = mbpo_tables(result, learned_reward=model.reward)
    prov = provenance({"args": args}, quick=args.quick)
    result = write_record(
        out / "results.json", result, prov | {"measured": measured_files()}, tables
    )
    summary = {k: result[k] for k in ("env", "real_steps", "ms_per_action", "wall_s")}
    summary["eval_returns"] = [{k: e[k] for k in ("steps", "mean", "ci95")} for e in eval_returns]
    print(json.dumps(json_safe(summary)))
    return result


if __name__ == "__main__":
    try:
        main(parse_args(Args, description=__doc__, presets=PRESETS))
    except ResumeError as e:  # one line, nothing touched
        raise SystemExit(f"error: {e}") from None
