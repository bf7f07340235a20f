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
import json
import statistics
import sys
import time
from dataclasses import dataclass

import numpy as np
import torch

from tdm_mbrl.args import parse_args
from tdm_mbrl.envs import collect, get_task
from tdm_mbrl.provenance import provenance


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


def main(argv: list[str]) -> dict:
    args = parse_args(Args, argv, __doc__.splitlines()[0])
    torch.set_num_threads(args.threads)
    envs = args.envs.split(",")
    counts = [int(n) for n in args.num_trajectories.split(",")]
    if len(counts) != len(envs):
        raise ValueError(f"give one trajectory count per env: {envs} vs {counts}")
    result: dict = {}
    for env_id, n in zip(envs, counts, strict=True):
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
    result["provenance"] = provenance({"args": args}, quick=args.quick)
    return result


if __name__ == "__main__":
    print(json.dumps(main(sys.argv[1:])))
