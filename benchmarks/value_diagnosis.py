"""Where the value-guided planner's return is won and lost: the world model's error on the
states the planner visits, and the critics' value against the return the episodes collected.

On one seed of ``examples/plan_with_value.py`` (its saved world model and agent, as
:func:`~tdm_mbrl.controllers.mbpo.load_seed_run` finds them) this plays real episodes from held-out starts
with the run's own planner (MPPI, its horizon and settings, the critics' terminal value and
the actor's candidates) and with the actor alone, all envs of a policy in lockstep. On each
policy's episodes it measures:

- ``model``: the world model's k-step open-loop error from 512 start points
  (:func:`tdm_mbrl.evaluate.horizon_errors`: real history, then the episode's true actions),
  normalized per dimension by the variances of the model's training data (1.0: as wrong as
  predicting the data mean);
- ``value``: ``V(x_t) = min_i Q_i(x_t, mu(x_t))``, what the planner adds at the end of every
  imagined sequence (the run's reduction of the critics), against the return the episode
  collected from ``x_t``: ``G_t = sum_{k<K} gamma^k r_{t+k} + gamma^K V(x_{t+K})``, ``K =
  --value-steps`` (default half an episode), for every ``t`` with ``t + K`` inside the episode. Its bias (mean of
  ``V - G`` over the mean of ``G``) and their correlation over every (episode, t).

The starts (``--eval-seeds``, default 60-69) are never training starts and are disjoint
from the run's reported evaluation starts (0-9) and from the value ablation's (50-59).

    python benchmarks/value_diagnosis.py --run-dir benchmarks/results/plan_with_value_halfcheetah_50k \
        --seed 0 --threads 1
    python benchmarks/value_diagnosis.py --preset quick --run-dir <a quick plan_with_value run>

Writes ``benchmarks/results/value_diagnosis/<env>_seed<k>.json`` (``--preset quick``:
``<out-dir>/<env>_seed<k>.json``) and its figure (``.png``): the normalized error against
the horizon, and ``V`` and ``G`` along the episodes. Last stdout line: JSON ``{"env", "seed",
"results", "figure", "policies": {name: {"return", "nmse", "value_bias", "value_corr"}},
"wall_s"}``.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import torch
from tensordict import TensorDictBase

from tdm_mbrl import TransformerWorldModel
from tdm_mbrl.args import parse_args
from tdm_mbrl.controllers import run_closed_loop
from tdm_mbrl.controllers.mbpo import SACAgent, SACSettings, agent_env, load_seed_run
from tdm_mbrl.controllers.optim import MPPISettings
from tdm_mbrl.controllers.policy import ObjectiveSettings
from tdm_mbrl.controllers.value import SACValue
from tdm_mbrl.envs import get_task
from tdm_mbrl.evaluate import horizon_errors
from tdm_mbrl.provenance import provenance
from tdm_mbrl.records import block, figure, json_safe, write_record
from tdm_mbrl.seeds import TRAIN_SEED_OFFSET, parse_seeds
from tdm_mbrl.stats import f1, g, mean_ci95, pm, seed_ranges


@dataclass
class Args:
    """The world model's error on the planner's states, and the value against the returns."""

    run_dir: str = "benchmarks/results/plan_with_value_halfcheetah_50k"
    """examples/plan_with_value.py's --out-dir: results/seed<k>.json and models/"""
    seed: int = 0
    """the training seed whose world model and agent are played"""
    eval_seeds: str = "60-69"
    """reset seeds of the episodes: never training starts (10,000+), and disjoint from the
    run's reported starts (0-9) and the value ablation's (50-59)"""
    horizons: str = "1,5,10,20"
    """the k of the reported k-step errors"""
    value_steps: int | None = None
    """K of the K-step return G_t the value is compared with (default: half an episode)"""
    episode_steps: int | None = None
    """steps per episode (default: the run's)"""
    threads: int = 1
    results: str = ""
    """the JSON to write (default: benchmarks/results/value_diagnosis/<env>_seed<k>.json)"""
    out_dir: str = "outputs/value_diagnosis"
    """where --preset quick writes"""
    quick: bool = False


def quick() -> Args:
    """A smoke run: two 10-step episodes per policy, short horizons."""
    return dataclasses.replace(
        Args(), eval_seeds="60-61", horizons="1,2", value_steps=3, episode_steps=10, quick=True
    )


PRESETS = {"quick": quick}


