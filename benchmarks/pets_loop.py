"""PETS-style iteration on a small real-step budget: random data, then plan -> collect -> refit.

For each training seed: ``--random-episodes`` random-action episodes train a
``TransformerWorldModel``; then ``--rounds`` rounds of
:func:`~tdm_mbrl.controllers.plan_collect_refit` run batched MPPI through the model on
``--round-envs`` real envs at once and refit on the new whole episodes. The total real steps
(random ones included) are reported and must stay within ``--budget``. Learned-model MPPI is
then scored on held-out reset seeds against MPPI on the exact dynamics with the same settings.

Reset seeds (all from :mod:`tdm_mbrl.seeds`): random data of training seed s is collected
with ``collect(seed=train_seed_start(s))`` (10_000 + 1000 s), so trajectory i resets with
``data_reset_seed(10_000 + 1000 s, i)`` (10^9 and up); planner round r of seed s resets env e
with ``refit_round_seeds`` from ``train_seed_start(s, PLAN_SEED_OFFSET)``
(20_000 + 1000 s + r * round_envs + e); evaluation uses ``--eval-seeds`` (0-49), so no
evaluation start is a training start. Tune with ``--seeds 1000-1002 --eval-seeds 1000-1049``.

Settings are the library's, nested: ``--model.*`` (WorldModelConfig), ``--train.*`` and
``--refit.*`` (TrainConfig of the first fit and of each refit; their seeds are the training
seed and that seed + 1), ``--planner.*`` (MPPISettings, learned and exact; its seed is the
training seed, 0 for the exact planner).

    python benchmarks/pets_loop.py                     # 3 training seeds, 50 held-out starts
    python benchmarks/pets_loop.py --seeds 0 --eval-seeds 0-1 --random-episodes 2 --rounds 1 \\
        --round-envs 1 --train.steps 5 --train.warmup-steps 0 --train.val-every 1 \\
        --refit.steps 5 --refit.warmup-steps 0 --refit.val-every 1 --max-steps 20   # smoke run

Last stdout line: JSON ``{"env", "threads", "budget", "real_steps", "exact", "learned":
{"per_seed", "mean", "ci95"}, "exact_over_learned", "paired_learned_minus_exact", ...}``.
Returns are negative, so ``exact_over_learned >= 0.98`` means learned within 2 % of exact.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from tdm_mbrl import TrainConfig, TransformerWorldModel, WorldModelConfig, train_world_model
from tdm_mbrl.args import check_dims
from tdm_mbrl.controllers import MPPI, plan_collect_refit, run_closed_loop
from tdm_mbrl.controllers.optim import MPPISettings
from tdm_mbrl.envs import ModelBasedEnv, PendulumDynamics, collect, get_task
from tdm_mbrl.evaluate import paired_difference
from tdm_mbrl.harness import run_benchmark
from tdm_mbrl.records import block
from tdm_mbrl.seeds import PLAN_SEED_OFFSET, parse_seeds, refit_round_seeds, train_seed_start
from tdm_mbrl.stats import f1, g, mean_ci95, pm, ratio_claim, seed_ranges, signed, verdict

ENV_ID = "Pendulum-v1"


@dataclass
class Args:
    """PETS-style plan -> collect -> refit on a small real-step budget."""

    seeds: str = "0-2"
    """training seeds (data, model init, planner)"""
    eval_seeds: str = "0-49"
    """reset seeds of the evaluation episodes"""
    budget: int = 5000
    """most real env steps a training seed may use, random ones included"""
    random_episodes: int = 10
    """random-action episodes (200 steps) before planning"""
    rounds: int = 3
    """plan -> collect -> refit rounds"""
    round_envs: int = 5
    """real envs (episodes) per round, planned in one batch"""
    share: float = 0.5
    """share of on-policy windows in a refit"""
    real_context: int = 8
    """real steps the planner conditions on"""
    max_steps: int | None = None
    """steps per episode (None: the env's 200)"""
    num_envs: int = 50
    """evaluation envs run at once"""
    threads: int = 2
    """torch.set_num_threads"""
    quick: bool = False
    """a smoke run: the machine's fingerprint is the quick one (a 512 matmul), not comparable"""
    model: WorldModelConfig = field(
        # Pendulum-v1's dimensions (no flags)
        default_factory=lambda: WorldModelConfig(
            obs_dim=3, action_dim=1, context_length=32, n_layer=2, n_embd=64
        )
    )
    """the transformer world model"""
    train: TrainConfig = field(
        default_factory=lambda: TrainConfig(**TrainConfig.schedule(1500), progress=False)
    )
    """the first fit on the random data (seed: the training seed)"""
    refit: TrainConfig = field(
        default_factory=lambda: TrainConfig(**TrainConfig.schedule(300), progress=False)
    )
    """each refit (seed: the training seed + 1)"""
    planner: MPPISettings = field(default_factory=lambda: MPPISettings(noise_sigma=2.0))
    """MPPI through the model and through the exact dynamics (seed: the training seed; 0 for the exact planner)"""


def episode_steps(args: Args) -> int:
    """Steps per real episode, once the plan's real steps are checked against ``--budget``."""
    horizon = args.max_steps or get_task(ENV_ID).max_episode_steps
    real_steps = args.random_episodes * horizon + args.rounds * args.round_envs * horizon
    if real_steps > args.budget:
        raise ValueError(
            f"{real_steps} real steps (random {args.random_episodes} + {args.rounds} "
            f"rounds x {args.round_envs} episodes of {horizon}) exceed --budget {args.budget}"
        )
    return horizon


def measure(args: Args) -> dict:
    t0 = time.perf_counter()
    eval_seeds = parse_seeds(args.eval_seeds)
    settings = dataclasses.asdict(args.planner)
    horizon = episode_steps(args)
    exact_env = ModelBasedEnv(PendulumDynamics(), ENV_ID)
    exact = run_closed_loop(
        ENV_ID, MPPI(exact_env, **{**settings, "seed": 0}), eval_seeds, args.max_steps,
        progress=False, num_envs=args.num_envs,
    )  # fmt: skip
    runs = []
    for seed in parse_seeds(args.seeds):
        torch.manual_seed(seed)
        data_seed = train_seed_start(seed)
        store = collect(
            ENV_ID, args.random_episodes, horizon, seed=data_seed, num_workers=1, progress=False
        )
        model = TransformerWorldModel(check_dims(args.model, store.obs_dim, store.action_dim))
        cfg = dataclasses.replace(args.train, seed=seed)
        train_world_model(model, store, cfg, val_data=store)
        model.eval()
        env = ModelBasedEnv(model, ENV_ID, real_context=args.real_context)
        policy = MPPI(env, **{**settings, "seed": seed})
        fine = dataclasses.replace(args.refit, seed=seed + 1)
        round_seeds = refit_round_seeds(
            args.rounds, args.round_envs, start=train_seed_start(seed, PLAN_SEED_OFFSET)
        )
        rounds = plan_collect_refit(
            model, store, policy, ENV_ID, round_seeds, fine, share=args.share, val_data=store,
            max_steps=args.max_steps, num_envs=args.round_envs,
        )  # fmt: skip
        learned = run_closed_loop(
            ENV_ID, policy, eval_seeds, args.max_steps, progress=False, num_envs=args.num_envs
        )
        runs.append(
            {
                "seed": seed,
                "data_seed": data_seed,
                "real_steps": int(store.num_steps),
                "mean": float(np.mean(learned.returns)),
                "returns": [float(r) for r in learned.returns],
                "rounds": rounds,
                "paired_learned_minus_exact": paired_difference(learned.returns, exact.returns),
            }
        )
        print(f"seed {seed}: learned {runs[-1]['mean']:.1f}, exact {np.mean(exact.returns):.1f}")
    means = [r["mean"] for r in runs]
    mean, half = mean_ci95(means)
    exact_mean = float(np.mean(exact.returns))
    result = {
        "env": ENV_ID,
        "threads": torch.get_num_threads(),
        "budget": args.budget,
        "real_steps": max(r["real_steps"] for r in runs),
        "eval_seeds": args.eval_seeds,
        "exact": {"mean": exact_mean, "returns": [float(r) for r in exact.returns]},
        "learned": {"per_seed": means, "mean": mean, "ci95": half},
        # Returns are negative: exact / learned >= 0.98 is "learned within 2 % of exact".
        "exact_over_learned": exact_mean / mean,
        "exact_over_learned_per_seed": [exact_mean / m for m in means],
        # Over every (training seed, evaluation start) pair.
        "paired_learned_minus_exact": paired_difference(
            np.concatenate([r["returns"] for r in runs]),
            np.tile(exact.returns, len(runs)),
        ),
        "settings": dataclasses.asdict(args),
        "runs": runs,
        "wall_s": time.perf_counter() - t0,
    }
    return result


def _num(x: Any) -> str:
    """A setting as written in a sentence: a number, a per-dimension list, or None."""
    return "/".join(g(v) for v in x) if isinstance(x, list) else g(x)


def _loop_block(result: Mapping[str, Any]) -> dict[str, Any]:
    st, runs, learned = result["settings"], result["runs"], result["learned"]
    model, plan, eval_seeds = st["model"], st["planner"], parse_seeds(result["eval_seeds"])
    seeds = [r["seed"] for r in runs]
    noise = (
        "noise a fraction of the action range"
        if plan["noise_sigma"] is None
        else f"noise {_num(plan['noise_sigma'])}"
    )
    text = [
        f"Per training seed: {g(st['random_episodes'])} random-action episodes train the "
        f"{g(model['n_layer'])}x{g(model['n_embd'])} transformer ({g(st['train']['steps'])} "
        f"steps), then {g(st['rounds'])} round(s) of `plan_collect_refit` run batched MPPI "
        f"through the model on {g(st['round_envs'])} real env(s) and refit on the new whole "
        f"episodes ({g(st['refit']['steps'])} steps, a share of {g(st['share'])} of the windows "
        f"on-policy): {g(result['real_steps'])} real steps in all (budget "
        f"{g(result['budget'])}). MPPI through the model ({g(plan['num_samples'])} candidates, "
        f"horizon {g(plan['horizon'])}, temperature {g(plan['temperature'])}, {noise}, "
        f"{g(st['real_context'])} real steps of context) is then scored on reset seeds "
        f"{seed_ranges(eval_seeds)} against MPPI on the exact dynamics with the same "
        f"settings; {g(result['wall_s'])} s."
    ]
    column = f"mean return, seeds {seed_ranges(eval_seeds)}"
    per_seed = result["exact_over_learned_per_seed"]
    rows = [
        ["MPPI, exact dynamics", f1(result["exact"]["mean"]), "–"],
        [f"MPPI, learned, training seed {' / '.join(g(s) for s in seeds)}",
         " / ".join(f1(m) for m in learned["per_seed"]), " / ".join(g(r, 4) for r in per_seed)],
    ]  # fmt: skip
    ratio, paired = result["exact_over_learned"], result["paired_learned_minus_exact"]
    if len(runs) > 1:
        rows.append([f"MPPI, learned, mean ± 95 % CI over the {g(len(runs))} seeds",
                     pm(learned["mean"], learned["ci95"], f1), g(ratio, 4)])  # fmt: skip
        over = f"the mean over the {g(len(runs))} training seeds"
    else:
        over = "one training seed"
    within = sum(r >= 0.98 for r in per_seed)
    notes = [
        f"- Exact ÷ learned mean return ≥ 0.98 (learned within 2 % of exact, or above it) on "
        f"{g(within)} of {g(len(runs))} training seeds."
    ] if len(runs) > 1 else []  # fmt: skip
    notes += [
        f"- Exact ÷ learned mean return, {over}: {g(ratio, 4)}, {ratio_claim(ratio, paired)}.",
        f"- Learned − exact, paired over the {g(paired['n'])} (seed, start) pairs: "
        f"{signed(paired['mean'])} (95 % bootstrap CI {signed(paired['low'])} to "
        f"{signed(paired['high'])}): {verdict(paired['low'], paired['high'])}.",
    ]
    return block(["", column, "exact ÷ learned"], rows, text=text, notes=notes)


def _seeds_block(result: Mapping[str, Any]) -> dict[str, Any]:
    """The evaluation starts (reported from 0, tuning from 1000), the planner rounds' starts
    and the random data's seeds."""
    eval_seeds, runs = parse_seeds(result["eval_seeds"]), result["runs"]
    which = (
        "plan-collect-refit tuning"
        if min(eval_seeds) >= 1000
        else "reported: plan-collect-refit evaluation"
    )
    trained = f"training seed{'s' if len(runs) > 1 else ''} {seed_ranges(r['seed'] for r in runs)}"
    rounds = [s for r in runs for rnd in r["rounds"] for s in rnd["collect_seeds"]]
    rows = [[seed_ranges(eval_seeds), which]]
    if rounds:
        rows.append(
            [seed_ranges(rounds), f"the plan-collect-refit rounds' real episodes ({trained})"]
        )
    rows.append([f"data seed{'s' if len(runs) > 1 else ''} "
                 f"{seed_ranges(r['data_seed'] for r in runs)}",
                 f"the random-action episodes before planning ({trained})"])  # fmt: skip
    return block(["seeds", "used for"], rows, topics=["seeds"])


def tables(result: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The record's blocks, worded from ``result`` (what :func:`measure` returns):

    - what ran; the mean return of MPPI through the exact dynamics and through each training
      seed's model, with exact ÷ learned read by :func:`~tdm_mbrl.stats.ratio_claim` against
      the paired interval of learned − exact (read by :func:`~tdm_mbrl.stats.verdict`);
    - the reset seeds it used, for the page of seeds.
    """
    return [_loop_block(result), _seeds_block(result)]


def main(argv: Sequence[str] | Args | None = None) -> dict:
    """Run the benchmark on ``argv`` (default: the command line) or an ``Args``."""
    return run_benchmark(
        measure, Args, argv, description=__doc__, check=episode_steps, tables=tables
    )


if __name__ == "__main__":
    main()
