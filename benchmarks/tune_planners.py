"""Tune MPPI's and CEM's settings on held-out tuning seeds through the exact dynamics.

Every setting of a small grid runs the same seeded Pendulum-v1 episodes (default: reset
seeds 1000-1049, disjoint from the 0-99 that the reported closed-loop runs use) through
``benchmarks/closed_loop.py``'s exact-dynamics planners. The report ranks the settings by
mean return and pairs each with the best one, seed by seed.

    python benchmarks/tune_planners.py                     # the default grid, ~2 min
    python benchmarks/tune_planners.py --seeds 1000-1003 --max-steps 20 --temperatures 0.2 \\
        --noise-sigmas 2.0 --cem-noise-sigmas 1.0 --quick   # smoke run

The last stdout line is one JSON object: {"seeds", "threads", "mppi": [...], "cem": [...],
"defaults": {...}, "provenance"}; each list entry has the setting, "mean_return", "ci95" and
"minus_best" (the paired difference against the best setting, with its bootstrap CI).
"""

from __future__ import annotations

import dataclasses
import itertools
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import closed_loop  # noqa: E402  (the benchmark next to this one)

from tdm_mbrl.evaluate import paired_difference  # noqa: E402
from tdm_mbrl.harness import run_benchmark  # noqa: E402
from tdm_mbrl.stats import mean_ci95  # noqa: E402


@dataclass
class Args:
    seeds: str = "1000-1049"
    """tuning reset seeds (keep them disjoint from the reported 0-99)"""
    temperatures: str = "0.1,0.2,0.5"
    """MPPI temperatures to try"""
    noise_sigmas: str = "1.0,2.0,3.0"
    """MPPI sampling stds to try"""
    cem_noise_sigmas: str = "0.5,1.0,2.0"
    """CEM initial stds to try"""
    max_steps: int | None = None
    """steps per episode (default: 200)"""
    threads: int = 2
    """torch.set_num_threads"""
    quick: bool = False
    """a smoke run: the machine's fingerprint is the quick one (a 512 matmul), not comparable"""


def floats(text: str) -> list[float]:
    return [float(x) for x in text.split(",") if x.strip()]


def rank(runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """``runs`` best first, each with its paired difference against the best."""
    runs = sorted(runs, key=lambda r: -r["mean_return"])
    best = runs[0]["returns"]
    for r in runs:
        if len(best) > 1:
            r["minus_best"] = paired_difference(r["returns"], best)
    return runs


def run(args: Args, planner: str, **settings: float) -> dict[str, Any]:
    """The exact-dynamics ``planner`` ("mppi" or "cem") of ``benchmarks/closed_loop.py`` with
    its settings changed by ``settings`` (the grid's names: ``cem_noise_sigma`` is CEM's
    ``noise_sigma``)."""
    base = closed_loop.Args(
        seeds=args.seeds, controllers=f"{planner}_exact", max_steps=args.max_steps,
        serial_seeds=0, threads=args.threads, progress=False, quick=args.quick,
    )  # fmt: skip
    changes = {k.removeprefix(f"{planner}_"): v for k, v in settings.items()}
    nested = {planner: dataclasses.replace(getattr(base, planner), **changes)}
    result = closed_loop.measure(dataclasses.replace(base, **nested))
    returns = result["controllers"][f"{planner}_exact"]["returns"]
    mean, half = mean_ci95(returns)
    return settings | {"mean_return": mean, "ci95": half, "returns": returns}


def measure(args: Args) -> dict[str, Any]:
    grid = itertools.product(floats(args.temperatures), floats(args.noise_sigmas))
    mppi = [run(args, "mppi", temperature=t, noise_sigma=s) for t, s in grid]
    cem = [run(args, "cem", cem_noise_sigma=s) for s in floats(args.cem_noise_sigmas)]
    d = closed_loop.Args()
    report = {
        "seeds": args.seeds,
        "threads": torch.get_num_threads(),
        "defaults": {
            "mppi": {"temperature": d.mppi.temperature, "noise_sigma": d.mppi.noise_sigma},
            "cem": {"cem_noise_sigma": d.cem.noise_sigma},
        },
        "mppi": rank(mppi),
        "cem": rank(cem),
    }
    for name in ("mppi", "cem"):
        best = report[name][0]
        keys = report["defaults"][name]
        print(
            f"{name}: best { ({k: best[k] for k in keys}) } {best['mean_return']:.1f}; "
            f"defaults {keys} rank "
            f"{[all(r[k] == v for k, v in keys.items()) for r in report[name]].index(True) + 1}"
            f" of {len(report[name])}",
            file=sys.stderr,
        )
    return report


def main(argv: Sequence[str] | Args | None = None) -> dict[str, Any]:
    """Run the benchmark on ``argv`` (default: the command line) or an ``Args``."""
    return run_benchmark(measure, Args, argv, description=__doc__.splitlines()[0])


if __name__ == "__main__":
    main()