def stacked(episodes: list[TensorDictBase]) -> TensorDictBase:
    """The episodes as one ``[E, T]`` TensorDict, cut to the shortest."""
    t = min(ep.shape[0] for ep in episodes)
    return torch.stack([ep[:t] for ep in episodes])


def k_step_returns(reward: torch.Tensor, value: torch.Tensor, k: int, gamma: float) -> torch.Tensor:
    """``G_t = sum_{j<k} gamma^j r_{t+j} + gamma^k V(x_{t+k})`` for t = 0 .. T-k-1, from rewards
    ``(E, T)`` and values ``(E, T)`` of x_0 .. x_{T-1}: ``(E, T-k)``."""
    t = reward.shape[1]
    discount = gamma ** torch.arange(k, dtype=reward.dtype)  # (K,)
    windows = reward.unfold(1, k, 1)[:, : t - k]  # (E, T-K, K): r_t .. r_{t+K-1}
    return windows @ discount + gamma**k * value[:, k:]


def value_check(value: SACValue, td: TensorDictBase, k: int, gamma: float) -> dict[str, Any]:
    """V(x_t) against the K-step return G_t on one policy's episodes ``[E, T]``."""
    t = td.shape[1]
    if k >= t:
        raise ValueError(f"--value-steps {k} leaves no step in episodes of {t} steps")
    v = value(td["observation"].float())  # (E, T)
    ret = k_step_returns(td["next", "reward"].float().squeeze(-1), v, k, gamma)  # (E, T-K)
    v_t = v[:, : t - k]
    corr = torch.corrcoef(torch.stack([v_t.flatten(), ret.flatten()]))[0, 1]
    return {
        "value_mean": float(v_t.mean()),
        "return_mean": float(ret.mean()),
        "value_bias": float((v_t - ret).mean() / ret.mean().abs()),
        "value_corr": float(corr),
        "value_curve": v_t.mean(0).tolist(),  # mean over episodes, per t
        "return_curve": ret.mean(0).tolist(),
    }


def plot(result: dict[str, Any], horizons: list[int], path: Path) -> Path:
    """Left: the normalized k-step error on each policy's states. Right: V(x_t) and G_t,
    mean over the episodes, along the episode."""
    fig, (err, val) = plt.subplots(1, 2, figsize=(10, 4))
    for (name, p), color in zip(result["policies"].items(), ("tab:blue", "tab:gray"), strict=True):
        nmse = p["model"]["nmse_by_horizon"]
        err.plot(range(1, len(nmse) + 1), nmse, color=color, label=f"{name}'s states")
        val.plot(p["value_curve"], color=color, label=f"{name}: V(x_t)")
        val.plot(p["return_curve"], color=color, ls="--", label=f"{name}: K-step return G_t")
    err.axvline(result["setup"]["planner"]["horizon"], color="k", lw=0.8, ls=":",
                label="planning horizon")  # fmt: skip
    err.set(xlabel="k (steps open loop)", ylabel="normalized MSE", yscale="log")
    val.set(xlabel="t (step of the episode)", ylabel="value, return")
    for ax in (err, val):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"{result['env']}, training seed {result['seed']}: where the return is lost",
                 fontsize=10)  # fmt: skip
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def tables(result: dict[str, Any], horizons: list[int], drawn: Path) -> list[dict[str, Any]]:
    setup = result["setup"]
    seeds, k = setup["eval_seeds"], setup["value_steps"]
    rows = []
    for name, p in result["policies"].items():
        nmse = p["model"]["nmse_by_horizon"]
        rows.append([
            name, pm(p["return"], p["return_ci95"], f1), *(g(nmse[h - 1]) for h in horizons),
            f1(p["value_mean"]), f1(p["return_mean"]), f"{100 * p['value_bias']:+.1f} %",
            f"{p['value_corr']:.2f}",
        ])  # fmt: skip
    text = (
        f"{result['env']}, the world model and agent of training seed {result['seed']}, "
        f"{len(seeds)} held-out starts (reset seeds {seed_ranges(seeds)}, "
        f"{setup['episode_steps']} steps). The planner is the run's (MPPI, H="
        f"{setup['planner']['horizon']}, N={setup['planner']['num_samples']}, the value and "
        f"the prior). nMSE@k: the world model's k-step error on that policy's episodes, per "
        "dimension over the training data's variance (lower is better). V: the critics' "
        f"value of x_t; G: the {k}-step return collected from x_t plus gamma^{k} V; "
        "bias: mean (V - G) over mean G:"
    )
    columns = ["policy", "return", *(f"nMSE@{h}" for h in horizons), "V", "G", "bias",
               "corr(V, G)"]  # fmt: skip
    return [
        block(columns, rows, text=[text]),
        block(figures=[figure(drawn.name, "model error and value along the episodes", True)]),
        block(
            ["seeds", "used for"],
            [
                [
                    seed_ranges(seeds),
                    "the diagnosis's starts, disjoint from the run's and the ablation's",
                ]
            ],
            topics=["seeds"],
        ),
    ]


