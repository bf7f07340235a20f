"""Planning with a learned value: MPPI acts, a TorchRL SAC agent learns, each helps the other.

TD-MPC and LOOP plan a short horizon through a model and end every candidate with a learned
value; the policy that value belongs to proposes candidates of its own. Here, for each
training seed:

1. random episodes from the training seed's own reset seeds fill an ``EpisodeStore`` and a
   replay buffer of real transitions; ``train_world_model`` fits the transformer world model
   on them, then refits it every ``refit_every`` real steps;
2. the acting policy is the planner: MPPI through the world model maximizing
   ``sum_k gamma^k r_k + gamma^H V(x_H)``, with ``V`` the SAC critics at the actor's action
   (:class:`~tdm_mbrl.controllers.value.SACValue`) and the actor's own sequences among the
   candidates (:class:`~tdm_mbrl.controllers.value.ActorPrior`);
3. after every real planner episode, the SAC agent learns off-policy from its transitions
   mixed with imagined branches from real states (``branch_rollouts``), as in
   ``examples/mbpo.py``; the planner's value and prior follow it;
4. every ``eval_every`` real steps both the planner and the actor alone play episodes from
   reset seeds that training never uses.

It writes one JSON per training seed (``<out-dir>/results/seed<k>.json``, with the full
configuration and provenance), the seed's trained world model and agent
(``<out-dir>/models/seed<k>.pt``, the project's checkpoint format, and
``<out-dir>/models/seed<k>_agent.pt``, :meth:`~tdm_mbrl.controllers.mbpo.SACAgent.save`; their
paths, relative to the out-dir, are the JSON's ``"models"``; ``benchmarks/value_ablation.py``
plays them) and ``<out-dir>/learning_curve.png`` (planner and actor, mean and 95 % CI over the
seeds), and prints one line of JSON last.

    python examples/plan_with_value.py --env Pendulum-v1    # defaults: 3 seeds
    python examples/plan_with_value.py --preset quick       # smoke run

The settings are the library's: ``--planner.*`` (MPPISettings), ``--objective.*``
(ObjectiveSettings: the discount and the prior's candidates), ``--model.*``
(WorldModelConfig), ``--first-fit.*`` and ``--refit.*`` (TrainConfig). The agent's own are
``--sac.*``.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import tyro
from torchrl.data import LazyTensorStorage, ReplayBuffer
from tqdm.auto import tqdm

from tdm_mbrl import TrainConfig, TransformerWorldModel, WorldModelConfig, train_world_model
from tdm_mbrl.args import parse_args
from tdm_mbrl.controllers.mbpo import (
    ANCHORS,
    SACAgent,
    SACSettings,
    agent_env,
    agent_model_config,
    branch_rollouts,
    evaluate_returns,
    transitions,
)
from tdm_mbrl.controllers.optim import MPPISettings
from tdm_mbrl.controllers.policy import ObjectiveSettings
from tdm_mbrl.data import EpisodeStore, json_safe, write_json
from tdm_mbrl.envs import get_task
from tdm_mbrl.envs.real import rollout
from tdm_mbrl.envs.tasks import Task
from tdm_mbrl.evaluate import mean_ci95
from tdm_mbrl.plots import plot_learning_curve
from tdm_mbrl.provenance import config_tree, provenance
from tdm_mbrl.seeds import parse_seeds, train_seed_start

CURVES = ("planner", "actor")


@dataclass
class Args:
    """MPPI with a learned terminal value and a policy prior, and the SAC agent they come from."""

    env: str = "Pendulum-v1"
    """a Gymnasium id with Box action and observation spaces (a SAC agent needs them)"""
    out_dir: str = "outputs/plan_with_value"
    """where results/ and learning_curve.png go"""
    seeds: str = "0-2"
    """training seeds (tune on >= 1000)"""
    eval_seeds: str = "0-9"
    """reset seeds of the evaluation episodes (never used in training)"""
    real_steps: int = 2000
    """real env steps per seed, random ones included"""
    init_random_steps: int = 400
    """random-action steps before the planner acts"""
    episode_steps: int = 200
    """steps per real episode, training and evaluation (at most the env's time limit)"""
    eval_every: int = 400
    """real steps between evaluations"""
    refit_every: int = 400
    """real steps between refits"""
    branches: int = 400
    """imagined rollouts after each real episode"""
    rollout_horizon: int = 5
    """steps per imagined rollout"""
    model_buffer: int = 100_000
    """imagined transitions kept"""
    value_reduce: str = "min"
    """the critics' reduction in the value: min or mean"""
    threads: int = 2
    """torch.set_num_threads"""
    quick: tyro.conf.Suppress[bool] = False
    """a smoke run (set by --preset quick)"""
    planner: MPPISettings = field(
        default_factory=lambda: MPPISettings(horizon=5, num_samples=128, temperature=1.0)
    )
    """the planner (its seed: the training seed)"""
    objective: ObjectiveSettings = field(
        default_factory=lambda: ObjectiveSettings(gamma=0.99, prior_samples=8)
    )
    """the planner's discount and policy-prior candidates"""
    model: WorldModelConfig = field(
        default_factory=lambda: WorldModelConfig(
            obs_dim=3, action_dim=1, context_length=16, n_layer=2, n_embd=64
        )
    )
    """the transformer world model (its dimensions come from --env)"""
    first_fit: TrainConfig = field(
        default_factory=lambda: TrainConfig(**TrainConfig.schedule(1000), progress=False)
    )
    """the world model's first fit (seed: the training seed)"""
    refit: TrainConfig = field(
        default_factory=lambda: TrainConfig(
            **TrainConfig.schedule(200), progress=False, fit_normalizer=False
        )
    )
    """each later refit, which keeps the normalizer (seed: the training seed)"""
    sac: SACSettings = field(default_factory=lambda: SACSettings(utd=2))
    """the agent"""


def quick() -> Args:
    """The smoke run: tiny budgets."""
    base = Args()
    return dataclasses.replace(
        base,
        seeds="0-1",
        eval_seeds="0-1",
        real_steps=60,
        init_random_steps=20,
        episode_steps=20,
        eval_every=40,
        refit_every=40,
        branches=16,
        rollout_horizon=2,
        quick=True,
        planner=dataclasses.replace(base.planner, horizon=3, num_samples=16),
        objective=dataclasses.replace(base.objective, prior_samples=2),
        model=dataclasses.replace(base.model, context_length=8, n_layer=1, n_embd=32),
        first_fit=dataclasses.replace(base.first_fit, **TrainConfig.schedule(10)),
        refit=dataclasses.replace(base.refit, **TrainConfig.schedule(3)),
        sac=dataclasses.replace(base.sac, hidden=32, batch_size=32, utd=1),
    )


PRESETS = {"quick": quick}


def train_seed(args: Args, task: Task, seed: int, eval_seeds: list[int]) -> dict:
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    agent = SACAgent(task, args.sac)
    actor = agent.actor
    model_config = agent_model_config(args.model, task)
    first_fit, refit = (dataclasses.replace(c, seed=seed) for c in (args.first_fit, args.refit))
    model = TransformerWorldModel(model_config)
    # Branches for the agent: non-finite predictions end a branch instead of poisoning targets.
    branch_env = agent_env(model, task, batch_size=[args.branches], nonfinite="terminate")
    planner = agent.planner(  # MPPI + the critics' value + the actor's sequences
        dataclasses.replace(args.planner, seed=seed),
        agent_env(model, task),
        args.objective,
        value=args.value_reduce,
    )
    store = EpisodeStore.in_memory(task.obs_dim, task.action_dim, {"env_id": task.env_id})
    real_rb = ReplayBuffer(storage=LazyTensorStorage(args.real_steps))
    model_rb = ReplayBuffer(storage=LazyTensorStorage(args.model_buffer))
    next_reset = train_seed_start(seed)  # this training seed's own reset seeds, in order

    def play(policy) -> int:
        nonlocal next_reset
        episode = rollout(task, policy, [next_reset], max_steps=args.episode_steps)
        next_reset += 1
        store.extend(episode)
        real_rb.extend(transitions(episode))
        return int(episode.batch_size[0])

    curve: list[dict] = []
    steps, last_refit, next_eval = 0, 0, args.init_random_steps
    bar = tqdm(total=args.real_steps, desc=f"{task.env_id} seed {seed}", unit="step")
    while steps < args.real_steps:
        random_phase = steps < args.init_random_steps
        n = play("random" if random_phase else planner)
        steps += n
        bar.update(n)
        if steps < args.init_random_steps:
            continue
        if last_refit == 0 or steps - last_refit >= args.refit_every:
            cfg = first_fit if last_refit == 0 else refit  # later refits keep the normalizer
            train_world_model(model, store, cfg, val_data=store)
            model.eval()
            last_refit = steps
        model_rb.extend(
            branch_rollouts(branch_env, store, actor, args.branches, args.rollout_horizon, gen)
        )
        agent.update(real_rb, model_rb, n)
        if steps >= next_eval or steps >= args.real_steps:
            point = {"steps": steps}
            for name, policy in zip(CURVES, (planner, actor), strict=True):
                returns = evaluate_returns(task, policy, eval_seeds, args.episode_steps)
                point[name] = {"mean": float(np.mean(returns)), "returns": returns}
            curve.append(point)
            next_eval = steps + args.eval_every
            bar.set_postfix(planner=f"{point['planner']['mean']:.1f}")
    bar.close()
    return {
        "seed": seed,
        "curve": curve,
        "planner_settings": planner.settings(),
        "models": save_models(args, model, agent, seed),
    }


def model_paths(seed: int) -> dict[str, str]:
    """Where training seed ``seed``'s trained world model and agent are saved, relative to
    the out-dir (so the folder can move): ``models/seed<k>.pt`` (the world model's checkpoint)
    and ``models/seed<k>_agent.pt`` (:meth:`SACAgent.save`)."""
    return {"world_model": f"models/seed{seed}.pt", "agent": f"models/seed{seed}_agent.pt"}


def save_models(args: Args, model: TransformerWorldModel, agent: SACAgent, seed: int) -> dict:
    """Save the seed's trained world model (:meth:`~tdm_mbrl.dynamics.DynamicsModel.save`,
    the project's checkpoint format) and agent (:meth:`SACAgent.save`) under the out-dir,
    each atomically; returns :func:`model_paths`. Saving draws no random numbers."""
    paths = model_paths(seed)
    extra = {"env_id": agent.task.env_id, "seed": seed, "real_steps": args.real_steps}
    model.save(Path(args.out_dir) / paths["world_model"], **extra)
    agent.save(Path(args.out_dir) / paths["agent"], **extra)
    return paths


def main(args: Args) -> dict:
    torch.set_num_threads(args.threads)
    task = get_task(args.env)
    out = Path(args.out_dir)
    (out / "results").mkdir(parents=True, exist_ok=True)
    eval_seeds, seeds = parse_seeds(args.eval_seeds), parse_seeds(args.seeds)
    t0 = time.perf_counter()
    prov = provenance(args, quick=args.quick)  # the machine's speed, measured once
    # A seed's result is reused when it was made with these settings (any --seeds): seeds
    # can run as separate one-thread processes, then one call over all of them draws the curve.
    key = config_tree(dataclasses.replace(args, seeds="", threads=0, out_dir=""))
    runs = []
    for s in seeds:
        path = out / "results" / f"seed{s}.json"
        if path.exists():
            done = json.loads(path.read_text())
            # Reused only with its saved world model and agent (older runs saved none).
            saved = all((out / f).is_file() for f in done.get("models", {}).values())
            if done.get("key") == json_safe(key) and done.get("models") and saved:
                print(f"seed {s}: from {path}", flush=True)
                runs.append(done)
                continue
        t_seed = time.perf_counter()
        run = train_seed(args, task, s, eval_seeds)
        run |= {
            "env": task.env_id,
            "eval_seeds": args.eval_seeds,
            "train_reset_seeds": f"from {train_seed_start(s)} on",
            "wall_s": time.perf_counter() - t_seed,
            "provenance": prov,
            "key": key,
        }
        write_json(path, run)
        runs.append(run)
    # Evaluation points are the same for every seed: episodes have fixed lengths here unless
    # an env terminates, so points are matched by index.
    n_points = min(len(r["curve"]) for r in runs)
    points = [runs[0]["curve"][i]["steps"] for i in range(n_points)]
    curves, summary_curves = {}, {}
    for name in CURVES:
        per_point = [[r["curve"][i][name]["mean"] for r in runs] for i in range(n_points)]
        stats = [mean_ci95(v) for v in per_point]
        curves[f"{name} ({'MPPI + value + prior' if name == 'planner' else 'SAC alone'})"] = {
            "steps": points,
            "mean": [m for m, _ in stats],
            "ci95": [h for _, h in stats],
            "per_seed": per_point,
        }
        summary_curves[name] = [
            {"steps": at, "mean": m, "ci95": h} for at, (m, h) in zip(points, stats, strict=True)
        ]
    anchors = ANCHORS.get(task.env_id, [])
    plot_learning_curve(curves, out / "learning_curve.png", anchors=anchors, env_id=task.env_id)
    summary = {
        "env": task.env_id,
        "seeds": seeds,
        "results": str(out / "results"),
        "eval_returns": summary_curves,
        "wall_s": time.perf_counter() - t0,
    }
    print(json.dumps(json_safe(summary)))
    return {"summary": summary, "runs": runs}


if __name__ == "__main__":
    main(parse_args(Args, description=__doc__, presets=PRESETS))
