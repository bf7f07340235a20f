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
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import closed_loop  # noqa: E402  (the benchmark next to this one)

from tdm_mbrl.evaluate import paired_difference  # noqa: E402
from tdm_mbrl.harness import run_benchmark  # noqa: E402
from tdm_mbrl.records import block  # noqa: E402
from tdm_mbrl.seeds import parse_seeds  # noqa: E402
from tdm_mbrl.stats import f1, g, mean_ci95, pm, seed_ranges, signed, verdict  # noqa: E402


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


#: The planners' names on the page.
NAMES = {"mppi": "MPPI", "cem": "CEM"}


def _difference(d: Mapping[str, float] | None) -> str:
    """A paired difference against the best, with its 95 % bootstrap CI (none: one seed)."""
    if d is None:
        return "–"
    return f"{signed(d['mean'], 2)} ({signed(d['low'], 2)} to {signed(d['high'], 2)})"


def _reading(d: Mapping[str, float]) -> str:
    """What the paired interval of the default − the best supports (two-sided)."""
    if d["low"] <= 0.0 <= d["high"]:
        return verdict(d["low"], d["high"])
    return (
        "the interval excludes 0: the default "
        + ("above" if d["low"] > 0 else "below")
        + " the best"
    )


def _planner_block(result: Mapping[str, Any], name: str, explain: bool) -> dict[str, Any]:
    runs, default = result[name], result["defaults"][name]
    keys = list(default)
    is_default = [all(r[k] == v for k, v in default.items()) for r in runs]
    rows = [[*(g(r[k]) for k in keys), pm(r["mean_return"], r["ci95"], f1),
             _difference(r.get("minus_best")), "default" if d else ""]
            for r, d in zip(runs, is_default, strict=True)]  # fmt: skip
    seeds = parse_seeds(result["seeds"])
    text = [
        f"{NAMES[name]} on reset seeds {seed_ranges(seeds)} through the exact dynamics, "
        f"{g(result['threads'])} thread(s), best mean return first:"
    ]
    setting = ", ".join(g(v) for v in default.values())
    if len(seeds) < 2:
        notes = ["- One reset seed: no interval, and no paired difference against the best."]
    elif is_default[0]:
        notes = [f"- The {NAMES[name]} default ({setting}) is the best of the grid."]
    elif any(is_default):
        d = runs[is_default.index(True)]["minus_best"]
        notes = [
            f"- The {NAMES[name]} default ({setting}) against the best, paired over the "
            f"{g(d['n'])} seeds: {signed(d['mean'], 2)} (95 % bootstrap CI "
            f"{signed(d['low'], 2)} to {signed(d['high'], 2)}): {_reading(d)}."
        ]
    else:
        notes = [f"- The {NAMES[name]} default ({setting}) is not in the grid."]
    if explain and len(seeds) > 1:
        notes.append(
            "- Minus best: a setting's return minus the best setting's, paired seed by seed, "
            "with its 95 % bootstrap CI; the mean return's CI is Student's t over the seeds."
        )
    columns = [*keys, "mean return ± 95 % CI", "minus best (95 % CI)", ""]
    return block(columns, rows, text=text, notes=notes)


def tables(result: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The MPPI and the CEM grids, best first, each setting against the best and the default
    read against it; then the tuning seeds, for the page of seeds."""
    seeds = parse_seeds(result["seeds"])
    used = "planner tuning (exact dynamics)"
    if min(seeds) < 1000:  # the project's rule: tuning starts from 1000, reported ones below
        used += ", on seeds below 1000: not held out from the reported ones"
    return [
        *(_planner_block(result, name, i == 0) for i, name in enumerate(NAMES)),
        block(["seeds", "used for"], [[seed_ranges(seeds), used]], topics=["seeds"]),
    ]


def main(argv: Sequence[str] | Args | None = None) -> dict[str, Any]:
    """Run the benchmark on ``argv`` (default: the command line) or an ``Args``."""
    return run_benchmark(measure, Args, argv, description=__doc__.splitlines()[0], tables=tables)


if __name__ == "__main__":
    main()
