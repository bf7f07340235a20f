"""Collection speed: tdm_mbrl.envs.collect against a plain single-env Gymnasium loop.

Both collect the same number of random-action trajectories of the same horizon and keep the
data (the plain loop stacks its observations, actions and rewards per trajectory). They run
interleaved, ``repeats`` times each, in this process; the figures are medians. A small
warm-up collection first imports torch/tensordict and builds the envs once, so the timings
are collection throughput, not import time.

    python benchmarks/collect.py                                   # ~1 minute on 2 cores
    python benchmarks/collect.py --num-trajectories 16,4 --repeats 1   # smoke run

The last stdout line is one JSON object:
{"Pendulum-v1": {"collect_traj_per_s": .., "plain_traj_per_s": .., "ratio": ..},
 "HalfCheetah-v5": {...}, "threads": ..}
"""

from __future__ import annotations

import functools
import statistics
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from tdm_mbrl.envs import collect, get_task
from tdm_mbrl.harness import run_benchmark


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
        }
    result["threads"] = args.threads
    return result


def main(argv: Sequence[str] | Args | None = None) -> dict:
    """Run the benchmark on ``argv`` (default: the command line) or an ``Args``."""
    return run_benchmark(measure, Args, argv, description=__doc__.splitlines()[0], check=env_counts)


if __name__ == "__main__":
    main()
