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
    python examples/mbpo.py --quick                # smoke run, well under a minute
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
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import DoubleToFloat, GymEnv, TransformedEnv
from torchrl.envs.utils import ExplorationType
from torchrl.objectives import SoftUpdate
from tqdm.auto import tqdm

from tdm_mbrl import TrainConfig, TransformerWorldModel, WorldModelConfig, train_world_model
from tdm_mbrl.args import config_from, parse_args, parse_seeds
from tdm_mbrl.controllers import run_closed_loop
from tdm_mbrl.controllers.mbpo import (
    ANCHORS,
    EpisodeAssembler,
    action_timer,
    branch_rollouts,
    make_sac,
    transitions,
)
from tdm_mbrl.data import EpisodeStore, json_safe, write_json
from tdm_mbrl.envs import ModelBasedEnv, get_task
from tdm_mbrl.evaluate import mean_ci95
from tdm_mbrl.plots import plot_learning_curve

#: Real-env reset seeds of training seed s start here, far from any evaluation seed.
TRAIN_SEED_OFFSET = 10_000


@dataclass
class Args:
    env: str = "Pendulum-v1"
    """any Gymnasium id with Box action and observation spaces"""
    out_dir: str = "outputs/mbpo"
    """where results.json and learning_curve.png go"""
    seeds: str = "0-2"
    """training seeds (tune on >= 1000)"""
    eval_seeds: str = "0-49"
    """reset seeds of the evaluation episodes (never used in training)"""
    real_steps: int = 5000
    """real env steps per seed, random ones included"""
    init_random_steps: int = 400
    """random-action steps before the agent acts"""
    frames_per_batch: int = 50
    """real steps per collector batch (an update round)"""
    eval_every: int = 1000
    """real steps between evaluations"""
    context_length: int = 16
    """world model window in steps"""
    n_layer: int = 2
    """transformer layers"""
    n_head: int = 4
    """attention heads"""
    n_embd: int = 64
    """embedding width"""
    first_model_steps: int = 1000
    """optimizer steps of the first world-model fit"""
    model_steps: int = 200
    """optimizer steps of each later refit"""
    refit_every: int = 250
    """real steps between refits"""
    learned_reward: bool = False
    """score imagined steps with a learned reward head even where the task knows the reward"""
    branches: int = 1000
    """imagined rollouts per collector batch"""
    rollout_horizon: int = 5
    """steps per imagined rollout"""
    model_buffer: int = 100_000
    """imagined transitions kept"""
    real_ratio: float = 0.05
    """share of real transitions in each SAC batch"""
    utd: int = 5
    """SAC updates per real step"""
    batch_size: int = 256
    """SAC batch"""
    hidden: int = 128
    """actor and critic width"""
    lr: float = 1e-3
    """SAC learning rate"""
    gamma: float = 0.99
    """discount"""
    tau: float = 0.005
    """target critic update rate"""
    threads: int = 2
    """torch.set_num_threads"""
    quick: bool = False
    """smoke mode: tiny budgets"""


QUICK = dict(
    seeds="0-1",
    eval_seeds="0-3",
    real_steps=300,
    init_random_steps=100,
    eval_every=100,
    first_model_steps=20,
    model_steps=5,
    refit_every=100,
    branches=32,
    rollout_horizon=3,
    utd=1,
    batch_size=32,
    hidden=32,
    context_length=8,
    n_layer=1,
    n_embd=32,
)


def make_env(task, seed: int) -> TransformedEnv:
    env = TransformedEnv(GymEnv(task.env_id, **task.env_kwargs), DoubleToFloat())
    env.set_seed(seed)
    return env


def evaluate(task, actor, seeds: list[int]) -> list[float]:
    res = run_closed_loop(task, actor, seeds, progress=False, num_envs=len(seeds))
    return [float(r) for r in res.returns]


