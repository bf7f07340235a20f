"""Reproduce TransDynaMo on Pendulum, Acrobot and HalfCheetah next to honest controls, then
control each real env by planning through the learned transformer.

Per system: collect random-action trajectories, split by trajectory; train the transformer
(on Pendulum also with smooth L1, Fig. 5), PETS's ensemble of 7 Gaussian MLPs on the same
data (mbrl-lib's training: on Pendulum and Acrobot its cartpole setting at the lr tuned on
held-out data, on HalfCheetah its own halfcheetah setting) and, on Acrobot, an ensemble of 5
transformers (each member trained as the transformer is); score them, the constant and the
zero-delta predictor open loop on held-out trajectories; redraw the paper's figures in
``<out>/<env>/figures``; then run MPC through the transformer on the real env against random
actions (MPPI; CEM over relaxed one-hot actions on Acrobot; on HalfCheetah after
plan-collect-refit rounds). Models are reused from ``<out>/<env>/models`` when nothing that
made them changed. Writes ``<out>/results.json``.

    python examples/reproduce_paper.py                          # default budget, 2 CPU cores
    python examples/reproduce_paper.py --envs Acrobot-v1        # one system (keeps the others)
    python examples/reproduce_paper.py --preset paper-scale --device cuda   # 100k trajectories each
    python examples/reproduce_paper.py --preset tiny            # smoke run

Each system's settings are the library's dataclasses, nested under its name (``pendulum``,
``acrobot``, ``halfcheetah``): ``--acrobot.model.*`` (WorldModelConfig), ``--acrobot.train.*``
(TrainConfig of the transformer; the deterministic ensemble trains on the same schedule with
``train.batch_size * model.context_length`` transitions per step), ``--acrobot.refit.*``
(TrainConfig of the refit rounds), ``--acrobot.pets.*`` (TrainConfig of PETS's ensemble),
``--acrobot.planner.*`` (CEMSettings on Acrobot, MPPISettings elsewhere), next to its budget (``--acrobot.num-trajectories``, ``--acrobot.seeds``, ...).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import tyro

from tdm_mbrl import plots
from tdm_mbrl.args import check_dims, parse_args
from tdm_mbrl.baselines import ConstantModel, MLPEnsemble, ProbabilisticEnsemble, ZeroDeltaModel
from tdm_mbrl.cache import train_key, train_or_load
from tdm_mbrl.controllers import RandomPolicy, make_planner, plan_collect_refit, run_closed_loop
from tdm_mbrl.controllers.optim import CEMSettings, MPPISettings
from tdm_mbrl.data import EpisodeStore
from tdm_mbrl.envs import ModelBasedEnv, collect, get_task
from tdm_mbrl.evaluate import (
    METRIC_KEYS,
    across_seeds,
    evaluate_models,
    median_trajectory,
    paired_difference,
)
from tdm_mbrl.normalizer import fit_normalizer
from tdm_mbrl.provenance import provenance
from tdm_mbrl.records import code_version, json_safe, read_result, write_json
from tdm_mbrl.seeds import parse_seeds, refit_round_seeds
from tdm_mbrl.train import TrainConfig
from tdm_mbrl.transformer_ensemble import TransformerEnsemble
from tdm_mbrl.world_model import TransformerWorldModel, WorldModelConfig

#: The paper's own statistic: the median per-trajectory MSE read off its histograms (Fig. 4b:
#: "about 50 % of the trajectories have loss values less than 5"; Fig. 7b: "less than 1.75").
#: For HalfCheetah it gives no number, only that the histogram does not start near zero.
PAPER_MEDIAN = {"Pendulum-v1": 5.0, "Acrobot-v1": 1.75, "HalfCheetah-v5": None}
#: The systems, by gym id, and the name of each one's settings (``--acrobot.seeds``, ...).
ENV_IDS = {"Pendulum-v1": "pendulum", "Acrobot-v1": "acrobot", "HalfCheetah-v5": "halfcheetah"}


@dataclass
class System:
    """One system's data budget, transformer, training and closed loop."""

    episode_steps: int
    """steps per random-action trajectory"""
    num_trajectories: int
    """random-action trajectories"""
    model: WorldModelConfig
    """the transformer (its dimensions are the env's)"""
    train: TrainConfig
    """the transformer's training (seed: each training seed; val_fraction: the validation split); the deterministic ensemble takes the same steps with train.batch_size * model.context_length transitions per step"""
    refit: TrainConfig
    """the refit rounds' fine-tuning of the first training seed's transformer (seed: that seed + 1)"""
    planner: MPPISettings | CEMSettings
    """the closed loop's planner (CEM over relaxed one-hot actions on Acrobot)"""
    real_context: int
    """real steps of history the planner conditions on"""
    seeds: str
    """closed-loop reset seeds"""
    height_weight: float = 0.0
    """Acrobot: tip-height shaping of the planning reward"""
    max_steps: int | None = None
    """closed-loop episode length (None: the env's limit)"""
    refit_rounds: int = 0
    """plan-collect-refit rounds before the closed-loop evaluation"""
    refit_episodes: int = 1
    """planner episodes per refit round"""
    loss_comparison: bool = False
    """also train with smooth L1 (the paper's Fig. 5)"""
    transformer_ensemble: int = 0
    """members of the transformer ensemble (0: none); each member trains with train, its full steps, on its own bootstrap resample; it trains on --transformer-ensemble-seeds"""
    pets: TrainConfig = field(default_factory=lambda: tuned_pets())
    """PETS's training (seed: each training seed), stopped early on validation"""


