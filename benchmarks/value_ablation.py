"""What the value buys: MPPI through a trained world model, with and without SAC's terminal
value and the actor's policy prior, at several planning horizons.

``examples/plan_with_value.py`` trains, per training seed, a transformer world model and a SAC
agent while MPPI acts with ``sum_k gamma^k r_k + gamma^H V(x_H)`` (``V``: the critics) and the
actor's sequences among its candidates, and saves both at the end of the seed
(``<run-dir>/models/seed<k>.pt`` and ``seed<k>_agent.pt``). This loads one seed's pair and
plays real Pendulum-v1 episodes (all envs in lockstep, ``run_closed_loop(...,
num_envs=len(eval_seeds))``) for every horizon ``H`` in ``--horizons`` x {with, without} the
terminal value x {with, without} the policy prior, and the actor alone as a reference. Every
other planner setting is the run's (``N``, temperature, noise, ``gamma``, prior candidates,
the critics' reduction, its seed: the training seed); without the value the imagined rewards
are still discounted by the run's ``gamma``, so one factor changes at a time. Every horizon
sees the same real context (``--real-context``; by default the largest that keeps every ``H``
on the KV cache, ``context_length - max(H) + 1``), so a longer horizon does not also see less
history or leave the cache: a set of horizons that cannot all stay on it is refused.

The starts are held out: ``--eval-seeds`` (default 50-59) are never training starts (a
training seed plays reset seeds 10,000 and up) and are disjoint from the reported run's
evaluation starts (``--eval-seeds 0-49`` in ``benchmarks/report.py``'s command), so nothing
about these starts was seen while the run was trained or read.

Each configuration's result (mean, 95 % CI over the episodes, the returns, ms per planner call)
is written to the JSON as soon as it finishes; a cut-off run, started again with the same
settings on the same files, skips the configurations the JSON holds. The figure is return
against ``H``, four lines (value x prior) with 95 % CI bars and the actor alone as a
horizontal band.

    python benchmarks/value_ablation.py --run-dir benchmarks/results/plan_with_value_pendulum \
        --seed 0 --threads 1
    python benchmarks/value_ablation.py --preset quick --run-dir <a quick plan_with_value run>

Writes ``benchmarks/results/value_ablation/<env>_seed<k>.json`` (``--preset quick``:
``<out-dir>/<env>_seed<k>.json``) and the figure next to it (``.png``). Last stdout line: JSON
``{"env", "seed", "results", "figure", "configs": {name: {"horizon", "value", "prior", "mean",
"ci95"}}, "reused", "wall_s"}``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import numpy as np
import torch
import tyro
from tqdm.auto import tqdm

from tdm_mbrl import TransformerWorldModel
from tdm_mbrl.args import parse_args
from tdm_mbrl.controllers import run_closed_loop
from tdm_mbrl.controllers.mbpo import SACAgent, SACSettings, agent_env, load_seed_run
from tdm_mbrl.controllers.optim import MPPISettings
from tdm_mbrl.controllers.policy import ObjectiveSettings
from tdm_mbrl.envs import get_task
from tdm_mbrl.provenance import provenance
from tdm_mbrl.records import block, figure, json_safe, write_json, write_record
from tdm_mbrl.seeds import TRAIN_SEED_OFFSET, parse_seeds
from tdm_mbrl.stats import f1, mean_ci95, pm, seed_ranges

ACTOR = "actor"  # the reference row: the actor alone, deterministic


@dataclass
class Args:
    """MPPI with and without the learned terminal value and the policy prior, per horizon."""

    run_dir: str = "benchmarks/results/plan_with_value_pendulum"
    """examples/plan_with_value.py's --out-dir: results/seed<k>.json and models/"""
    seed: int = 0
    """the training seed whose world model and agent are played"""
    eval_seeds: str = "50-59"
    """reset seeds of the episodes: never training starts (10,000+), and disjoint from the
    reported run's evaluation starts (0-49)"""
    horizons: str = "1,3,5,10"
    """planning horizons H"""
    real_context: int | None = None
    """real steps every plan conditions on, the same for every H (default: the largest that
    keeps every H on the KV cache, context_length - max(H) + 1)"""
    episode_steps: int | None = None
    """steps per episode (default: the run's --episode-steps)"""
    threads: int = 1
    """torch.set_num_threads"""
    results: str = ""
    """where the JSON is written (default: benchmarks/results/value_ablation/<env>_seed<k>.json;
    with --preset quick: <out-dir>/<env>_seed<k>.json); the figure goes next to it"""
    out_dir: str = "outputs/value_ablation"
    """where a quick run writes its JSON and figure"""
    progress: bool = True
    """a tqdm bar over the configurations (on stderr)"""
    quick: tyro.conf.Suppress[bool] = False
    """a smoke run (set by --preset quick)"""


def quick() -> Args:
    """The smoke run: two horizons, two starts, a few steps."""
    return dataclasses.replace(
        Args(), eval_seeds="50-51", horizons="1,2", episode_steps=5, progress=False, quick=True
    )


PRESETS = {"quick": quick}


