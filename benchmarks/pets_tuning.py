"""PETS's probabilistic ensemble tuned on held-out data: mbrl-lib's settings against today's.

On Pendulum-v1 random-action trajectories of data seed ``--data-seed`` (1000: a seed no
reported run uses), split by trajectory as ``examples/reproduce_paper.py`` splits them, PETS
trains with training seed ``--train-seed`` (1000) at each point of a small grid, every point
early-stopped on the validation split (``TrainConfig.patience``) and given back its best
validation weights, and is scored open loop on the same held-out validation trajectories
(MSE at 1, 10 and 30 steps, :func:`tdm_mbrl.evaluate.evaluate_models`, as reproduce_paper
scores models). The test split is never touched.

The grid:

- ``untuned``: today's setting, reproduce_paper's PETS (5 members of 4x200; AdamW lr 1e-3
  with warm-up and cosine decay over the budget, weight decay 1e-4, betas (0.9, 0.95),
  gradient clipping 1.0, 1024 transitions per step), with the grid's validation and early
  stopping;
- ``mbrl_cartpole`` and ``mbrl_halfcheetah``: mbrl-lib's ensemble
  (:meth:`ProbabilisticEnsemble.mbrl_lib`, 7 members) trained as its ``pets_cartpole.yaml``
  (lr 7.5e-4, weight decay 3e-5, batch 256) and ``pets_halfcheetah.yaml`` (lr 2.8e-4, 1e-4,
  batch 32) say (:meth:`TrainConfig.mbrl_lib_pets`: constant lr, Adam's betas, no clipping);
- with ``--neighbours``: the best of those three with its lr stepped by ``--lr-factor`` (3),
  up and then down, for as long as each step gives the best point so far (at most
  ``--max-lr-steps`` each way), so that the chosen lr has a measured, worse neighbour on both
  sides. The record says whether it does (``lr_interior``).

Every point is capped at ``--max-steps`` optimizer steps. The chosen setting has the lowest
validation MSE@1; points within ``--tie-rtol`` (relative) of it tie, and the lowest MSE@10
among them is chosen.

Each point's JSON is written as it finishes to ``<results-dir>/<env>/<name>.json`` with its
settings key; a rerun whose key matches skips that point. The merged JSON (the grid table,
the chosen setting, provenance) is ``<results-dir>/<env>.json``, and its summary is the last
stdout line.

    python benchmarks/pets_tuning.py --threads 1         # the grid, under an hour at 1 thread
    python benchmarks/pets_tuning.py --preset tiny       # smoke run (seconds), to --out-dir
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import tyro
from tqdm.auto import tqdm

from tdm_mbrl.baselines import ProbabilisticEnsemble
from tdm_mbrl.cache import train_key
from tdm_mbrl.envs import collect
from tdm_mbrl.evaluate import evaluate_models
from tdm_mbrl.harness import run_benchmark
from tdm_mbrl.normalizer import fit_normalizer
from tdm_mbrl.provenance import provenance
from tdm_mbrl.records import block, json_safe, read_result, write_record
from tdm_mbrl.stats import g
from tdm_mbrl.train import TrainConfig

#: The metrics each point reports.
SCORES = ("mse_1", "mse_10", "mse_30", "valid_horizon", "paper_median")


@dataclass
class Args:
    """Tune PETS's probabilistic ensemble on held-out Pendulum-v1 data: mbrl-lib's settings,
    today's untuned one and lr neighbours of the best, each early-stopped on validation."""

    env: str = "Pendulum-v1"
    """gymnasium id of the task"""
    num_trajectories: int = 2000
    """random-action trajectories (reproduce_paper's Pendulum budget)"""
    episode_steps: int = 200
    """steps per trajectory"""
    data_seed: int = 1000
    """seed of the data and its split (and of the evaluation's start points): a tuning seed, never a reported one"""
    train_seed: int = 1000
    """training seed of every point (initial weights, windows, bootstrap draws)"""
    val_fraction: float = 0.05
    """trajectories of the validation split: early stopping and the scores"""
    test_fraction: float = 0.05
    """trajectories of the test split (held out, never used here; reproduce_paper's split)"""
    max_steps: int = 2500
    """optimizer steps per point at most (the budget): mbrl_cartpole takes about 5 min at 1 thread on a loaded 2-core CPU, the untuned point (1024 transitions per step) about 3x that"""
    val_every: int = 250
    """optimizer steps between validations"""
    patience: int = 4
    """validations in a row without a member improving before a point stops"""
    min_improvement: float = 0.01
    """relative drop of a member's validation loss that counts as an improvement"""
    val_windows: int = 4096
    """held-out transitions of each validation"""
    neighbours: bool = True
    """also step the lr of the best of the first three points by --lr-factor, up and down, while it improves"""
    lr_factor: float = 3.0
    """lr step of the neighbours"""
    max_lr_steps: int = 3
    """lr steps at most in each direction: the walk stops earlier at the first step that does not improve on the best"""
    tie_rtol: float = 0.02
    """points whose MSE@1 is within this fraction of the lowest tie; MSE@10 decides"""
    members: int = 7
    """members of mbrl-lib's ensemble (the untuned point keeps reproduce_paper's 5)"""
    hidden: int = 200
    """width of every member"""
    layers: int = 4
    """hidden layers of every member"""
    num_starts: int = 512
    """start points for the k-step errors"""
    threads: int = 1
    """torch.set_num_threads"""
    collect_workers: int = 1
    """processes for data collection"""
    out_dir: str = "outputs/pets_tuning"
    """the dataset (and, for --preset tiny, the results) go here"""
    results_dir: str | None = None
    """per-point JSONs go to <results-dir>/<env>/ and the merged JSON to <results-dir>/<env>.json (None: benchmarks/results/pets_tuning; with --preset tiny: <out-dir>/results)"""
    progress: bool = True
    """tqdm bars on stderr"""
    quick: tyro.conf.Suppress[bool] = False
    """a smoke run (set by --preset tiny)"""


