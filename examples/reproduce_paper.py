"""Reproduce TransDynaMo on Pendulum, Acrobot and HalfCheetah next to honest controls, then
control each real env by planning through the learned transformer.

Per system: collect random-action trajectories and split them by trajectory; train the
transformer (MSE; on Pendulum also smooth L1, Fig. 5), a PETS-style ensemble of 5 MLPs on the
same data and budget, and the constant and zero-delta predictors; score them open loop on
held-out trajectories (the paper's per-trajectory MSE from x_0, our 1/10/30-step errors and
valid horizon); redraw the paper's figures under ``<out>/<env>/figures``; then run MPC through
the transformer on the real env against random actions (MPPI on Pendulum, CEM over relaxed
one-hot actions on Acrobot, MPPI on HalfCheetah for 1000 steps after plan-collect-refit rounds).
Trained models are reused from ``<out>/<env>/models`` when nothing that made them changed.
Writes ``<out>/results.json`` (running a subset of systems keeps the others' entries).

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
from tdm_mbrl.args import config_from, parse_args
from tdm_mbrl.baselines import ConstantModel, MLPEnsemble, ZeroDeltaModel
from tdm_mbrl.cache import train_or_load
from tdm_mbrl.controllers import RandomPolicy, make_planner, plan_collect_refit, run_closed_loop
from tdm_mbrl.controllers.optim import CEMSettings, MPPISettings
from tdm_mbrl.data import EpisodeStore
from tdm_mbrl.envs import ModelBasedEnv, collect, get_task
from tdm_mbrl.evaluate import METRIC_KEYS, evaluate_models, paper_protocol
from tdm_mbrl.train import TrainConfig
from tdm_mbrl.world_model import TransformerWorldModel, WorldModelConfig

#: The paper's own statistic: the median per-trajectory MSE read off its histograms (Fig. 4b:
#: "about 50 % of the trajectories have loss values less than 5"; Fig. 7b: "less than 1.75").
#: For HalfCheetah it gives no number, only that the histogram does not start near zero.
PAPER_MEDIAN = {"Pendulum-v1": 5.0, "Acrobot-v1": 1.75, "HalfCheetah-v5": None}
PLANNER_SETTINGS = {"mppi": MPPISettings, "cem": CEMSettings}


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
    temperature: float = 0.2  # MPPI only
    noise_sigma: float | None = None  # None: the planner's default fraction of the action range
    iterations: int = 1
    num_elites: int = 20  # CEM only
    height_weight: float = 0.0  # Acrobot: tip-height shaping of the planning reward
    max_steps: int | None = None  # closed-loop episode length (None: the env's limit)
    refit_rounds: int = 0  # plan-collect-refit rounds before the closed-loop evaluation
    refit_episodes: int = 1
    refit_steps: int = 1000
    loss_comparison: bool = False  # also train with smooth L1 (the paper's Fig. 5)


# fmt: off
SYSTEMS = {
    "Pendulum-v1": System(
        episode_steps=200, num_trajectories=2000, train_steps=4000, context_length=32,
        planner="mppi", horizon=20, num_samples=200, real_context=8, seeds="0-9",
        temperature=0.2, noise_sigma=2.0, loss_comparison=True),
    "Acrobot-v1": System(
        episode_steps=500, num_trajectories=1000, train_steps=4000, context_length=32,
        planner="cem", horizon=25, num_samples=100, real_context=1, seeds="0-9",
        iterations=2, num_elites=10, height_weight=1.0),
    "HalfCheetah-v5": System(
        episode_steps=200, num_trajectories=1000, train_steps=4000, context_length=16,
        planner="mppi", horizon=10, num_samples=200, real_context=1, seeds="0-2",
        temperature=0.3, noise_sigma=0.3, max_steps=1000, refit_rounds=6, refit_steps=1000),
}
# fmt: on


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
            s, num_trajectories=12, train_steps=10, horizon=min(s.horizon, 5), num_samples=16,
            num_elites=4, iterations=1, seeds="0", max_steps=15,
            refit_rounds=min(s.refit_rounds, 1), refit_steps=5,
        )  # fmt: skip
    names = ("num_trajectories", "train_steps", "seeds", "refit_rounds")
    overrides = {k: getattr(args, k) for k in names if getattr(args, k) is not None}
    return dataclasses.replace(s, **overrides)


def progress_signal(task: Any, episode: Any) -> tuple[np.ndarray, str, float | None]:
    """The scalar that shows how an episode went: cos θ, tip height or x position."""
    obs = torch.cat([episode["observation"][:1], episode["next", "observation"]])  # x_0..x_T
    if task.env_id == "Pendulum-v1":
        return obs[:, 0].numpy(), "cos θ (1 = upright)", 1.0
    if task.env_id == "Acrobot-v1":
        return task.tip_height(obs).numpy(), "tip height", task.goal_height
    return obs[:, 0].numpy(), "x position (m)", None


def summarize(task: Any, result: Any) -> dict[str, Any]:
    episodes = [result.episode(i) for i in range(len(result.seeds))]
    wins = [task.success(ep) for ep in episodes]
    steps = [int(ep.batch_size[0]) for ep in episodes]
    return result.summary() | {"success_rate": float(np.mean(wins)), "episode_steps": steps}


def run_system(args: Args, env_id: str, out: Path) -> dict[str, Any]:
    s, task = budget(args, env_id), get_task(env_id)
    fig_dir, model_dir = out / env_id / "figures", out / env_id / "models"
    seconds: dict[str, float] = {}

    # 1. random-action trajectories (resumed from disk), split by trajectory
    t0 = time.perf_counter()
    path = out / "data" / f"{env_id}_random_n{s.num_trajectories}_T{s.episode_steps}_s{args.seed}"
    store = collect(
        env_id, s.num_trajectories, horizon=s.episode_steps, policy="random", seed=args.seed,
        path=path, num_workers=args.collect_workers, progress=args.progress,
    )  # fmt: skip
    seconds["collect"] = time.perf_counter() - t0
    train_frac = 1.0 - args.val_fraction - args.test_fraction
    fractions = (train_frac, args.val_fraction, args.test_fraction)
    train_view, val_view, test_view = store.split(fractions, seed=args.seed)

    # 2-3. the transformer(s) and the ensemble, trained or reused from model_dir
    batch = max(1, args.batch_tokens // s.context_length)
    val_every = max(1, min(250, s.train_steps))
    cfg = config_from(TrainConfig, args, steps=s.train_steps, batch_size=batch, val_every=val_every)
    dims = {"obs_dim": store.obs_dim, "action_dim": store.action_dim}
    wm_cfg = config_from(WorldModelConfig, args, **dims, context_length=s.context_length)
    runs = {"transformer": cfg}
    if s.loss_comparison:
        runs["transformer_smooth_l1"] = dataclasses.replace(cfg, loss="smooth_l1")
    # Same steps and transitions per step: a Markov model sees each window step as one sample.
    runs["mlp_ensemble"] = dataclasses.replace(cfg, batch_size=batch * s.context_length)
    models, histories, checkpoints = {}, {}, {}
    for name, run_cfg in runs.items():
        torch.manual_seed(args.seed)  # the initial weights are part of the cache key
        extra: dict[str, Any] = {}
        if name == "mlp_ensemble":
            members, hidden, layers = args.ensemble_members, args.mlp_hidden, args.mlp_layers
            model = MLPEnsemble(members, hidden=hidden, layers=layers, **dims)
            extra = {"fit": lambda m, d, c, v: m.fit(d, c, v), "method": "bootstrap_ensemble"}
        else:
            model = TransformerWorldModel(wm_cfg)
        t0 = time.perf_counter()
        model, info = train_or_load(
            model.to(args.device), train_view, run_cfg, model_dir, val_data=val_view, **extra
        )
        seconds[f"train_{name}"] = 0.0 if info["reused"] else time.perf_counter() - t0
        print(f"{name}: {'reused' if info['reused'] else 'trained'} {info['path']}", flush=True)
        models[name], history = model, info["history"]
        checkpoints[name] = {"path": info["path"], "reused": info["reused"]}
        if name == "mlp_ensemble":
            name, history = "mlp_ensemble (member 0)", history[0] if history else None
        histories[name] = history
    models["constant"] = ConstantModel.fit(train_view).to(args.device)
    models["zero_delta"] = ZeroDeltaModel(store.obs_dim, store.action_dim)

    # 4. open-loop evaluation on the held-out trajectories
    t0 = time.perf_counter()
    test_td = test_view.episodes()
    results = evaluate_models(
        models, test_td, num_starts=args.num_starts, valid_horizon_steps=min(100, s.episode_steps),
        seed=args.seed, details=True, progress=args.progress,
    )  # fmt: skip
    seconds["evaluate"] = time.perf_counter() - t0
    report: dict[str, Any] = {
        "paper_reported_median": PAPER_MEDIAN[env_id],
        "num_trajectories": s.num_trajectories,
        "num_test_trajectories": test_view.num_episodes,
        "episode_steps": s.episode_steps,
        "train_steps": s.train_steps,
        "models": {},
        "checkpoints": checkpoints,
    }
    for name, r in results.items():
        entry = {k: r[k] for k in METRIC_KEYS}
        entry["params"] = sum(p.numel() for p in models[name].parameters())
        if name in runs:
            entry["train_seconds"] = seconds[f"train_{name}"]
        report["models"][name] = entry

    # 5. the paper's figures, on the test trajectory with the median transformer error
    figures: list[Path] = []
    if args.plots:
        per_traj = np.asarray(results["transformer"]["per_traj"])
        pick = int(np.nanargmin(np.abs(per_traj - np.nanmedian(per_traj))))
        rollouts = {k: paper_protocol(models[k], test_td[pick : pick + 1]) for k in runs}
        true = rollouts["transformer"]["true"][0]
        preds = {k: r["pred"][0] for k, r in rollouts.items()}
        sl1 = preds.pop("transformer_smooth_l1", None)
        title = f"{env_id}: open-loop prediction from x_0 vs truth (test trajectory {pick})"
        figures += plots.plot_open_loop_figures(
            true, preds, results, fig_dir, obs_names=task.obs_names, dt=task.dt,
            histories=histories, raw_mse=False, smooth=20, trajectory_title=title,
        )  # fmt: skip
        if sl1 is not None:
            title = f"{env_id}: transformer trained with MSE vs smooth L1 (Fig. 5)"
            pair = {"MSE loss": preds["transformer"], "smooth L1 loss": sl1}
            path = fig_dir / "mse_vs_smooth_l1.png"
            figures.append(plots.plot_trajectory(true, pair, path, task.obs_names, task.dt, title))
    if args.closed_loop:
        t0 = time.perf_counter()
        model, views = models["transformer"], (train_view, val_view)
        report["closed_loop"], cl_figs = closed_loop(args, s, task, model, cfg, *views, fig_dir)
        seconds["closed_loop"] = time.perf_counter() - t0
        figures += cl_figs
    report["seconds"] = seconds
    report["figures"] = [str(p) for p in figures]
    return report


def closed_loop(args, s, task, model, cfg, train_view, val_view, fig_dir):
    """6. MPC through the learned transformer on the real env, against random actions, after
    ``s.refit_rounds`` plan-collect-refit rounds (which fine-tune ``model`` in place)."""
    env_id = task.env_id
    shaping = {"height_weight": s.height_weight} if s.height_weight else {}  # Acrobot only
    plan_task = dataclasses.replace(task, **shaping)
    env = ModelBasedEnv(model, plan_task, device=args.device, real_context=s.real_context)
    settings = config_from(PLANNER_SETTINGS[s.planner], s, seed=args.seed)
    policy = make_planner(s.planner, env, **dataclasses.asdict(settings))
    rounds: list[dict] = []
    t0 = time.perf_counter()
    if s.refit_rounds:
        # A writable store of the training episodes; the planner's episodes join it, tagged.
        dims = train_view.obs_dim, train_view.action_dim
        mem = EpisodeStore.in_memory(*dims, train_view.meta["identity"])
        mem.extend(train_view.steps)
        n = s.refit_episodes
        seeds = [[10_000 + r * n + e for e in range(n)] for r in range(s.refit_rounds)]
        fine = dataclasses.replace(
            cfg, steps=s.refit_steps, warmup_steps=min(50, s.refit_steps), lr=cfg.lr * 0.3,
            seed=cfg.seed + 1,
        )  # fmt: skip
        rounds = plan_collect_refit(
            model, mem, policy, env_id, seeds, fine, share=0.5, val_data=val_view,
            max_steps=s.max_steps, progress=args.progress,
        )  # fmt: skip
    refit_seconds = time.perf_counter() - t0
    t0 = time.perf_counter()
    learned = run_closed_loop(env_id, policy, s.seeds, s.max_steps, progress=args.progress)
    learned_seconds = time.perf_counter() - t0
    random_policy = RandomPolicy(task, seed=args.seed)
    random = run_closed_loop(env_id, random_policy, s.seeds, s.max_steps, progress=False)
    out = {
        "settings": dataclasses.asdict(s),
        "success": task.success_rule,
        "learned": summarize(task, learned) | {"planner": policy.settings()},
        "random": summarize(task, random),
        "refit_rounds": rounds,
        "seconds": {"refit": refit_seconds, "learned_episodes": learned_seconds},
    }
    if not args.plots:
        return out, []
    returns = {"learned MPC": learned.returns, "random": random.returns}
    title = f"{env_id}: closed-loop return on the real env"
    figures = [plots.plot_returns(returns, fig_dir / "closed_loop_returns.png", title)]
    if rounds:
        per_round = {f"round {r['round']}": r["returns"] for r in rounds}
        title = f"{env_id}: return of the episodes collected before each refit, then of the evaluation episodes"
        path = fig_dir / "refit_rounds.png"
        figures.append(plots.plot_returns(per_round | {"evaluation": learned.returns}, path, title))
    signals: dict[str, list] = {}
    for name, res in (("learned MPC", learned), ("random", random)):
        traces = [progress_signal(task, res.episode(i)) for i in range(len(res.seeds))]
        signals[name] = [y for y, _, _ in traces]
    _, ylabel, goal = traces[0]
    figures.append(plots.plot_signal(
        signals, fig_dir / "closed_loop_episodes.png", ylabel=ylabel, dt=task.dt, goal=goal,
        title=f"{env_id}: closed-loop episodes",
    ))  # fmt: skip
    return out, figures


def _json_safe(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _fmt(x: Any) -> str:
    return "–" if x is None else str(x) if isinstance(x, int) else f"{x:.3g}"


def tables(report: dict) -> str:
    row = lambda *cells: "| " + " | ".join(str(c) for c in cells) + " |"  # noqa: E731
    lines = [
        row("system", "model", "paper median (reported)", "paper median", "MSE@1", "MSE@10",
            "MSE@30", "valid horizon"),
        row(*["---"] * 8),
    ]  # fmt: skip
    for env_id, sysr in report["systems"].items():
        for name, m in sysr["models"].items():
            reported = _fmt(sysr["paper_reported_median"]) if name == "transformer" else ""
            errors = [_fmt(m[k]) for k in ("paper_median", "mse_1", "mse_10", "mse_30")]
            lines.append(row(env_id, name, reported, *errors, m["valid_horizon"]))
    lines += ["", row("system", "controller", "mean return", "success rate", "ms/step", "episodes")]
    lines.append(row(*["---"] * 6))
    for env_id, sysr in report["systems"].items():
        for name in ("learned", "random") if sysr.get("closed_loop") else ():
            c = sysr["closed_loop"][name]
            cells = f"{c['mean']:.1f}", f"{c['success_rate']:.2f}", _fmt(c["ms_per_step"])
            lines.append(row(env_id, name, *cells, len(c["returns"])))
    return "\n".join(lines)


def main(args: Args) -> dict[str, Any]:
    env_ids = [e.strip() for e in args.envs.split(",") if e.strip()]
    for env_id in env_ids or [args.envs]:
        if env_id not in SYSTEMS:
            raise ValueError(f"--envs: unknown env id {env_id!r}; known: {', '.join(SYSTEMS)}")
    torch.set_num_threads(args.threads)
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
