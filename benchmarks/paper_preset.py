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

    python benchmarks/paper_preset.py --num-trajectories 40 --steps 3 --num-starts 8 \
        --data-path /tmp/paper_preset_smoke                           # smoke run
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass

import torch

from tdm_mbrl.args import parse_args
from tdm_mbrl.data import code_version
from tdm_mbrl.envs import collect
from tdm_mbrl.evaluate import evaluate_models
from tdm_mbrl.train import TrainConfig, train_world_model
from tdm_mbrl.world_model import TransformerWorldModel, WorldModelConfig


@dataclass
class Args:
    num_trajectories: int = 2000
    """random-action Pendulum-v1 trajectories (split 90/5/5 by trajectory)"""
    data_path: str = "outputs/paper_preset/data"
    """dataset folder (collected once, then reused)"""
    steps: int = 600
    """optimizer steps for both settings (the paper's 600)"""
    num_starts: int = 256
    """start points for the k-step errors"""
    settings: str = "paper,paper_constant_lr,ours"
    """comma-separated settings to run"""
    threads: int = 2
    device: str = "cpu"
    seed: int = 0


def main(args: Args) -> dict:
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    store = collect("Pendulum-v1", args.num_trajectories, seed=args.seed, path=args.data_path)
    train, val, test = store.split((0.9, 0.05, 0.05), seed=args.seed)
    test_episodes = test.episodes()
    common = dict(
        steps=args.steps, val_every=100, progress=False, device=args.device, seed=args.seed
    )
    paper_model = WorldModelConfig.paper(3, 1, episode_steps=200)
    ours_model = WorldModelConfig(obs_dim=3, action_dim=1, context_length=200)
    settings = {
        "paper": (paper_model, TrainConfig.paper(**common)),
        "paper_constant_lr": (paper_model, TrainConfig.paper(warmup_steps=0, **common)),
        "ours": (ours_model, TrainConfig(batch_size=64, warmup_steps=30, **common)),
    }
    names = [n for n in args.settings.split(",") if n]
    unknown = sorted(set(names) - set(settings))
    if unknown:
        raise ValueError(f"unknown settings {unknown}; known: {', '.join(settings)}")
    out: dict = {"threads": args.threads, "code_version": code_version(), "settings": {}}
    for name in names:
        model_cfg, cfg = settings[name]
        torch.manual_seed(args.seed)  # every setting starts from its model's same weights
        model = TransformerWorldModel(model_cfg)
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
    print(json.dumps(main(parse_args(Args))))