def tuned_pets(setting: str = "cartpole", **overrides: Any) -> TrainConfig:
    """mbrl-lib's PETS training ``setting`` with early stopping (patience 4 validations, every
    250 steps, at most 10k steps: 2.56M transitions at the cartpole setting's batch of 256).
    The cartpole setting runs at the lr (constant) that ``benchmarks/pets_tuning.py`` chose on
    the system's held-out data (data and training seed 1000): 2.5e-4 on Pendulum, the default
    here; a system tuned to another lr passes it (Acrobot)."""
    base = {"steps": 10_000, "val_every": 250, "patience": 4, "progress": False}
    lr = {"lr": 2.5e-4} if setting == "cartpole" else {}
    return TrainConfig.mbrl_lib_pets(setting, **base | lr | overrides)


def _dims(env_id: str) -> dict[str, int]:
    task = get_task(env_id)
    return {"obs_dim": task.obs_dim, "action_dim": task.action_dim}


# Per system: windows per step are 1024 transitions / context length; validation every 250 steps.
def pendulum() -> System:
    return System(
        episode_steps=200, num_trajectories=2000,
        model=WorldModelConfig(**_dims("Pendulum-v1"), context_length=32),
        train=TrainConfig(steps=4000, batch_size=32, val_every=250),
        refit=TrainConfig(steps=1000, batch_size=32, val_every=250, warmup_steps=50, lr=3e-4),
        planner=MPPISettings(horizon=20, num_samples=200, temperature=0.2, noise_sigma=2.0),
        real_context=8, seeds="0-9", loss_comparison=True,
    )  # fmt: skip


def acrobot() -> System:
    return System(
        episode_steps=500, num_trajectories=1000,
        model=WorldModelConfig(**_dims("Acrobot-v1"), context_length=32),
        train=TrainConfig(steps=4000, batch_size=32, val_every=250),
        refit=TrainConfig(steps=1000, batch_size=32, val_every=250, warmup_steps=50, lr=3e-4),
        planner=CEMSettings(horizon=25, num_samples=100, iterations=2, num_elites=10),
        real_context=1, seeds="0-9", height_weight=1.0, transformer_ensemble=5,
        # pets_tuning's choice on Acrobot's held-out data (pets_tuning/acrobot.json): mbrl-lib's
        # cartpole lr times 3; Pendulum's 2.5e-4 scored 13x its one-step error there.
        pets=tuned_pets(lr=2.25e-3),
    )  # fmt: skip


def halfcheetah() -> System:
    return System(
        episode_steps=200, num_trajectories=1000,
        model=WorldModelConfig(**_dims("HalfCheetah-v5"), context_length=16),
        train=TrainConfig(steps=4000, batch_size=64, val_every=250),
        refit=TrainConfig(steps=1000, batch_size=64, val_every=250, warmup_steps=50, lr=3e-4),
        planner=MPPISettings(horizon=10, num_samples=200, temperature=0.3, noise_sigma=0.3),
        real_context=1, seeds="0-2", max_steps=1000, refit_rounds=6,
        # mbrl-lib's own HalfCheetah setting (not tuned here). Its batch is 32 transitions, so
        # 10k steps are under 2 passes over the 190k training transitions, and the validation
        # loss still fell at the cap: 30k steps (about 5 passes), validated every 500.
        pets=tuned_pets("halfcheetah", steps=30_000, val_every=500),
    )  # fmt: skip


