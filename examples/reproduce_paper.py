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

Each system's settings are the library's dataclasses nested under its name (``pendulum``,
``acrobot``, ``halfcheetah``): ``--acrobot.model.*`` (WorldModelConfig), ``--acrobot.train.*``,
``--acrobot.refit.*`` and ``--acrobot.pets.*`` (TrainConfig of the transformer, the refit
rounds and PETS), ``--acrobot.planner.*`` (CEMSettings on Acrobot, MPPISettings elsewhere), and
its budget (``--acrobot.num-trajectories``, ``--acrobot.seeds``, ...): see ``--help``.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import tyro

from tdm_mbrl.args import check_dims, parse_args
from tdm_mbrl.baselines import ConstantModel, ZeroDeltaModel
from tdm_mbrl.controllers.systems import (
    RUN_CONFIG,
    System,
    build_model,
    closed_loop_figures,
    open_loop_figures,
    plan_and_score,
    reference_loops,
)
from tdm_mbrl.envs import collect, get_task
from tdm_mbrl.evaluate import METRIC_KEYS
from tdm_mbrl.normalizer import fit_normalizer
from tdm_mbrl.provenance import provenance
from tdm_mbrl.records import code_version, json_safe, markdown, read_result, write_record
from tdm_mbrl.runs import (
    ModelRun,
    closed_loop_key,
    data_key,
    keep_closed_loop,
    loops_across_seeds,
    models_across_seeds,
    report_blocks,
    reuse_or_run,
    run_key,
    run_version,
    train_and_score,
)
from tdm_mbrl.seeds import parse_seeds

#: The paper's own statistic: the median per-trajectory MSE read off its histograms (Fig. 4b:
#: "about 50 % of the trajectories have loss values less than 5"; Fig. 7b: "less than 1.75").
#: For HalfCheetah it gives no number, only that the histogram does not start near zero.
PAPER_MEDIAN = {"Pendulum-v1": 5.0, "Acrobot-v1": 1.75, "HalfCheetah-v5": None}
#: The systems, by gym id, and the name of each one's settings (``--acrobot.seeds``, ...).
ENV_IDS = {"Pendulum-v1": "pendulum", "Acrobot-v1": "acrobot", "HalfCheetah-v5": "halfcheetah"}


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
    pendulum: System = field(default_factory=System.pendulum)
    """Pendulum-v1"""
    acrobot: System = field(default_factory=System.acrobot)
    """Acrobot-v1"""
    halfcheetah: System = field(default_factory=System.halfcheetah)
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
    """The smoke run: every system's :meth:`System.tiny`, with PETS ensembles of 2 members and
    32 start points (each re-encodes once the window slides: 512 made it minutes long)."""
    return dataclasses.replace(_presets(System.tiny), pets_members=2, num_starts=32, quick=True)


def paper_scale() -> Args:
    """The paper's 100k trajectories per system and a longer schedule (for a GPU machine)."""
    return _presets(System.paper_scale)


PRESETS = {"tiny": tiny, "paper-scale": paper_scale}


def seed_sets(args: Args) -> tuple[list[int], list[int], list[int]]:
    """The training seeds, the ensembles' seeds (default: all training seeds) and the
    transformer ensemble's (default: all ensemble seeds)."""
    train = parse_seeds(args.train_seeds)
    ensembles = train if args.ensemble_seeds is None else parse_seeds(args.ensemble_seeds)
    te = args.transformer_ensemble_seeds
    te_seeds = ensembles if te is None else parse_seeds(te)
    if not set(ensembles) <= set(train):
        raise ValueError(f"--ensemble-seeds {args.ensemble_seeds!r} must be a subset of "
                         f"--train-seeds {args.train_seeds!r}")  # fmt: skip
    if not set(te_seeds) <= set(ensembles):
        raise ValueError(f"--transformer-ensemble-seeds {te!r} must be a subset of the "
                         f"ensemble seeds {sorted(ensembles)}")  # fmt: skip
    return train, ensembles, te_seeds


