"""Tune CasadiPendulumMPC on the real Gymnasium Pendulum-v1: return, solve time, failures.

Every variant runs the same seeded episodes (``env.reset(seed=s)``). Besides the return it
checks that the plan agrees with the real env: the first predicted state against the state
Gymnasium actually reaches.

    python benchmarks/casadi_mpc.py --seeds 100 --variants first,stuck,always
    python benchmarks/casadi_mpc.py --seeds 2 --max-steps 50    # smoke run

The last stdout line is one JSON object: {"args": ..., "variants": {name: figures}}.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from tqdm import tqdm

from tdm_mbrl.controllers.casadi_mpc import CasadiPendulumMPC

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
    seed_start: int = 0
    """first reset seed"""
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


def parse_args(argv: list[str]) -> Args:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for f in dataclasses.fields(Args):
        flag = "--" + f.name.replace("_", "-")
        if f.type in ("bool", bool):
            parser.add_argument(flag, type=lambda s: s.lower() in ("1", "true", "yes"))
        else:
            parser.add_argument(flag, type=type(f.default))
        parser.set_defaults(**{f.name: f.default})
    return Args(**vars(parser.parse_args(argv)))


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


def run_variant(name: str, args: Args) -> dict[str, Any]:
    overrides = parse_overrides(args.custom) if name == "custom" else VARIANTS[name]
    kwargs = {"horizon": args.horizon, **overrides}
    mpc = CasadiPendulumMPC(**kwargs)
    env = gym.make("Pendulum-v1")
    returns, solve_ms, failures, restart_steps = [], [], 0, 0
    max_pred_err, max_speed, clip_steps = 0.0, 0.0, 0
    if args.seed_list:
        seeds = [int(s) for s in args.seed_list.split(",")]
    else:
        seeds = list(range(args.seed_start, args.seed_start + args.seeds))
    for seed in tqdm(seeds, desc=name, disable=not args.progress, file=sys.stderr):
        obs, _ = env.reset(seed=seed)
        mpc.reset()
        total = 0.0
        for _ in range(args.max_steps):
            action = mpc.act(obs)
            pred = None if mpc.predicted_states is None else mpc.predicted_states[1]
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            th, thdot = env.unwrapped.state
            max_speed = max(max_speed, abs(thdot))
            clip_steps += abs(thdot) >= 8.0
            if pred is not None:
                dth = (pred[0] - th + math.pi) % (2 * math.pi) - math.pi
                max_pred_err = max(max_pred_err, abs(dth), abs(pred[1] - thdot))
            if terminated or truncated:
                break
        returns.append(total)
        solve_ms += [s["solve_ms"] for s in mpc.stats]
        failures += mpc.failures
        restart_steps += sum(s["solves"] > 1 for s in mpc.stats)
    r = np.asarray(returns)
    out = {
        "kwargs": kwargs,
        "mean_return": float(r.mean()),
        "median_return": float(np.median(r)),
        "min_return": float(r.min()),
        "worst_seed": int(seeds[int(r.argmin())]),
        "episodes_below_-500": int((r < -500).sum()),
        "median_solve_ms": float(np.median(solve_ms)),
        "p95_solve_ms": float(np.percentile(solve_ms, 95)),
        "max_solve_ms": float(np.max(solve_ms)),
        "failures": failures,
        "multi_start_steps": int(restart_steps),
        "max_first_state_error": max_pred_err,
        "max_abs_thdot": float(max_speed),
        "speed_clip_steps": int(clip_steps),
    }
    if args.per_seed:
        out["returns"] = [round(x, 2) for x in returns]
    return out


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    torch.set_num_threads(args.threads)
    names = [n for n in args.variants.split(",") if n]
    if args.custom:
        names.append("custom")
    unknown = [n for n in names if n not in VARIANTS and n != "custom"]
    if unknown:
        raise ValueError(f"unknown variants {unknown}; known: {sorted(VARIANTS)}")
    result = {"args": {**dataclasses.asdict(args), "threads": torch.get_num_threads()}}
    result["variants"] = {}
    for name in names:
        result["variants"][name] = run_variant(name, args)
        print(name, json.dumps(result["variants"][name]), file=sys.stderr)
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
