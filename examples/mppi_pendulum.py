"""Swing up the real Gymnasium pendulum with MPPI through a learned transformer world model.

1. collects random-action Pendulum-v1 trajectories (cached),
2. trains a TransformerWorldModel on them (cached checkpoint, reused while the settings match),
3. runs closed-loop episodes on the real env from identical seeded starts with MPPI through
   the learned model, MPPI through the exact dynamics (same planner settings), the CasADi
   NMPC on the analytic dynamics, and random actions,
4. prints a table, writes results.json, plots and a GIF of one learned-model swing-up.

    python examples/mppi_pendulum.py                   # defaults: about 4 minutes on 2 CPU cores
    python examples/mppi_pendulum.py --preset quick    # smoke run, well under a minute
    python examples/mppi_pendulum.py --help            # every setting, the library's nested

The settings are the library's own dataclasses, nested: ``--model.*`` (WorldModelConfig),
``--train.*`` (TrainConfig), ``--planner.*`` (MPPISettings, for both MPPI planners).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch
import tyro
from matplotlib.animation import FuncAnimation, PillowWriter

from tdm_mbrl import TrainConfig, TransformerWorldModel, WorldModelConfig, collect, train_or_load
from tdm_mbrl.args import check_dims, parse_args
from tdm_mbrl.controllers import MPPI, CasadiPendulumMPC, RandomPolicy, run_closed_loop
from tdm_mbrl.controllers.optim import MPPISettings
from tdm_mbrl.envs import ModelBasedEnv, PendulumDynamics
from tdm_mbrl.evaluate import paired_difference
from tdm_mbrl.provenance import provenance
from tdm_mbrl.records import block, figure, write_record
from tdm_mbrl.seeds import parse_seeds
from tdm_mbrl.stats import ratio_claim, verdict

ENV_ID = "Pendulum-v1"


@dataclass
class Args:
    """Learned-model MPPI against exact-dynamics MPPI, CasADi NMPC and random actions on the
    real Pendulum-v1."""

    out_dir: str = "outputs/mppi_pendulum"
    """where data, checkpoint, results.json and figures go"""
    seeds: str = "0-49"
    """closed-loop episodes: reset seeds, e.g. 0-19 or 0,4,7"""
    num_trajectories: int = 1000
    """random-action trajectories to train on (200 steps each)"""
    real_context: int = 8
    """real steps of history the planner conditions on (model.context_length >= real_context + planner.horizon - 1 keeps plans on the KV cache)"""
    casadi_horizon: int = 60
    """CasADi NMPC horizon"""
    max_steps: int | None = None
    """steps per closed-loop episode (None: the env's 200)"""
    num_envs: int = 50
    """real envs run at once; the MPPI planners plan for all of them in one batched pass"""
    gif: bool = True
    """write a GIF of one learned-model swing-up"""
    threads: int = 2
    """torch.set_num_threads"""
    device: str = "cpu"
    """torch device for the model (its training too) and the planner"""
    seed: int = 0
    """seed of the data, its split, the model's initial weights and the random baseline"""
    quick: tyro.conf.Suppress[bool] = False
    """a smoke run (set by --preset quick; marks the results)"""
    model: WorldModelConfig = field(
        # Pendulum-v1's 3 observations (cos, sin, thdot) and 1 torque: from the data, no flags.
        default_factory=lambda: WorldModelConfig(
            obs_dim=3, action_dim=1, context_length=32, n_layer=2, n_embd=64
        )
    )
    """the transformer world model"""
    train: TrainConfig = field(default_factory=lambda: TrainConfig(**TrainConfig.schedule(3000)))
    """its training"""
    planner: MPPISettings = field(default_factory=lambda: MPPISettings(noise_sigma=2.0))
    """both MPPI planners (learned and exact dynamics)"""


def quick() -> Args:
    """The smoke run: tiny data, training, planner and episodes."""
    base = Args()
    return dataclasses.replace(
        base,
        seeds="0-1",
        num_trajectories=40,
        real_context=4,
        casadi_horizon=20,
        max_steps=25,
        quick=True,
        model=dataclasses.replace(base.model, context_length=20),
        train=TrainConfig(**TrainConfig.schedule(30)),
        planner=dataclasses.replace(base.planner, horizon=10, num_samples=32),
    )


PRESETS = {"quick": quick}


def visited(episode) -> np.ndarray:
    """The observations an episode visited, x_0..x_T, ``(T+1, O)``."""
    return torch.cat([episode["observation"][:1], episode["next", "observation"]]).numpy()


def draw_swing_up(episode, path: Path, dt: float) -> None:
    """A GIF of the pendulum from the recorded observations (cos, sin, thdot)."""
    obs, act = visited(episode), episode["action"][:, 0].numpy()
    fig, ax = plt.subplots(figsize=(3, 3))
    ax.set(xlim=(-1.2, 1.2), ylim=(-1.2, 1.2), aspect="equal", xticks=[], yticks=[])
    (rod,) = ax.plot([], [], lw=6, color="tab:blue", solid_capstyle="round")
    label = ax.text(-1.1, 1.05, "", fontsize=8)

    def frame(i: int):
        c, s = obs[i, 0], obs[i, 1]
        rod.set_data([0, -s], [0, c])  # theta = 0 is upright; gym draws x = -sin, y = cos
        u = act[min(i, len(act) - 1)]
        label.set_text(f"t={i * dt:4.1f}s  u={u:+.2f}")
        return rod, label

    anim = FuncAnimation(fig, frame, frames=range(0, len(obs), 2), blit=True)
    anim.save(path, writer=PillowWriter(fps=10))
    plt.close(fig)


def plot_episode(results: dict, path: Path, dt: float) -> None:
    fig, axes = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    for name, res in results.items():
        episode = res.episode(0)
        obs, act = visited(episode), episode["action"][:, 0].numpy()
        t = np.arange(len(obs)) * dt
        axes[0].plot(t, np.arctan2(obs[:, 1], obs[:, 0]), label=name)
        axes[1].plot(t[:-1], act, label=name)
    axes[0].set_ylabel("angle θ (rad)")
    axes[1].set_ylabel("torque u")
    axes[1].set_xlabel("time (s)")
    axes[0].legend()
    axes[0].set_title(f"seed {int(next(iter(results.values())).seeds[0])}: same start")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_returns(summary: dict, seeds: list[int], path: Path) -> None:
    fig, ax = plt.subplots(figsize=(7, 4))
    styles = {"mppi_learned": "o-", "mppi_exact": "x--", "casadi": "s:", "random": ".-"}
    for name, s in summary.items():
        ax.plot(seeds, s["returns"], styles.get(name, "o-"), ms=4, lw=1, label=name)
    ax.set(xlabel="seed (identical start for every controller)", ylabel="episode return")
    ax.legend(ncols=len(summary), loc="upper center", bbox_to_anchor=(0.5, -0.15), fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


FIGURES = {"episode.png": "seed 0: angle and torque", "returns_per_seed.png": "return per start",
           "swing_up_learned.gif": "the learned model's swing-up"}  # fmt: skip
COLUMNS = ["controller", "mean ± std", "median", "worst", "ms/step", "ms/env-step", "failures"]


def tables(args: Args, summary: dict, paired: dict | None, ratio: float, params: int) -> list:
    """The record's page: the returns table (the README's headline too), what ran, the
    figures and the starts."""
    rows = [
        [name, f"{s['mean']:.1f} ± {s['std']:.1f}", f"{s['median']:.1f}", f"{s['min']:.1f}",
         f"{s['ms_per_step']:.1f}", f"{s['ms_per_env_step']:.2f}", str(s["failures"])]
        for name, s in summary.items()
    ]  # fmt: skip
    n, m, p = len(parse_seeds(args.seeds)), args.model, args.planner
    notes = [f"- exact ÷ learned MPPI mean return: {ratio:.3f}, {ratio_claim(ratio, paired)}."]
    if paired is not None:
        notes.insert(0, f"- Learned − exact MPPI return, paired over the {n} starts: "
                        f"{paired['mean']:+.1f} (95 % bootstrap CI {paired['low']:+.1f} to "
                        f"{paired['high']:+.1f}): {verdict(paired['low'], paired['high'])}.")  # fmt: skip
    headline = (
        f"`make run` on {ENV_ID}, {n} real episodes per controller from the same seeded starts "
        f"({args.seeds}), closed-loop return (higher is better):"
    )
    setup = (
        f"Collects {args.num_trajectories} random-action {ENV_ID} trajectories, trains a "
        f"{m.n_layer}-layer, {m.n_embd}-wide transformer ({params:,} parameters, "
        f"{args.train.steps} steps, context {m.context_length}), then runs {n} real episodes "
        f"per controller from identical seeded starts (seeds {args.seeds}), {args.num_envs} "
        "envs in lockstep: each MPPI planner plans for all of them in one batched pass, the "
        "CasADi NMPC one env at a time. MPPI uses the same settings (horizon "
        f"{p.horizon}, {p.num_samples} samples, temperature {p.temperature}, noise "
        f"{p.noise_sigma}, real context {args.real_context}) through the learned model and "
        "through the exact dynamics."
    )
    shown = [f for f in FIGURES if args.gif or not f.endswith(".gif")]
    return [
        block(COLUMNS, rows, text=[headline], notes=notes, topics=["headline"]),
        block(COLUMNS, rows, text=[setup], notes=notes),
        block(
            text=[
                "`ms/step` is the latency of one control call for all the envs it planned "
                "for; `ms/env-step` is that call's time per env."
            ]
        ),
        block(figures=[figure(f"figures/{f}", FIGURES[f]) for f in shown]),
        block(["seeds", "used for"], [[args.seeds, "reported: the main job"]], topics=["seeds"]),
    ]


def main(args: Args) -> dict:
    torch.set_num_threads(args.threads)
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    seeds = parse_seeds(args.seeds)

    t0 = time.perf_counter()
    store = collect(
        ENV_ID,
        args.num_trajectories,
        seed=args.seed,
        path=out / "data" / f"{ENV_ID}_random_n{args.num_trajectories}_s{args.seed}",
    )
    train, val = store.split((0.95, 0.05), seed=args.seed)
    train_cfg = args.train
    torch.manual_seed(args.seed)
    model = TransformerWorldModel(check_dims(args.model, store.obs_dim, store.action_dim))
    model, info = train_or_load(model.to(args.device), train, train_cfg, out / "models", val)
    print(
        f"world model: {'reused' if info['reused'] else 'trained'} "
        f"({model.num_params():,} parameters, {time.perf_counter() - t0:.0f} s)"
    )

    planner = dataclasses.asdict(args.planner)
    learned_env = ModelBasedEnv(model, ENV_ID, device=args.device, real_context=args.real_context)
    controllers = {
        "mppi_learned": MPPI(learned_env, **planner),
        "mppi_exact": MPPI(
            ModelBasedEnv(PendulumDynamics(), ENV_ID, device=args.device), **planner
        ),
        "casadi": CasadiPendulumMPC(horizon=args.casadi_horizon),
        "random": RandomPolicy(ENV_ID, seed=args.seed),
    }
    results, summary = {}, {}
    for name, controller in controllers.items():
        res = run_closed_loop(
            ENV_ID, controller, seeds, max_steps=args.max_steps, num_envs=args.num_envs
        )
        results[name] = res
        summary[name] = res.summary()
        summary[name].setdefault("failures", 0)

    print(f"\nclosed-loop return on {ENV_ID}, seeds {args.seeds} ({len(seeds)} episodes)")
    # ms/step: one call's latency (for all the envs it planned for at once); ms/env-step: that
    # call's time per env, what a step of one episode costs.
    print(
        f"{'controller':<14}{'mean ± std':>20}{'median':>10}{'worst':>10}{'ms/step':>10}"
        f"{'ms/env-step':>13}{'failures':>10}"
    )
    for name, s in summary.items():
        print(
            f"{name:<14}{s['mean']:>11.1f} ± {s['std']:<6.1f}{s['median']:>10.1f}{s['min']:>10.1f}"
            f"{s['ms_per_step']:>10.1f}{s['ms_per_env_step']:>13.2f}{s['failures']:>10d}"
        )
    # Returns are negative: exact / learned >= 1 means the learned model did at least as well.
    ratio = summary["mppi_exact"]["mean"] / summary["mppi_learned"]["mean"]
    paired = None
    if len(seeds) > 1:
        paired = paired_difference(
            summary["mppi_learned"]["returns"], summary["mppi_exact"]["returns"]
        )
    blocks = tables(args, summary, paired, ratio, model.num_params())
    print("\n".join(note.removeprefix("- ") for note in blocks[0]["notes"]))  # the record's words

    figures = out / "figures"
    figures.mkdir(exist_ok=True)
    dt = learned_env.task.dt
    plot_episode(
        {k: results[k] for k in ("mppi_learned", "mppi_exact")}, figures / "episode.png", dt
    )
    plot_returns(summary, seeds, figures / "returns_per_seed.png")
    if args.gif:
        draw_swing_up(results["mppi_learned"].episode(0), figures / "swing_up_learned.gif", dt)
    report = {
        "env": ENV_ID,
        "seeds": seeds,
        "threads": args.threads,
        "args": dataclasses.asdict(args),
        "model": {"params": model.num_params(), "reused": info["reused"]},
        "controllers": summary,
        "paired_learned_minus_exact": paired,
    }
    prov = provenance(
        {"args": args, "model": model.config, "train": train_cfg, "planner": planner},
        device=args.device,
        quick=args.quick,
    )
    path = out / "results.json"
    report = write_record(path, report, prov, blocks)
    print(f"results: {path.resolve()}\nfigures: {figures.resolve()}")
    return report


if __name__ == "__main__":
    main(parse_args(Args, presets=PRESETS))