def configs(args: Args, env_id: str, train_seed: int) -> dict[str, Any]:
    """Every configuration system ``env_id`` trains and plans with, for one training seed."""
    ens = {"members": args.ensemble_members, "hidden": args.mlp_hidden, "layers": args.mlp_layers}
    return args.system(env_id).configs(train_seed, ens, ens | {"members": args.pets_members})


def split(args: Args, s: System) -> list[float]:
    """The train, validation and test fractions of the system's trajectories."""
    return [1.0 - s.train.val_fraction - args.test_fraction, s.train.val_fraction,
            args.test_fraction]  # fmt: skip


def evaluation(args: Args, s: System) -> dict[str, Any]:
    """The open-loop evaluation's settings (:func:`~tdm_mbrl.evaluate.evaluate_models`)."""
    return {"num_starts": args.num_starts, "valid_horizon_steps": min(100, s.episode_steps),
            "seed": args.seed}  # fmt: skip


def system_key(args: Args, env_id: str) -> dict[str, Any]:
    """What every result file of system ``env_id`` shares in its key."""
    s = args.system(env_id)
    return data_key(env_id, args.seed, s.num_trajectories, s.episode_steps, split(args, s),
                    evaluation(args, s))  # fmt: skip


def build_runs(args: Args, env_id: str, i: int, train_seed: int, runs_dir: Path) -> list[ModelRun]:
    """The ``i``-th training seed's runs, each model built from ``train_seed`` and training
    from the RNG state right after its own build, as if built alone."""
    s, c, dkey = args.system(env_id), configs(args, env_id, train_seed), system_key(args, env_id)
    dims = {"obs_dim": s.model.obs_dim, "action_dim": s.model.action_dim}
    runs = []
    _, ensemble_seeds, te_seeds = seed_sets(args)
    ensembles, te = train_seed in ensemble_seeds, train_seed in te_seeds  # nested sets
    for name in s.run_names(i == 0, ensembles, te, args.deterministic_ensemble):
        torch.manual_seed(train_seed)
        model, fit = build_model(name, s, c, s.model, dims, train_seed)
        train, path = c[RUN_CONFIG[name]], runs_dir / f"{name}_seed{train_seed}.json"
        runs.append(ModelRun(name, model, train, run_key(dkey, model, train), path, fit,
                             torch.get_rng_state()))  # fmt: skip
    return runs


def closed_loop(args, env_id, train_seed, models, data) -> dict[str, Any]:
    """6. MPC through the seed's transformer on the real env, every other model scoring the
    planner's episodes (:func:`~tdm_mbrl.controllers.systems.plan_and_score`)."""
    s = args.system(env_id)
    others = {k: v for k, v in models.items() if k not in ("transformer", "transformer_smooth_l1")}
    # Refit rounds fine-tune a copy: the figures show the model trained on random data.
    model = copy.deepcopy(models["transformer"]) if s.refit_rounds else models["transformer"]
    fine = configs(args, env_id, train_seed)["fine"]
    loop = plan_and_score(
        s, get_task(env_id), model, fine, (data["train"], data["val"], data["test_td"]), others,
        args.num_starts, seed=args.seed, device=args.device, num_envs=args.num_envs,
        progress=args.progress,
    )  # fmt: skip
    return loop | {"train_seed": train_seed}


