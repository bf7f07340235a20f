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

It writes one record per training seed (``<out-dir>/results/seed<k>.json``, with the full
configuration and provenance), once every seed is done ``<out-dir>/summary.json`` (the record
of the seeds together: the table of planner and actor, mean and 95 % CI over the seeds, beside
an MBPO-style run of the same env where ``<out-dir>/../mbpo/`` holds one made like for like,
and the published returns; a finished seed is read back from its record, so the same command
reassembles it), the seed's trained world model and agent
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
from tqdm.auto import tqdm

from tdm_mbrl import TransformerWorldModel, train_world_model
from tdm_mbrl.args import parse_args
from tdm_mbrl.controllers.agent_tables import (
    like_for_like_mbpo,
    seed_cost_tables,
    value_planner_tables,
)
from tdm_mbrl.controllers.mbpo import (
    AgentLoopSettings,
    SACAgent,
    SACSettings,
    agent_env,
    branch_rollouts,
    evaluate_returns,
    published_anchors,
    transitions,
)
from tdm_mbrl.controllers.optim import MPPISettings
from tdm_mbrl.controllers.policy import ObjectiveSettings
from tdm_mbrl.envs import get_task
from tdm_mbrl.envs.real import rollout
from tdm_mbrl.envs.tasks import Task
from tdm_mbrl.plots import plot_learning_curve
from tdm_mbrl.provenance import config_tree, measured_files, provenance
from tdm_mbrl.records import json_safe, write_record
from tdm_mbrl.resume import LoopCheckpoint, ResumeError
from tdm_mbrl.seeds import parse_seeds, train_seed_start
from tdm_mbrl.stats import mean_ci95

CURVES = ("planner", "actor")


@dataclass
class Args(AgentLoopSettings):
    """MPPI with a learned terminal value and a policy prior, and the SAC agent they come from."""

    out_dir: str = "outputs/plan_with_value"
    """where results/ and learning_curve.png go"""
    episode_steps: int = 200
    """steps per real episode, training and evaluation (at most the env's time limit)"""
    # Budgets of its own (the flags' help is AgentLoopSettings'): an update round per episode.
    eval_seeds: str = "0-9"
    real_steps: int = 2000
    eval_every: int = 400
    refit_every: int = 400
    branches: int = 400
    value_reduce: str = "min"
    """the critics' reduction in the value: min or mean"""
    planner: MPPISettings = field(
        default_factory=lambda: MPPISettings(horizon=5, num_samples=128, temperature=1.0)
    )
    """the planner (its seed: the training seed)"""
    objective: ObjectiveSettings = field(default_factory=lambda: ObjectiveSettings(prior_samples=8))
    """the planner's discount (default: the agent's) and policy-prior candidates"""
    sac: SACSettings = field(default_factory=lambda: SACSettings(utd=2))


def quick() -> Args:
    """The smoke run: tiny budgets."""
    base = Args()
    return base.smoke(
        10, 3, eval_seeds="0-1", real_steps=60, init_random_steps=20, episode_steps=20,
        eval_every=40, refit_every=40, branches=16, rollout_horizon=2,
        planner=dataclasses.replace(base.planner, horizon=3, num_samples=16),
        objective=dataclasses.replace(base.objective, prior_samples=2),
    )  # fmt: skip


PRESETS = {"quick": quick}


#: The parts of the loop's time that ``cost_s`` splits it into (seconds, summed over the run).
COST_PARTS = ("random", "planner", "refit", "branches", "sac", "eval_planner", "eval_actor",
              "checkpoint")  # fmt: skip


#: The settings a seed's checkpoint may differ in (set to these values before comparing):
#: none changes the loop's results, and the step budget may grow.
RESUME_IGNORES = {"seeds": "", "threads": 0, "out_dir": "", "checkpoint_every": 0, "real_steps": 0}