def tiny() -> Args:
    """The smoke run: a few short trajectories, small members and a few steps per point."""
    return dataclasses.replace(
        Args(),
        num_trajectories=8,
        episode_steps=12,
        max_steps=4,
        val_every=2,
        patience=1,
        val_windows=64,
        members=2,
        hidden=16,
        layers=1,
        num_starts=8,
        progress=False,
        quick=True,
    )


PRESETS = {"tiny": tiny}


def env_name(env: str) -> str:
    return env.split("-")[0].lower()


def untuned_config(args: Args) -> tuple[dict[str, int], TrainConfig]:
    """reproduce_paper's PETS today: 5 members, the transformer's optimizer, 32 windows of 32
    steps' worth of transitions (1024) per step; the grid's validation and early stopping."""
    model = {"members": 5, "hidden": args.hidden, "layers": args.layers}
    if args.quick:
        model["members"] = args.members
    base = TrainConfig(**TrainConfig.schedule(args.max_steps))
    cfg = dataclasses.replace(
        base, batch_size=32 * 32, loss="gaussian_nll", val_every=args.val_every, keep="best"
    )
    return model, cfg


def first_points(args: Args) -> dict[str, tuple[dict[str, int], TrainConfig]]:
    """The untuned point and mbrl-lib's two settings: ``name -> (model kwargs, TrainConfig)``."""
    model = {"members": args.members, "hidden": args.hidden, "layers": args.layers}
    points = {"untuned": untuned_config(args)}
    for setting in ("cartpole", "halfcheetah"):
        points[f"mbrl_{setting}"] = (model, TrainConfig.mbrl_lib_pets(setting))
    return points


