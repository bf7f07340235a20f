"""Reproduce TransDynaMo on Pendulum, Acrobot and HalfCheetah next to honest controls, then
control each real env by planning through the learned transformer.

For every system (the paper's episode lengths: 200, 500 and 200 steps):

1. collect random-action trajectories (cached) and split them by trajectory,
2. train the transformer on the next-state delta (MSE; on Pendulum also smooth L1, Fig. 5),
3. train the controls on the same data and budget: a PETS-style ensemble of 5 MLPs, plus the
   constant (dataset mean) and zero-delta (persistence) predictors,
4. score all of them open loop on held-out trajectories: the paper's per-trajectory MSE from
   x_0 over the whole episode, and our 1/10/30-step errors and valid horizon,
5. redraw the paper's figures (predicted vs true, training loss, per-trajectory histogram,
   MSE vs smooth L1, difference and accumulated loss) under ``<out>/<env>/figures``,
6. run MPC through the learned transformer on the real env against random actions: MPPI on
   Pendulum, CEM over the relaxed one-hot actions on Acrobot, and MPPI on HalfCheetah for 1000
   steps after a few plan-collect-refit rounds.

Writes ``<out>/results.json`` (path printed; running a subset of systems updates their entries
and keeps the others) and prints markdown tables.

    python examples/reproduce_paper.py                          # default budget, 2 CPU cores
    python examples/reproduce_paper.py --envs Acrobot-v1        # one system
    python examples/reproduce_paper.py --paper-scale --device cuda   # 100k trajectories each
    python examples/reproduce_paper.py --tiny                   # smoke run
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from tdm_mbrl import plots
from tdm_mbrl.args import parse_args
from tdm_mbrl.baselines import ConstantModel, MLPEnsemble, ZeroDeltaModel
from tdm_mbrl.controllers import CEM, MPPI, RandomPolicy, run_closed_loop
from tdm_mbrl.data import collect, episodes_to_dataset, split_dataset
from tdm_mbrl.envs import ModelBasedEnv, get_task
from tdm_mbrl.evaluate import METRIC_KEYS, evaluate_models, paper_protocol
from tdm_mbrl.train import TrainConfig, train_world_model
from tdm_mbrl.world_model import TransformerWorldModel, WorldModelConfig

#: The paper's own statistic: the median per-trajectory MSE read off its histograms (Fig. 4b:
#: "about 50 % of the trajectories have loss values less than 5"; Fig. 7b: "less than 1.75").
#: For HalfCheetah it gives no number, only that the histogram does not start near zero.
PAPER_MEDIAN = {"Pendulum-v1": 5.0, "Acrobot-v1": 1.75, "HalfCheetah-v5": None}

SUCCESS = {
    "Pendulum-v1": "cos(theta) > 0.95 on each of the last 20 steps (upright at the end)",
    "Acrobot-v1": "the tip reached the goal height (the episode terminated)",
    "HalfCheetah-v5": "episode return > 0 (net forward progress after the control cost)",
}


@dataclass
class System:
    """Per-system budget and planner settings of the default run."""

    episode_steps: int
    num_trajectories: int
    train_steps: int
    context_length: int
    planner: str  # "mppi" or "cem"
    horizon: int
    num_samples: int
    real_context: int
    seeds: str
    temperature: float = 0.2
    noise_sigma: float = 1.0
    iterations: int = 1
    num_elites: int = 20
    height_weight: float = 0.0  # Acrobot: tip-height shaping of the planning reward
    max_steps: int | None = None  # closed-loop episode length (None: the env's limit)
    refit_rounds: int = 0  # plan-collect-refit rounds before the closed-loop evaluation
    refit_episodes: int = 1
    refit_steps: int = 1000
    loss_comparison: bool = False  # also train with smooth L1 (the paper's Fig. 5)


SYSTEMS = {
    "Pendulum-v1": System(
        episode_steps=200,
        num_trajectories=2000,
        train_steps=4000,
        context_length=32,
        planner="mppi",
        horizon=20,
        num_samples=200,
        real_context=8,
        seeds="0-9",
        temperature=0.2,
        noise_sigma=2.0,
        loss_comparison=True,
    ),
    "Acrobot-v1": System(
        episode_steps=500,
        num_trajectories=1000,
        train_steps=4000,
        context_length=32,
        planner="cem",
        horizon=25,
        num_samples=100,
        real_context=1,
        seeds="0-9",
        iterations=2,
        num_elites=10,
        height_weight=1.0,
    ),
    "HalfCheetah-v5": System(
        episode_steps=200,
        num_trajectories=1000,
        train_steps=4000,
        context_length=16,
        planner="mppi",
        horizon=10,
        num_samples=200,
        real_context=1,
        seeds="0-2",
        temperature=0.3,
        noise_sigma=0.3,
        max_steps=1000,
        refit_rounds=6,
        refit_steps=1000,
    ),
}


@dataclass
class Args:
    envs: str = "Pendulum-v1,Acrobot-v1,HalfCheetah-v5"
    """comma-separated gym ids to run"""
    out_dir: str = "outputs/reproduce_paper"
    """data, checkpoints, figures and results.json go here"""
    paper_scale: bool = False
    """the paper's 100k trajectories per system and a longer schedule (for a GPU machine)"""
    tiny: bool = False
    """smoke run: a few trajectories, steps and closed-loop steps"""
    num_trajectories: int | None = None
    """random-action trajectories per system (default: the system's budget)"""
    train_steps: int | None = None
    """optimizer steps for the transformer and each ensemble member (default: per system)"""
    seeds: str | None = None
    """closed-loop reset seeds, e.g. 0-9 (default: per system)"""
    refit_rounds: int | None = None
    """HalfCheetah plan-collect-refit rounds (default: per system)"""
    closed_loop: bool = True
    """run the MPC experiments"""
    batch_tokens: int = 1024
    """transitions per optimizer step: batch_tokens / context_length transformer windows, or
    batch_tokens single transitions for each MLP"""
    lr: float = 1e-3
    """peak learning rate (warmup + cosine decay)"""
    n_layer: int = 3
    """transformer layers (the paper's size)"""
    n_head: int = 4
    """attention heads"""
    n_embd: int = 128
    """embedding width"""
    ensemble_members: int = 5
    """MLPs in the PETS-style ensemble"""
    mlp_hidden: int = 200
    """width of each ensemble member (PETS: 200)"""
    mlp_layers: int = 4
    """hidden layers of each ensemble member (PETS: 4)"""
    val_fraction: float = 0.05
    """trajectories held out for validation during training"""
    test_fraction: float = 0.05
    """trajectories held out for the open-loop evaluation"""
    num_starts: int = 512
    """start points for the k-step errors"""
    threads: int = 2
    """torch.set_num_threads"""
    collect_workers: int = 2
    """processes for data collection"""
    device: str = "cpu"
    """torch device for training, evaluation and planning"""
    seed: int = 0
    """seed of data, splits, initialization and planners"""
    plots: bool = True
    """write the figures"""
    progress: bool = True
    """tqdm bars on stderr"""