def train_seed(args: Args, task: Task, seed: int, eval_seeds: list[int]) -> dict:
    p = args.parts(task, seed)
    agent, model, first_fit, refit, store, real_rb, model_rb, gen = p
    actor = agent.actor
    # Branches for the agent: a non-finite prediction cuts its branch (nothing is stored).
    branch_env = agent_env(model, task, batch_size=[args.branches], nonfinite="truncate")
    planner = agent.planner(  # MPPI + the critics' value + the actor's sequences
        dataclasses.replace(args.planner, seed=seed),
        agent_env(model, task),
        args.objective,
        value=args.value_reduce,
    )
    # Everything the loop changes as it goes: a checkpoint holds it all.
    parts = p.state() | {"planner": planner}
    loop = {
        "steps": 0,
        "last_refit": 0,
        "next_eval": args.init_random_steps,
        "next_checkpoint": args.checkpoint_every,
        "next_reset": train_seed_start(seed),  # this training seed's own reset seeds, in order
        "curve": [],
        "cut_branches": 0,
        "cost_s": dict.fromkeys(COST_PARTS, 0.0),
        "checkpoints": [],
        "resumed_at": [],
    }
    ckpt = LoopCheckpoint.for_seed(args.out_dir, seed, args, RESUME_IGNORES)
    loop = ckpt.resume(parts, loop, args.real_steps)
    cost = loop["cost_s"]

    def timed(part: str, fn, *a, **kw):
        t0 = time.perf_counter()
        out = fn(*a, **kw)
        cost[part] += time.perf_counter() - t0
        return out

    def play(policy) -> int:
        episode = rollout(task, policy, [loop["next_reset"]], max_steps=args.episode_steps)
        loop["next_reset"] += 1
        store.extend(episode)
        real_rb.extend(transitions(episode))
        return int(episode.batch_size[0])

    def learn(n: int) -> None:
        """Refit on schedule, branch from real states, update the agent."""
        if loop["last_refit"] == 0 or loop["steps"] - loop["last_refit"] >= args.refit_every:
            cfg = first_fit if loop["last_refit"] == 0 else refit  # refits keep the normalizer
            timed("refit", train_world_model, model, store, cfg, val_data=store)
            model.eval()
            loop["last_refit"] = loop["steps"]
        branches = timed("branches", branch_rollouts, branch_env, store, actor, args.branches,
                         args.rollout_horizon, gen)  # fmt: skip
        model_rb.extend(branches.transitions)
        loop["cut_branches"] += branches.cut
        timed("sac", agent.update, real_rb, model_rb, n)

    def evaluate() -> None:
        point = {"steps": loop["steps"]}
        for name, policy in zip(CURVES, (planner, actor), strict=True):
            returns = timed(
                f"eval_{name}", evaluate_returns, task, policy, eval_seeds, args.episode_steps
            )
            point[name] = {"mean": float(np.mean(returns)), "returns": returns}
        point["cut_branches"] = loop["cut_branches"]
        loop["curve"].append(point)
        loop["next_eval"] = loop["steps"] + args.eval_every
        bar.set_postfix(planner=f"{point['planner']['mean']:.1f}")

    def checkpoint() -> None:
        written = timed("checkpoint", ckpt.save, parts, loop)  # draws no random numbers
        loop["checkpoints"].append({"steps": loop["steps"], **written})
        loop["next_checkpoint"] = loop["steps"] + args.checkpoint_every

    bar = tqdm(total=args.real_steps, initial=loop["steps"], desc=f"{task.env_id} seed {seed}",
               unit="step")  # fmt: skip
    while loop["steps"] < args.real_steps:
        random_phase = loop["steps"] < args.init_random_steps
        n = timed("random" if random_phase else "planner", play,
                  "random" if random_phase else planner)  # fmt: skip
        loop["steps"] += n
        bar.update(n)
        evaluated = False
        if loop["steps"] >= args.init_random_steps:
            learn(n)
            if loop["steps"] >= loop["next_eval"] or loop["steps"] >= args.real_steps:
                evaluate()
                evaluated = True
        # Between episodes, after an evaluation (and every checkpoint_every real steps if
        # set): the loop's whole state, so that the same command continues from here.
        every = args.checkpoint_every and loop["steps"] >= loop["next_checkpoint"]
        if evaluated or every:
            checkpoint()
    bar.close()
    return {
        "seed": seed,
        "curve": loop["curve"],
        "planner_settings": planner.settings(),
        "real_steps": loop["steps"],
        "cost_s": cost,
        "cut_branches": loop["cut_branches"],
        "checkpoints": loop["checkpoints"],
        "resumed_at": loop["resumed_at"],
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
    key = config_tree(
        dataclasses.replace(args, seeds="", threads=0, out_dir="", checkpoint_every=0)
    )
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
        run = train_seed(args, task, s, eval_seeds)
        run |= {
            "env": task.env_id,
            "eval_seeds": args.eval_seeds,
            "train_reset_seeds": f"from {train_seed_start(s)} on",
            # The loop's own time over every process that ran it (cost_s), kills excluded.
            "wall_s": sum(run["cost_s"].values()),
            "provenance": prov | {"measured": measured_files()},  # what it imported, all
            "key": key,
        }
        metrics = {k: v for k, v in run.items() if k != "provenance"}
        write_record(path, metrics, run["provenance"], seed_cost_tables(run))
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
    anchors = published_anchors(task.env_id, episode_steps=args.episode_steps)
    plot_learning_curve(curves, out / "learning_curve.png", anchors=anchors, env_id=task.env_id)
    summary = {
        "env": task.env_id,
        "seeds": seeds,
        "results": str(out / "results"),
        "eval_returns": summary_curves,
        "wall_s": time.perf_counter() - t0,
    }
    # The seeds together, once all are done: the record a rerun of this command reassembles.
    tables = value_planner_tables(runs, like_for_like_mbpo(out, runs[0]), anchors, out)
    parts = [f"results/seed{r['seed']}.json" for r in runs]
    write_record(
        out / "summary.json", summary, prov | {"measured": measured_files()}, tables, parts
    )
    print(json.dumps(json_safe(summary)))
    return {"summary": summary, "runs": runs}


if __name__ == "__main__":
    try:
        main(parse_args(Args, description=__doc__, presets=PRESETS))
    except ResumeError as e:  # one line, nothing touched
        raise SystemExit(f"error: {e}") from None
