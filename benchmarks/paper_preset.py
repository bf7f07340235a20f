"""TransDynaMo as its paper describes it against our defaults, on the same data and budget.

Every setting trains a paper-size transformer (3 layers, 4 heads, 128 wide) on whole 200-step
Pendulum-v1 trajectories (context 200) for 600 steps of 64:

- ``paper``: ``WorldModelConfig.paper`` (interleaved x_t, u_t tokens, each with the learned
  embedding of its env timestep, dropout 0.1) and ``TrainConfig.paper()`` (AdamW lr 0.1,
  weight decay 1e-4, Decision Transformer's linear warmup stepped every iteration);
- ``paper_constant_lr``: the same model at a constant lr 0.1 (the hyperparameter table read
  without a scheduler);
- ``ours``: our layout (one token per step, rotary positions, no dropout) and our schedule
  (lr 1e-3, warmup, cosine decay).

Every setting trains once per training seed (``--train-seeds``: its initial weights and
windows) on the one dataset and split of ``--seed``. Each (training seed) result is written to
``<results-dir>/seed<k>.json`` as soon as its settings are scored, and a rerun with the same
settings resumes from those files.

Last stdout line: JSON ``{"threads", "train_seeds", "per_seed": [...], "across_seeds":
{setting: {metric: {"values", "mean", "ci95"}}}}``.

    python benchmarks/paper_preset.py --preset quick --data-path /tmp/paper_preset_smoke  # smoke

Each setting is a WorldModelConfig and a TrainConfig, nested: ``--paper.model.*``,
``--paper.train.*``, ``--paper-constant-lr.*``, ``--ours.*``.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from tdm_mbrl.args import parse_args
from tdm_mbrl.cache import train_key
from tdm_mbrl.envs import collect
from tdm_mbrl.evaluate import METRIC_KEYS, across_seeds, evaluate_models
from tdm_mbrl.provenance import provenance
from tdm_mbrl.records import json_safe, read_result, write_json
from tdm_mbrl.seeds import parse_seeds
from tdm_mbrl.train import TrainConfig, train_world_model
from tdm_mbrl.world_model import TransformerWorldModel, WorldModelConfig


@dataclass
class Setting:
    """One setting: a model and its training."""

    model: WorldModelConfig
    """the transformer"""
    train: TrainConfig
    """its training"""


# Whole 200-step Pendulum-v1 trajectories (context 200), 600 steps of 64, validation every 100;
# each setting's training shows its tqdm bar (the paper's interleaved 400-token windows make a
# step seconds long on a CPU: the first setting had not finished after 29 minutes at 1 thread).
_RUN = dict(steps=600, val_every=100)


@dataclass
class Args:
    """TransDynaMo as its paper describes it against our defaults, on the same data and
    budget."""

    num_trajectories: int = 2000
    """random-action Pendulum-v1 trajectories (split 90/5/5 by trajectory)"""
    data_path: str = "outputs/paper_preset/data"
    """dataset folder (collected once, then reused)"""
    num_starts: int = 256
    """start points for the k-step errors"""
    settings: str = "paper,paper_constant_lr,ours"
    """comma-separated settings to run"""
    threads: int = 2
    """torch.set_num_threads"""
    device: str = "cpu"
    """torch device of the models"""
    seed: int = 0
    """seed of the data and its split"""
    train_seeds: str = "0-2"
    """training seeds (initial weights and windows): every setting trains once per seed"""
    results_dir: str | None = None
    """write each training seed's result to <results_dir>/seed<k>.json as it finishes and resume from those files (None: keep nothing)"""
    quick: bool = False
    """the smoke preset (recorded in the provenance)"""
    paper: Setting = field(
        default_factory=lambda: Setting(
            WorldModelConfig.paper(3, 1, episode_steps=200), TrainConfig.paper(**_RUN)
        )
    )
    """WorldModelConfig.paper and TrainConfig.paper"""
    paper_constant_lr: Setting = field(
        default_factory=lambda: Setting(
            WorldModelConfig.paper(3, 1, episode_steps=200),
            TrainConfig.paper(warmup_steps=0, **_RUN),
        )
    )
    """the same model at the constant lr 0.1"""
    ours: Setting = field(
        default_factory=lambda: Setting(
            WorldModelConfig(obs_dim=3, action_dim=1, context_length=200),
            TrainConfig(batch_size=64, warmup_steps=30, **_RUN),
        )
    )
    """our layout and schedule"""


