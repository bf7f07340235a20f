"""MPPI through PETS's probabilistic ensemble on Pendulum-v1: seeded particles, their cost, and
the closed-loop return against exact dynamics.

The ensemble (PETS's members, as ``examples/reproduce_paper.py`` builds them) is trained with
the train-or-load cache on the random-action data of ``examples/mppi_pendulum.py`` (the same
collection settings and seed; training starts are reset from 10^9 up, so no evaluation seed is
one). MPPI plans through it by trajectory sampling, ``--particles`` per candidate, each
particle on one member for the whole horizon, and scores a candidate by the mean return of its
particles. Measured in one run:

- ``reproducibility``: the actions of the same planner seeds under two global torch seeds
  (their largest difference must be 0: the noise comes from the planner's per-env generators);
- ``batched_vs_alone``: envs planned together against each env planned alone;
- ``cost``: planning ms per env-step with ``--particles`` against 1 particle;
- ``closed_loop``: the real return over ``--seeds`` of MPPI through the ensemble and of the same
  MPPI through the exact ``PendulumDynamics`` behind the same ``ModelBasedEnv``, and their
  paired difference (learned - exact) with 95 % intervals.

The default run is cut to fit about 25 minutes of one thread on a small 2-core machine (the JSON
lists each cut under ``"budget_cuts"``): fewer training steps, fewer MPPI candidates (for both
planners), fewer evaluation seeds.

    python benchmarks/pets_planning.py                   # the default run, writes the JSON below
    python benchmarks/pets_planning.py --preset quick    # smoke run (seconds), writes to --out-dir

Settings are the library's, nested: ``--train.*`` (TrainConfig of each member) and
``--planner.*`` (MPPISettings, for the learned and the exact planner alike).

Last stdout line: the JSON written to ``--results``
(``benchmarks/results/pets_planning/pendulum.json``).
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import tyro

from tdm_mbrl import TrainConfig, collect, train_or_load
from tdm_mbrl.args import parse_args
from tdm_mbrl.baselines import ProbabilisticEnsemble
from tdm_mbrl.controllers import MPPI, run_closed_loop
from tdm_mbrl.controllers.optim import MPPISettings
from tdm_mbrl.envs import ModelBasedEnv, PendulumDynamics
from tdm_mbrl.evaluate import paired_difference
from tdm_mbrl.provenance import provenance
from tdm_mbrl.records import json_safe, write_json
from tdm_mbrl.seeds import parse_seeds
from tdm_mbrl.stats import mean_ci95

ENV_ID = "Pendulum-v1"


@dataclass
class Args:
    """MPPI through PETS's probabilistic ensemble on Pendulum-v1."""

    out_dir: str = "outputs/pets_planning"
    """data and the ensemble's train-or-load cache go here"""
    results: str = "benchmarks/results/pets_planning/pendulum.json"
    """where the JSON is written (with --preset quick: <out-dir>/quick.json)"""
    seeds: str = "0-19"
    """closed-loop reset seeds (cut from 0-49 to fit the budget)"""
    num_trajectories: int = 1000
    """random-action trajectories (200 steps each), as examples/mppi_pendulum.py"""
    members: int = 5
    """ensemble members (PETS: 5)"""
    hidden: int = 200
    """width of each member (PETS: 200)"""
    layers: int = 4
    """hidden layers of each member (PETS: 4)"""
    particles: int = 20
    """trajectory-sampling particles per candidate (PETS, mbrl-lib: 20)"""
    num_envs: int = 20
    """real envs of a closed loop, planned in one batched pass"""
    max_steps: int | None = None
    """steps per closed-loop episode (None: the env's 200)"""
    check_steps: int = 10
    """closed-loop steps of the reproducibility and batched-vs-alone checks"""
    check_envs: int = 3
    """envs (seeds 0..) of those checks"""
    timing_steps: int = 5
    """planner calls timed for each particle count"""
    threads: int = 1
    """torch.set_num_threads"""
    device: str = "cpu"
    """torch device of the models and planners"""
    seed: int = 0
    """seed of the data, its split and the ensemble's initial weights"""
    progress: bool = True
    """tqdm bars on stderr (training's: --train.progress)"""
    quick: tyro.conf.Suppress[bool] = False
    """a smoke run (set by --preset quick)"""
    train: TrainConfig = field(
        # steps cut to fit the budget; batch_size: transitions (reproduce_paper's 1024)
        default_factory=lambda: TrainConfig(
            **TrainConfig.schedule(500), batch_size=1024, loss="gaussian_nll"
        )
    )
    """each member's training"""
    planner: MPPISettings = field(
        # num_samples cut to fit the budget, for both planners
        default_factory=lambda: MPPISettings(num_samples=32, noise_sigma=2.0)
    )
    """MPPI through the ensemble and through the exact dynamics"""