def config_name(horizon: int, value: bool, prior: bool) -> str:
    """``H5+value+prior``, ``H5+value``, ``H5+prior``, ``H5`` (plain MPPI)."""
    return f"H{horizon}" + ("+value" if value else "") + ("+prior" if prior else "")


def configs(horizons: list[int]) -> list[tuple[str, dict[str, Any]]]:
    """The actor alone, then every horizon x value x prior, as ``(name, spec)``."""
    out: list[tuple[str, dict[str, Any]]] = [
        (ACTOR, {"horizon": None, "value": None, "prior": None})
    ]
    for h in horizons:
        for value in (True, False):
            for prior in (True, False):
                out.append(
                    (config_name(h, value, prior), {"horizon": h, "value": value, "prior": prior})
                )
    return out


def shared_real_context(context_length: int, horizons: list[int], real_context: int | None) -> int:
    """The one real context every horizon plans from: ``real_context``, or the largest that
    keeps every horizon on the KV cache (``real_context + H - 1 <= context_length``).

    Example:
        >>> shared_real_context(16, [1, 3, 5, 10], None)
        7
    """
    longest = max(horizons)
    fits = context_length - longest + 1
    if fits < 1:
        raise ValueError(
            f"H={longest} cannot stay on the KV cache of a {context_length}-step context: "
            f"use horizons up to {context_length}"
        )
    if real_context is None:
        return fits
    if not 1 <= real_context <= fits:
        raise ValueError(
            f"--real-context {real_context} with H={longest} leaves the {context_length}-step "
            f"KV cache: use 1 to {fits}, or shorter horizons"
        )
    return real_context


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def plot_value_ablation(result: dict[str, Any], path: Path) -> Path:
    """Return against the planning horizon: one line per value x prior combination with its
    95 % CI as error bars, and the actor alone as a horizontal line with its CI band."""
    fig, ax = plt.subplots(figsize=(7, 4.2))
    done = result["configs"]
    horizons = sorted({c["horizon"] for c in done.values() if c["horizon"] is not None})
    for i, (value, prior) in enumerate(
        ((True, True), (True, False), (False, True), (False, False))
    ):
        rows = [done.get(config_name(h, value, prior)) for h in horizons]
        pts = [(h, r["mean"], r["ci95"]) for h, r in zip(horizons, rows, strict=True) if r]
        if not pts:
            continue
        hs, mean, half = (np.asarray(v, dtype=float) for v in zip(*pts, strict=True))
        label = ("value" if value else "no value") + " + " + ("prior" if prior else "no prior")
        ax.errorbar(hs + (i - 1.5) * 0.04 * hs, mean, yerr=np.nan_to_num(half), fmt="o-",
                    ms=4, capsize=3, label=label)  # fmt: skip
    actor = done.get(ACTOR)
    if actor:
        ax.axhline(actor["mean"], ls="--", color="black", lw=1, label="actor alone")
        if np.isfinite(actor["ci95"] if actor["ci95"] is not None else np.nan):
            lo, hi = actor["mean"] - actor["ci95"], actor["mean"] + actor["ci95"]
            ax.axhspan(lo, hi, color="black", alpha=0.08)
    ax.set_xscale("log")
    ax.set_xticks(horizons, [str(h) for h in horizons])
    ax.xaxis.set_minor_formatter(plt.NullFormatter())
    n = len(result["setup"]["eval_seeds"])
    ax.set(xlabel="planning horizon H", ylabel=f"return (mean, 95 % CI over {n} held-out starts)")
    ax.set_title(f"{result['env']}: MPPI through the world model of training seed "
                 f"{result['seed']}", fontsize=10)  # fmt: skip
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def tables(
    result: dict[str, Any], run_config: dict[str, Any], figure_path: Path
) -> list[dict[str, Any]]:
    """The record's page: return per planner (rows) and horizon (columns), the actor alone,
    the figure and the starts."""
    setup, done = result["setup"], result["configs"]
    horizons = sorted({c["horizon"] for c in done.values() if c["horizon"] is not None})
    seeds = setup["eval_seeds"]
    gamma = setup["objective"]["gamma"]
    gamma = run_config["sac"]["gamma"] if gamma is None else gamma  # None: the agent's
    rows = []
    for value, prior in ((True, True), (True, False), (False, True), (False, False)):
        label = f"{'value' if value else 'no value'}, {'prior' if prior else 'no prior'}"
        cells = [done.get(config_name(h, value, prior)) for h in horizons]
        rows.append([label, *(pm(c["mean"], c["ci95"], f1) if c else "" for c in cells)])
    actor = done.get(ACTOR)
    notes = [f"- The actor alone: {pm(actor['mean'], actor['ci95'], f1)}."] if actor else []
    text = (
        f"{result['env']}, the world model and agent of training seed {result['seed']}, "
        f"{len(seeds)} held-out starts (reset seeds {seed_ranges(seeds)}, "
        f"{setup['episode_steps']} steps), real context {setup['real_context']} at every H; "
        f"MPPI with N={setup['planner']['num_samples']}, gamma {gamma} with or without the "
        f"value, {setup['objective']['prior_samples']} prior candidates when on; mean ± 95 % "
        "CI over the starts:"
    )
    return [
        block(["planner", *(f"H={h}" for h in horizons)], rows, text=[text], notes=notes),
        block(figures=[figure(figure_path.name, "return against the planning horizon", True)]),
        block(
            ["seeds", "used for"],
            [
                [
                    seed_ranges(seeds),
                    "the value ablation's starts: disjoint from the run's reported ones",
                ]
            ],
            topics=["seeds"],
        ),
    ]