def load_data(args: Args, env_id: str, out: Path, seconds: dict[str, float]) -> dict[str, Any]:
    """1. Random-action trajectories (resumed from disk), split by trajectory, with where the
    system's models and result files go and the open-loop evaluation's arguments."""
    s, t0 = args.system(env_id), time.perf_counter()
    path = out / "data" / f"{env_id}_random_n{s.num_trajectories}_T{s.episode_steps}_s{args.seed}"
    store = collect(
        env_id, s.num_trajectories, horizon=s.episode_steps, policy="random", seed=args.seed,
        path=path, num_workers=args.collect_workers, progress=args.progress,
    )  # fmt: skip
    seconds["collect"] = time.perf_counter() - t0
    check_dims(s.model, store.obs_dim, store.action_dim)
    train, val, test = store.split(tuple(split(args, s)), seed=args.seed)
    # One obs_var for every model's normalized error (the training split's, which is what each
    # model's fitted normalizer holds), so a model scored alone scores as it does with others.
    obs_var = fit_normalizer(train).obs_std.detach().float().cpu() ** 2
    return {
        "store": store, "train": train, "val": val, "test_td": test.episodes(),
        "num_test": test.num_episodes, "model_dir": out / env_id / "models",
        "runs_dir": runs_dir(args, out) / env_id,
        "eval_kw": evaluation(args, s) | {"obs_var": obs_var, "details": True},
    }  # fmt: skip


def runs_dir(args: Args, out: Path) -> Path:
    return Path(args.results_dir) if args.results_dir else out / "runs"


def run_system(args: Args, env_id: str, out: Path) -> dict[str, Any]:
    """One system's entry of results.json: its data, each training seed's models (from their
    result files where they are on file) and closed loop, the figures and the references."""
    s, task, seconds, fig_dir = args.system(env_id), get_task(env_id), {}, out / env_id / "figures"
    data = load_data(args, env_id, out, seconds)
    train_seeds, ensemble_seeds, te_seeds = seed_sets(args)
    plan_seeds = (
        train_seeds if args.closed_loop_seeds is None else parse_seeds(args.closed_loop_seeds)
    )
    per_seed, loops, first = [], [], {}
    for i, train_seed in enumerate(train_seeds):
        runs = build_runs(args, env_id, i, train_seed, data["runs_dir"])
        # Each planning seed's transformer plans (and its other models score the planner's
        # episodes) unless its loop is on file; the first seed's models draw the figures.
        loop_path = data["runs_dir"] / f"closed_loop_seed{train_seed}.json"
        fine = configs(args, env_id, train_seed)["fine"]
        loop_key = closed_loop_key(system_key(args, env_id), s.closed_loop_settings(),
                                   args.num_envs, runs, fine)  # fmt: skip
        plan_here = args.closed_loop and train_seed in plan_seeds
        loop_done = read_result(loop_path, loop_key) is not None if plan_here else False
        need_models = (i == 0 and args.plots) or (plan_here and not loop_done)
        # 2-4. the seed's models, trained or reused, scored open loop on the held-out
        # trajectories (the same starts every seed) beside the controls
        controls = {
            "constant": ConstantModel.fit(data["train"]).to(args.device),
            "zero_delta": ZeroDeltaModel(data["store"].obs_dim, data["store"].action_dim),
        }
        seed = train_and_score(
            runs, data["train"], data["val"], data["test_td"], data["eval_kw"], data["model_dir"],
            train_seed, need_models=need_models, seconds=seconds, device=args.device,
            quick=args.quick, controls=controls,
        )  # fmt: skip
        if plan_here:
            t0 = time.perf_counter()
            run = functools.partial(closed_loop, args, env_id, train_seed, seed["models"], data)
            label = f"closed loop (training seed {train_seed})"
            loops.append(reuse_or_run(loop_path, loop_key, run, label, args.device, args.quick))
            if not loop_done:
                seconds[f"closed_loop_s{train_seed}"] = time.perf_counter() - t0
        per_seed.append({
            "train_seed": train_seed,
            # each model's from its result file; the controls are fitted by this run
            "code_versions": {r.name: run_version(r.path) for r in runs}
            | dict.fromkeys(controls, code_version()),
            "models": {name: {k: r[k] for k in METRIC_KEYS} | {"params": r["params"]}
                       for name, r in seed["results"].items()},
            "checkpoints": seed["checkpoints"],
        })  # fmt: skip
        if i == 0:
            first = seed | {"names": [r.name for r in runs]}
    c = configs(args, env_id, train_seeds[-1])
    report: dict[str, Any] = {
        "paper_reported_median": PAPER_MEDIAN[env_id], "num_test_trajectories": data["num_test"],
        "num_trajectories": s.num_trajectories, "episode_steps": s.episode_steps,
        "train_steps": s.train.steps, "train_seeds": train_seeds, "ensemble_seeds": ensemble_seeds,
        "transformer_ensemble_seeds": te_seeds if s.transformer_ensemble else [],
        "models": models_across_seeds(per_seed), "per_seed": per_seed,
        "settings": {
            "data_seed": args.seed, "split": split(args, s),
            "world_model": dataclasses.asdict(s.model),
            "train": dataclasses.asdict(s.train) | {"seed": "the training seed"},
            "precision": "bf16 autocast" if s.train.bf16 else "fp32",
            "ensembles": c["ens"] | {"batch_size": c["mlp"].batch_size},
            "pets": c["pets_ens"] | {"train": dataclasses.asdict(s.pets) | {"seed": "the training seed"}},
            "transformer_ensemble": s.transformer_ensemble, "num_starts": args.num_starts,
        },
    }  # fmt: skip
    figures = open_loop_figures(task, first, data["test_td"], fig_dir) if args.plots else []
    if args.closed_loop:
        t0 = time.perf_counter()
        reference = reuse_or_run(
            data["runs_dir"] / "closed_loop_reference.json",
            closed_loop_key(system_key(args, env_id), s.closed_loop_settings(), args.num_envs),
            lambda: reference_loops(s, task, seed=args.seed, device=args.device,
                                    num_envs=args.num_envs, progress=args.progress),
            "closed loop references", device=args.device, quick=args.quick,
        )  # fmt: skip
        seconds["closed_loop_reference"] = time.perf_counter() - t0
        settings = s.closed_loop_settings() | {
            "refit": dataclasses.asdict(s.refit) | {"seed": "the training seed + 1"}
        }
        report["closed_loop"] = {"settings": settings, "success": task.success_rule,
                                 **loops_across_seeds(loops, reference)}  # fmt: skip
        if args.plots:
            figures += closed_loop_figures(task, loops, reference, fig_dir)
    report["seconds"] = seconds
    report["figures"] = [str(p) for p in figures]
    report["provenance"] = provenance(
        {"args": args, "system": s}, device=args.device, quick=args.quick
    )  # per system: the systems of one results.json may come from different runs
    return report