def quick() -> Args:
    """The smoke run: tiny data, model, planner and episodes."""
    base = Args()
    return dataclasses.replace(
        base,
        seeds="0-1",
        num_trajectories=6,
        members=2,
        hidden=16,
        layers=1,
        particles=4,
        num_envs=2,
        max_steps=20,
        check_steps=3,
        check_envs=2,
        timing_steps=2,
        progress=False,
        quick=True,
        train=dataclasses.replace(
            base.train, **TrainConfig.schedule(3), batch_size=64, progress=False
        ),
        planner=dataclasses.replace(base.planner, horizon=5, num_samples=8),
    )


PRESETS = {"quick": quick}


def budget_cuts(args: Args) -> list[str]:
    """What the run cut from the main job's settings to fit its compute budget."""
    cuts = []
    full, planner = MPPISettings(), args.planner
    if args.train.steps < 4000:
        cuts.append(
            f"ensemble training: {args.train.steps} steps per member "
            "(examples/reproduce_paper.py trains Pendulum-v1's ensemble for 4000)"
        )
    if planner.num_samples < full.num_samples or planner.horizon < full.horizon:
        cuts.append(
            f"MPPI: {planner.num_samples} candidates, horizon {planner.horizon} for both the "
            f"learned and the exact planner (MPPISettings: {full.num_samples}, {full.horizon})"
        )
    if len(parse_seeds(args.seeds)) < 50:
        cuts.append(f"evaluation seeds {args.seeds} (planned: 0-49)")
    return cuts


def train_ensemble(
    args: Args, out: Path
) -> tuple[ProbabilisticEnsemble, TrainConfig, dict[str, Any]]:
    """PETS's ensemble on examples/mppi_pendulum.py's data, trained or reused from the cache."""
    store = collect(
        ENV_ID,
        args.num_trajectories,
        seed=args.seed,
        path=out / "data" / f"{ENV_ID}_random_n{args.num_trajectories}_s{args.seed}",
        num_workers=1,
        progress=args.progress,
    )
    train, val = store.split((0.95, 0.05), seed=args.seed)
    cfg = args.train
    torch.manual_seed(args.seed)  # the initial weights are part of the cache key
    model = ProbabilisticEnsemble(
        members=args.members, obs_dim=store.obs_dim, action_dim=store.action_dim,
        hidden=args.hidden, layers=args.layers, propagation="ts", particles=args.particles,
    ).to(args.device)  # fmt: skip
    t0 = time.perf_counter()
    model, info = train_or_load(
        model, train, cfg, out / "models", val_data=val, fit=ProbabilisticEnsemble.fit,
        method="pets_ensemble",
    )  # fmt: skip
    return (
        model,
        cfg,
        {
            "path": info["path"],
            "reused": info["reused"],
            "train_s": None if info["reused"] else time.perf_counter() - t0,
            "config": model.config_dict(),
            "params": model.num_params(),
            "train_trajectories": train.num_episodes,
        },
    )


def actions_of(result) -> np.ndarray:
    """Every episode's actions, ``(E, T, A)`` (the episodes of a check have equal lengths)."""
    return np.stack([result.episode(i)["action"].numpy() for i in range(len(result.seeds))])