@dataclass
class Args:
    """TransDynaMo's open-loop comparison and closed-loop control on Pendulum, Acrobot and
    HalfCheetah."""

    envs: str = "Pendulum-v1,Acrobot-v1,HalfCheetah-v5"
    """comma-separated gym ids to run"""
    out_dir: str = "outputs/reproduce_paper"
    """data, checkpoints, figures and results.json go here"""
    results_dir: str | None = None
    """each (system, model, training seed) result is written to <results-dir>/<env>/<model>_seed<k>.json as soon as it is scored; a rerun with the same settings and data takes it from there instead of training and scoring again (None: <out-dir>/runs)"""
    closed_loop: bool = True
    """run the MPC experiments"""
    num_envs: int = 10
    """real envs per closed loop, planned in one batched pass"""
    train_seeds: str = "0-2"
    """training seeds (initial weights, windows, bootstrap draws) of every learned model, on the one dataset and split of --seed; tables give the mean and 95 % CI over them"""
    ensemble_seeds: str | None = None
    """training seeds of the ensembles (the MLP ones and the transformer ensemble), a subset of --train-seeds (None: all of them); an ensemble costs its members' training, so on a small machine it may get fewer seeds"""
    transformer_ensemble_seeds: str | None = None
    """training seeds of the transformer ensemble, a subset of the ensemble seeds (None: all of them); it costs its members' training, five transformers' on Acrobot"""
    closed_loop_seeds: str | None = None
    """training seeds whose transformer plans in the closed loop, a subset of --train-seeds (None: all of them); the table gives the mean over them and each one's paired difference against exact dynamics where the task has them"""
    ensemble_members: int = 5
    """members of the deterministic ensemble"""
    pets_members: int = 7
    """members of PETS's probabilistic ensemble (mbrl-lib's 7)"""
    mlp_hidden: int = 200
    """width of each ensemble member (PETS: 200)"""
    mlp_layers: int = 4
    """hidden layers of each ensemble member (PETS: 4)"""
    deterministic_ensemble: bool = False
    """also train the deterministic bootstrap ensemble of MSE-trained MLPs"""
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
    """seed of the data, its split and the evaluation's start points"""
    plots: bool = True
    """write the figures"""
    progress: bool = True
    """tqdm bars on stderr (training's: each system's --*.train.progress)"""
    quick: tyro.conf.Suppress[bool] = False
    """a smoke run (set by --preset tiny)"""
    pendulum: System = field(default_factory=pendulum)
    """Pendulum-v1"""
    acrobot: System = field(default_factory=acrobot)
    """Acrobot-v1"""
    halfcheetah: System = field(default_factory=halfcheetah)
    """HalfCheetah-v5"""

    def system(self, env_id: str) -> System:
        """The settings of the system ``env_id``."""
        return getattr(self, ENV_IDS[env_id])


def _presets(change: Callable[[System], System]) -> Args:
    """The default run with every system changed by ``change(system) -> System``."""
    base = Args()
    return dataclasses.replace(
        base, **{name: change(base.system(e)) for e, name in ENV_IDS.items()}
    )


def tiny() -> Args:
    """The smoke run: a few trajectories, steps and closed-loop steps on every system, and a
    transformer ensemble of 2 members on every system (so that the smoke run covers it)."""

    def shrink(s: System) -> System:
        planner = dataclasses.replace(
            s.planner, horizon=min(s.planner.horizon, 5), num_samples=16, iterations=1,
            **({"num_elites": 4} if isinstance(s.planner, CEMSettings) else {}),
        )  # fmt: skip
        return dataclasses.replace(
            s, num_trajectories=12, train=dataclasses.replace(s.train, steps=10, val_every=10),
            refit=dataclasses.replace(s.refit, steps=5, warmup_steps=5, val_every=10),
            planner=planner, seeds="0", max_steps=15, refit_rounds=min(s.refit_rounds, 1),
            transformer_ensemble=2,
            pets=dataclasses.replace(s.pets, steps=10, val_every=5, patience=1),
        )  # fmt: skip

    return dataclasses.replace(_presets(shrink), pets_members=2, quick=True)


def paper_scale() -> Args:
    """The paper's 100k trajectories per system and a longer schedule (for a GPU machine)."""
    return _presets(
        lambda s: dataclasses.replace(
            s, num_trajectories=100_000, train=dataclasses.replace(s.train, steps=50_000)
        )
    )


PRESETS = {"tiny": tiny, "paper-scale": paper_scale}


def planner_kind(settings: MPPISettings | CEMSettings) -> str:
    return "cem" if isinstance(settings, CEMSettings) else "mppi"


def configs(args: Args, env_id: str, train_seed: int) -> dict[str, Any]:
    """Every configuration system ``env_id`` trains and plans with, for one training seed."""
    s = args.system(env_id)
    train = dataclasses.replace(s.train, seed=train_seed)
    # Same steps and transitions per step: a Markov model sees each window step as one sample,
    # with the one-step loss only.
    flat = dataclasses.replace(train, batch_size=train.batch_size * s.model.context_length, kstep=0)
    return {
        "model": s.model,
        "train": train,
        "smooth_l1": dataclasses.replace(train, loss="smooth_l1"),
        "pets": dataclasses.replace(s.pets, seed=train_seed),
        "mlp": flat,
        "fine": dataclasses.replace(s.refit, seed=train_seed + 1),
        "planner": s.planner,
        "planner_kind": planner_kind(s.planner),
        "refit_seeds": refit_round_seeds(s.refit_rounds, s.refit_episodes),
        "ens": {"members": args.ensemble_members, "hidden": args.mlp_hidden,
                "layers": args.mlp_layers},
        "pets_ens": {"members": args.pets_members, "hidden": args.mlp_hidden,
                     "layers": args.mlp_layers},
    }  # fmt: skip