def budget(args: Args, env_id: str) -> System:
    """The system's settings with the scale presets and command-line overrides applied."""
    s = SYSTEMS[env_id]
    if args.paper_scale:
        s = dataclasses.replace(s, num_trajectories=100_000, train_steps=50_000)
    if args.tiny:
        s = dataclasses.replace(
            s,
            num_trajectories=12,
            train_steps=10,
            horizon=min(s.horizon, 5),
            num_samples=16,
            num_elites=4,
            iterations=1,
            seeds="0",
            max_steps=15,
            refit_rounds=min(s.refit_rounds, 1),
            refit_steps=5,
        )
    overrides = {
        "num_trajectories": args.num_trajectories,
        "train_steps": args.train_steps,
        "seeds": args.seeds,
        "refit_rounds": args.refit_rounds,
    }
    return dataclasses.replace(s, **{k: v for k, v in overrides.items() if v is not None})


# ------------------------------------------------------------------------------ training
def cached(path: Path, provenance: dict, load: Any) -> tuple[Any, dict | None] | None:
    """``(model, history)`` from ``path`` if it was trained with exactly ``provenance``."""
    if not path.exists():
        return None
    model = load(path)
    if model.checkpoint_extra.get("provenance") != json.loads(json.dumps(provenance)):
        return None
    hist_path = path.with_suffix(".history.json")
    history = json.loads(hist_path.read_text()) if hist_path.exists() else None
    return model, history