def main(args: Args) -> dict[str, Any]:
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    run_dir = Path(args.run_dir)
    run = load_seed_run(run_dir, args.seed)
    cfg = run["provenance"]["config"]  # plan_with_value's Args, as a tree
    task = get_task(run["env"])
    eval_seeds = parse_seeds(args.eval_seeds)
    if any(s >= TRAIN_SEED_OFFSET for s in eval_seeds):
        raise ValueError(
            f"eval seeds must be held out (below {TRAIN_SEED_OFFSET}), got {args.eval_seeds}"
        )
    horizons = [int(h) for h in args.horizons.split(",") if h.strip()]
    steps = args.episode_steps if args.episode_steps is not None else int(cfg["episode_steps"])
    planner = MPPISettings(**cfg["planner"])
    objective = ObjectiveSettings(**cfg["objective"])
    model = TransformerWorldModel.load(run["paths"]["world_model"]).eval()
    try:
        real_context = shared_real_context(model.config.context_length, horizons, args.real_context)
    except ValueError as e:  # bad input: one line, nothing run
        raise SystemExit(f"error: {e}") from None
    agent = SACAgent.load(run["paths"]["agent"], task, SACSettings(**cfg["sac"]))
    setup = {
        "run_dir": str(run_dir),
        "seed": args.seed,
        "run_key": hashlib.sha256(json.dumps(run["key"], sort_keys=True).encode()).hexdigest(),
        "world_model_sha256": _sha256(run["paths"]["world_model"]),
        "agent_sha256": _sha256(run["paths"]["agent"]),
        "eval_seeds": eval_seeds,
        "episode_steps": steps,
        "planner": dataclasses.asdict(planner),
        "objective": dataclasses.asdict(objective),
        "value_reduce": cfg["value_reduce"],
        "real_context": real_context,
    }
    stem = f"{task.env_id.split('-')[0].lower()}_seed{args.seed}"
    if args.quick:
        results = Path(args.out_dir) / f"{stem}.json"
    else:
        results = Path(args.results or f"benchmarks/results/value_ablation/{stem}.json")
    results.parent.mkdir(parents=True, exist_ok=True)
    result: dict[str, Any] = {"env": task.env_id, "seed": args.seed, "setup": json_safe(setup)}
    if results.exists():
        old = json.loads(results.read_text())
        if old.get("setup") == result["setup"]:
            result["configs"] = old.get("configs", {})
        else:
            print(f"{results}: made with other settings or files; starting again", flush=True)
    result.setdefault("configs", {})
    result["provenance"] = provenance({"args": args, "run": cfg}, quick=args.quick)
    todo = configs(horizons)
    reused = [name for name, _ in todo if name in result["configs"]]
    bar = tqdm(todo, desc=f"value ablation seed {args.seed}", disable=not args.progress)
    for name, spec in bar:
        if name in reused:
            continue
        bar.set_postfix_str(name)
        if name == ACTOR:
            policy = agent.actor
        else:
            policy = agent.planner(
                dataclasses.replace(planner, seed=args.seed, horizon=spec["horizon"]),
                agent_env(model, task, real_context=real_context),
                objective,
                value=cfg["value_reduce"] if spec["value"] else None,
                prior=spec["prior"],
            )
        t_config = time.perf_counter()
        res = run_closed_loop(
            task, policy, eval_seeds, max_steps=steps, progress=False, num_envs=len(eval_seeds)
        )
        returns = [float(r) for r in res.returns]
        mean, half = mean_ci95(returns)
        summary = res.summary()
        result["configs"][name] = {
            **spec,
            "mean": mean,
            "ci95": half,
            "returns": returns,
            "ms_per_call": summary["ms_per_step"],  # one call plans for every env
            "planner_settings": None if name == ACTOR else policy.settings(),
            "wall_s": time.perf_counter() - t_config,
        }
        write_json(results, result)  # each configuration as it finishes: a cut-off run resumes
        print(name, json.dumps(json_safe({"mean": mean, "ci95": half})), flush=True)
    bar.close()
    drawn = plot_value_ablation(result, results.with_suffix(".png"))
    provenance_ = result.pop("provenance")
    write_record(results, result, provenance_, tables(result, provenance_["config"]["run"], drawn))
    keep = ("horizon", "value", "prior", "mean", "ci95")
    return {
        "env": task.env_id,
        "seed": args.seed,
        "results": str(results),
        "figure": str(drawn),
        "configs": {n: {k: c[k] for k in keep} for n, c in result["configs"].items()},
        "reused": reused,
        "wall_s": time.perf_counter() - t0,
    }


if __name__ == "__main__":
    print(json.dumps(json_safe(main(parse_args(Args, description=__doc__, presets=PRESETS)))))
