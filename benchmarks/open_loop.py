"""Open-loop accuracy of the transformer world model against an MLP and two trivial controls.

Pipeline: collect random-policy trajectories (cached under the output folder) -> split by
trajectory -> train the transformer and a Markov MLP on the same budget (same optimizer steps,
same number of transitions per step), or load both from the train-or-load cache when that
exact run was done before -> evaluate both, the dataset-mean constant and the zero-delta
(persistence) model with the paper's protocol and k-step errors -> plots.

    python benchmarks/open_loop.py --env Pendulum-v1
    python benchmarks/open_loop.py --env Pendulum-v1 --train-seeds 0-2   # mean and 95 % CI
    python benchmarks/open_loop.py --preset paper     # TransDynaMo's model and training
    python benchmarks/open_loop.py --num-trajectories 32 --train.steps 50 --num-starts 64  # smoke

Settings are the library's, nested: ``--model.*`` (WorldModelConfig; its dimensions are the
env's) and ``--train.*`` (TrainConfig, for the transformer and the MLP alike: the MLP gets
``train.batch_size * model.context_length`` transitions per step and no k-step loss;
``train.val_fraction`` is also the validation split).

The last stdout line is one JSON object:
{"env", "threads", "models": {"transformer": {"paper_median", "paper_p90",
"paper_frac_below_5", "mse_1", "mse_10", "mse_30", "valid_horizon", ...}, "mlp": ...,
"constant": ..., "zero_delta": ...}, ...}
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from tdm_mbrl import plots
from tdm_mbrl.args import parse_args
from tdm_mbrl.baselines import ConstantModel, MLPDynamics, ZeroDeltaModel
from tdm_mbrl.cache import train_or_load
from tdm_mbrl.data import EpisodeStore
from tdm_mbrl.envs import collect, get_task
from tdm_mbrl.evaluate import METRIC_KEYS, across_seeds, evaluate_models, median_trajectory
from tdm_mbrl.provenance import provenance
from tdm_mbrl.records import json_safe, write_json
from tdm_mbrl.seeds import parse_seeds
from tdm_mbrl.train import TrainConfig, train_world_model
from tdm_mbrl.world_model import TransformerWorldModel, WorldModelConfig


@dataclass
class Args:
    """Open-loop accuracy of the transformer world model against an MLP and two trivial
    controls."""

    env: str = "Pendulum-v1"
    """gymnasium id of the task"""
    num_trajectories: int = 2000
    """random-policy episodes to collect (split by trajectory into train/val/test)"""
    episode_steps: int | None = None
    """steps per episode (None: the task's time limit, 200 for Pendulum-v1)"""
    test_fraction: float = 0.05
    """fraction of trajectories held out for the evaluation (validation: train.val_fraction)"""
    mlp_hidden: int = 256
    """MLP width"""
    mlp_layers: int = 3
    """MLP hidden layers"""
    num_starts: int = 512
    """start points for the k-step errors"""
    valid_horizon_steps: int = 100
    """rollout length for the valid horizon"""
    threshold: float = 0.1
    """normalized MSE that ends the valid horizon"""
    threads: int = 2
    """torch.set_num_threads"""
    collect_workers: int = 2
    """processes for data collection"""
    seed: int = 0
    """seed of the collection, the split and the evaluation's start points; the models' initial weights and windows are train.seed's, so training seeds compare on the same test set"""
    train_seeds: str | None = None
    """several training seeds, e.g. 0-2 (each replaces train.seed): one run each (cached models are reused), and the report adds each metric's per-seed values and mean with its 95 % CI ("across_seeds")"""
    device: str = "cpu"
    """torch device for training and evaluation"""
    out_dir: str = "outputs/open_loop"
    """folder for plots, the model cache and the cached dataset"""
    data_path: str | None = None
    """dataset cache (None: <out_dir>/data/<env>_n<N>_s<seed>); reused when present"""
    cache_dir: str | None = None
    """train-or-load cache (None: <out_dir>/models)"""
    reuse_checkpoints: bool = True
    """load a model from the cache when this exact run (model config, initial weights, training config, data) was trained before; --no-reuse-checkpoints trains afresh and saves nothing"""
    quick: bool = False
    """a smoke run: the machine's fingerprint is the quick one (a 512 matmul), not comparable"""
    results_dir: str | None = None
    """also write each training seed's report to <results_dir>/seed<k>.json as it finishes (a run cut short keeps the seeds it finished)"""
    plots: bool = True
    """write the PNG figures"""
    progress: bool = True
    """tqdm bars on stderr (training's: --train.progress)"""
    model: WorldModelConfig = field(
        # the paper's size with a 16-step window; the dimensions are --env's (no flags)
        default_factory=lambda: WorldModelConfig(obs_dim=3, action_dim=1, context_length=16)
    )
    """the transformer"""
    train: TrainConfig = field(default_factory=lambda: TrainConfig(steps=15000))
    """the training of the transformer and of the MLP"""


def paper() -> Args:
    """TransDynaMo's model and training (``WorldModelConfig.paper``, ``TrainConfig.paper``) on
    whole 200-step Pendulum-v1 trajectories."""
    return Args(
        model=WorldModelConfig.paper(obs_dim=3, action_dim=1, episode_steps=200),
        train=TrainConfig.paper(),
    )


PRESETS = {"paper": paper}


def load_or_collect(args: Args, out: Path) -> tuple[EpisodeStore, Path, float]:
    """The dataset at the cache path: collected once, then reused (or resumed) by collect."""
    path = Path(
        args.data_path or out / "data" / f"{args.env}_n{args.num_trajectories}_s{args.seed}"
    )
    t0 = time.perf_counter()
    store = collect(
        args.env,
        args.num_trajectories,
        horizon=args.episode_steps,
        policy="random",
        seed=args.seed,
        path=path,
        num_workers=args.collect_workers,
        progress=args.progress,
    )
    return store, path, time.perf_counter() - t0


def train_cached(
    model: Any, train: EpisodeStore, val: EpisodeStore, cfg: TrainConfig, args: Args, out: Path
) -> tuple[Any, dict, float]:
    """``model`` trained on ``train`` or loaded from the cache; its info and training seconds."""
    t0 = time.perf_counter()
    if args.reuse_checkpoints:
        cache_dir = Path(args.cache_dir or out / "models")
        model, info = train_or_load(model, train, cfg, cache_dir, val_data=val)
    else:
        history = train_world_model(model, train, cfg, val_data=val)
        info = {"reused": False, "path": None, "history": history}
    return model.eval(), info, 0.0 if info["reused"] else time.perf_counter() - t0


def make_plots(
    args: Args, out: Path, models: dict, test_td: Any, results: dict, histories: dict
) -> list[str]:
    task = get_task(args.env)
    names, dt = task.obs_names, task.dt
    learned = [k for k in ("transformer", "mlp") if k in models]
    # The paper's Fig. 1 / 6a on the test trajectory of median transformer error.
    per_traj = results[learned[0]]["per_traj"]
    _, true, preds = median_trajectory({k: models[k] for k in learned}, test_td, per_traj)
    paths = plots.plot_open_loop_figures(
        true,
        preds,
        results,
        out / "figures",
        obs_names=names,
        dt=dt,
        histories=histories,
        threshold=args.threshold,
    )
    return [str(p) for p in paths]


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse_args(
        Args, sys.argv[1:] if argv is None else argv, __doc__.splitlines()[0], presets=PRESETS
    )
    if not args.train_seeds:
        report = run(args)
    else:
        seeds = parse_seeds(args.train_seeds)
        runs = [
            run(
                dataclasses.replace(
                    args,
                    train=dataclasses.replace(args.train, seed=s),
                    plots=args.plots and i == 0,
                )
            )
            for i, s in enumerate(seeds)
        ]
        report = runs[0] | {"train_seeds": seeds, "across_seeds": across_seeds(runs, METRIC_KEYS)}
    print(json.dumps(json_safe(report)))
    return report


def run(args: Args) -> dict[str, Any]:
    """One benchmark run: data, both models (trained or cached), evaluation, plots."""
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)

    store, data_path, collect_s = load_or_collect(args, out)
    val_fraction = args.train.val_fraction
    train_frac = 1.0 - val_fraction - args.test_fraction
    train, val, test = store.split((train_frac, val_fraction, args.test_fraction), seed=args.seed)
    test_td = test.episodes()  # [N, T] padded, with the mask key
    obs_dim, action_dim = store.obs_dim, store.action_dim
    device = torch.device(args.device)

    # train_world_model fits each model's normalizer on the training split.
    base, train_seed = args.train, args.train.seed
    torch.manual_seed(train_seed)
    dims = {"obs_dim": obs_dim, "action_dim": action_dim}  # the data's, not flags
    model_cfg = dataclasses.replace(args.model, **dims)
    transformer = TransformerWorldModel(model_cfg)
    transformer, tf_info, tf_s = train_cached(transformer.to(device), train, val, base, args, out)
    # Same steps and the same number of transitions per step: the Markov MLP is trained on
    # windows of one step, so it gets batch_size * context_length of them.
    mlp_cfg = dataclasses.replace(
        base, batch_size=base.batch_size * model_cfg.context_length, kstep=0
    )
    torch.manual_seed(train_seed)
    mlp = MLPDynamics(obs_dim, action_dim, args.mlp_hidden, args.mlp_layers)
    mlp, mlp_info, mlp_s = train_cached(mlp.to(device), train, val, mlp_cfg, args, out)
    models = {
        "transformer": transformer.to(device),
        "mlp": mlp.to(device),
        "constant": ConstantModel.fit(train).to(device),
        "zero_delta": ZeroDeltaModel(obs_dim, action_dim),
    }
    histories = {"transformer": tf_info["history"], "mlp": mlp_info["history"]}
    t0 = time.perf_counter()
    results = evaluate_models(
        models,
        test_td,
        num_starts=args.num_starts,
        valid_horizon_steps=args.valid_horizon_steps,
        threshold=args.threshold,
        seed=args.seed,
        details=True,
        progress=args.progress,
    )
    eval_s = time.perf_counter() - t0
    figures = make_plots(args, out, models, test_td, results, histories) if args.plots else []

    summary: dict[str, dict[str, Any]] = {}
    for name, r in results.items():
        summary[name] = {k: r[k] for k in METRIC_KEYS} | {"eval_seconds": r["eval_seconds"]}
    for name, info, secs in (("transformer", tf_info, tf_s), ("mlp", mlp_info, mlp_s)):
        summary[name]["train_seconds"] = secs
        if info["history"] is not None:
            summary[name]["best_val"] = info["history"]["best_val"]
        summary[name]["params"] = models[name].num_params()
        summary[name]["reused"] = info["reused"]
        summary[name]["checkpoint"] = info["path"]
    report = {
        "env": args.env,
        "threads": args.threads,
        "device": str(device),
        "seed": args.seed,
        "train_seed": train_seed,
        "num_trajectories": args.num_trajectories,
        "num_test_trajectories": test.num_episodes,
        "episode_steps": test_td.batch_size[1],
        "steps": base.steps,
        "batch_size": base.batch_size,
        "context_length": model_cfg.context_length,
        "models": summary,
        "seconds": {"collect": collect_s, "evaluate": eval_s},
        "data_path": str(data_path),
        "figures": figures,
        "provenance": provenance({"args": args}, device, quick=args.quick),
    }
    if args.results_dir:
        Path(args.results_dir).mkdir(parents=True, exist_ok=True)
        write_json(Path(args.results_dir) / f"seed{train_seed}.json", report)
    return report


if __name__ == "__main__":
    main()