def main(args: Args) -> dict[str, Any]:
    torch.set_num_threads(args.threads)
    t_start = time.perf_counter()
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    results = out / "quick.json" if args.quick else Path(args.results)
    seeds = parse_seeds(args.seeds)
    mppi = args.planner
    settings = dataclasses.asdict(mppi)
    report: dict[str, Any] = {
        "env": ENV_ID,
        "threads": torch.get_num_threads(),
        "budget_cuts": budget_cuts(args),
        "note": "timings are wall clock on a machine shared with another job (contended)",
    }

    model, train_cfg, report["ensemble"] = train_ensemble(args, out)
    log = f"ensemble {'reused' if report['ensemble']['reused'] else 'trained'}"
    print(f"{log} ({time.perf_counter() - t_start:.0f} s)", flush=True)
    learned_env = ModelBasedEnv(model, ENV_ID, device=args.device)
    exact_env = ModelBasedEnv(PendulumDynamics(), ENV_ID, device=args.device)

    def closed_loop(env: ModelBasedEnv, seed_list: list[int], **kw: Any):
        return run_closed_loop(ENV_ID, MPPI(env, **settings), seed_list, **kw)

    # The same planner seeds under two global torch seeds: identical actions.
    check = seeds[: args.check_envs]
    runs = []
    for global_seed in (1, 2):
        torch.manual_seed(global_seed)
        runs.append(actions_of(closed_loop(learned_env, check, max_steps=args.check_steps,
                                           progress=False, num_envs=len(check))))  # fmt: skip
    report["reproducibility"] = {
        "global_seeds": [1, 2],
        "seeds": check,
        "steps": args.check_steps,
        "max_abs_action_diff": float(np.abs(runs[0] - runs[1]).max()),
    }
    # The envs planned together against each planned alone (the same planner seed).
    alone = actions_of(closed_loop(learned_env, check, max_steps=args.check_steps,
                                   progress=False, num_envs=1))  # fmt: skip
    report["batched_vs_alone"] = {
        "seeds": check,
        "steps": args.check_steps,
        "max_abs_action_diff": float(np.abs(runs[0] - alone).max()),
    }
    print(f"checks done ({time.perf_counter() - t_start:.0f} s)", flush=True)

    # Planning cost per env-step, P particles against 1, on the same envs and steps.
    cost = {}
    timed = seeds[: args.num_envs]
    for p in (args.particles, 1):
        model.particles = p
        res = closed_loop(learned_env, timed, max_steps=args.timing_steps, progress=False,
                          num_envs=len(timed))  # fmt: skip
        cost[p] = res.summary()["ms_per_env_step"]
    model.particles = args.particles
    report["cost"] = {
        "envs_per_call": len(timed),
        "calls": args.timing_steps,
        f"ms_per_env_step_{args.particles}_particles": cost[args.particles],
        "ms_per_env_step_1_particle": cost[1],
        "ratio": cost[args.particles] / cost[1],
    }
    print(f"cost done ({time.perf_counter() - t_start:.0f} s)", flush=True)

    # Closed loop on the real env: learned (PETS, P particles) against exact dynamics.
    summaries = {}
    for name, env in (("exact", exact_env), ("learned", learned_env)):
        t0 = time.perf_counter()
        res = closed_loop(
            env, seeds, max_steps=args.max_steps, progress=args.progress, num_envs=args.num_envs
        )
        summaries[name] = res.summary() | {"wall_s": time.perf_counter() - t0}
        print(f"{name}: mean return {summaries[name]['mean']:.1f} "
              f"({time.perf_counter() - t_start:.0f} s)", flush=True)  # fmt: skip
    learned, exact = summaries["learned"]["returns"], summaries["exact"]["returns"]
    paired = None
    if len(seeds) > 1:
        # Bootstrap over the paired starts (as the main job reports it), and Student's t.
        paired = paired_difference(learned, exact)
        mean, half = mean_ci95(np.asarray(learned) - np.asarray(exact))
        paired["t_low"], paired["t_high"] = mean - half, mean + half
    report["closed_loop"] = {
        "seeds": seeds,
        "num_envs": args.num_envs,
        "particles": args.particles,
        "controllers": summaries,
        "paired_learned_minus_exact": paired,
    }
    report["wall_s"] = time.perf_counter() - t_start
    report["provenance"] = provenance(
        {"args": args, "mppi": mppi, "train": train_cfg, "ensemble": model.config_dict()},
        device=args.device,
        quick=args.quick,
    )
    results.parent.mkdir(parents=True, exist_ok=True)
    write_json(results, report)
    print(json.dumps(json_safe(report)))
    return report


if __name__ == "__main__":
    main(parse_args(Args, description=__doc__, presets=PRESETS))
