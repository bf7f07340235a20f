"""The CLI end to end on a Gymnasium env with no built-in task (Hopper-v5 by default).

Runs ``python -m tdm_mbrl collect``, then ``train`` and ``evaluate`` once per training seed,
each as its own process, exactly as a user would. The model learns the reward and the
termination too (the env has no known task). Reports the transformer's open-loop errors
against the constant and zero-delta predictors, and the heads' errors, as mean and 95 % CI
over the training seeds.

    python benchmarks/cli_any_env.py                        # Hopper-v5, 3 training seeds
    python benchmarks/cli_any_env.py --env Swimmer-v5 --seeds 0

The model's and the training's settings are the CLI's flags (``--model.*``, ``--train.*``):
``--train-flags='...'`` passes them to ``python -m tdm_mbrl train`` as written
(``--train.seed`` is added for each training seed).

Last stdout line: JSON ``{"env", "seeds", "models": {name: {"mse_1": {"mean", "ci95"},
...}}, "heads": {...}, "runs": [...], "wall_s"}``.
"""

from __future__ import annotations

import json
import math
import os
import shlex
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tdm_mbrl.harness import run_benchmark
from tdm_mbrl.records import block
from tdm_mbrl.seeds import parse_seeds
from tdm_mbrl.stats import g, mean_ci95, overlap, seed_ranges


@dataclass
class Args:
    env: str = "Hopper-v5"
    """any Gymnasium id with a Box action space"""
    out_dir: str = "outputs/cli_any_env"
    """dataset and checkpoints"""
    num_trajectories: int = 300
    """random-action trajectories"""
    horizon: int = 200
    """steps per trajectory at most (episodes that terminate are shorter)"""
    seeds: str = "0-2"
    """training seeds (model init and windows; the data split is fixed)"""
    train_flags: str = (
        "--train.steps 1500 --model.context-length 16 --model.n-layer 2 --model.n-embd 64"
    )
    """flags of `python -m tdm_mbrl train` for every training seed (its --help lists them); pass them with '=': --train-flags='--train.steps 100 --model.n-layer 1'"""
    threads: int = 2
    """torch threads of each command (OMP_NUM_THREADS)"""
    quick: bool = False
    """a smoke run: the machine's fingerprint is the quick one (a 512 matmul), not comparable"""


