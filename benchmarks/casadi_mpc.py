"""Tune CasadiPendulumMPC on the real Gymnasium Pendulum-v1: return, solve time, failures.

Every variant runs the same seeded episodes (``env.reset(seed=s)``) through
``run_closed_loop``. Besides the return it checks that the plan agrees with the real env: the
first predicted state against the state Gymnasium actually reaches.

    python benchmarks/casadi_mpc.py --seeds 100 --variants first,stuck,always   # tune: 1000-1099
    python benchmarks/casadi_mpc.py --seed-start 0 --variants default          # report: 0-99
    python benchmarks/casadi_mpc.py --seeds 2 --max-steps 50 --quick    # smoke run

The last stdout line is one JSON object: {"args": ..., "variants": {name: figures},
"provenance"}.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from tdm_mbrl.controllers import run_closed_loop
from tdm_mbrl.controllers.casadi_mpc import CasadiPendulumMPC
from tdm_mbrl.harness import run_benchmark
from tdm_mbrl.records import block
from tdm_mbrl.seeds import parse_seeds
from tdm_mbrl.stats import f1, f2, seed_ranges

# Name -> constructor overrides on top of the defaults below.
VARIANTS: dict[str, dict[str, Any]] = {
    "default": {},  # horizon 60, poly angle cost, terminal weight 10, restarts "stuck", duals
    "naive": {"restarts": "never"},  # warm start only; zero-torque guess at the first step
    "first": {"restarts": "first"},  # multi-start on the first step only
    "always": {"restarts": "always"},  # multi-start at every step
    "no_duals": {"warm_start_duals": False},
    "cos": {"angle_cost": "cos"},
    "wrapped": {"angle_cost": "wrapped"},
    "tw1": {"terminal_weight": 1.0},
    "tw30": {"terminal_weight": 30.0},
    "h20": {"horizon": 20},
    "h40": {"horizon": 40},
    "h50": {"horizon": 50},
    "naive_h40": {"restarts": "never", "horizon": 40},
    "naive_h20": {"restarts": "never", "horizon": 20},
    # The stall (th ~ 2.7, u = -2, return ~ -1500): a local minimum that restarts fix ...
    "naive_h10": {"restarts": "never", "horizon": 10},
    "stuck_h10": {"horizon": 10},
    # ... and, without a terminal cost, the optimum of too short a problem, which they cannot.
    "naive_h30_cos_tw0": {
        "restarts": "never",
        "horizon": 30,
        "angle_cost": "cos",
        "terminal_weight": 0.0,
    },
    "stuck_h30_cos_tw0": {"horizon": 30, "angle_cost": "cos", "terminal_weight": 0.0},
}


@dataclass
class Args:
    seeds: int = 100
    """number of episodes, reset seeds seed_start .. seed_start + seeds - 1"""
    seed_start: int = 1000
    """first reset seed (tuning seeds from 1000: the reported runs use 0-99)"""
    seed_list: str = ""
    """comma-separated reset seeds; overrides seeds/seed_start when given"""
    variants: str = "default,naive,first"
    """comma-separated names from VARIANTS"""
    horizon: int = 60
    """default horizon (a variant may override it)"""
    custom: str = ""
    """extra variant "custom" from constructor overrides, e.g. restarts=never,horizon=20"""
    max_steps: int = 200
    """steps per episode (Pendulum-v1's time limit is 200)"""
    threads: int = 2
    """torch.set_num_threads"""
    progress: bool = True
    """show a tqdm bar per variant"""
    per_seed: bool = False
    """also report every episode's return"""
    quick: bool = False
    """a smoke run: the machine's fingerprint is the quick one (a 512 matmul), not comparable"""


def parse_overrides(text: str) -> dict[str, Any]:
    """ "a=1,b=x" -> {"a": 1, "b": "x"} (numbers and booleans are converted)."""
    out: dict[str, Any] = {}
    for item in filter(None, text.split(",")):
        key, _, value = item.partition("=")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


class Recorder:
    """The MPC as a controller for ``run_closed_loop``, keeping every step's solver stats and
    its predicted next state ``[th, thdot]`` (NaN where the MPC had no plan)."""

    def __init__(self, mpc: CasadiPendulumMPC) -> None:
        self.mpc = mpc
        self.stats: list[dict[str, Any]] = []
        self.predicted: list[np.ndarray] = []

    @property
    def failures(self) -> int:  # per episode: the MPC's count restarts at reset()
        return self.mpc.failures

    def reset(self) -> None:
        self.mpc.reset()

    def act(self, obs: np.ndarray) -> np.ndarray:
        action = self.mpc.act(obs)
        self.stats.append(self.mpc.stats[-1])
        pred = self.mpc.predicted_states
        self.predicted.append(np.full(2, np.nan) if pred is None else pred[1])
        return action


def reset_seeds(args: Args | Mapping[str, Any]) -> list[int]:
    """The episodes' reset seeds: ``seed_list``, else ``seeds`` from ``seed_start`` (of the
    arguments or of their record)."""
    a = dataclasses.asdict(args) if isinstance(args, Args) else args
    if a["seed_list"]:
        return parse_seeds(a["seed_list"])
    return list(range(a["seed_start"], a["seed_start"] + a["seeds"]))


def run_variant(name: str, args: Args) -> dict[str, Any]:
    overrides = parse_overrides(args.custom) if name == "custom" else VARIANTS[name]
    kwargs = {"horizon": args.horizon, **overrides}
    rec = Recorder(CasadiPendulumMPC(**kwargs))
    res = run_closed_loop(
        "Pendulum-v1", rec, reset_seeds(args), max_steps=args.max_steps, progress=args.progress
    )
    # The state Gymnasium reached after each step, from the observation [cos, sin, thdot].
    nxt = res.episodes["next", "observation"].double().numpy()
    th, thdot = np.arctan2(nxt[:, 1], nxt[:, 0]), nxt[:, 2]
    pred = np.stack(rec.predicted)  # (S, 2), in the same step order
    dth = (pred[:, 0] - th + np.pi) % (2 * np.pi) - np.pi
    pred_err = np.maximum(np.abs(dth), np.abs(pred[:, 1] - thdot))
    solve_ms = [s["solve_ms"] for s in rec.stats]
    r = res.returns
    out = {
        "kwargs": kwargs,
        "mean_return": float(r.mean()),
        "median_return": float(np.median(r)),
        "min_return": float(r.min()),
        "worst_seed": int(res.seeds[int(r.argmin())]),
        "episodes_below_-500": int((r < -500).sum()),
        "median_solve_ms": float(np.median(solve_ms)),
        "p95_solve_ms": float(np.percentile(solve_ms, 95)),
        "max_solve_ms": float(np.max(solve_ms)),
        "failures": int(res.failures.sum()),
        "multi_start_steps": int(sum(s["solves"] > 1 for s in rec.stats)),
        "max_first_state_error": float(np.nanmax(pred_err, initial=0.0)),
        "max_abs_thdot": float(np.abs(thdot).max()),
        "speed_clip_steps": int((np.abs(thdot) >= 8.0).sum()),
    }
    if args.per_seed:
        out["returns"] = [round(float(x), 2) for x in r]
    return out


def variant_names(args: Args) -> list[str]:
    """The variants to run: ``--variants`` and ``custom`` where ``--custom`` is given."""
    names = [n for n in args.variants.split(",") if n]
    if args.custom:
        names.append("custom")
    unknown = [n for n in names if n not in VARIANTS and n != "custom"]
    if unknown:
        raise ValueError(f"unknown variants {unknown}; known: {sorted(VARIANTS)}")
    return names


def measure(args: Args) -> dict[str, Any]:
    result = {"args": {**dataclasses.asdict(args), "threads": torch.get_num_threads()}}
    result["variants"] = {}
    for name in variant_names(args):
        result["variants"][name] = run_variant(name, args)
        print(name, json.dumps(result["variants"][name]), file=sys.stderr)
    return result


def tables(result: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The variants' returns, failures and solve times, and the seeds' use: reported (0-99)
    or tuning (from 1000)."""
    seeds = reset_seeds(result["args"])
    tuning = min(seeds) >= 1000
    rows = [
        [name, json.dumps(v["kwargs"]), f1(v["mean_return"]), f1(v["median_return"]),
         f1(v["min_return"]), v["episodes_below_-500"], v["failures"], f2(v["median_solve_ms"])]
        for name, v in result["variants"].items()
    ]  # fmt: skip
    columns = ["variant", "kwargs", "mean", "median", "worst", "episodes below -500",
               "solver failures", "median solve ms"]  # fmt: skip
    text = [f"CasADi variants on seeds {seed_ranges(seeds)}:"] if tuning else []
    used = "CasADi tuning" if tuning else "reported: CasADi NMPC"
    return [
        block(columns, rows, text=text),
        block(["seeds", "used for"], [[seed_ranges(seeds), used]], topics=["seeds"]),
    ]


def main(argv: Sequence[str] | Args | None = None) -> dict[str, Any]:
    """Run the benchmark on ``argv`` (default: the command line) or an ``Args``."""
    return run_benchmark(
        measure, Args, argv, description=__doc__.splitlines()[0], check=variant_names,
        tables=tables,
    )  # fmt: skip


if __name__ == "__main__":
    main()
