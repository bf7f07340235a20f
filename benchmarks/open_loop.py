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

The last stdout line is one JSON object, the run's record (``tdm_mbrl.records``: its metrics,
``provenance`` and the ``tables`` of :func:`tables`, worded from its own metrics):
{"env", "threads", "models": {"transformer": {"paper_median", "paper_p90",
"paper_frac_below_5", "mse_1", "mse_10", "mse_30", "valid_horizon", ...}, "mlp": ...,
"constant": ..., "zero_delta": ...}, ..., "provenance", "tables"}
With ``--results-dir`` each training seed's record is also ``<results-dir>/seed<k>.json`` and,
with ``--train-seeds``, the record across them ``<results-dir>/summary.json`` (its ``parts``:
the seeds' records).
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time
from collections.abc import Mapping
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
from tdm_mbrl.evaluate import (
    METRIC_KEYS,
    MIN_TEST_EPISODES,
    across_seeds,
    evaluate_models,
    median_trajectory,
)
from tdm_mbrl.harness import run_benchmark
from tdm_mbrl.provenance import provenance
from tdm_mbrl.records import block, figure, write_record
from tdm_mbrl.seeds import parse_seeds
from tdm_mbrl.stats import f1, g, overlap, pm, seed_ranges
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
    """also write each training seed's report to <results_dir>/seed<k>.json as it finishes (a run cut short keeps the seeds it finished); with --train-seeds, the record across them to <results_dir>/summary.json once all are done"""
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


def measure(args: Args) -> dict[str, Any]:
    """One run (:func:`run`), or one per ``--train-seeds`` seed with every metric's per-seed
    values, mean and 95 % CI across them (``across_seeds``)."""
    if not args.train_seeds:
        return run(args)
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
    result = runs[0] | {"train_seeds": seeds, "across_seeds": across_seeds(runs, METRIC_KEYS)}
    if args.results_dir:
        result["parts"] = [f"seed{s}.json" for s in seeds]  # next to summary.json
    return result


def summary_path(args: Args) -> Path | None:
    """Where the record across ``--train-seeds`` goes: ``<results-dir>/summary.json`` (None
    without both: a single seed's record is its ``seed<k>.json``)."""
    if args.results_dir and args.train_seeds:
        return Path(args.results_dir) / "summary.json"
    return None


def main(argv: list[str] | Args | None = None) -> dict[str, Any]:
    """Parse the flags (or take an ``Args``), measure through the harness and return the
    record (printed as the last stdout line; written to :func:`summary_path` where it names
    one)."""
    if isinstance(argv, Args):
        args = argv
    else:
        args = parse_args(
            Args, sys.argv[1:] if argv is None else argv, __doc__.splitlines()[0], presets=PRESETS
        )
    folder = Path(args.results_dir) if args.results_dir else None
    return run_benchmark(
        measure,
        Args,
        args,
        results=summary_path(args),
        tables=lambda result: tables(result, folder),
    )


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
        "setup": {
            **{k: getattr(model_cfg, k) for k in ("n_layer", "n_head", "n_embd", "layout", "pos")},
            "kstep": base.kstep,
            "bf16": base.bf16,
        },
        "models": summary,
        "seconds": {"collect": collect_s, "evaluate": eval_s},
        "data_path": str(data_path),
        "figures": figures,
    }
    if args.results_dir:
        folder = Path(args.results_dir)
        folder.mkdir(parents=True, exist_ok=True)
        prov = provenance({"args": args}, device, quick=args.quick)
        write_record(folder / f"seed{train_seed}.json", report, prov, tables(report, folder))
    return report


#: The metrics of the models' table, with their column headings.
COLUMNS = {
    "paper_median": "paper median",
    "paper_p90": "paper p90",
    "paper_frac_below_5": "frac < 5",
    "mse_1": "MSE@1",
    "mse_10": "MSE@10",
    "mse_30": "MSE@30",
    "valid_horizon": "valid horizon",
}
#: How the transformer's token layout and position encoding are worded.
LAYOUTS = {"step": "one token per step", "interleaved": "interleaved (paper)"}
POSITIONS = {"rope": "rotary", "learned": "learned position"}


def _count(n: int, word: str, plural: str | None = None) -> str:
    """``n word``, the plural (``word + "s"`` unless given) where ``n`` is not 1."""
    return f"{n} {word if n == 1 else plural or word + 's'}"


def variant(setup: Mapping[str, Any] | None) -> str:
    """The transformer's size, token layout, position encoding and training extras, in words
    (empty for a record made before they were recorded)."""
    if not setup:
        return ""
    words = [
        f"{_count(setup['n_layer'], 'layer')}, {_count(setup['n_head'], 'head')}, "
        f"{setup['n_embd']} wide",
        LAYOUTS.get(setup["layout"], setup["layout"]),
        POSITIONS.get(setup["pos"], setup["pos"]),
    ]
    if setup.get("bf16"):
        words.append("bf16 autocast")
    if setup.get("kstep"):
        words.append(f"k-step loss over the last {setup['kstep']} steps of each window")
    return ", ".join(words)


def _across_cell(stats: Mapping[str, Any] | None, seeds: int) -> str:
    """``mean ± ci`` over the seeds; the value alone where every seed gave the same."""
    if not stats:
        return g(None)
    values = stats["values"]
    cell = g(values[0]) if len(set(values)) == 1 else pm(stats["mean"], stats["ci95"])
    return cell if len(values) == seeds else f"{cell} ({len(values)} of {seeds} seeds)"


def _params(models: Mapping[str, Any], name: str) -> str:
    params = (models.get(name) or {}).get("params")
    return "" if params is None else f"{g(params)} parameters"


