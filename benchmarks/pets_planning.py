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

The record (its metrics, ``provenance`` and the ``tables`` worded from them by :func:`tables`)
is written to ``--results`` (``benchmarks/results/pets_planning/pendulum.json``; with ``--preset
quick``: ``<out-dir>/quick.json``) and is the last stdout line; progress goes to stderr.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import tyro

from tdm_mbrl import TrainConfig, collect, train_or_load
from tdm_mbrl.baselines import ProbabilisticEnsemble
from tdm_mbrl.controllers import MPPI, run_closed_loop
from tdm_mbrl.controllers.optim import MPPISettings
from tdm_mbrl.envs import ModelBasedEnv, PendulumDynamics, get_task
from tdm_mbrl.evaluate import paired_difference
from tdm_mbrl.harness import run_benchmark
from tdm_mbrl.records import block
from tdm_mbrl.seeds import data_reset_seed, parse_seeds
from tdm_mbrl.stats import f1, f2, g, mean_ci95, pm, ratio_claim, seed_ranges, signed, verdict

ENV_ID = "Pendulum-v1"
#: The particle count the planning cost of ``--particles`` is compared with.
BASELINE_PARTICLES = 1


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


def make_ensemble(args: Args, obs_dim: int, action_dim: int) -> ProbabilisticEnsemble:
    """PETS's ensemble of ``args`` (trajectory sampling, ``--particles`` per candidate)."""
    return ProbabilisticEnsemble(
        members=args.members, obs_dim=obs_dim, action_dim=action_dim, hidden=args.hidden,
        layers=args.layers, propagation="ts", particles=args.particles,
    ).to(args.device)  # fmt: skip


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
    model = make_ensemble(args, store.obs_dim, store.action_dim)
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
            "train_steps": cfg.steps,
            "train_trajectories": train.num_episodes,
            "data": {
                "seed": args.seed,
                "trajectories": args.num_trajectories,
                "first_reset_seed": data_reset_seed(args.seed, 0),
            },
        },
    )


def actions_of(result) -> np.ndarray:
    """Every episode's actions, ``(E, T, A)`` (the episodes of a check have equal lengths)."""
    return np.stack([result.episode(i)["action"].numpy() for i in range(len(result.seeds))])


def log(message: str) -> None:
    """A progress line, on stderr: stdout's last line is the record."""
    print(message, file=sys.stderr, flush=True)


def measure(args: Args) -> dict[str, Any]:
    """The checks, the planning cost and the closed loops of the module's docstring."""
    t_start = time.perf_counter()
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    seeds = parse_seeds(args.seeds)
    settings = dataclasses.asdict(args.planner)
    report: dict[str, Any] = {
        "env": ENV_ID,
        "threads": torch.get_num_threads(),
        "budget_cuts": budget_cuts(args),
        "note": "timings are wall clock on a machine shared with another job (contended)",
        "planner": settings,
    }

    model, _, report["ensemble"] = train_ensemble(args, out)
    log(f"ensemble {'reused' if report['ensemble']['reused'] else 'trained'} "
        f"({time.perf_counter() - t_start:.0f} s)")  # fmt: skip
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
    log(f"checks done ({time.perf_counter() - t_start:.0f} s)")

    # Planning cost per env-step, P particles against 1, on the same envs and steps.
    cost = {}
    timed = seeds[: args.num_envs]
    for p in (args.particles, BASELINE_PARTICLES):
        model.particles = p
        res = closed_loop(learned_env, timed, max_steps=args.timing_steps, progress=False,
                          num_envs=len(timed))  # fmt: skip
        cost[p] = res.summary()["ms_per_env_step"]
    model.particles = args.particles
    report["cost"] = {
        "envs_per_call": len(timed),
        "calls": args.timing_steps,
        f"ms_per_env_step_{args.particles}_particles": cost[args.particles],
        "ms_per_env_step_1_particle": cost[BASELINE_PARTICLES],
        "ratio": cost[args.particles] / cost[BASELINE_PARTICLES],
    }
    log(f"cost done ({time.perf_counter() - t_start:.0f} s)")

    # Closed loop on the real env: learned (PETS, P particles) against exact dynamics.
    summaries = {}
    for name, env in (("exact", exact_env), ("learned", learned_env)):
        t0 = time.perf_counter()
        res = closed_loop(
            env, seeds, max_steps=args.max_steps, progress=args.progress, num_envs=args.num_envs
        )
        summaries[name] = res.summary() | {"wall_s": time.perf_counter() - t0}
        log(f"{name}: mean return {summaries[name]['mean']:.1f} "
            f"({time.perf_counter() - t_start:.0f} s)")  # fmt: skip
    learned, exact = summaries["learned"]["returns"], summaries["exact"]["returns"]
    paired = None
    if len(seeds) > 1:
        # Bootstrap over the paired starts (as the main job reports it), and Student's t.
        paired = paired_difference(learned, exact)
        mean, half = mean_ci95(np.asarray(learned) - np.asarray(exact))
        paired["t_low"], paired["t_high"] = mean - half, mean + half
    learned_mean = summaries["learned"]["mean"]
    report["closed_loop"] = {
        "seeds": seeds,
        "num_envs": args.num_envs,
        "particles": args.particles,
        "controllers": summaries,
        "paired_learned_minus_exact": paired,
        # Returns are negative: exact / learned >= 0.98 is "learned within 2 % of exact".
        "exact_over_learned": summaries["exact"]["mean"] / learned_mean if learned_mean else None,
    }
    report["wall_s"] = time.perf_counter() - t_start
    return report