def save_trained(model: Any, path: Path, provenance: dict, history: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    # Stored as JSON types (tuples become lists), so it compares equal when read back.
    model.save(path, provenance=json.loads(json.dumps(provenance)))
    path.with_suffix(".history.json").write_text(json.dumps(history))


def train_transformer(
    args: Args, s: System, cfg: TrainConfig, train_td: Any, val_td: Any, path: Path, prov: dict
) -> tuple[TransformerWorldModel, dict | None, float]:
    prov = {**prov, "train": dataclasses.asdict(cfg) | {"progress": None, "device": None}}
    hit = cached(path, prov, lambda p: TransformerWorldModel.load(p, map_location=args.device))
    if hit is not None:
        print(f"{path.stem}: reused {path}", flush=True)
        return hit[0], hit[1], 0.0
    wm_cfg = WorldModelConfig(
        obs_dim=train_td["observation"].shape[-1],
        action_dim=train_td["action"].shape[-1],
        context_length=s.context_length,
        n_layer=args.n_layer,
        n_head=args.n_head,
        n_embd=args.n_embd,
    )
    model = TransformerWorldModel(wm_cfg)
    t0 = time.perf_counter()
    history = train_world_model(model, train_td, cfg, val_dataset=val_td)
    seconds = time.perf_counter() - t0
    save_trained(model, path, prov, history)
    return model, history, seconds


def train_ensemble(
    args: Args, cfg: TrainConfig, train_td: Any, val_td: Any, path: Path, prov: dict
) -> tuple[MLPEnsemble, list | None, float]:
    prov = {**prov, "train": dataclasses.asdict(cfg) | {"progress": None, "device": None}}
    prov["ensemble"] = [args.ensemble_members, args.mlp_hidden, args.mlp_layers]
    hit = cached(path, prov, lambda p: MLPEnsemble.load(p, map_location=args.device))
    if hit is not None:
        print(f"{path.stem}: reused {path}", flush=True)
        return hit[0], hit[1], 0.0
    ensemble = MLPEnsemble(
        members=args.ensemble_members,
        obs_dim=train_td["observation"].shape[-1],
        action_dim=train_td["action"].shape[-1],
        hidden=args.mlp_hidden,
        layers=args.mlp_layers,
    )
    t0 = time.perf_counter()
    histories = ensemble.fit(train_td, cfg, val_dataset=val_td)
    seconds = time.perf_counter() - t0
    save_trained(ensemble, path, prov, histories)
    return ensemble.to(args.device), histories, seconds


# ---------------------------------------------------------------------------- closed loop
def make_policy(s: System, env: ModelBasedEnv, seed: int) -> MPPI | CEM:
    if s.planner == "mppi":
        return MPPI(
            env,
            horizon=s.horizon,
            num_samples=s.num_samples,
            temperature=s.temperature,
            noise_sigma=s.noise_sigma,
            iterations=s.iterations,
            seed=seed,
        )
    if s.planner == "cem":
        return CEM(
            env,
            horizon=s.horizon,
            num_samples=s.num_samples,
            num_elites=s.num_elites,
            iterations=s.iterations,
            seed=seed,
        )
    raise ValueError(f"unknown planner {s.planner!r}; use 'mppi' or 'cem'")


def success(env_id: str, traj: dict[str, np.ndarray], ret: float) -> bool:
    obs = traj["observations"]
    if env_id == "Pendulum-v1":
        return bool((obs[-20:, 0] > 0.95).all())
    if env_id == "Acrobot-v1":
        task = get_task(env_id)
        return bool(task.tip_height(torch.as_tensor(obs[-1])) > task.goal_height)
    return ret > 0.0


def progress_signal(env_id: str, obs: np.ndarray) -> tuple[np.ndarray, str, float | None]:
    """The scalar that shows how an episode went: cos θ, tip height or x position."""
    if env_id == "Pendulum-v1":
        return obs[:, 0], "cos θ (1 = upright)", 1.0
    if env_id == "Acrobot-v1":
        task = get_task(env_id)
        return task.tip_height(torch.as_tensor(obs)).numpy(), "tip height", task.goal_height
    return obs[:, 0], "x position (m)", None


def summarize(env_id: str, result: Any) -> dict[str, Any]:
    out = result.summary()
    wins = [success(env_id, t, r) for t, r in zip(result.trajectories, result.returns, strict=True)]
    out["success_rate"] = float(np.mean(wins))
    out["episode_steps"] = [int(len(t["actions"])) for t in result.trajectories]
    return out


def refit(
    s: System,
    model: TransformerWorldModel,
    cfg: TrainConfig,
    train_td: Any,
    val_td: Any,
    on_policy: Any,
) -> dict:
    """Fine-tune on random data plus the planner's own episodes, which make half the windows."""
    repeats = max(1, round(train_td.batch_size[0] / on_policy.batch_size[0]))
    data = torch.cat([train_td, *([on_policy] * repeats)], dim=0)
    fine = dataclasses.replace(
        cfg,
        steps=s.refit_steps,
        warmup_steps=min(50, s.refit_steps),
        lr=cfg.lr * 0.3,
        fit_normalizer=False,  # keep the statistics the model was trained with
        seed=cfg.seed + on_policy.batch_size[0],
    )
    history = train_world_model(model, data, fine, val_dataset=val_td)
    model.eval()
    return history


def closed_loop(
    args: Args,
    env_id: str,
    s: System,
    model: TransformerWorldModel,
    cfg: TrainConfig,
    train_td: Any,
    val_td: Any,
    fig_dir: Path,
) -> tuple[dict, list[str]]:
    task = get_task(env_id)
    plan_task = (
        dataclasses.replace(task, height_weight=s.height_weight) if s.height_weight else task
    )
    env = ModelBasedEnv(model, plan_task, device=args.device, real_context=s.real_context)
    policy = make_policy(s, env, args.seed)
    out: dict[str, Any] = {"settings": dataclasses.asdict(s), "success": SUCCESS[env_id]}

    rounds, on_policy = [], None
    t0 = time.perf_counter()
    for r in range(s.refit_rounds):
        seeds = [10_000 + r * s.refit_episodes + e for e in range(s.refit_episodes)]
        res = run_closed_loop(env_id, policy, seeds, s.max_steps, progress=args.progress)
        new = episodes_to_dataset(res.trajectories, s.episode_steps, first_episode=10_000 * r)
        on_policy = new if on_policy is None else torch.cat([on_policy, new], dim=0)
        history = refit(s, model, cfg, train_td, val_td, on_policy)
        rounds.append(
            {
                "round": r,
                "collect_seeds": seeds,
                "returns": [float(x) for x in res.returns],
                "mean": float(np.mean(res.returns)),
                "ms_per_step": res.summary()["ms_per_step"],
                "best_val_after_refit": history["best_val"],
            }
        )
    refit_seconds = time.perf_counter() - t0

    t0 = time.perf_counter()
    learned = run_closed_loop(env_id, policy, s.seeds, s.max_steps, progress=args.progress)
    learned_seconds = time.perf_counter() - t0
    random = run_closed_loop(
        env_id, RandomPolicy(task, seed=args.seed), s.seeds, s.max_steps, progress=False
    )
    out["learned"] = summarize(env_id, learned) | {"planner": policy.settings()}
    out["random"] = summarize(env_id, random)
    out["refit_rounds"] = rounds
    out["seconds"] = {"refit": refit_seconds, "learned_episodes": learned_seconds}

    figures: list[str] = []
    if args.plots:
        figures.append(
            str(
                plots.plot_returns(
                    {"learned MPC": learned.returns, "random": random.returns},
                    fig_dir / "closed_loop_returns.png",
                    title=f"{env_id}: closed-loop return on the real env",
                )
            )
        )
        if rounds:
            per_round = {f"round {r['round']}": r["returns"] for r in rounds}
            figures.append(
                str(
                    plots.plot_returns(
                        per_round | {"evaluation": learned.returns},
                        fig_dir / "refit_rounds.png",
                        title=f"{env_id}: return of the episodes collected before each refit, "
                        "then of the evaluation episodes",
                    )
                )
            )
        signals, ylabel, goal = {}, "", None
        for name, res in (("learned MPC", learned), ("random", random)):
            signals[name] = []
            for traj in res.trajectories:
                y, ylabel, goal = progress_signal(env_id, traj["observations"])
                signals[name].append(y)
        figures.append(
            str(
                plots.plot_signal(
                    signals,
                    fig_dir / "closed_loop_episodes.png",
                    ylabel=ylabel,
                    dt=task.dt,
                    goal=goal,
                    title=f"{env_id}: closed-loop episodes",
                )
            )
        )
    return out, figures


# ------------------------------------------------------------------------------- figures
def paper_figures(
    env_id: str,
    models: dict,
    test_td: Any,
    results: dict,
    histories: dict,
    fig_dir: Path,
) -> list[str]:
    """The paper's figures for one system, with the controls drawn beside the transformer."""
    dt, names = get_task(env_id).dt, plots.OBS_NAMES.get(env_id)
    # The test trajectory with the median transformer error: neither the best nor the worst.
    per_traj = np.asarray(results["transformer"]["per_traj"])
    pick = int(np.nanargmin(np.abs(per_traj - np.nanmedian(per_traj))))
    one = test_td[pick : pick + 1]
    learned = [k for k in ("transformer", "mlp_ensemble") if k in models]
    rollouts = {k: paper_protocol(models[k], one) for k in learned}
    true = rollouts["transformer"]["true"][0]
    preds = {k: v["pred"][0] for k, v in rollouts.items()}
    paths = plots.plot_open_loop_figures(
        true,
        preds,
        results,
        fig_dir,
        obs_names=names,
        dt=dt,
        histories=histories,
        raw_mse=False,
        smooth=20,
        trajectory_title=f"{env_id}: open-loop prediction from x_0 vs truth (test trajectory {pick})",
    )
    if "transformer_smooth_l1" in models:
        sl1 = paper_protocol(models["transformer_smooth_l1"], one)["pred"][0]
        paths.append(
            plots.plot_trajectory(
                true,
                {"MSE loss": preds["transformer"], "smooth L1 loss": sl1},
                fig_dir / "mse_vs_smooth_l1.png",
                obs_names=names,
                dt=dt,
                title=f"{env_id}: transformer trained with MSE vs smooth L1 (Fig. 5)",
            )
        )
    return [str(p) for p in paths]


# ---------------------------------------------------------------------------------- main
def run_system(args: Args, env_id: str, out: Path) -> dict[str, Any]:
    s = budget(args, env_id)
    # Seeded per system, so a system's result does not depend on which systems ran before it.
    torch.manual_seed(args.seed)
    sys_dir = out / env_id
    fig_dir = sys_dir / "figures"
    seconds: dict[str, float] = {}

    t0 = time.perf_counter()
    data_path = (
        out / "data" / f"{env_id}_random_n{s.num_trajectories}_T{s.episode_steps}_s{args.seed}"
    )
    td = collect(
        env_id,
        s.num_trajectories,
        horizon=s.episode_steps,
        policy="random",
        seed=args.seed,
        path=data_path,
        num_workers=args.collect_workers,
        progress=args.progress,
    )
    seconds["collect"] = time.perf_counter() - t0
    train_frac = 1.0 - args.val_fraction - args.test_fraction
    train_td, val_td, test_td = split_dataset(
        td, (train_frac, args.val_fraction, args.test_fraction), seed=args.seed
    )

    cfg = TrainConfig(
        steps=s.train_steps,
        batch_size=max(1, args.batch_tokens // s.context_length),
        lr=args.lr,
        seed=args.seed,
        device=args.device,
        progress=args.progress,
        val_every=max(1, min(250, s.train_steps)),
    )
    prov = {
        "data": str(data_path),
        "split": [args.val_fraction, args.test_fraction, args.seed],
        "model": [s.context_length, args.n_layer, args.n_head, args.n_embd],
    }
    models: dict[str, Any] = {}
    histories: dict[str, Any] = {}
    transformer, histories["transformer"], seconds["train_transformer"] = train_transformer(
        args, s, cfg, train_td, val_td, sys_dir / "transformer.pt", prov
    )
    models["transformer"] = transformer.eval()
    if s.loss_comparison:
        sl1_cfg = dataclasses.replace(cfg, loss="smooth_l1")
        sl1, histories["transformer_smooth_l1"], seconds["train_transformer_smooth_l1"] = (
            train_transformer(
                args, s, sl1_cfg, train_td, val_td, sys_dir / "transformer_smooth_l1.pt", prov
            )
        )
        models["transformer_smooth_l1"] = sl1.eval()
    # Same steps and transitions per step as the transformer: a Markov model sees each window
    # step as one transition.
    mlp_cfg = dataclasses.replace(cfg, batch_size=cfg.batch_size * s.context_length)
    ensemble, ens_hist, seconds["train_mlp_ensemble"] = train_ensemble(
        args, mlp_cfg, train_td, val_td, sys_dir / "mlp_ensemble.pt", prov
    )
    models["mlp_ensemble"] = ensemble.eval()
    histories["mlp_ensemble (member 0)"] = ens_hist[0] if ens_hist else None
    models["constant"] = ConstantModel.fit(train_td).to(args.device)
    models["zero_delta"] = ZeroDeltaModel(transformer.obs_dim, transformer.action_dim)

    t0 = time.perf_counter()
    results = evaluate_models(
        models,
        test_td,
        num_starts=args.num_starts,
        valid_horizon_steps=min(100, s.episode_steps),
        seed=args.seed,
        details=True,
        progress=args.progress,
    )
    seconds["evaluate"] = time.perf_counter() - t0
    figures = (
        paper_figures(env_id, models, test_td, results, histories, fig_dir) if args.plots else []
    )

    report: dict[str, Any] = {
        "paper_reported_median": PAPER_MEDIAN[env_id],
        "num_trajectories": s.num_trajectories,
        "num_test_trajectories": int(test_td.batch_size[0]),
        "episode_steps": s.episode_steps,
        "train_steps": s.train_steps,
        "models": {},
    }
    for name, r in results.items():
        entry = {k: r[k] for k in METRIC_KEYS}
        if name in models and hasattr(models[name], "parameters"):
            entry["params"] = sum(p.numel() for p in models[name].parameters())
        report["models"][name] = entry
    for name in ("transformer", "transformer_smooth_l1", "mlp_ensemble"):
        if name in report["models"]:
            report["models"][name]["train_seconds"] = seconds[f"train_{name}"]

    if args.closed_loop:
        t0 = time.perf_counter()
        report["closed_loop"], cl_figs = closed_loop(
            args, env_id, s, transformer, cfg, train_td, val_td, fig_dir
        )
        seconds["closed_loop"] = time.perf_counter() - t0
        figures += cl_figs
    report["seconds"] = seconds
    report["figures"] = figures
    return report


def _json_safe(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _fmt(x: Any) -> str:
    if x is None:
        return "–"
    if isinstance(x, int):
        return str(x)
    return f"{x:.3g}"


def tables(report: dict) -> str:
    lines = [
        "| system | model | paper median (reported) | paper median | MSE@1 | MSE@10 | MSE@30 "
        "| valid horizon |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for env_id, sysr in report["systems"].items():
        for name, m in sysr["models"].items():
            reported = _fmt(sysr["paper_reported_median"]) if name == "transformer" else ""
            lines.append(
                f"| {env_id} | {name} | {reported} | {_fmt(m['paper_median'])} | "
                f"{_fmt(m['mse_1'])} | {_fmt(m['mse_10'])} | {_fmt(m['mse_30'])} | "
                f"{m['valid_horizon']} |"
            )
    lines += [
        "",
        "| system | controller | mean return | success rate | ms/step | episodes |",
        "|---|---|---|---|---|---|",
    ]
    for env_id, sysr in report["systems"].items():
        cl = sysr.get("closed_loop")
        if not cl:
            continue
        for name in ("learned", "random"):
            c = cl[name]
            lines.append(
                f"| {env_id} | {name} | {c['mean']:.1f} | {c['success_rate']:.2f} | "
                f"{c['ms_per_step']:.1f} | {len(c['returns'])} |"
            )
    return "\n".join(lines)


def main(args: Args) -> dict[str, Any]:
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    env_ids = [e.strip() for e in args.envs.split(",") if e.strip()]
    unknown = [e for e in env_ids if e not in SYSTEMS]
    if unknown or not env_ids:
        raise SystemExit(f"--envs: unknown {unknown or env_ids}; known: {', '.join(SYSTEMS)}")
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    results_path = out / "results.json"
    report: dict[str, Any] = {"systems": {}}
    if results_path.exists():
        try:
            report = json.loads(results_path.read_text())
        except json.JSONDecodeError:
            print(f"{results_path} is not valid JSON; starting a new one")
    for env_id in env_ids:
        print(f"== {env_id}", flush=True)
        report["systems"][env_id] = _json_safe(run_system(args, env_id, out))
        report.update(threads=args.threads, device=args.device, torch=torch.__version__)
        results_path.write_text(json.dumps(report, indent=1))
    print(tables(report))
    print(f"results: {results_path}")
    return report


if __name__ == "__main__":
    main(parse_args(Args, description=__doc__.splitlines()[0]))