def neighbour_points(
    args: Args, best: str, point: tuple[dict[str, int], TrainConfig], step: int = 1
) -> dict[str, tuple[dict[str, int], TrainConfig]]:
    """``best``'s setting with its lr times and divided by ``args.lr_factor ** step`` (a
    constant schedule stays constant; a cosine keeps its floor)."""
    model, cfg = point
    f = args.lr_factor**step
    return {
        f"{best}_lr_{tag}{f:g}": (model, dataclasses.replace(cfg, lr=cfg.lr * m))
        for tag, m in (("x", f), ("div", 1.0 / f))
    }


def with_budget(args: Args, cfg: TrainConfig) -> TrainConfig:
    """``cfg`` capped at the budget with the grid's validation, early stopping and seed."""
    return dataclasses.replace(
        cfg,
        steps=args.max_steps,
        val_every=args.val_every,
        val_windows=args.val_windows,
        val_fraction=args.val_fraction,
        patience=args.patience,
        min_improvement=args.min_improvement,
        keep="best",
        seed=args.train_seed,
        progress=args.progress,
    )


def choose(results: dict[str, dict[str, Any]], tie_rtol: float) -> str:
    """The point of lowest MSE@1; those within ``tie_rtol`` of it tie, decided by MSE@10."""
    low = min(r["scores"]["mse_1"] for r in results.values())
    tied = [n for n, r in results.items() if r["scores"]["mse_1"] <= low * (1.0 + tie_rtol)]
    return min(tied, key=lambda n: (results[n]["scores"]["mse_10"], results[n]["scores"]["mse_1"]))


def results_dir(args: Args) -> Path:
    return Path(
        args.results_dir
        or (Path(args.out_dir) / "results" if args.quick else "benchmarks/results/pets_tuning")
    )


def run_point(
    args: Args,
    name: str,
    model_kwargs: dict[str, int],
    cfg: TrainConfig,
    data: dict[str, Any],
    path: Path,
) -> dict[str, Any]:
    """Train, score and write one grid point's record (or read it back when its key matches)."""
    store = data["store"]
    dims = {"obs_dim": store.obs_dim, "action_dim": store.action_dim}
    torch.manual_seed(args.train_seed)  # the initial weights: part of the key
    model = ProbabilisticEnsemble(**model_kwargs, **dims)
    key = json_safe(data["key"] | {"model": model.config_dict(), "train": train_key(cfg)})
    done = read_result(path, key)
    if done is not None:
        return done | {"reused": True}
    t0 = time.perf_counter()
    history = model.fit(data["train"], cfg, val_data=data["val"])
    train_s = time.perf_counter() - t0
    model.eval()
    t0 = time.perf_counter()
    scores = evaluate_models({name: model}, data["val_td"], **data["eval_kw"])[name]
    point = {
        "name": name,
        "key": key,
        "model": model_kwargs,
        "train": dataclasses.asdict(cfg),
        "scores": {k: scores[k] for k in SCORES},
        "steps": history["steps"],
        "stopped_at": history["stopped_at"],
        "best_step": history["best_step"],
        "best_val": history["best_val"],
        "val_loss": history["val_loss"],
        "train_seconds": train_s,
        "eval_seconds": time.perf_counter() - t0,
        "params": model.num_params(),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    prov = provenance({"args": args, "key": key}, quick=args.quick)
    return write_record(path, point, prov) | {"reused": False}


def load_data(args: Args) -> dict[str, Any]:
    """The random-action trajectories of ``args.data_seed`` (collected once, then reused),
    their split, the validation episodes and the evaluation's settings."""
    out = Path(args.out_dir)
    path = (
        out / "data" / f"{args.env}_random_n{args.num_trajectories}_T{args.episode_steps}"
        f"_s{args.data_seed}"
    )
    store = collect(
        args.env, args.num_trajectories, horizon=args.episode_steps, policy="random",
        seed=args.data_seed, path=path, num_workers=args.collect_workers, progress=args.progress,
    )  # fmt: skip
    val, test = args.val_fraction, args.test_fraction
    split = [1.0 - val - test, val, test]
    # In memory: drawing windows from the on-disk views cost 30 ms per batch of 256, more
    # than the ensemble's training step.
    train_view, val_view = (v.to_memory() for v in store.split(split, seed=args.data_seed)[:2])
    # One obs_var for every point's normalized error (the training split's), as reproduce_paper.
    obs_var = fit_normalizer(train_view).obs_std.detach().float().cpu() ** 2
    eval_kw = {
        "num_starts": args.num_starts,
        "valid_horizon_steps": min(100, args.episode_steps),
        "seed": args.data_seed,
        "obs_var": obs_var,
    }
    key = {
        "env": args.env, "data_seed": args.data_seed, "num_trajectories": args.num_trajectories,
        "episode_steps": args.episode_steps, "split": split, "scored_on": "validation",
        "evaluation": {k: v for k, v in eval_kw.items() if k != "obs_var"},
    }  # fmt: skip
    return {
        "store": store,
        "train": train_view,
        "val": val_view,
        "val_td": val_view.episodes(),
        "eval_kw": eval_kw,
        "key": key,
        "path": str(path),
    }


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.3g}"  # None: a JSON null (NaN, e.g. episodes too short)