def run_system(args: Args, env_id: str, out: Path) -> dict[str, Any]:
    s, task = args.system(env_id), get_task(env_id)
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
    val, test = s.train.val_fraction, args.test_fraction
    train_view, val_view, test_view = store.split((1.0 - val - test, val, test), seed=args.seed)

    # 2-4. per training seed: the transformer(s) and the ensembles, trained or reused from
    # model_dir, then scored open loop on the held-out trajectories (same starts every seed)
    wm_cfg = check_dims(s.model, store.obs_dim, store.action_dim)
    dims = {"obs_dim": store.obs_dim, "action_dim": store.action_dim}
    test_td = test_view.episodes()
    train_seeds, ensemble_seeds, te_seeds = seed_sets(args)
    # One obs_var for every model's normalized error (the training split's, which is what each
    # model's fitted normalizer holds), so a model scored alone scores as it does with others.
    obs_var = fit_normalizer(train_view).obs_std.detach().float().cpu() ** 2
    eval_kw = evaluation(args, s) | {"obs_var": obs_var, "details": True}
    runs_dir = (Path(args.results_dir) if args.results_dir else out / "runs") / env_id
    dkey = data_key(args, env_id)
    plan_seeds = (
        train_seeds if args.closed_loop_seeds is None else parse_seeds(args.closed_loop_seeds)
    )
    per_seed: list[dict[str, Any]] = []
    loops: list[dict[str, Any]] = []  # per planning seed: its closed loop's summary
    first: dict[str, Any] = {}  # the first training seed's models, histories and results
    for i, train_seed in enumerate(train_seeds):
        c = configs(args, env_id, train_seed)
        names = ["transformer"]
        if s.loss_comparison and i == 0:  # Fig. 5, on the first training seed
            names.append("transformer_smooth_l1")
        if train_seed in ensemble_seeds:
            names.append("pets_ensemble")
            if args.deterministic_ensemble:
                names.append("mlp_ensemble")
            if s.transformer_ensemble and train_seed in te_seeds:
                names.append("transformer_ensemble")
        runs = {name: c[RUN_CONFIG[name]] for name in names}
        # Every run's model (its initial weights are part of its key) and its result's key.
        built: dict[str, tuple[Any, dict[str, Any], Any, torch.Tensor]] = {}
        for name, run_cfg in runs.items():
            torch.manual_seed(train_seed)
            model, extra = build_model(name, s, c, wm_cfg, dims, train_seed)
            key = run_key(dkey, model, run_cfg)
            # Each run trains from the RNG state right after its own build, as if built alone.
            built[name] = (model, extra, key, torch.get_rng_state())
        # The first seed's models draw the figures; each planning seed's transformer plans
        # (and its other models score the planner's episodes) unless its loop is on file.
        loop_path = runs_dir / f"closed_loop_seed{train_seed}.json"
        loop_key = json_safe(
            dkey | {"runs": {name: b[2] for name, b in built.items()},
                        "fine": train_key(c["fine"]), "closed_loop": closed_loop_settings(s),
                        "num_envs": args.num_envs}
        )  # fmt: skip
        plan_here = args.closed_loop and train_seed in plan_seeds
        loop_done = read_result(loop_path, loop_key) if plan_here else None
        need_models = (i == 0 and args.plots) or (plan_here and loop_done is None)
        models, histories, checkpoints, results = {}, {}, {}, {}
        for name, run_cfg in runs.items():
            # Each (system, model, seed) result is its own file, written when it is scored:
            # a run cut short resumes from the files, and they can be committed as they land.
            run_path = runs_dir / f"{name}_seed{train_seed}.json"
            model, extra, key, rng = built[name]
            torch.set_rng_state(rng)
            done = read_result(run_path, key)
            if done is not None and not need_models:
                print(f"{name} (training seed {train_seed}): from {run_path}", flush=True)
                results[name], checkpoints[name] = done["result"], done["checkpoint"]
                seconds[f"train_{name}_s{train_seed}"] = done["train_seconds"]
                continue
            t0 = time.perf_counter()
            model, info = train_or_load(
                model.to(args.device), train_view, run_cfg, model_dir, val_data=val_view, **extra
            )
            train_s = 0.0 if info["reused"] else time.perf_counter() - t0
            seconds[f"train_{name}_s{train_seed}"] = train_s
            verb = "reused" if info["reused"] else "trained"
            print(f"{name} (training seed {train_seed}): {verb} {info['path']}", flush=True)
            models[name], history = model.eval(), info["history"]
            checkpoints[name] = {"path": info["path"], "reused": info["reused"]}
            # A vectorized ensemble trains as one model with one history (an ensemble cached
            # before that kept one per member: the first member's stands for it). The
            # transformer ensemble's history holds its members' mean curves.
            histories[name] = history[0] if isinstance(history, list) and history else history
            if done is not None:
                results[name] = done["result"]
                continue
            t0 = time.perf_counter()
            results[name] = evaluate_models({name: model}, test_td, **eval_kw)[name]
            results[name]["params"] = model.num_params()
            seconds[f"evaluate_{name}_s{train_seed}"] = time.perf_counter() - t0
            run_path.parent.mkdir(parents=True, exist_ok=True)
            write_json(
                run_path,
                {"key": key, "result": on_file(results[name]), "checkpoint": checkpoints[name],
                 "train_seconds": train_s,
                 "provenance": provenance({"key": key}, device=args.device, quick=args.quick)},
            )  # fmt: skip
        controls = {
            "constant": ConstantModel.fit(train_view).to(args.device),
            "zero_delta": ZeroDeltaModel(store.obs_dim, store.action_dim),
        }
        # The controls are cheap to score: every seed scores them again.
        for name, r in evaluate_models(controls, test_td, **eval_kw).items():
            results[name] = r | {"params": controls[name].num_params()}
        models |= controls
        if loop_done is not None:
            print(f"closed loop (training seed {train_seed}): from {loop_path}", flush=True)
            loops.append(loop_done["result"])
        elif plan_here:
            t0 = time.perf_counter()
            others = {
                k: v for k, v in models.items() if k not in ("transformer", "transformer_smooth_l1")
            }
            # Refit rounds fine-tune a copy: the figures show the model trained on random data.
            planner_model = (
                copy.deepcopy(models["transformer"]) if s.refit_rounds else models["transformer"]
            )
            loop = closed_loop_seed(
                args, s, task, planner_model, c["fine"], train_view, val_view, others, test_td
            )
            loop["train_seed"] = train_seed
            seconds[f"closed_loop_s{train_seed}"] = time.perf_counter() - t0
            loops.append(loop)
            write_json(
                loop_path,
                {"key": loop_key, "result": loop,
                 "provenance": provenance({"key": loop_key}, device=args.device, quick=args.quick)},
            )  # fmt: skip
        per_seed.append(
            {
                "train_seed": train_seed,
                "models": {
                    name: {k: r[k] for k in METRIC_KEYS} | {"params": r["params"]}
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
        "num_trajectories": s.num_trajectories,
        "episode_steps": s.episode_steps,
        "train_steps": s.train.steps,
        "train_seeds": train_seeds,
        "ensemble_seeds": ensemble_seeds,
        "transformer_ensemble_seeds": te_seeds if s.transformer_ensemble else [],
        "models": flat_across_seeds(per_seed),
        "per_seed": per_seed,
        "settings": {
            "data_seed": args.seed,
            "split": [1.0 - val - test, val, test],
            "world_model": dataclasses.asdict(wm_cfg),
            "train": dataclasses.asdict(s.train) | {"seed": "the training seed"},
            "precision": "bf16 autocast" if s.train.bf16 else "fp32",
            "ensembles": c["ens"] | {"batch_size": c["mlp"].batch_size},
            "pets": c["pets_ens"]
            | {"train": dataclasses.asdict(s.pets) | {"seed": "the training seed"}},
            "transformer_ensemble": s.transformer_ensemble,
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
        reference = reference_loops(args, s, task, runs_dir, dkey)
        seconds["closed_loop_reference"] = time.perf_counter() - t0
        report["closed_loop"] = summarize_loops(s, task, loops, reference)
        if args.plots:
            figures += closed_loop_figures(env_id, task, loops, reference, fig_dir)
    report["seconds"] = seconds
    report["figures"] = [str(p) for p in figures]
    report["provenance"] = provenance(
        {"args": args, "system": s}, device=args.device, quick=args.quick
    )  # per system: the systems of one results.json may come from different runs
    return report


def seed_sets(args: Args) -> tuple[list[int], list[int], list[int]]:
    """The training seeds, the ensembles' seeds (default: all training seeds) and the
    transformer ensemble's (default: all ensemble seeds)."""
    train = parse_seeds(args.train_seeds)
    ensembles = train if args.ensemble_seeds is None else parse_seeds(args.ensemble_seeds)
    te = args.transformer_ensemble_seeds
    return train, ensembles, ensembles if te is None else parse_seeds(te)


#: Each run's train config: its key in :func:`configs` (every member of the transformer
#: ensemble on the transformer's own schedule).
RUN_CONFIG = {"transformer": "train", "transformer_smooth_l1": "smooth_l1",
              "pets_ensemble": "pets", "mlp_ensemble": "mlp", "transformer_ensemble": "train"}  # fmt: skip


def evaluation(args: Args, s: System) -> dict[str, Any]:
    """The open-loop evaluation's settings (:func:`~tdm_mbrl.evaluate.evaluate_models`)."""
    return {"num_starts": args.num_starts, "valid_horizon_steps": min(100, s.episode_steps),
            "seed": args.seed}  # fmt: skip


def data_key(args: Args, env_id: str) -> dict[str, Any]:
    """What every result of system ``env_id`` shares in its key: the data, its split and the
    evaluation."""
    s = args.system(env_id)
    val, test = s.train.val_fraction, args.test_fraction
    return {
        "env": env_id, "data_seed": args.seed, "num_trajectories": s.num_trajectories,
        "episode_steps": s.episode_steps, "split": [1.0 - val - test, val, test],
        "evaluation": evaluation(args, s),
    }  # fmt: skip


def run_key(dkey: dict[str, Any], model: Any, train: TrainConfig) -> dict[str, Any]:
    """The key of one (system, model, training seed) result file: the data key, the model's
    config and its training (the training seed included)."""
    return json_safe(dkey | {"model": model.config_dict(), "train": train_key(train)})


def reference_key(args: Args, s: System, dkey: dict[str, Any]) -> dict[str, Any]:
    """The key of a system's closed-loop references (exact dynamics, random actions)."""
    return json_safe(dkey | {"closed_loop": closed_loop_settings(s), "num_envs": args.num_envs})


def build_model(
    name: str,
    s: System,
    c: dict[str, Any],
    wm_cfg: WorldModelConfig,
    dims: dict[str, int],
    train_seed: int,
) -> tuple[Any, dict[str, Any]]:
    """The untrained model of run ``name`` (from the global RNG, which the caller seeds) and
    the ``train_or_load`` arguments that train it."""
    if name == "pets_ensemble":
        return ProbabilisticEnsemble(**c["pets_ens"], **dims), {
            "fit": ProbabilisticEnsemble.fit,
            "method": "pets_ensemble",
        }
    if name == "mlp_ensemble":
        return MLPEnsemble(**c["ens"], **dims), {
            "fit": MLPEnsemble.fit,
            "method": "bootstrap_ensemble",
        }
    if name == "transformer_ensemble":  # members from tdm_mbrl.seeds.member_seed(train_seed)
        return TransformerEnsemble(wm_cfg, members=s.transformer_ensemble, seed=train_seed), {
            "fit": TransformerEnsemble.fit,
            "method": "transformer_ensemble",
        }
    return TransformerWorldModel(wm_cfg), {}  # fmt: skip


def on_file(result: dict[str, Any]) -> dict[str, Any]:
    """A model's scores as its result file keeps them: everything the tables and figures read,
    without the rollouts themselves (``paper``'s ``pred``, ``true`` and ``mask``: megabytes
    per model, which the figures redraw from the models)."""
    paper = {k: v for k, v in result["paper"].items() if k not in ("pred", "true", "mask")}
    return result | {"paper": paper}


def flat_across_seeds(per_seed: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per model: :func:`~tdm_mbrl.evaluate.across_seeds` flattened into the table's keys:
    each metric's mean over the seeds that ran it, ``"<metric>_ci95"`` (None for one seed),
    ``"<metric>_per_seed"``, the seed count and the parameter count."""
    stats = across_seeds(per_seed, METRIC_KEYS)
    out: dict[str, dict[str, Any]] = {}
    for name, metrics in stats.items():
        ran = [r["models"][name] for r in per_seed if name in r["models"]]
        out[name] = {"seeds": len(ran), "params": ran[0]["params"]}
        for key, st in metrics.items():
            out[name] |= {
                key: st["mean"],
                f"{key}_ci95": st["ci95"],
                f"{key}_per_seed": st["values"],
            }
    return out


def closed_loop_settings(s: System) -> dict[str, Any]:
    """What a system's closed loop runs, flat: the planner by name and its settings, the
    real context, the reset seeds, the episode length, the shaping and the refit rounds."""
    settings = {"planner": planner_kind(s.planner), **dataclasses.asdict(s.planner)}
    return settings | {k: getattr(s, k) for k in ("real_context", "seeds", "max_steps",
                                                  "height_weight", "refit_rounds",
                                                  "refit_episodes")}  # fmt: skip


def _plan_task(s: System, task: Any) -> Any:
    # Acrobot: the planner sees a shaped reward; the real env scores the episode.
    return dataclasses.replace(task, height_weight=s.height_weight) if s.height_weight else task


def closed_loop_seed(args, s, task, model, fine, train_view, val_view, others, test_td):
    """6. MPC through one training seed's transformer on the real env from the reset seeds
    ``s.seeds``, after ``s.refit_rounds`` plan-collect-refit rounds (which fine-tune ``model``
    in place with the train config ``fine``: pass a copy to keep it); then every model's open-loop error on the
    planner's own closed-loop episodes ("on_policy"), next to that on the random-action test
    set. Returns the summary, with the episodes' progress traces (:func:`traces`)."""
    env_id = task.env_id
    env = ModelBasedEnv(model, _plan_task(s, task), device=args.device, real_context=s.real_context)
    policy = make_planner(s.planner, env)
    rounds, seconds, t0 = [], {}, time.perf_counter()
    scored = {"transformer": model} | others
    if s.refit_rounds:
        # Kept as trained on random data, to score next to the refit model.
        scored = {"transformer (random data only)": copy.deepcopy(model).eval()} | others
        seeds = refit_round_seeds(s.refit_rounds, s.refit_episodes)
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
        "learned": learned.summary() | {"planner": policy.settings(), "progress": traces(learned)},
        "on_policy": on_policy_scores | {"valid_horizon_steps": horizon},
        "refit_rounds": rounds,
        "seconds": seconds,
    }
    return out


def traces(result: Any) -> list[list[float]]:
    """A closed loop's per-episode progress traces as a result file keeps them (4 decimals:
    they only redraw the episodes figure)."""
    return [np.round(t, 4).tolist() for t in result.progress()]


def reference_loops(args, s, task, runs_dir, dkey) -> dict[str, Any]:
    """The references every planning seed is compared with, on the same reset seeds: the same
    planner through the task's exact dynamics where it has them, and random actions, each with
    its progress traces. Written to ``closed_loop_reference.json`` and resumed from it."""
    path = runs_dir / "closed_loop_reference.json"
    key = reference_key(args, s, dkey)
    done = read_result(path, key)
    if done is not None:
        print(f"closed loop references: from {path}", flush=True)
        return done["result"]
    controllers: dict[str, Any] = {"random": RandomPolicy(task, seed=args.seed)}
    exact = task.exact_dynamics()
    if exact is not None:
        env = ModelBasedEnv(exact, _plan_task(s, task), device=args.device)
        controllers = {"exact MPC": make_planner(s.planner, env)} | controllers
    out: dict[str, Any] = {"exact": None}
    for name, controller in controllers.items():
        res = run_closed_loop(
            task.env_id, controller, s.seeds, s.max_steps, progress=args.progress and name != "random",
            num_envs=args.num_envs,
        )  # fmt: skip
        out["exact" if name == "exact MPC" else name] = res.summary() | {"progress": traces(res)}
    write_json(
        path,
        {"key": key, "result": out,
         "provenance": provenance({"key": key}, device=args.device, quick=args.quick)},
    )  # fmt: skip
    return out


def summarize_loops(s, task, loops, reference) -> dict[str, Any]:
    """The closed-loop section: each planning seed's loop, the references, the mean return
    and success rate over the planning seeds with their 95 % CI, and learned − exact return
    paired by reset seed: per planning seed, and for the mean over planning seeds."""
    # The progress traces stay in the loop files, which the episodes figure reads.
    bare = lambda r: r and {k: v for k, v in r.items() if k != "progress"}  # noqa: E731
    out: dict[str, Any] = {
        "settings": closed_loop_settings(s)
        | {"refit": dataclasses.asdict(s.refit) | {"seed": "the training seed + 1"}},
        "success": task.success_rule,
        "train_seeds": [r["train_seed"] for r in loops],
        "per_seed": [r | {"learned": bare(r["learned"])} for r in loops],
        **{name: bare(r) for name, r in reference.items()},
    }
    if not loops:
        return out
    rows = [
        {
            "models": {
                "learned": {k: r["learned"][k] for k in ("mean", "success_rate", "ms_per_env_step")}
            }
        }
        for r in loops
    ]
    out["across_seeds"] = across_seeds(rows)["learned"]
    exact = reference.get("exact")
    if exact is not None and len(exact["returns"]) > 1:
        # Returns are negative on Pendulum: exact / learned >= 0.98 is "within 2 % of exact".
        seed_mean = np.mean([r["learned"]["returns"] for r in loops], axis=0)
        out["paired_learned_minus_exact"] = {
            "per_seed": {
                str(r["train_seed"]): paired_difference(r["learned"]["returns"], exact["returns"])
                for r in loops
            },
            "seed_mean": paired_difference(seed_mean, exact["returns"]),
            "exact_over_learned": exact["mean"] / float(seed_mean.mean()),
        }
    return out


def closed_loop_figures(env_id, task, loops, reference, fig_dir) -> list[Path]:
    """Every episode's return per controller, the first planning seed's refit rounds, and every
    episode's progress from the traces on file (a loop written before they were kept has
    none: it is left out of that figure)."""
    returns = {f"learned, seed {r['train_seed']}": r["learned"]["returns"] for r in loops}
    progress = {f"learned, seed {r['train_seed']}": r["learned"].get("progress") for r in loops}
    for name, label in (("exact", "exact MPC"), ("random", "random")):
        if reference.get(name) is not None:
            returns[label] = reference[name]["returns"]
            progress[label] = reference[name].get("progress")
    title = f"{env_id}: closed-loop return on the real env"
    figures = [plots.plot_returns(returns, fig_dir / "closed_loop_returns.png", title)]
    if loops and loops[0]["refit_rounds"]:
        per_round = {f"round {r['round']}": r["returns"] for r in loops[0]["refit_rounds"]}
        per_round["evaluation"] = loops[0]["learned"]["returns"]
        title = f"{env_id}: return before each refit, then of the evaluation episodes (seed {loops[0]['train_seed']})"
        figures.append(plots.plot_returns(per_round, fig_dir / "refit_rounds.png", title))
    progress = {name: p for name, p in progress.items() if p}
    if any(name.startswith("learned") for name in progress):
        path = fig_dir / "closed_loop_episodes.png"
        figures.append(plots.plot_progress(task, progress, path))
    return figures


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
    rate = lambda x: "–" if x is None else f"{x:.2f}"  # noqa: E731
    paired_lines = []
    for env_id, r in report["systems"].items():
        cl = r.get("closed_loop") or {}
        controllers = [(f"learned (training seed {p['train_seed']})", p["learned"])
                       for p in cl.get("per_seed", [])]  # fmt: skip
        if "per_seed" not in cl and cl.get("learned"):  # one seed's loop, before per-seed loops
            controllers.append(("learned", cl["learned"]))
        controllers += [(name, cl[name]) for name in ("exact", "random") if cl.get(name)]
        for name, c in controllers:
            cells = f"{c['mean']:.1f}", rate(c["success_rate"]), fmt(c["ms_per_step"])
            lines.append(row(env_id, name, *cells, len(c["returns"])))
        for seed, p in (cl.get("paired_learned_minus_exact") or {}).get("per_seed", {}).items():
            paired_lines.append(f"{env_id}: learned (training seed {seed}) - exact, paired by "
                                f"reset seed: {p['mean']:+.1f} (95 % CI {p['low']:+.1f} to "
                                f"{p['high']:+.1f})")  # fmt: skip
    lines += ["", *paired_lines] if paired_lines else []
    # On-policy: the same metric on the planner's closed-loop episodes, then on random data
    # (the first planning seed's).
    head = ("system", "model", "MSE@1 planner / random", "MSE@10 planner / random",
            "MSE@30 planner / random", "valid horizon planner / random")  # fmt: skip
    lines += ["", row(*head), row(*["---"] * 6)]
    for env_id, r in report["systems"].items():
        loops = (r.get("closed_loop") or {}).get("per_seed") or [{}]
        scores = loops[0].get("on_policy")
        for name in scores["planner_episodes"] if scores else ():
            on, off = scores["planner_episodes"][name], scores["random_test"][name]
            keys = ("mse_1", "mse_10", "mse_30", "valid_horizon")
            lines.append(row(env_id, name, *[f"{fmt(on[k])} / {fmt(off[k])}" for k in keys]))
    return "\n".join(lines)


def main(args: Args) -> dict[str, Any]:
    env_ids = [e.strip() for e in args.envs.split(",") if e.strip()]
    for env_id in env_ids or [args.envs]:
        if env_id not in ENV_IDS:
            raise ValueError(f"--envs: unknown env id {env_id!r}; known: {', '.join(ENV_IDS)}")
    train_seeds, ensemble_seeds, te_seeds = seed_sets(args)
    if not set(ensemble_seeds) <= set(train_seeds):
        raise ValueError(
            f"--ensemble-seeds {args.ensemble_seeds!r} must be a subset of --train-seeds "
            f"{args.train_seeds!r}"
        )
    if not set(te_seeds) <= set(ensemble_seeds):
        raise ValueError(
            f"--transformer-ensemble-seeds {args.transformer_ensemble_seeds!r} must be a "
            f"subset of the ensemble seeds {sorted(ensemble_seeds)}"
        )
    for env_id in env_ids:  # before anything trains: a transformer ensemble's limits
        s = args.system(env_id)
        if s.transformer_ensemble and s.train.kstep:
            raise ValueError(
                f"--{ENV_IDS[env_id]}.transformer-ensemble {s.transformer_ensemble} trains on "
                f"one-step losses: it cannot take --{ENV_IDS[env_id]}.train.kstep "
                f"{s.train.kstep} (set one of them to 0)"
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
        before = report["systems"].get(env_id) or {}
        system = json_safe(run_system(args, env_id, out))
        if not args.closed_loop and before.get("closed_loop"):
            # The open loop alone was rerun: the system keeps its earlier closed loop, named
            # as such with the code version that ran it, and that loop's figures.
            version = (before.get("provenance") or {}).get("code_version") or before.get(
                "code_version", report.get("code_version")
            )
            system["closed_loop"] = before["closed_loop"] | {
                "carried_over_from": before["closed_loop"].get("carried_over_from", version)
            }
            loop_figures = ("closed_loop_", "refit_rounds")
            system["figures"] += [f for f in before.get("figures", [])
                                  if Path(f).name.startswith(loop_figures)]  # fmt: skip
        report["systems"][env_id] = system
        report.update(
            threads=args.threads, device=args.device, torch=torch.__version__,
            code_version=code_version(),
        )  # fmt: skip
        write_json(results_path, report)
    print(tables(report))
    print(f"results: {results_path}")
    return report


if __name__ == "__main__":
    main(parse_args(Args, presets=PRESETS))