def main(args: Args) -> dict[str, Any]:
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    run = load_seed_run(Path(args.run_dir), args.seed)
    cfg = run["provenance"]["config"]  # plan_with_value's Args, as a tree
    task = get_task(run["env"])
    eval_seeds = parse_seeds(args.eval_seeds)
    if any(s >= TRAIN_SEED_OFFSET for s in eval_seeds):
        raise SystemExit(f"error: eval seeds must be held out (below {TRAIN_SEED_OFFSET})")
    horizons = [int(h) for h in args.horizons.split(",") if h.strip()]
    steps = args.episode_steps if args.episode_steps is not None else int(cfg["episode_steps"])
    planner_settings = dataclasses.replace(MPPISettings(**cfg["planner"]), seed=args.seed)
    objective = ObjectiveSettings(**cfg["objective"])
    gamma = objective.gamma if objective.gamma is not None else float(cfg["sac"]["gamma"])
    value_steps = args.value_steps if args.value_steps is not None else steps // 2
    model = TransformerWorldModel.load(run["paths"]["world_model"]).eval()
    agent = SACAgent.load(run["paths"]["agent"], task, SACSettings(**cfg["sac"]))
    value = SACValue(agent.loss, cfg["value_reduce"])
    policies = {
        "planner": agent.planner(
            planner_settings, agent_env(model, task), objective, value=cfg["value_reduce"]
        ),
        "actor": agent.actor,
    }
    setup = {
        "run_dir": args.run_dir,
        "seed": args.seed,
        "eval_seeds": eval_seeds,
        "episode_steps": steps,
        "planner": dataclasses.asdict(planner_settings),
        "objective": dataclasses.asdict(objective),
        "value_reduce": cfg["value_reduce"],
        "gamma": gamma,
        "value_steps": value_steps,
    }
    result: dict[str, Any] = {"env": task.env_id, "seed": args.seed, "setup": json_safe(setup)}
    result["policies"] = {}
    for name, policy in policies.items():
        res = run_closed_loop(
            task, policy, eval_seeds, max_steps=steps, progress=True, num_envs=len(eval_seeds)
        )
        td = stacked([res.episode(i) for i in range(len(eval_seeds))])  # [E, T]
        returns = [float(r) for r in res.returns]
        mean, half = mean_ci95(returns)
        model_err = horizon_errors(
            model, td, horizons, max_horizon=max(horizons), valid_horizon_steps=max(horizons)
        )
        result["policies"][name] = {
            "return": mean,
            "return_ci95": half,
            "returns": returns,
            "model": {k: model_err[k] for k in ("nmse_by_horizon", "mse_by_horizon")},
            **value_check(value, td, value_steps, gamma),
        }
        print(name, json.dumps(json_safe({"return": mean, "nmse": model_err["nmse_by_horizon"]})),
              flush=True)  # fmt: skip
    stem = f"{task.env_id.split('-')[0].lower()}_seed{args.seed}"
    if args.quick:
        path = Path(args.out_dir) / f"{stem}.json"
    else:
        path = Path(args.results or f"benchmarks/results/value_diagnosis/{stem}.json")
    drawn = plot(result, horizons, path.with_suffix(".png"))
    prov = provenance({"args": args, "run": cfg}, quick=args.quick)
    write_record(path, result, prov, tables(result, horizons, drawn))
    keep = ("return", "value_bias", "value_corr")
    return {
        "env": task.env_id,
        "seed": args.seed,
        "results": str(path),
        "figure": str(drawn),
        "policies": {
            n: {**{k: p[k] for k in keep}, "nmse": p["model"]["nmse_by_horizon"]}
            for n, p in result["policies"].items()
        },
        "wall_s": time.perf_counter() - t0,
    }


if __name__ == "__main__":
    print(json.dumps(json_safe(main(parse_args(Args, description=__doc__, presets=PRESETS)))))