def _row(point: dict[str, Any]) -> dict[str, Any]:
    cfg = point["train"]
    return {
        "name": point["name"],
        "members": point["model"]["members"],
        "lr": cfg["lr"],
        "weight_decay": cfg["weight_decay"],
        "batch_size": cfg["batch_size"],
        **point["scores"],
        "steps": point["steps"],
        "stopped_at": point["stopped_at"],
        "best_step": point["best_step"],
        "train_seconds": point["train_seconds"],
    }


def measure(args: Args) -> dict[str, Any]:
    """The grid: the first three points, then the lr of the best of them stepped by
    ``--lr-factor`` in each direction for as long as each step gives the best point so far
    (at most ``--max-lr-steps``), so that the chosen lr lies inside the grid."""
    out = results_dir(args)
    point_dir = out / env_name(args.env)
    data = load_data(args)
    bar = tqdm(desc="grid", disable=not args.progress, dynamic_ncols=True)
    results: dict[str, dict[str, Any]] = {}
    configs: dict[str, tuple[dict[str, int], TrainConfig]] = {}

    def run(name: str, model_kwargs: dict[str, int], cfg: TrainConfig) -> None:
        bar.set_postfix_str(name)
        cfg = with_budget(args, cfg)
        configs[name] = (model_kwargs, cfg)
        point = run_point(args, name, model_kwargs, cfg, data, point_dir / f"{name}.json")
        results[name] = point
        s = point["scores"]
        verb = "from its JSON" if point["reused"] else f"{point['train_seconds']:.0f} s"
        errors = " ".join(f"@{k} {_fmt(s[f'mse_{k}'])}" for k in (1, 10, 30))
        bar.write(f"{name}: MSE{errors}, {point['steps']} steps ({verb})")
        bar.update(1)

    for name, (model_kwargs, cfg) in first_points(args).items():
        run(name, model_kwargs, cfg)
    best_first = choose(results, args.tie_rtol)
    # Walk each direction while the step wins: the chosen lr then has a worse (measured)
    # neighbour on both sides, unless the walk ran out of steps (reported as not interior).
    edge = {"x": False, "div": False}
    for side in (0, 1) if args.neighbours else ():
        for step in range(1, args.max_lr_steps + 1):
            name, (model_kwargs, cfg) = list(
                neighbour_points(args, best_first, configs[best_first], step).items()
            )[side]
            run(name, model_kwargs, cfg)
            if choose(results, args.tie_rtol) != name:
                break
        else:
            edge[("x", "div")[side]] = True
    bar.close()
    chosen = choose(results, args.tie_rtol)
    lrs = sorted({r["train"]["lr"] for n, r in results.items() if n.startswith(best_first)})
    chosen_lr = results[chosen]["train"]["lr"]
    interior = chosen.startswith(best_first) and lrs[0] < chosen_lr < lrs[-1]
    untuned = results["untuned"]["scores"]["mse_1"]
    return {
        "env": args.env,
        "data_seed": args.data_seed,
        "train_seed": args.train_seed,
        "scored_on": "the validation split of the data seed (the test split is untouched)",
        "rule": f"lowest validation MSE@1; within {args.tie_rtol:.0%} of it, lowest MSE@10",
        "chosen": chosen,
        "chosen_settings": {"model": results[chosen]["model"], "train": results[chosen]["train"]},
        "chosen_mse_1": results[chosen]["scores"]["mse_1"],
        "untuned_mse_1": untuned,
        "untuned_over_chosen_mse_1": untuned / results[chosen]["scores"]["mse_1"],
        "best_of_first_three": best_first,
        "lr_interior": interior,
        "walk_ran_out": edge,
        "max_steps": args.max_steps,
        "grid": [_row(p) for p in results.values()],
        "points": {n: f"{env_name(args.env)}/{n}.json" for n in results},
        "data_path": data["path"],
    }