def cli(*argv: str, threads: int) -> dict:
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    proc = subprocess.run(
        [sys.executable, "-m", "tdm_mbrl", *argv], capture_output=True, text=True, env=env
    )
    if proc.returncode:
        raise SystemExit(f"error: {' '.join(argv[:1])} failed: {proc.stderr.strip()[-500:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _mean_ci(values: list[float | None]) -> dict[str, float | int | None]:
    """Mean and 95 % CI over the seeds that have the figure (``evaluate`` gives ``None`` for,
    e.g., a termination recall on data with no terminal step)."""
    known = [v for v in values if v is not None]
    if not known:
        return {"mean": None, "ci95": None, "seeds": 0}
    mean, half = mean_ci95(known)
    return {"mean": mean, "ci95": half, "seeds": len(known)}


def measure(args: Args) -> dict:
    # The harness sets torch's threads to the commands' (the machine's fingerprint at them).
    t0 = time.perf_counter()
    out = Path(args.out_dir)
    data = out / f"{args.env}_n{args.num_trajectories}_h{args.horizon}"
    collected = cli("collect", "--env", args.env, "--num-trajectories", str(args.num_trajectories),
                    "--horizon", str(args.horizon), "--out", str(data), threads=args.threads)  # fmt: skip
    runs = []
    for seed in parse_seeds(args.seeds):
        trained = cli("train", "--data", str(data), "--out", str(out / f"model_s{seed}"),
                      *shlex.split(args.train_flags), "--train.seed", str(seed),
                      threads=args.threads)  # fmt: skip
        report = cli("evaluate", "--data", str(data), "--checkpoint", trained["checkpoint"],
                     threads=args.threads)  # fmt: skip
        runs.append({"seed": seed, "train": trained, **report})
    metrics = ("mse_1", "mse_10", "mse_30", "valid_horizon")
    models = {
        name: {m: _mean_ci([r["models"][name][m] for r in runs]) for m in metrics}
        for name in runs[0]["models"]
    }
    heads = {k: _mean_ci([r["heads"][k] for r in runs]) for k in runs[0].get("heads", {})}
    result = {
        "env": args.env,
        "seeds": parse_seeds(args.seeds),
        "data": collected,
        "models": models,
        "heads": heads,
        "transformer_over_constant_mse_10": models["transformer"]["mse_10"]["mean"]
        / models["constant"]["mse_10"]["mean"],
        "threads": args.threads,
        "runs": runs,
        "wall_s": time.perf_counter() - t0,
    }
    return result


#: The open-loop figures of the table, with their column names.
METRICS = {
    "mse_1": "MSE@1",
    "mse_10": "MSE@10",
    "mse_30": "MSE@30",
    "valid_horizon": "valid horizon",
}


def _cell(stat: Mapping[str, Any], percent: bool = False) -> str:
    """A figure's mean ± its 95 % CI over the training seeds; the mean alone where there is no
    interval (one seed) or the figure was the same on every seed (a half-width of 0)."""
    fmt = (lambda x: f"{g(100.0 * x)} %") if percent else g  # noqa: E731
    mean, ci = stat["mean"], stat["ci95"]
    if mean is None or not math.isfinite(mean):
        return g(None)
    return fmt(mean) if not ci or not math.isfinite(ci) else f"{fmt(mean)} ± {fmt(ci)}"


def _heads_note(heads: Mapping[str, Mapping[str, Any]], seeds: int) -> list[str]:
    """The learned reward's and termination's errors on the test steps, as one item."""
    parts = []
    if "reward_mse" in heads:
        parts.append(
            f"reward MSE {_cell(heads['reward_mse'])} against the reward's variance "
            f"{_cell(heads['reward_var'])} (the MSE of predicting the mean reward)"
        )
    if "termination_accuracy" in heads:
        recall = heads["termination_recall"]
        found = (
            "no terminal step to find"
            if recall["mean"] is None
            else f"{_cell(recall, percent=True)} of the terminal steps found"
            + ("" if recall["seeds"] == seeds else f" (on {g(recall['seeds'])} seeds)")
        )
        parts.append(
            f"termination right on {_cell(heads['termination_accuracy'], percent=True)} of "
            f"the test steps, {found} ({_cell(heads['terminal_fraction'], percent=True)} of "
            "the steps are terminal)"
        )
    return [f"- Learned heads on the test steps: {'; '.join(parts)}."] if parts else []


def tables(result: Mapping[str, Any]) -> list[dict[str, Any]]:
    """One block: what ran, each model's open-loop errors (mean ± the 95 % CI over the
    training seeds), the transformer's MSE@10 against the constant predictor's (their ratio
    and whether their intervals overlap) and the learned heads' errors."""
    seeds, data, models = result["seeds"], result["data"], result["models"]
    test = result["runs"][0]  # every training seed's evaluation uses the same split
    reused = data["episodes"] - data["added"]
    text = [
        f"{result['env']}: `collect` ({g(data['episodes'])} episodes, {g(data['steps'])} steps"
        + (f", {g(reused)} of them already on disk" if reused else "")
        + f"), then `train` and `evaluate` for training seed{'s' if len(seeds) > 1 else ''} "
        f"{seed_ranges(seeds)}, each command its own process; errors on the "
        f"{g(test['test_episodes'])} test episode{'s' if test['test_episodes'] != 1 else ''} "
        f"({g(test['test_steps'])} steps); "
        f"{g(result['wall_s'])} s."
    ]
    rows = [[name, *(_cell(m[k]) for k in METRICS)] for name, m in models.items()]
    if len(seeds) > 1:
        same = [n for n, m in models.items() if all(" ± " not in _cell(m[k]) for k in METRICS)]
        notes = [
            f"- Mean ± the 95 % CI over the {g(len(seeds))} training seeds; a figure without "
            "± was the same on every seed"
            + (f" (every figure of {', '.join(same)})." if same else ".")
        ]
    else:
        notes = ["- One training seed: no interval."]
    if any(g(None) in r for r in rows):
        notes.append("- A dash: not measured (no test episode that long).")
    ours, const = models["transformer"]["mse_10"], models["constant"]["mse_10"]
    ratio = result["transformer_over_constant_mse_10"]
    if ratio is not None and math.isfinite(ratio) and g(None) not in (_cell(ours), _cell(const)):
        notes.append(
            f"- Transformer ÷ constant MSE@10, means over the training seeds: {g(ratio)}"
            + (f" (1/{g(1 / ratio)})" if 0 < ratio < 1 else "")
            + overlap(ours["mean"], ours["ci95"], const["mean"], const["ci95"])
        )
    notes += _heads_note(result.get("heads", {}), len(seeds))
    return [block(["model", *METRICS.values()], rows, text=text, notes=notes)]


def main(argv: Sequence[str] | Args | None = None) -> dict:
    """Run the benchmark on ``argv`` (default: the command line) or an ``Args``."""
    return run_benchmark(measure, Args, argv, description=__doc__, tables=tables)


if __name__ == "__main__":
    main()