def train_seed(args: Args, task, seed: int, eval_seeds: list[int]) -> dict:
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    actor, _, loss = make_sac(task, hidden=args.hidden, gamma=args.gamma)
    optimizer = torch.optim.Adam(loss.parameters(), lr=args.lr)
    target = SoftUpdate(loss, tau=args.tau)
    learn_reward = args.learned_reward or not task.known_reward
    model = TransformerWorldModel(
        config_from(
            WorldModelConfig,
            args,
            obs_dim=task.obs_dim,
            action_dim=task.action_dim,
            reward=learn_reward,
            termination=not task.known_reward,
        )
    )
    model_env = ModelBasedEnv(
        model,
        task,
        batch_size=[args.branches],
        nonfinite="terminate",
        reward="model" if learn_reward else "task",
    )
    store = EpisodeStore.in_memory(task.obs_dim, task.action_dim, {"env_id": task.env_id})
    real_rb = ReplayBuffer(storage=LazyTensorStorage(args.real_steps))
    model_rb = ReplayBuffer(storage=LazyTensorStorage(args.model_buffer))
    assembler = EpisodeAssembler()
    collector = Collector(
        make_env(task, TRAIN_SEED_OFFSET + 1000 * seed),
        actor,
        frames_per_batch=args.frames_per_batch,
        total_frames=args.real_steps,
        init_random_frames=args.init_random_steps,
        exploration_type=ExplorationType.RANDOM,
        auto_register_policy_transforms=False,  # the actor is Markov: it needs no transforms
    )
    model_cfg = TrainConfig(
        **TrainConfig.schedule(args.first_model_steps), seed=seed, progress=False, batch_size=64
    )
    curve, steps, fitted, last_refit = [], 0, False, 0
    bar = tqdm(total=args.real_steps, desc=f"{task.env_id} seed {seed}", unit="step")
    for batch in collector:
        n = batch.numel()
        steps += n
        bar.update(n)
        real_rb.extend(transitions(batch))
        finished = assembler.add(batch)
        if finished.numel():
            store.extend(finished)
        if steps >= args.init_random_steps and store.num_episodes >= 1:
            if not fitted or steps - last_refit >= args.refit_every:
                cfg = model_cfg
                if fitted:  # later refits keep the normalizer and train for less
                    cfg = dataclasses.replace(
                        cfg, **TrainConfig.schedule(args.model_steps), fit_normalizer=False
                    )
                train_world_model(model, store, cfg, val_data=store)
                model.eval()
                fitted, last_refit = True, steps
            model_rb.extend(
                branch_rollouts(model_env, store, actor, args.branches, args.rollout_horizon, gen)
            )
            n_real = max(1, round(args.batch_size * args.real_ratio))
            for _ in range(args.utd * n):
                sample = torch.cat(
                    [real_rb.sample(n_real), model_rb.sample(args.batch_size - n_real)]
                )
                losses = loss(sample)
                total = losses["loss_actor"] + losses["loss_qvalue"] + losses["loss_alpha"]
                optimizer.zero_grad(set_to_none=True)
                total.backward()
                optimizer.step()
                target.step()
            collector.update_policy_weights_()
        if steps % args.eval_every == 0 or steps == args.real_steps:
            returns = evaluate(task, actor, eval_seeds)
            curve.append({"steps": steps, "mean": float(np.mean(returns)), "returns": returns})
            bar.set_postfix(eval=f"{curve[-1]['mean']:.1f}")
    bar.close()
    collector.shutdown()
    return {"seed": seed, "curve": curve, "ms_per_action": action_timer(actor, task)}


def main(args: Args) -> dict:
    if args.quick:
        args = dataclasses.replace(args, **QUICK)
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
    anchors = ANCHORS.get(task.env_id, [])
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
        "train_reset_seeds": f"from {TRAIN_SEED_OFFSET} + 1000 * seed on",
        "real_steps": points,
        "eval_returns": eval_returns,
        "ms_per_action": float(np.median([r["ms_per_action"] for r in runs])),
        "anchors": anchors,
        "threads": torch.get_num_threads(),
        "wall_s": time.perf_counter() - t0,
        "args": dataclasses.asdict(args),
        "runs": runs,
    }
    write_json(out / "results.json", result)
    summary = {k: result[k] for k in ("env", "real_steps", "ms_per_action", "wall_s")}
    summary["eval_returns"] = [{k: e[k] for k in ("steps", "mean", "ci95")} for e in eval_returns]
    print(json.dumps(json_safe(summary)))
    return result


if __name__ == "__main__":
    main(parse_args(Args, description=__doc__))