def tables(result: dict[str, Any]) -> list[dict[str, Any]]:
    """The grid with the chosen point in bold, the choice, and where the grid binds."""
    cols = ["setting", "members", "lr", "weight decay", "batch", "MSE@1", "MSE@10", "MSE@30",
            "valid horizon", "steps", "best step", "train s"]  # fmt: skip
    rows = []
    for r in result["grid"]:
        name = f"**{r['name']}**" if r["name"] == result["chosen"] else r["name"]
        rows.append([name, r["members"], g(r["lr"]), g(r["weight_decay"]), r["batch_size"],
                     g(r["mse_1"]), g(r["mse_10"]), g(r["mse_30"]), g(r["valid_horizon"]),
                     r["steps"], g(r["best_step"]), f"{r['train_seconds']:.0f}"])  # fmt: skip
    lr = g(result["chosen_settings"]["train"]["lr"])
    at_cap = sum(
        r["best_step"] is not None and r["best_step"] >= r["steps"] for r in result["grid"]
    )
    notes = [
        f"- Chosen: `{result['chosen']}` (lr {lr}), MSE@1 {g(result['chosen_mse_1'])}; the "
        f"untuned setting scores {g(result['untuned_mse_1'])} on the same split (untuned ÷ "
        f"chosen {g(result['untuned_over_chosen_mse_1'])}).",
        "- The chosen lr lies inside the grid: a lower and a higher lr of its setting were "
        "measured and scored worse."
        if result["lr_interior"]
        else "- The chosen lr is at the edge of the grid (the walk stopped before a worse "
        "neighbour on one side): it is not bracketed.",
        f"- {at_cap} of {len(result['grid'])} points had their best validation at their last "
        f"step, so their validation loss was still falling when the budget of "
        f"{result['max_steps']} steps ended."
        if at_cap
        else f"- Every point's best validation came before its last step (budget "
        f"{result['max_steps']} steps).",
    ]
    text = (
        f"{result['env']}, data seed {result['data_seed']}, training seed "
        f"{result['train_seed']}, scored on {result['scored_on']}; the rule: {result['rule']}. "
        "Each point trains with mbrl-lib's PETS settings or the untuned one, the lr of the best "
        "of the first three then stepped in each direction while it improves:"
    )
    return [block(cols, rows, text=[text], notes=notes)]


def summary(record: dict[str, Any]) -> dict[str, Any]:
    out = {k: record[k] for k in ("env", "chosen", "chosen_mse_1", "untuned_mse_1", "lr_interior")}
    out["grid"] = {
        r["name"]: {k: r[k] for k in ("mse_1", "mse_10", "mse_30", "steps", "train_seconds")}
        for r in record["grid"]
    }
    return out


def main(argv: Args | list[str] | None = None) -> dict[str, Any]:
    return run_benchmark(
        measure, Args, argv, description=__doc__, presets=PRESETS, tables=tables,
        summary=summary, results=lambda a: results_dir(a) / f"{env_name(a.env)}.json",
    )  # fmt: skip


if __name__ == "__main__":
    main()
