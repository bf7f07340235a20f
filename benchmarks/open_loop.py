"""Open-loop accuracy of the transformer world model against an MLP and two trivial controls.

Pipeline: collect random-policy trajectories (cached under the output folder) -> split by
trajectory -> train the transformer and a Markov MLP on the same budget (same optimizer steps,
same number of transitions per step) -> evaluate both, the dataset-mean constant and the
zero-delta (persistence) model with the paper's protocol and k-step errors -> plots.

    python benchmarks/open_loop.py --env Pendulum-v1
    python benchmarks/open_loop.py --num-trajectories 32 --steps 50 --num-starts 64   # smoke

The last stdout line is one JSON object:
{"env", "threads", "models": {"transformer": {"paper_median", "paper_p90",
"paper_frac_below_5", "mse_1", "mse_10", "mse_30", "valid_horizon", ...}, "mlp": ...,
"constant": ..., "zero_delta": ...}, ...}
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from tdm_mbrl import plots
from tdm_mbrl.args import parse_args
from tdm_mbrl.baselines import ConstantModel, MLPDynamics, ZeroDeltaModel
from tdm_mbrl.data import collect, split_dataset
from tdm_mbrl.envs import get_task
from tdm_mbrl.evaluate import METRIC_KEYS, evaluate_models, paper_protocol
from tdm_mbrl.normalizer import Normalizer
from tdm_mbrl.train import TrainConfig, train_world_model
from tdm_mbrl.world_model import TransformerWorldModel, WorldModelConfig


@dataclass
class Args:
    env: str = "Pendulum-v1"
    """gymnasium id of the task"""
    num_trajectories: int = 2000
    """random-policy episodes to collect (split by trajectory into train/val/test)"""
    episode_steps: int | None = None
    """steps per episode (default: the task's time limit, 200 for Pendulum-v1)"""
    val_fraction: float = 0.05
    """fraction of trajectories for validation during training"""
    test_fraction: float = 0.05
    """fraction of trajectories held out for the evaluation"""
    steps: int = 15000
    """optimizer steps, for the transformer and the MLP alike"""
    batch_size: int = 64
    """transformer windows per step; the MLP gets batch_size * context_length transitions"""
    context_length: int = 16
    """steps of history the transformer sees (train = eval)"""
    n_layer: int = 3
    """transformer layers"""
    n_head: int = 4
    """attention heads"""
    n_embd: int = 128
    """embedding width"""
    layout: str | None = None
    """token layout passed to WorldModelConfig ("step" or "interleaved"; default: its own)"""
    pos: str | None = None
    """position encoding passed to WorldModelConfig ("rope" or "learned"; default: its own)"""
    lr: float = 1e-3
    """peak learning rate (warmup + cosine decay)"""
    warmup_steps: int = 100
    """linear warmup steps"""
    kstep: int = 0
    """extra k-step open-loop loss for the transformer (the Markov MLP has none)"""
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
    """seed for collection, split, initialization and sampling"""
    device: str = "cpu"
    """torch device for training and evaluation"""
    bf16: bool = False
    """bfloat16 autocast in training"""
    out_dir: str = "outputs/open_loop"
    """folder for plots, checkpoints and the cached dataset"""
    data_path: str | None = None
    """dataset cache (default: <out_dir>/data/<env>_n<N>_s<seed>); reused when present"""
    checkpoint: str | None = None
    """transformer checkpoint (default: <out_dir>/transformer.pt)"""
    mlp_checkpoint: str | None = None
    """MLP checkpoint (default: <out_dir>/mlp.pt)"""
    reuse_checkpoints: bool = False
    """load existing checkpoints instead of training"""
    plots: bool = True
    """write the PNG figures"""
    progress: bool = True
    """tqdm bars on stderr"""


def load_or_collect(args: Args, out: Path) -> tuple[Any, Path, float]:
    """The dataset at the cache path: collected once, then reused (or resumed) by collect."""
    path = Path(
        args.data_path or out / "data" / f"{args.env}_n{args.num_trajectories}_s{args.seed}"
    )
    t0 = time.perf_counter()
    td = collect(
        args.env,
        args.num_trajectories,
        horizon=args.episode_steps,
        policy="random",
        seed=args.seed,
        path=path,
        num_workers=args.collect_workers,
        progress=args.progress,
    )
    return td, path, time.perf_counter() - t0


def model_config(args: Args, obs_dim: int, action_dim: int) -> WorldModelConfig:
    known = {f.name for f in dataclasses.fields(WorldModelConfig)}
    extra = {}
    for name in ("layout", "pos"):
        value = getattr(args, name)
        if value is None:
            continue
        if name not in known:
            raise ValueError(f"--{name} is not supported: WorldModelConfig has no field {name!r}")
        extra[name] = value
    return WorldModelConfig(
        obs_dim=obs_dim,
        action_dim=action_dim,
        context_length=args.context_length,
        n_layer=args.n_layer,
        n_head=args.n_head,
        n_embd=args.n_embd,
        **extra,
    )


def train_or_load(
    model: Any, path: Path, train_td: Any, val_td: Any, cfg: TrainConfig, reuse: bool
) -> tuple[Any, dict | None, float]:
    """Train ``model`` (and save it to ``path``) or load it from ``path`` when reusing."""
    if reuse and path.exists():
        return type(model).load(path, map_location=cfg.device), None, 0.0
    path.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    history = train_world_model(model, train_td, cfg, val_dataset=val_td)
    seconds = time.perf_counter() - t0
    model.save(path)
    return model, history, seconds


def make_plots(
    args: Args, out: Path, models: dict, test_td: Any, results: dict, histories: dict
) -> list[str]:
    names = plots.OBS_NAMES.get(args.env)
    dt = get_task(args.env).dt
    learned = [k for k in ("transformer", "mlp") if k in models]
    # One test trajectory for the paper's Fig. 1 / 6a.
    one = {k: paper_protocol(models[k], test_td[:1]) for k in learned}
    true = next(iter(one.values()))["true"][0]
    preds = {k: v["pred"][0] for k, v in one.items()}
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


def _json_safe(x: Any) -> Any:
    """NaN/inf -> None, so the last line is strict JSON."""
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse_args(Args, sys.argv[1:] if argv is None else argv, __doc__.splitlines()[0])
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)

    td, data_path, collect_s = load_or_collect(args, out)
    train_frac = 1.0 - args.val_fraction - args.test_fraction
    train_td, val_td, test_td = split_dataset(
        td, fractions=(train_frac, args.val_fraction, args.test_fraction), seed=args.seed
    )
    obs_dim, action_dim = td["observation"].shape[-1], td["action"].shape[-1]
    normalizer = Normalizer.fit(train_td)

    base = TrainConfig(
        steps=args.steps,
        batch_size=args.batch_size,
        lr=args.lr,
        warmup_steps=args.warmup_steps,
        kstep=args.kstep,
        seed=args.seed,
        device=args.device,
        bf16=args.bf16,
        progress=args.progress,
    )
    transformer = TransformerWorldModel(model_config(args, obs_dim, action_dim), normalizer)
    transformer, tf_hist, tf_s = train_or_load(
        transformer,
        Path(args.checkpoint or out / "transformer.pt"),
        train_td,
        val_td,
        base,
        args.reuse_checkpoints,
    )
    # Same steps and the same number of transitions per step: the Markov MLP is trained on
    # windows of one step, so it gets batch_size * context_length of them.
    mlp_cfg = dataclasses.replace(base, batch_size=args.batch_size * args.context_length, kstep=0)
    mlp = MLPDynamics(
        obs_dim, action_dim, args.mlp_hidden, args.mlp_layers, normalizer=Normalizer.fit(train_td)
    )
    mlp, mlp_hist, mlp_s = train_or_load(
        mlp,
        Path(args.mlp_checkpoint or out / "mlp.pt"),
        train_td,
        val_td,
        mlp_cfg,
        args.reuse_checkpoints,
    )
    device = torch.device(args.device)
    models = {
        "transformer": transformer.to(device),
        "mlp": mlp.to(device),
        "constant": ConstantModel.fit(train_td).to(device),
        "zero_delta": ZeroDeltaModel(obs_dim, action_dim),
    }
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
    figures = (
        make_plots(args, out, models, test_td, results, {"transformer": tf_hist, "mlp": mlp_hist})
        if args.plots
        else []
    )

    summary: dict[str, dict[str, Any]] = {}
    for name, r in results.items():
        summary[name] = {k: r[k] for k in METRIC_KEYS} | {"eval_seconds": r["eval_seconds"]}
    for name, hist, secs in (("transformer", tf_hist, tf_s), ("mlp", mlp_hist, mlp_s)):
        summary[name]["train_seconds"] = secs
        if hist is not None:
            summary[name]["best_val"] = hist["best_val"]
        summary[name]["params"] = sum(p.numel() for p in models[name].parameters())
    report = {
        "env": args.env,
        "threads": args.threads,
        "device": str(device),
        "num_trajectories": args.num_trajectories,
        "num_test_trajectories": test_td.batch_size[0],
        "episode_steps": test_td.batch_size[1],
        "steps": args.steps,
        "batch_size": args.batch_size,
        "context_length": args.context_length,
        "models": summary,
        "seconds": {"collect": collect_s, "evaluate": eval_s},
        "data_path": str(data_path),
        "figures": figures,
    }
    print(json.dumps(_json_safe(report)))
    return report


if __name__ == "__main__":
    main()
