"""Collection speed: tdm_mbrl.envs.collect against a plain single-env Gymnasium loop.

Both collect the same number of random-action trajectories of the same horizon and keep the
data (the plain loop stacks its observations, actions and rewards per trajectory). They run
interleaved, ``repeats`` times each, in this process; the figures are medians. A small
warm-up collection first imports torch/tensordict and builds the envs once, so the timings
are collection throughput, not import time.

    python benchmarks/collect.py                                   # ~1 minute on 2 cores
    python benchmarks/collect.py --num-trajectories 16,4 --repeats 1   # smoke run

The last stdout line is one JSON object:
{"Pendulum-v1": {"collect_traj_per_s": .., "plain_traj_per_s": .., "ratio": ..,
                 "num_trajectories": .., "collect_runs": [..], "plain_runs": [..]},
 "HalfCheetah-v5": {...}, "threads": .., "device": "cpu", "args": {...}, "tables": [...]}
(``*_runs``: the traj/s of each repeat; the figures are their medians). The tables
(:func:`tables`) word this run's own figures.
"""

from __future__ import annotations

import functools
import statistics
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from tdm_mbrl.envs import collect, get_task
from tdm_mbrl.harness import run_benchmark
from tdm_mbrl.records import block
from tdm_mbrl.stats import f2, g


@dataclass
class Args:
    envs: str = "Pendulum-v1,HalfCheetah-v5"
    """comma-separated env ids"""
    num_trajectories: str = "512,256"
    """comma-separated trajectories per measurement, one per env"""
    horizon: int = 200
    """steps per trajectory"""
    num_workers: int = 2
    """collect's num_workers (processes, this one included)"""
    repeats: int = 3
    """measurements of each method, interleaved"""
    threads: int = 2
    """torch threads"""
    quick: bool = False
    """a smoke run: the machine's fingerprint is the quick one (a 512 matmul), not comparable"""


def plain_loop(env_id: str, num_trajectories: int, horizon: int) -> None:
    """What one writes without a collector: one env, ``env.action_space.sample()``."""
    env = get_task(env_id).make_env()
    trajectories = []
    for i in range(num_trajectories):
        obs, _ = env.reset(seed=i)
        env.action_space.seed(i)
        observations, actions, rewards = [obs], [], []
        for _ in range(horizon):
            action = env.action_space.sample()
            obs, reward, terminated, truncated, _ = env.step(action)
            observations.append(obs)
            actions.append(action)
            rewards.append(reward)
            if terminated or truncated:
                break
        trajectories.append((np.stack(observations), np.stack(actions), np.array(rewards)))
    env.close()


def rate(fn, num_trajectories: int) -> float:
    start = time.perf_counter()
    fn()
    return num_trajectories / (time.perf_counter() - start)


def env_counts(args: Args) -> list[tuple[str, int]]:
    """The (env id, trajectories) pairs of ``--envs`` and ``--num-trajectories``."""
    envs = args.envs.split(",")
    counts = [int(n) for n in args.num_trajectories.split(",")]
    if len(counts) != len(envs):
        raise ValueError(f"give one trajectory count per env: {envs} vs {counts}")
    return list(zip(envs, counts, strict=True))


def measure(args: Args) -> dict:
    result: dict = {}
    for env_id, n in env_counts(args):
        collect(env_id, 2, horizon=5, num_workers=args.num_workers, progress=False)  # warm-up
        plain, fast = [], []
        for rep in range(args.repeats):
            plain.append(rate(functools.partial(plain_loop, env_id, n, args.horizon), n))
            run = functools.partial(
                collect, env_id, n, args.horizon, num_workers=args.num_workers, progress=False
            )
            fast.append(rate(run, n))
            print(
                f"{env_id} repeat {rep}: plain {plain[-1]:.1f} traj/s, "
                f"collect {fast[-1]:.1f} traj/s",
                flush=True,
            )
        collect_rate, plain_rate = statistics.median(fast), statistics.median(plain)
        result[env_id] = {
            "collect_traj_per_s": round(collect_rate, 2),
            "plain_traj_per_s": round(plain_rate, 2),
            "ratio": round(collect_rate / plain_rate, 3),
            "num_trajectories": n,
            "collect_runs": [round(r, 2) for r in fast],
            "plain_runs": [round(r, 2) for r in plain],
        }
    result["threads"] = args.threads
    result["device"] = "cpu"  # the envs step on the CPU; collect has no torch device
    result["args"] = asdict(args)
    return result


def _count(n: int, what: str) -> str:
    return f"{g(n)} {what}" + ("" if n == 1 else "s")


def _rate(x: float) -> str:
    """A rate: whole numbers from 100 up (no exponent), else 3 significant figures."""
    return f"{x:.0f}" if abs(x) >= 100 else g(x)


def _spread(runs: Sequence[float]) -> str:
    """The range of the repeats, or a dash where there was one (no spread)."""
    return f"{_rate(min(runs))}–{_rate(max(runs))}" if len(runs) > 1 else "–"


def tables(result: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The record's block, worded from ``result`` (what :func:`measure` returns) alone: per
    env, the median trajectories per second of ``collect`` and of the plain loop with the
    range of the repeats, and their ratio; the text says what ran, at how many threads on
    which device, and the notes what the ratio compares."""
    args = result["args"]
    rows = []
    for env_id in args["envs"].split(","):
        v = result[env_id]
        rows.append([env_id, g(v["num_trajectories"]), _rate(v["collect_traj_per_s"]),
                     _spread(v["collect_runs"]), _rate(v["plain_traj_per_s"]),
                     _spread(v["plain_runs"]), f2(v["ratio"])])  # fmt: skip
    columns = ["env", "trajectories", "collect traj/s (median)", "collect min–max",
               "plain loop traj/s (median)", "plain loop min–max", "ratio"]  # fmt: skip
    text = [
        f"`benchmarks/collect.py`: random-action trajectories of {g(args['horizon'])} steps, "
        f"kept as data: `collect` with num_workers={g(args['num_workers'])} (processes, this "
        "one included) against a plain single-env Gymnasium loop that stacks each "
        f"trajectory's arrays; {_count(args['repeats'], 'measurement')} of each, interleaved, "
        f"after a warm-up collection, at {_count(result['threads'], 'torch thread')} on "
        f"{result['device']}:"
    ]
    notes = [
        "- ratio: `collect`'s median traj/s ÷ the plain loop's median traj/s, both timed "
        "(wall clock, `collect`'s worker processes included) from this process on the same "
        "machine."
    ]
    if args["repeats"] == 1:
        notes.append("- One measurement of each: a single timing, no spread.")
    return [block(columns, rows, text=text, notes=notes)]


def main(argv: Sequence[str] | Args | None = None) -> dict:
    """Run the benchmark on ``argv`` (default: the command line) or an ``Args``."""
    return run_benchmark(
        measure, Args, argv, description=__doc__.splitlines()[0], check=env_counts,
        tables=tables,
    )  # fmt: skip


if __name__ == "__main__":
    main()
