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
import os
import shlex
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from tdm_mbrl.harness import run_benchmark
from tdm_mbrl.seeds import parse_seeds
from tdm_mbrl.stats import mean_ci95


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
    heads = {k: _mean_ci([r["heads"][k] for r in runs]) for k in runs[0]["heads"]}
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


def main(argv: Sequence[str] | Args | None = None) -> dict:
    """Run the benchmark on ``argv`` (default: the command line) or an ``Args``."""
    return run_benchmark(measure, Args, argv, description=__doc__)


if __name__ == "__main__":
    main()
