"""TransDynaMo's published training setting against ours, on the same data and step budget.

Both train the paper-size transformer on whole 200-step trajectories (context 200) for 600
steps of 64: ``TrainConfig.paper()`` (AdamW, constant lr 0.1, weight decay 1e-4) and our
schedule (lr 1e-3, warmup, cosine decay). Last stdout line: JSON
``{"paper_lr0.1": {...}, "ours_lr1e-3_same_budget": {...}}`` with the open-loop metrics.

    python benchmarks/paper_preset.py --num-trajectories 40 --steps 3 --num-starts 8 \
        --data-path /tmp/paper_preset_smoke                           # smoke run
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass

import torch

from tdm_mbrl.args import parse_args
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
    settings = {
        "paper_lr0.1": TrainConfig.paper(**common),
        "ours_lr1e-3_same_budget": TrainConfig(batch_size=64, warmup_steps=30, **common),
    }
    out: dict = {"threads": args.threads}
    for name, cfg in settings.items():
        torch.manual_seed(args.seed)  # both settings start from the same weights
        model = TransformerWorldModel(WorldModelConfig(obs_dim=3, action_dim=1, context_length=200))
        t0 = time.perf_counter()
        try:
            hist = train_world_model(model, train, cfg, val_data=val)
        except FloatingPointError as err:  # a diverged run is a result too
            out[name] = {"error": str(err)}
            continue
        res = evaluate_models(
            {"transformer": model.eval()}, test_episodes.to(args.device), num_starts=args.num_starts
        )
        out[name] = {
            "best_val": hist["best_val"],
            "final_train_loss": hist["train_loss"][-1][1],
            "train_s": time.perf_counter() - t0,
            **res["transformer"],
        }
        print(name, out[name], file=sys.stderr, flush=True)
    return out


if __name__ == "__main__":
    print(json.dumps(main(parse_args(Args))))