def _relative(path: str, folder: str | Path | None) -> str:
    """``path`` relative to the record's ``folder`` (as it is where there is none)."""
    if folder is None:
        return path
    return os.path.relpath(Path(path).resolve(), Path(folder).resolve())


def tables(result: Mapping[str, Any], folder: str | Path | None = None) -> list[dict[str, Any]]:
    """The blocks a run shows, worded from its own result: the models' table (one row per
    model, a column per metric of :data:`COLUMNS`; over ``--train-seeds`` each cell is the
    mean ± the 95 % half-width, and the transformer and the MLP are compared per metric by
    :func:`tdm_mbrl.stats.overlap`), the transformer's paper p90 per seed, the figures (by path
    relative to ``folder``, the record's; as recorded where None) and the seeds it used.

    Example:
        >>> run = {"env": "Pendulum-v1", "num_trajectories": 40, "threads": 1, "steps": 10,
        ...        "batch_size": 8, "context_length": 4, "train_seed": 0}
        >>> constant = {k: 0.5 for k in COLUMNS}
        >>> table, seeds = tables(run | {"models": {"constant": constant}})
        >>> table["rows"], seeds["rows"][0][0]
        ([['constant', '0.5', '0.5', '0.5', '0.5', '0.5', '0.5', '0.5']], 'training seed 0')
    """
    models = result["models"]
    seeds = result.get("train_seeds")
    across = result.get("across_seeds") if seeds else None
    columns = ["model", *COLUMNS.values()]
    if across:
        rows = [[name, *(_across_cell(across[name].get(k), len(seeds)) for k in COLUMNS)]
                for name in across]  # fmt: skip
        cells = (
            f"Each cell is the mean ± the 95 % half-width over training seeds {seed_ranges(seeds)}"
        )
        cells += " (a value alone: the same for every seed):"
    else:
        rows = [[name, *(g(m.get(k)) for k in COLUMNS)] for name, m in models.items()]
        seed = result.get("train_seed")
        cells = "Each cell is one training run's value (one seed: no interval):"
        if seed is not None:
            cells = f"Each cell is training seed {seed}'s value (one seed: no interval):"
    setup = variant(result.get("setup"))
    transformer = ", ".join(w for w in (_params(models, "transformer"), setup) if w)
    mlp = _params(models, "mlp")
    data = [f"{result['num_trajectories']} random-action {result['env']} trajectories"]
    if result.get("episode_steps") is not None:
        data.append(f"of {result['episode_steps']} steps")
    data.append("split by trajectory")
    if result.get("num_test_trajectories") is not None:
        data[-1] += f", {result['num_test_trajectories']} of them for test"
    if result.get("seed") is not None:
        data.append(f"(data seed {result['seed']})")
    text = (
        f"{' '.join(data)}; the transformer{f' ({transformer})' if transformer else ''} and an "
        f"MLP{f' ({mlp})' if mlp else ''} trained with the same budget ({result['steps']} steps "
        f"of {result['batch_size']} windows, context {result['context_length']}; the MLP gets "
        f"{result['batch_size'] * result['context_length']} one-step transitions per step). "
        + cells
    )
    notes = []
    n_test = result.get("num_test_trajectories")
    if n_test is not None and n_test < MIN_TEST_EPISODES:
        few = _count(n_test, "test trajectory", "test trajectories")
        notes.append(
            f"- Only {few}: the paper's median and p90 are percentiles over them and need at "
            f"least {MIN_TEST_EPISODES}."
        )
    if across and {"transformer", "mlp"} <= set(across):
        for key, heading in COLUMNS.items():
            a, b = across["transformer"].get(key), across["mlp"].get(key)
            if a and b:
                notes.append(
                    f"- {heading}: transformer {_across_cell(a, len(seeds))} against the MLP "
                    f"{_across_cell(b, len(seeds))}"
                    + overlap(a["mean"], a["ci95"], b["mean"], b["ci95"])
                )
    elif not across:
        threads = result["threads"]
        on = f"{_count(threads, 'thread')} on {result.get('device', 'cpu')}"
        for name, shown in (("transformer", "transformer"), ("mlp", "MLP")):
            m = models.get(name) or {}
            if m.get("reused"):
                notes.append(f"- The {shown}: loaded from the cache (trained before).")
            elif m.get("train_seconds") is not None:
                notes.append(f"- The {shown}: trained in {f1(m['train_seconds'])} s at {on}.")
        notes.append("- One training seed: no interval, so no difference between the models is "
                     "claimed from this table.")  # fmt: skip
    out = [block(columns, rows, text=[text], notes=notes)]
    p90 = (across or {}).get("transformer", {}).get("paper_p90")
    if p90:
        per_seed = ", ".join(g(v, 2) for v in p90["values"])
        out.append(block(text=[f"The transformer's paper p90 per seed: {per_seed}."]))
    if result.get("figures"):
        figs = [
            figure(_relative(p, folder), Path(p).stem.replace("_", " ")) for p in result["figures"]
        ]
        whose = f"the training-seed-{result['train_seed']}" if "train_seed" in result else "this"
        out.append(block(text=[f"The figures of {whose} run:"], figures=figs))
    trained = seeds or ([result["train_seed"]] if "train_seed" in result else None)
    if trained is not None:
        on = f" on data seed {result['seed']}" if result.get("seed") is not None else ""
        word = "seeds" if len(trained) > 1 else "seed"
        out.append(
            block(
                ["seeds", "used for"],
                [
                    [
                        f"training {word} {seed_ranges(trained)}{on}",
                        "the models of the open-loop benchmark's table",
                    ]
                ],
                topics=["seeds"],
            )
        )
    return out


if __name__ == "__main__":
    main()