def quick() -> Args:
    """The smoke run: 40 trajectories, 3 steps per setting, 8 starts."""
    base = Args()
    short = {
        name: dataclasses.replace(s, train=dataclasses.replace(s.train, steps=3))
        for name, s in (("paper", base.paper), ("paper_constant_lr", base.paper_constant_lr),
                        ("ours", base.ours))
    }  # fmt: skip
    return dataclasses.replace(
        base, num_trajectories=40, num_starts=8, train_seeds="0", quick=True, **short
    )


PRESETS = {"quick": quick}


def run_seed(args: Args, names: list[str], train_seed: int, train, val, test) -> dict:
    """Every setting of ``names`` trained with ``train_seed`` and scored on ``test``."""
    out: dict = {"train_seed": train_seed, "models": {}}
    for name in names:
        setting: Setting = getattr(args, name)
        model_cfg, cfg = setting.model, dataclasses.replace(setting.train, seed=train_seed)
        torch.manual_seed(train_seed)  # every setting starts from its model's same weights
        model = TransformerWorldModel(model_cfg).to(args.device)
        entry = {"model": asdict(model_cfg), "train": asdict(cfg)}
        t0 = time.perf_counter()
        try:
            hist = train_world_model(model, train, cfg, val_data=val)
        except FloatingPointError as err:  # a diverged run is a result too
            out["models"][name] = entry | {"error": str(err)}
            continue
        res = evaluate_models({"transformer": model.eval()}, test, num_starts=args.num_starts)
        out["models"][name] = entry | {
            "best_val": hist["best_val"],
            "final_train_loss": hist["train_loss"][-1][1],
            "train_s": time.perf_counter() - t0,
            **res["transformer"],
        }
        print(name, train_seed, {k: res["transformer"][k] for k in METRIC_KEYS},
              file=sys.stderr, flush=True)  # fmt: skip
    return out


def seed_key(args: Args, names: list[str], train_seed: int) -> dict:
    """What a seed's file must match to be reused: everything but the run's own plumbing."""
    settings = {
        n: {"model": asdict(getattr(args, n).model), "train": train_key(getattr(args, n).train)}
        for n in names
    }
    return json_safe(
        {"seed_of_data": args.seed, "train_seed": train_seed, "names": names,
         "num_trajectories": args.num_trajectories, "num_starts": args.num_starts, **settings}
    )  # fmt: skip


def main(args: Args) -> dict:
    torch.set_num_threads(args.threads)
    store = collect("Pendulum-v1", args.num_trajectories, seed=args.seed, path=args.data_path)
    train, val, test = store.split((0.9, 0.05, 0.05), seed=args.seed)
    test_episodes = test.episodes().to(args.device)
    known = ("paper", "paper_constant_lr", "ours")  # the Setting fields of Args
    names = [n for n in args.settings.split(",") if n]
    unknown = sorted(set(names) - set(known))
    if unknown:
        raise ValueError(f"unknown settings {unknown}; known: {', '.join(known)}")
    seeds = parse_seeds(args.train_seeds)
    per_seed = []
    for train_seed in seeds:
        key = seed_key(args, names, train_seed)
        path = Path(args.results_dir) / f"seed{train_seed}.json" if args.results_dir else None
        done = read_result(path, key) if path is not None else None
        if done is not None:
            print(f"training seed {train_seed}: from {path}", file=sys.stderr, flush=True)
            per_seed.append(done["result"])
            continue
        result = run_seed(args, names, train_seed, train, val, test_episodes)
        per_seed.append(result)
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            prov = provenance({"args": args}, device=args.device, quick=args.quick)
            write_json(path, {"key": key, "result": result, "provenance": prov})
    return {
        "threads": args.threads,
        "train_seeds": seeds,
        "per_seed": per_seed,
        "across_seeds": across_seeds(per_seed, (*METRIC_KEYS, "best_val", "train_s")),
        "provenance": provenance({"args": args}, device=args.device, quick=args.quick),
    }


if __name__ == "__main__":
    print(json.dumps(json_safe(main(parse_args(Args, presets=PRESETS)))))
