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

Last stdout line: JSON ``{"threads", "settings": {name: {...}}}`` with each setting's
configs and open-loop metrics.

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

import torch

from tdm_mbrl.args import parse_args
from tdm_mbrl.data import code_version
from tdm_mbrl.envs import collect
from tdm_mbrl.evaluate import evaluate_models
from tdm_mbrl.train import TrainConfig, train_world_model
from tdm_mbrl.world_model import TransformerWorldModel, WorldModelConfig


@dataclass
class Setting:
    """One setting: a model and its training."""

    model: WorldModelConfig
    """the transformer"""
    train: TrainConfig
    """its training"""


# Whole 200-step Pendulum-v1 trajectories (context 200), 600 steps of 64, validation every 100.
_RUN = dict(steps=600, val_every=100, progress=False)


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
    """seed of the data, its split and the models' initial weights"""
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
    return dataclasses.replace(base, num_trajectories=40, num_starts=8, **short)


PRESETS = {"quick": quick}


def main(args: Args) -> dict:
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    store = collect("Pendulum-v1", args.num_trajectories, seed=args.seed, path=args.data_path)
    train, val, test = store.split((0.9, 0.05, 0.05), seed=args.seed)
    test_episodes = test.episodes()
    settings = {"paper": args.paper, "paper_constant_lr": args.paper_constant_lr, "ours": args.ours}
    names = [n for n in args.settings.split(",") if n]
    unknown = sorted(set(names) - set(settings))
    if unknown:
        raise ValueError(f"unknown settings {unknown}; known: {', '.join(settings)}")
    out: dict = {"threads": args.threads, "code_version": code_version(), "settings": {}}
    for name in names:
        model_cfg, cfg = settings[name].model, settings[name].train
        torch.manual_seed(args.seed)  # every setting starts from its model's same weights
        model = TransformerWorldModel(model_cfg).to(args.device)
        entry = {"model": asdict(model_cfg), "train": asdict(cfg)}
        t0 = time.perf_counter()
        try:
            hist = train_world_model(model, train, cfg, val_data=val)
        except FloatingPointError as err:  # a diverged run is a result too
            out["settings"][name] = entry | {"error": str(err)}
            continue
        res = evaluate_models(
            {"transformer": model.eval()}, test_episodes.to(args.device), num_starts=args.num_starts
        )
        out["settings"][name] = entry | {
            "best_val": hist["best_val"],
            "final_train_loss": hist["train_loss"][-1][1],
            "train_s": time.perf_counter() - t0,
            **res["transformer"],
        }
        print(name, out["settings"][name], file=sys.stderr, flush=True)
    return out


if __name__ == "__main__":
    print(json.dumps(main(parse_args(Args, presets=PRESETS))))