def config(args: Args) -> dict[str, Any]:
    """The provenance's configuration tree: the arguments, the planner's and each member's
    settings and the ensemble's configuration."""
    task = get_task(ENV_ID)
    ensemble = make_ensemble(args, task.obs_dim, task.action_dim).config_dict()
    return {"args": args, "mppi": args.planner, "train": args.train, "ensemble": ensemble}


def results_path(args: Args) -> Path:
    """Where the record goes: ``--results``, or ``<out-dir>/quick.json`` for a smoke run."""
    return Path(args.out_dir) / "quick.json" if args.quick else Path(args.results)


#: What each planner of the closed loop plans through.
PLANNERS = {
    "learned": "PETS's ensemble (trajectory sampling)",
    "exact": "the exact PendulumDynamics",
}


def _closed_loop_block(result: Mapping[str, Any]) -> dict[str, Any]:
    loop, ens, mppi = result["closed_loop"], result["ensemble"], result["planner"]
    cfg, data, seeds = ens["config"], ens["data"], loop["seeds"]
    rows = []
    for name, through in PLANNERS.items():
        s = loop["controllers"][name]
        rows.append([
            f"MPPI, {name}", through, pm(*mean_ci95(s["returns"]), f1), f1(s["median"]),
            f1(s["min"]), g(s["success_rate"]), f2(s["ms_per_env_step"]), f1(s["wall_s"]),
        ])  # fmt: skip
    columns = ["planner", "plans through", "return (mean ± 95 % CI)", "median", "worst",
               "success rate", "ms/env-step", "wall s"]  # fmt: skip
    trained = (
        "reused from the train-or-load cache"
        if ens["reused"]
        else f"trained in {f1(ens['train_s'])} s"
    )
    text = [
        f"{result['env']}, {g(len(seeds))} real episodes per planner from the same reset seeds "
        f"({seed_ranges(seeds)}), {g(loop['num_envs'])} envs planned in one batched pass; "
        "closed-loop return, higher is better. Both planners are the same MPPI "
        f"({g(mppi['num_samples'])} candidates, horizon {g(mppi['horizon'])}, temperature "
        f"{g(mppi['temperature'])}, noise {g(mppi['noise_sigma'])}, {g(mppi['iterations'])} "
        f"iteration(s), planner seed {g(mppi['seed'])}) behind the same ModelBasedEnv: "
        f"through PETS's ensemble ({g(cfg['members'])} members of {g(cfg['layers'])}×"
        f"{g(cfg['hidden'])}, {g(ens['params'])} parameters, {g(loop['particles'])} particles "
        f"per candidate, each on one member for the whole horizon; {g(ens['train_steps'])} "
        f"training steps per member on {g(ens['train_trajectories'])} of "
        f"{g(data['trajectories'])} random-action trajectories of data seed {g(data['seed'])}; "
        f"{trained}) and through the exact dynamics. The 95 % CI is Student's t over the "
        "reset seeds:"
    ]
    notes = []
    paired, ratio = loop["paired_learned_minus_exact"], loop["exact_over_learned"]
    if paired is not None:
        n = g(paired["n"])
        notes += [
            f"- Learned − exact return, paired over the {n} starts: {signed(paired['mean'])} "
            f"(95 % bootstrap CI {signed(paired['low'])} to {signed(paired['high'])}): "
            f"{verdict(paired['low'], paired['high'])}.",
            f"- The same difference with Student's t over the {n} pairs: "
            f"{signed(paired['t_low'])} to {signed(paired['t_high'])}: "
            f"{verdict(paired['t_low'], paired['t_high'])}.",
        ]
    else:
        notes.append("- One reset seed: no paired interval of learned − exact.")
    if ratio is not None:
        notes.append(f"- Exact ÷ learned mean return: {g(ratio, 4)}, {ratio_claim(ratio, paired)}.")
    if result["budget_cuts"]:
        notes.append("Cut from the main job's settings to fit the compute budget:")
        notes += [f"- {cut}" for cut in result["budget_cuts"]]
    return block(columns, rows, text=text, notes=notes)


