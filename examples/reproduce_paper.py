"""Reproduce TransDynaMo on Pendulum, Acrobot and HalfCheetah next to honest controls, then
control each real env by planning through the learned transformer.

Per system: collect random-action trajectories, split by trajectory; train the transformer
(on Pendulum also with smooth L1, Fig. 5) and an ensemble of 5 MLPs on the same data and
budget; score them, the constant and the zero-delta predictor open loop on held-out
trajectories; redraw the paper's figures in ``<out>/<env>/figures``; then run MPC through the
transformer on the real env against random actions (MPPI; CEM over relaxed one-hot actions on
Acrobot; on HalfCheetah after plan-collect-refit rounds). Models are reused from
``<out>/<env>/models`` when nothing that made them changed. Writes ``<out>/results.json``.

    python examples/reproduce_paper.py                          # default budget, 2 CPU cores
    python examples/reproduce_paper.py --envs Acrobot-v1        # one system (keeps the others)
    python examples/reproduce_paper.py --paper-scale --device cuda   # 100k trajectories each
    python examples/reproduce_paper.py --tiny                   # smoke run
"""

from __future__ import annotations

import copy
import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from tdm_mbrl import plots
from tdm_mbrl.args import config_from, parse_args, parse_seeds
from tdm_mbrl.baselines import ConstantModel, MLPEnsemble, ProbabilisticEnsemble, ZeroDeltaModel
from tdm_mbrl.cache import train_or_load
from tdm_mbrl.controllers import RandomPolicy, make_planner, plan_collect_refit, run_closed_loop
from tdm_mbrl.controllers.optim import CEMSettings, MPPISettings
from tdm_mbrl.data import EpisodeStore, code_version, json_safe, write_json
from tdm_mbrl.envs import ModelBasedEnv, collect, get_task
from tdm_mbrl.evaluate import METRIC_KEYS, evaluate_models, mean_ci95, median_trajectory
from tdm_mbrl.provenance import provenance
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
    num_envs: int = 10
    """real envs per closed loop, planned in one batched pass"""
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
    context_length: int | None = None
    """transformer context in steps (default: per system)"""
    dropout: float = 0.0
    """transformer dropout"""
    weight_decay: float = 1e-4
    """AdamW weight decay of every learned model"""
    kstep: int = 0
    """k-step open-loop loss length of the transformer (0: off)"""
    train_seeds: str = "0-2"
    """training seeds (initial weights, windows, bootstrap draws) of every learned model, on
    the one dataset and split of --seed; tables give the mean and 95 % CI over them"""
    ensemble_seeds: str | None = None
    """training seeds of the ensembles, a subset of --train-seeds (default: all of them); an
    ensemble costs its members' training, so on a small machine it may get fewer seeds"""
    ensemble_members: int = 5
    """members of PETS's probabilistic ensemble (and of the deterministic one)"""
    mlp_hidden: int = 200
    """width of each ensemble member (PETS: 200)"""
    mlp_layers: int = 4
    """hidden layers of each ensemble member (PETS: 4)"""
    deterministic_ensemble: bool = False
    """also train the deterministic bootstrap ensemble of MSE-trained MLPs"""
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
    """seed of the data, its split, the evaluation's start points and the planners"""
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
    names = ("num_trajectories", "train_steps", "seeds", "refit_rounds", "context_length")
    overrides = {k: getattr(args, k) for k in names if getattr(args, k) is not None}
    return dataclasses.replace(s, **overrides)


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
    val, test = args.val_fraction, args.test_fraction
    train_view, val_view, test_view = store.split((1.0 - val - test, val, test), seed=args.seed)

    # 2-4. per training seed: the transformer(s) and the ensembles, trained or reused from
    # model_dir, then scored open loop on the held-out trajectories (same starts every seed)
    batch = max(1, args.batch_tokens // s.context_length)
    val_every = max(1, min(250, s.train_steps))
    cfg = config_from(TrainConfig, args, steps=s.train_steps, batch_size=batch, val_every=val_every)
    dims = {"obs_dim": store.obs_dim, "action_dim": store.action_dim}
    wm_cfg = config_from(WorldModelConfig, args, **dims, context_length=s.context_length)
    ens = {"members": args.ensemble_members, "hidden": args.mlp_hidden, "layers": args.mlp_layers}
    test_td = test_view.episodes()
    train_seeds = parse_seeds(args.train_seeds)
    ensemble_seeds = (
        train_seeds if args.ensemble_seeds is None else parse_seeds(args.ensemble_seeds)
    )
    per_seed: list[dict[str, Any]] = []
    first: dict[str, Any] = {}  # the first training seed's models, histories and results
    for i, train_seed in enumerate(train_seeds):
        seed_cfg = dataclasses.replace(cfg, seed=train_seed)
        runs = {"transformer": seed_cfg}
        if s.loss_comparison and i == 0:  # Fig. 5, on the first training seed
            runs["transformer_smooth_l1"] = dataclasses.replace(seed_cfg, loss="smooth_l1")
        # Same steps and transitions per step: a Markov model sees each window step as one
        # sample.
        flat = dataclasses.replace(seed_cfg, batch_size=batch * s.context_length)
        flat = dataclasses.replace(flat, kstep=0)  # Markov models: one-step loss only
        if train_seed in ensemble_seeds:
            runs["pets_ensemble"] = dataclasses.replace(flat, loss="gaussian_nll")
            if args.deterministic_ensemble:
                runs["mlp_ensemble"] = flat
        models, histories, checkpoints = {}, {}, {}
        for name, run_cfg in runs.items():
            torch.manual_seed(train_seed)  # the initial weights are part of the cache key
            extra: dict[str, Any] = {}
            if name == "pets_ensemble":
                model = ProbabilisticEnsemble(**ens, **dims)
                extra = {"fit": ProbabilisticEnsemble.fit, "method": "pets_ensemble"}
            elif name == "mlp_ensemble":
                model = MLPEnsemble(**ens, **dims)
                extra = {"fit": MLPEnsemble.fit, "method": "bootstrap_ensemble"}
            else:
                model = TransformerWorldModel(wm_cfg)
            t0 = time.perf_counter()
            model, info = train_or_load(
                model.to(args.device), train_view, run_cfg, model_dir, val_data=val_view, **extra
            )
            seconds[f"train_{name}_s{train_seed}"] = (
                0.0 if info["reused"] else time.perf_counter() - t0
            )
            verb = "reused" if info["reused"] else "trained"
            print(f"{name} (training seed {train_seed}): {verb} {info['path']}", flush=True)
            models[name], history = model.eval(), info["history"]
            checkpoints[name] = {"path": info["path"], "reused": info["reused"]}
            if name.endswith("ensemble"):
                name, history = f"{name} (member 0)", history[0] if history else None
            histories[name] = history
        models["constant"] = ConstantModel.fit(train_view).to(args.device)
        models["zero_delta"] = ZeroDeltaModel(store.obs_dim, store.action_dim)
        t0 = time.perf_counter()
        results = evaluate_models(
            models, test_td, num_starts=args.num_starts,
            valid_horizon_steps=min(100, s.episode_steps), seed=args.seed, details=True,
            progress=args.progress,
        )  # fmt: skip
        seconds[f"evaluate_s{train_seed}"] = time.perf_counter() - t0
        per_seed.append(
            {
                "train_seed": train_seed,
                "models": {
                    name: {k: r[k] for k in METRIC_KEYS} | {"params": models[name].num_params()}
                    for name, r in results.items()
                },
                "checkpoints": checkpoints,
            }
        )
        if i == 0:
            first = {"models": models, "histories": histories, "results": results, "runs": runs}
    report: dict[str, Any] = {
        "paper_reported_median": PAPER_MEDIAN[env_id],
        "num_test_trajectories": test_view.num_episodes,
        **{k: getattr(s, k) for k in ("num_trajectories", "episode_steps", "train_steps")},
        "train_seeds": train_seeds,
        "ensemble_seeds": ensemble_seeds,
        "models": across_seeds(per_seed),
        "per_seed": per_seed,
        "settings": {
            "data_seed": args.seed,
            "split": [1.0 - val - test, val, test],
            "world_model": dataclasses.asdict(wm_cfg),
            "train": dataclasses.asdict(cfg) | {"seed": "the training seed"},
            "precision": "bf16 autocast" if cfg.bf16 else "fp32",
            "ensembles": ens | {"batch_size": batch * s.context_length},
            "num_starts": args.num_starts,
        },
    }
    models, histories, results, runs = (
        first[k] for k in ("models", "histories", "results", "runs")
    )

    # 5. the paper's figures, on the test trajectory with the median transformer error
    figures: list[Path] = []
    if args.plots:
        learned = {k: models[k] for k in runs}
        pick, true, preds = median_trajectory(learned, test_td, results["transformer"]["per_traj"])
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
        # The first training seed's transformer plans (its refit rounds fine-tune it).
        model, tf_cfg, views = models["transformer"], runs["transformer"], (train_view, val_view)
        others = {
            k: v for k, v in models.items() if k not in ("transformer", "transformer_smooth_l1")
        }
        report["closed_loop"], cl_figs = closed_loop(
            args, s, task, model, tf_cfg, *views, fig_dir, others, test_td
        )
        seconds["closed_loop"] = time.perf_counter() - t0
        figures += cl_figs
    report["seconds"] = seconds
    report["figures"] = [str(p) for p in figures]
    report["provenance"] = provenance(
        {"args": args, "system": s}, device=args.device, quick=args.tiny
    )  # per system: the systems of one results.json may come from different runs
    return report


def across_seeds(per_seed: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per model: each metric's mean over the training seeds that ran it, its 95 % CI
    half-width (``"<metric>_ci95"``, None for one seed) and the per-seed values."""
    out: dict[str, dict[str, Any]] = {}
    names = {name: None for r in per_seed for name in r["models"]}  # first-seen order
    for name in names:
        runs = [r["models"][name] for r in per_seed if name in r["models"]]
        entry: dict[str, Any] = {"seeds": len(runs), "params": runs[0]["params"]}
        for key in METRIC_KEYS:
            values = [r[key] for r in runs]
            mean, half = mean_ci95(values)
            entry |= {key: mean, f"{key}_ci95": half, f"{key}_per_seed": values}
        out[name] = entry
    return out


def closed_loop(args, s, task, model, cfg, train_view, val_view, fig_dir, others, test_td):
    """6. MPC through the learned transformer on the real env, against random actions, after
    ``s.refit_rounds`` plan-collect-refit rounds (which fine-tune ``model`` in place); then
    every model's open-loop error on the planner's own closed-loop episodes ("on_policy"),
    next to that on the random-action test set."""
    env_id, plan_task = task.env_id, task
    if s.height_weight:  # Acrobot: the planner sees a shaped reward, the real env scores
        plan_task = dataclasses.replace(task, height_weight=s.height_weight)
    env = ModelBasedEnv(model, plan_task, device=args.device, real_context=s.real_context)
    settings = config_from(PLANNER_SETTINGS[s.planner], s, seed=args.seed)
    policy = make_planner(s.planner, env, **dataclasses.asdict(settings))
    rounds, seconds, t0 = [], {}, time.perf_counter()
    scored = {"transformer": model} | others
    if s.refit_rounds:
        # Kept as trained on random data, to score next to the refit model.
        scored = {"transformer (random data only)": copy.deepcopy(model).eval()} | others
        n, steps = s.refit_episodes, s.refit_steps
        seeds = [[10_000 + r * n + e for e in range(n)] for r in range(s.refit_rounds)]
        fine = dataclasses.replace(cfg, steps=steps, warmup_steps=min(50, steps), lr=cfg.lr * 0.3,
                                   seed=cfg.seed + 1)  # fmt: skip
        # The planner's episodes join a writable copy of the training episodes, tagged.
        rounds = plan_collect_refit(
            model, train_view.to_memory(), policy, env_id, seeds, fine, share=0.5,
            val_data=val_view, max_steps=s.max_steps, progress=args.progress,
            num_envs=args.num_envs,
        )  # fmt: skip
    seconds["refit"], t0 = time.perf_counter() - t0, time.perf_counter()
    learned = run_closed_loop(
        env_id, policy, s.seeds, s.max_steps, progress=args.progress, num_envs=args.num_envs
    )
    seconds["learned_episodes"] = time.perf_counter() - t0
    rand = RandomPolicy(task, seed=args.seed)
    random = run_closed_loop(
        env_id, rand, s.seeds, s.max_steps, progress=False, num_envs=args.num_envs
    )
    if s.refit_rounds:
        scored["transformer (refit on planner data)"] = model.eval()
    # Open-loop error on the planner's own states, against that on random-action data.
    t0 = time.perf_counter()
    on_policy = EpisodeStore.in_memory(task.obs_dim, task.action_dim)
    on_policy.extend(learned.episodes)
    horizon = min(100, int(on_policy.lengths.max()))
    keys = ("mse_1", "mse_10", "mse_30", "valid_horizon")
    on_policy_scores = {}
    for name, data in (("planner_episodes", on_policy.episodes()), ("random_test", test_td)):
        res = evaluate_models(
            scored, data, num_starts=args.num_starts, valid_horizon_steps=horizon,
            seed=args.seed, progress=False,
        )  # fmt: skip
        on_policy_scores[name] = {m: {k: r[k] for k in keys} for m, r in res.items()}
    seconds["on_policy_evaluate"] = time.perf_counter() - t0
    out = {
        "settings": dataclasses.asdict(s),
        "success": task.success_rule,
        "on_policy": on_policy_scores | {"valid_horizon_steps": horizon},
        "learned": learned.summary() | {"planner": policy.settings()},
        "random": random.summary(),
        "refit_rounds": rounds,
        "seconds": seconds,
    }
    if not args.plots:
        return out, []
    returns = {"learned MPC": learned.returns, "random": random.returns}
    title = f"{env_id}: closed-loop return on the real env"
    figures = [plots.plot_returns(returns, fig_dir / "closed_loop_returns.png", title)]
    if rounds:
        per_round = {f"round {r['round']}": r["returns"] for r in rounds}
        per_round["evaluation"] = learned.returns
        title = f"{env_id}: return before each refit, then of the evaluation episodes"
        figures.append(plots.plot_returns(per_round, fig_dir / "refit_rounds.png", title))
    results = {"learned MPC": learned, "random": random}
    figures.append(plots.plot_progress(task, results, fig_dir / "closed_loop_episodes.png"))
    return out, figures


def tables(report: dict) -> str:
    """The open-loop and closed-loop tables of ``report`` in Markdown: open-loop cells are the
    mean over training seeds ± the 95 % CI half-width."""
    fmt = lambda x: "–" if x is None else str(x) if isinstance(x, int) else f"{x:.3g}"  # noqa: E731
    row = lambda *cells: "| " + " | ".join(map(str, cells)) + " |"  # noqa: E731

    def cell(m: dict, key: str) -> str:
        half = m.get(f"{key}_ci95")
        return fmt(m[key]) + ("" if half is None or not m.get("seeds", 1) > 1 else f" ± {half:.2g}")

    head = ("system", "model", "seeds", "paper median (reported)", "paper median", "MSE@1",
            "MSE@10", "MSE@30", "valid horizon")  # fmt: skip
    lines = [row(*head), row(*["---"] * 9)]
    for env_id, r in report["systems"].items():
        for name, m in r["models"].items():
            reported = fmt(r["paper_reported_median"]) if name == "transformer" else ""
            keys = ("paper_median", "mse_1", "mse_10", "mse_30", "valid_horizon")
            lines.append(
                row(env_id, name, m.get("seeds", 1), reported, *[cell(m, k) for k in keys])
            )
    if not any("closed_loop" in r for r in report["systems"].values()):
        return "\n".join(lines)
    head = ("system", "controller", "mean return", "success rate", "ms/step", "episodes")
    lines += ["", row(*head), row(*["---"] * 6)]
    for env_id, r in report["systems"].items():
        for name in ("learned", "random") if "closed_loop" in r else ():
            c = r["closed_loop"][name]
            cells = f"{c['mean']:.1f}", f"{c['success_rate']:.2f}", fmt(c["ms_per_step"])
            lines.append(row(env_id, name, *cells, len(c["returns"])))
    # On-policy: the same metric on the planner's closed-loop episodes, then on random data.
    head = ("system", "model", "MSE@1 planner / random", "MSE@10 planner / random",
            "MSE@30 planner / random", "valid horizon planner / random")  # fmt: skip
    lines += ["", row(*head), row(*["---"] * 6)]
    for env_id, r in report["systems"].items():
        scores = r.get("closed_loop", {}).get("on_policy")
        for name in scores["planner_episodes"] if scores else ():
            on, off = scores["planner_episodes"][name], scores["random_test"][name]
            keys = ("mse_1", "mse_10", "mse_30", "valid_horizon")
            lines.append(row(env_id, name, *[f"{fmt(on[k])} / {fmt(off[k])}" for k in keys]))
    return "\n".join(lines)


def main(args: Args) -> dict[str, Any]:
    env_ids = [e.strip() for e in args.envs.split(",") if e.strip()]
    for env_id in env_ids or [args.envs]:
        if env_id not in SYSTEMS:
            raise ValueError(f"--envs: unknown env id {env_id!r}; known: {', '.join(SYSTEMS)}")
    if args.ensemble_seeds is not None and not set(parse_seeds(args.ensemble_seeds)) <= set(
        parse_seeds(args.train_seeds)
    ):
        raise ValueError(
            f"--ensemble-seeds {args.ensemble_seeds!r} must be a subset of --train-seeds "
            f"{args.train_seeds!r}"
        )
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
        report["systems"][env_id] = json_safe(run_system(args, env_id, out))
        report.update(
            threads=args.threads, device=args.device, torch=torch.__version__,
            code_version=code_version(),
        )  # fmt: skip
        write_json(results_path, report)
    print(tables(report))
    print(f"results: {results_path}")
    return report


if __name__ == "__main__":
    main(parse_args(Args, description=__doc__.splitlines()[0]))
