"""Closed-loop return of MPPI and CEM with exact and learned dynamics, and a random baseline.

Every controller runs the same seeded real Gymnasium episodes. The exact and the learned
planners share all planner settings and differ only in the dynamics inside the
``ModelBasedEnv``: ``PendulumDynamics`` or a ``TransformerWorldModel``. Without
``--checkpoint`` a world model is trained first with the project's defaults (random-policy data),
or loaded from the train-or-load cache under ``<out_dir>/models`` when that exact run was done.

    python benchmarks/closed_loop.py --seeds 0-99                     # the full comparison
    python benchmarks/closed_loop.py --seeds 0-99 --num-envs 1        # the same, one env at a time
    python benchmarks/closed_loop.py --checkpoint outputs/closed_loop/models/TransformerWorldModel-<hash>.pt
    python benchmarks/closed_loop.py --seeds 0-1 --max-steps 20 --train-trajectories 8 \\
        --train.steps 5 --train.warmup-steps 0 --train.val-every 1 --quick  # smoke run

Settings are the library's, nested: ``--mppi.*`` (MPPISettings) and ``--cem.*`` (CEMSettings),
shared by the exact and the learned planner; ``--model.*`` (WorldModelConfig; its dimensions are
the env's) and ``--train.*`` (TrainConfig) of the default model.

Every controller plans ``--num-envs`` real envs at once (batched MPPI and CEM: one imagined
pass of ``num_envs x N`` candidates per step); each seed's episode is the one a single env
would give. With ``--num-envs`` above 1 the first ``--serial-seeds`` seeds also run one env at
a time in the same run, for ``"speedup"`` (batched episodes per second over serial ones) and
``"serial_max_abs_diff"`` (the largest return difference on those seeds).

Last stdout line: JSON ``{"env", "seeds", "threads", "num_envs", "wall_s", "settings",
"controllers": {name: {"mean", "median", "std", "min", "ms_per_step", "returns",
"episodes_per_s", "wall_s", ["serial_episodes_per_s", "speedup", "serial_max_abs_diff"]}}}``;
``ms_per_step`` is the time of one call for all the envs; a controller's ``wall_s`` is its
batched run alone, the top-level ``wall_s`` includes the serial checks. ``"paired_learned_minus_exact"``
gives, per planner, the mean paired return difference with a 95 % bootstrap interval, and
``"provenance"`` the configuration, code version and machine speed.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from tdm_mbrl import TrainConfig, TransformerWorldModel, WorldModelConfig
from tdm_mbrl.cache import train_or_load
from tdm_mbrl.controllers import RandomPolicy, make_planner, run_closed_loop
from tdm_mbrl.controllers.optim import CEMSettings, MPPISettings
from tdm_mbrl.envs import ModelBasedEnv, PendulumDynamics, collect, get_task
from tdm_mbrl.evaluate import paired_difference
from tdm_mbrl.harness import run_benchmark
from tdm_mbrl.records import block
from tdm_mbrl.seeds import parse_seeds
from tdm_mbrl.stats import f1, f2, g, ratio_claim, seed_ranges, signed, verdict

CONTROLLERS = ("mppi_exact", "mppi_learned", "cem_exact", "cem_learned", "random")


@dataclass
class Args:
    """Closed-loop return of MPPI and CEM with exact and learned dynamics, and random actions."""

    env: str = "Pendulum-v1"
    """gymnasium id (exact dynamics exist for Pendulum-v1 only)"""
    seeds: str = "0-99"
    """reset seeds: a range 0-99 or a list 1,5,9"""
    controllers: str = ",".join(CONTROLLERS)
    """comma-separated subset of mppi_exact, mppi_learned, cem_exact, cem_learned, random"""
    max_steps: int | None = None
    """steps per episode (None: the env's time limit, 200 for Pendulum-v1)"""
    num_envs: int = 50
    """real envs stepped in lockstep, planned in one batched pass"""
    serial_seeds: int = 4
    """with num_envs > 1: the first this many seeds also run one env at a time (0: skip)"""
    checkpoint: str | None = None
    """TransformerWorldModel checkpoint; None: train one and save it to <out_dir>"""
    real_context: int | None = 8
    """real steps the learned model's context keeps (ModelBasedEnv real_context)"""
    train_trajectories: int = 1000
    """random-policy episodes collected to train the default model"""
    data_seed: int = 0
    """seed of the collection, the split and the initial weights of the default model"""
    random_seed: int = 0
    """seed of the random baseline's actions"""
    out_dir: str = "outputs/closed_loop"
    """where the default model and its data are written"""
    device: str = "cpu"
    """torch device for the models and the planners"""
    threads: int = 2
    """torch.set_num_threads"""
    progress: bool = True
    """tqdm bars on stderr"""
    quick: bool = False
    """a smoke run: the machine's fingerprint is the quick one (a 512 matmul), not comparable"""
    mppi: MPPISettings = field(default_factory=lambda: MPPISettings(noise_sigma=2.0))
    """both MPPI planners (exact and learned)"""
    cem: CEMSettings = field(default_factory=lambda: CEMSettings(noise_sigma=1.0))
    """both CEM planners (exact and learned)"""
    model: WorldModelConfig = field(
        # The env's dimensions (no flags); model.context_length >= real_context + horizon - 1
        # keeps plans on the KV cache.
        default_factory=lambda: WorldModelConfig(
            obs_dim=3, action_dim=1, context_length=32, n_layer=2, n_embd=64
        )
    )
    """the default model (without --checkpoint)"""
    train: TrainConfig = field(default_factory=lambda: TrainConfig(**TrainConfig.schedule(3000)))
    """the default model's training"""


def train_default_model(args: Args) -> tuple[TransformerWorldModel, str]:
    """The default world model: random-policy data, then training; both cached on disk."""
    task = get_task(args.env)
    out = Path(args.out_dir)
    store = collect(
        args.env,
        args.train_trajectories,
        seed=args.data_seed,
        path=out / "data" / f"{args.env}_random_n{args.train_trajectories}_s{args.data_seed}",
        progress=args.progress,
    )
    train, val = store.split((0.95, 0.05), seed=args.data_seed)
    torch.manual_seed(args.data_seed)
    dims = {"obs_dim": task.obs_dim, "action_dim": task.action_dim}  # the env's, not flags
    model = TransformerWorldModel(dataclasses.replace(args.model, **dims)).to(args.device)
    model, info = train_or_load(model, train, args.train, out / "models", val_data=val)
    return model, info["path"]


def make_controller(name: str, args: Args, learned: TransformerWorldModel | None) -> Any:
    if name == "random":
        return RandomPolicy(args.env, seed=args.random_seed, device=args.device)
    planner, dynamics = name.split("_")
    if dynamics == "exact":
        if args.env != "Pendulum-v1":
            raise ValueError(f"exact dynamics exist for Pendulum-v1 only, not {args.env}")
        env = ModelBasedEnv(PendulumDynamics(), args.env, device=args.device)
    else:
        if learned is None:
            raise ValueError(f"{name} needs a learned model")
        env = ModelBasedEnv(learned, args.env, device=args.device, real_context=args.real_context)
    return make_planner(args.mppi if planner == "mppi" else args.cem, env)


def controller_names(args: Args) -> list[str]:
    """The controllers of ``--controllers``, checked against :data:`CONTROLLERS`."""
    names = [n.strip() for n in args.controllers.split(",") if n.strip()]
    unknown = sorted(set(names) - set(CONTROLLERS))
    if unknown:
        raise ValueError(f"unknown controllers {unknown}; known: {', '.join(CONTROLLERS)}")
    return names


def measure(args: Args) -> dict[str, Any]:
    """Every controller's closed loop on the seeds (the record's metrics, without provenance)."""
    names = controller_names(args)
    seeds = parse_seeds(args.seeds)
    result: dict[str, Any] = {"env": args.env, "seeds": seeds, "threads": args.threads}
    learned = None
    if any(n.endswith("_learned") for n in names):
        if args.checkpoint:
            learned = TransformerWorldModel.load(args.checkpoint, map_location=args.device)
            checkpoint = args.checkpoint
        else:
            t0 = time.perf_counter()
            learned, checkpoint = train_default_model(args)
            result["train_s"] = time.perf_counter() - t0
        learned = learned.to(args.device).eval()
        result["checkpoint"] = checkpoint
    result["num_envs"] = args.num_envs
    result["settings"] = asdict(args)
    result["controllers"] = {}
    start = time.perf_counter()
    for name in names:
        result["controllers"][name] = run_controller(name, args, learned, seeds)
    result["wall_s"] = time.perf_counter() - start
    # Learned against exact dynamics, seed by seed (the same starts): a bootstrap interval on
    # the mean paired difference of returns (positive: the learned model did better).
    ctl = result["controllers"]
    result["paired_learned_minus_exact"] = {
        p: paired_difference(ctl[f"{p}_learned"]["returns"], ctl[f"{p}_exact"]["returns"])
        for p in ("mppi", "cem")
        if f"{p}_learned" in ctl and f"{p}_exact" in ctl and len(seeds) > 1
    }
    return result


def run_controller(
    name: str, args: Args, learned: TransformerWorldModel | None, seeds: list[int]
) -> dict[str, Any]:
    """Summary of ``name`` on every seed, batched, plus the serial check on the first seeds."""

    def timed(seed_list: list[int], num_envs: int):
        controller = make_controller(name, args, learned)
        t0 = time.perf_counter()
        res = run_closed_loop(
            args.env,
            controller,
            seed_list,
            max_steps=args.max_steps,
            progress=args.progress,
            num_envs=num_envs,
        )
        return res, time.perf_counter() - t0

    res, wall = timed(seeds, args.num_envs)
    out = res.summary()
    out["wall_s"] = wall
    out["episodes_per_s"] = len(seeds) / wall
    k = min(args.serial_seeds, len(seeds))
    if args.num_envs > 1 and k > 0:
        serial, serial_wall = timed(seeds[:k], 1)
        out["serial_seeds"] = seeds[:k]
        out["serial_episodes_per_s"] = k / serial_wall
        out["speedup"] = out["episodes_per_s"] / out["serial_episodes_per_s"]
        out["serial_max_abs_diff"] = float(np.max(np.abs(serial.returns - res.returns[:k])))
    return out


def tables(result: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The record's blocks, worded from ``result`` (what :func:`measure` returns): every
    controller's returns and cost, the same run's batched-against-serial check, learned
    against exact dynamics per planner (:func:`~tdm_mbrl.stats.ratio_claim` on the means, read
    with the paired interval by :func:`~tdm_mbrl.stats.verdict`), and the reset seeds."""
    st, ctl, seeds = result["settings"], result["controllers"], result["seeds"]
    n = st["num_envs"]
    serial = n > 1 and any("speedup" in c for c in ctl.values())
    if result.get("train_s") is not None:
        model = st["model"]
        what = (f"the default {g(model['n_layer'])}x{g(model['n_embd'])} transformer, trained "
                f"in this run on {g(st['train_trajectories'])} random-action episodes "
                f"({g(st['train']['steps'])} steps, {g(result['train_s'])} s)")  # fmt: skip
    else:
        what = f"the checkpoint `{result.get('checkpoint')}`"
    learned = any(name.endswith("_learned") for name in ctl)
    text = [
        f"Reset seeds {seed_ranges(seeds)} of {result['env']}, every controller on the same "
        + (f"starts; the learned planners plan through {what} with {g(st['real_context'])} "
           "real steps of context, and share every planner setting with the exact ones. "
           if learned else "starts. ")
        + (f"{g(n)} real envs in lockstep, each planner planning for all of them in one pass"
           if n > 1 else "One env at a time")
        + f"; {g(result['threads'])} thread(s)."
    ]  # fmt: skip
    columns = ["controller", "mean", "median", "std", "worst"]
    columns += [f"ms/env-step, {g(n)} envs", f"episodes/s, {g(n)} envs"] if n > 1 else [
        "ms/step", "episodes/s"]  # fmt: skip
    if serial:
        k = len(next(c["serial_seeds"] for c in ctl.values() if "serial_seeds" in c))
        text.append(f"The serial columns are this run's one-env-at-a-time episodes of the "
                    f"first {g(k)} seeds.")  # fmt: skip
        columns += ["episodes/s, 1 env", f"{g(n)} envs ÷ 1 env, episodes/s",
                    "max |Δ return|, batched vs serial"]  # fmt: skip
    rows = []
    for name, c in ctl.items():
        row = [name, f1(c["mean"]), f1(c["median"]), f1(c["std"]), f1(c["min"])]
        row += [f2(c["ms_per_env_step"] if n > 1 else c["ms_per_step"]), g(c["episodes_per_s"])]
        if serial:
            row += [g(c.get("serial_episodes_per_s", "–")), g(c["speedup"]) + "x"
                    if "speedup" in c else "–", g(c.get("serial_max_abs_diff", "–"), 2)]  # fmt: skip
        rows.append(row)
    batched = sum(c["wall_s"] for c in ctl.values())
    notes = [f"- The {g(len(ctl))} controllers took {batched:.0f} s"
             + (f" batched ({result['wall_s']:.0f} s with the serial checks)." if serial else ".")]  # fmt: skip
    for planner, paired in result.get("paired_learned_minus_exact", {}).items():
        exact, ours = ctl[f"{planner}_exact"]["mean"], ctl[f"{planner}_learned"]["mean"]
        ratio = exact / ours
        notes.append(
            f"- {planner.upper()} learned − exact, paired by seed over {g(paired['n'])} "
            f"starts: {signed(paired['mean'], 2)} ({signed(paired['low'], 2)} to "
            f"{signed(paired['high'], 2)}): {verdict(paired['low'], paired['high'])}. "
            f"Exact ÷ learned mean return {ratio:.3f}: {ratio_claim(ratio, paired)}."
        )
    which = "planner tuning" if min(seeds) >= 1000 else "reported: the closed-loop benchmark"
    return [
        block(columns, rows, text=text, notes=notes),
        block(["seeds", "used for"], [[seed_ranges(seeds), which]], topics=["seeds"]),
    ]


def main(argv: Sequence[str] | Args | None = None) -> dict[str, Any]:
    """Run the benchmark on ``argv`` (default: the command line) or an ``Args``."""
    return run_benchmark(measure, Args, argv, check=controller_names, tables=tables)


if __name__ == "__main__":
    main()