def main(args: Args) -> dict[str, Any]:
    env_ids = [e.strip() for e in args.envs.split(",") if e.strip()]
    for env_id in env_ids or [args.envs]:
        if env_id not in ENV_IDS:
            raise ValueError(f"--envs: unknown env id {env_id!r}; known: {', '.join(ENV_IDS)}")
    seed_sets(args)  # checks that the seed sets nest
    for env_id in env_ids:  # before anything trains
        args.system(env_id).check(ENV_IDS[env_id])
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
        if not args.closed_loop:  # the open loop alone was rerun
            version = (report.get("provenance") or report).get("code_version")
            system = keep_closed_loop(system, before, version)
        report["systems"][env_id] = system
        # The record: its own provenance and blocks, and the result files it was merged from.
        parts = [os.path.relpath(p, out) for env in report["systems"]
                 for p in sorted((runs_dir(args, out) / env).glob("*.json"))]  # fmt: skip
        old = ("provenance", "tables", "parts", "threads", "device", "torch", "code_version")
        result = {k: v for k, v in report.items() if k not in old}  # the provenance has these
        prov = provenance({"args": args}, device=args.device, quick=args.quick)
        report = write_record(results_path, result, prov, report_blocks(report, out), parts)
    print(markdown(report["tables"]))
    print(f"results: {results_path}")
    return report


if __name__ == "__main__":
    main(parse_args(Args, presets=PRESETS))