def _checks_block(result: Mapping[str, Any]) -> dict[str, Any]:
    rep, both = result["reproducibility"], result["batched_vs_alone"]
    global_seeds = " and ".join(g(s) for s in rep["global_seeds"])
    rows = [
        [f"the same planner seeds under global torch seeds {global_seeds}",
         seed_ranges(rep["seeds"]), g(rep["steps"]), g(rep["max_abs_action_diff"]),
         "identical actions" if rep["max_abs_action_diff"] == 0 else "the actions differ"],
        ["the envs planned in one batched pass against each env planned alone",
         seed_ranges(both["seeds"]), g(both["steps"]), g(both["max_abs_action_diff"]),
         "identical actions" if both["max_abs_action_diff"] == 0 else "the actions differ"],
    ]  # fmt: skip
    text = [
        "MPPI through the ensemble, closed loop on the real env: its noise comes from the "
        "planner's per-env generators, seeded by the planner's seed, so neither the global "
        "torch seed nor the batch an env is planned in should change its actions:"
    ]
    columns = ["check", "reset seeds", "steps", "largest |action difference|", "reading"]
    return block(columns, rows, title="Checks", text=text)


def _cost_block(result: Mapping[str, Any]) -> dict[str, Any]:
    cost, p = result["cost"], result["closed_loop"]["particles"]
    rows = [
        [g(p), f2(cost[f"ms_per_env_step_{p}_particles"])],
        [g(BASELINE_PARTICLES), f2(cost["ms_per_env_step_1_particle"])],
    ]
    text = [
        "Planning time of MPPI through the ensemble per env-step (a call's time over the envs "
        f"it plans for, the median of {g(cost['calls'])} calls of {g(cost['envs_per_call'])} "
        f"envs each), with {g(p)} particles per candidate and with {g(BASELINE_PARTICLES)}, on "
        "the same envs and steps:"
    ]
    notes = [
        f"- {g(p)} particles cost {g(cost['ratio'])}× the planning time of "
        f"{g(BASELINE_PARTICLES)}.",
        f"- The whole run took {f1(result['wall_s'])} s at {g(result['threads'])} thread(s); "
        f"{result['note']}.",
    ]
    return block(["particles per candidate", "ms/env-step"], rows, title="Planning cost",
                 text=text, notes=notes)  # fmt: skip


def _seeds_block(result: Mapping[str, Any]) -> dict[str, Any]:
    data = result["ensemble"]["data"]
    rows = [
        [seed_ranges(result["closed_loop"]["seeds"]),
         f"reported: PETS planning's {result['env']} closed loops (learned and exact MPPI)"],
        [f"from {g(data['first_reset_seed'])} on",
         f"the PETS planning ensemble's training data (data seed {g(data['seed'])})"],
    ]  # fmt: skip
    return block(["seeds", "used for"], rows, topics=["seeds"])


def tables(result: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The record's blocks, worded from ``result`` (what :func:`measure` returns) alone:

    - the closed-loop returns of MPPI through the ensemble and through the exact dynamics,
      one row per planner (mean ± the 95 % CI over the reset seeds, median, worst, success
      rate, time), with what ran, the paired difference learned − exact read with
      :func:`~tdm_mbrl.stats.verdict` (bootstrap and Student's t intervals), exact ÷ learned
      read with :func:`~tdm_mbrl.stats.ratio_claim`, and the budget's cuts;
    - the checks: the largest action difference under two global torch seeds, and batched
      against alone;
    - the planning cost per env-step with ``--particles`` against 1 particle, and the run's
      wall time;
    - the reset seeds it used, for the page of seeds.
    """
    return [
        _closed_loop_block(result),
        _checks_block(result),
        _cost_block(result),
        _seeds_block(result),
    ]


def main(argv: Sequence[str] | Args | None = None) -> dict[str, Any]:
    """Run the benchmark on ``argv`` (default: the command line) or an ``Args``; returns the
    record it wrote."""
    return run_benchmark(
        measure, Args, argv, description=__doc__, presets=PRESETS, results=results_path,
        tables=tables, config=config,
    )  # fmt: skip


if __name__ == "__main__":
    main()
