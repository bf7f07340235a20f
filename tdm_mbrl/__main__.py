"""``python -m tdm_mbrl collect|train|evaluate``: data, training and open-loop evaluation.

Every user error (an unknown env id, a missing or corrupt dataset, a bad checkpoint) ends the
command with one line on stderr and exit code 2, never a traceback.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Sequence
from pathlib import Path


def _collect(args: argparse.Namespace) -> None:
    from tdm_mbrl.envs.real import collect

    store = collect(
        args.env,
        args.num_trajectories,
        horizon=args.horizon,
        policy=args.policy,
        seed=args.seed,
        path=args.out,
        num_workers=args.workers,
    )
    print(
        json.dumps(
            {"path": str(args.out), "episodes": store.num_episodes, "steps": store.num_steps}
        )
    )


def _train(args: argparse.Namespace) -> None:
    import torch

    from tdm_mbrl.args import config_from
    from tdm_mbrl.cache import train_or_load
    from tdm_mbrl.data import load_dataset
    from tdm_mbrl.train import TrainConfig
    from tdm_mbrl.world_model import TransformerWorldModel, WorldModelConfig

    store = load_dataset(args.data)
    train, val, _ = store.split(seed=args.split_seed)
    base = TrainConfig.paper() if args.preset == "paper" else TrainConfig()
    given = {
        f.name: getattr(args, f.name)
        for f in dataclasses.fields(TrainConfig)
        if getattr(args, f.name, None) is not None
    }
    cfg = dataclasses.replace(base, **given, checkpoint_dir=str(args.out), log_dir=str(args.out))

    torch.manual_seed(args.seed)
    model_cfg = config_from(
        WorldModelConfig, args, obs_dim=store.obs_dim, action_dim=store.action_dim
    )
    model, info = train_or_load(
        TransformerWorldModel(model_cfg),
        train,
        cfg,
        args.out,
        val_data=val,
        split_seed=args.split_seed,
        env_id=store.meta["identity"].get("env_id"),
    )
    history = info["history"] or {}
    print(
        json.dumps(
            {
                "checkpoint": info["path"],
                "reused": info["reused"],
                "best_val": history.get("best_val"),
                "seconds": history.get("seconds"),
            }
        )
    )


def _evaluate(args: argparse.Namespace) -> None:
    import torch

    from tdm_mbrl.baselines import ConstantModel, ZeroDeltaModel
    from tdm_mbrl.data import load_dataset
    from tdm_mbrl.evaluate import evaluate_models
    from tdm_mbrl.world_model import TransformerWorldModel

    model = TransformerWorldModel.load(args.checkpoint, map_location=args.device).eval()
    key = model.checkpoint_extra.get("cache_key", {})
    split_seed = key.get("extra", {}).get("split_seed", args.split_seed)
    train, _, test = load_dataset(args.data).split(seed=split_seed)
    models = {
        "transformer": model,
        "constant": ConstantModel.fit(train).to(args.device),
        "zero_delta": ZeroDeltaModel(model.obs_dim, model.action_dim).to(args.device),
    }
    with torch.no_grad():
        results = evaluate_models(models, test.episodes().to(args.device), progress=True)
    print(json.dumps({"checkpoint": str(args.checkpoint), "models": results}))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m tdm_mbrl", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("collect", help="collect trajectories from a Gymnasium env to a folder")
    p.add_argument("--env", default="Pendulum-v1", help="Pendulum-v1, Acrobot-v1 or HalfCheetah-v5")
    p.add_argument("--num-trajectories", type=int, default=2000)
    p.add_argument("--horizon", type=int, default=None, help="steps per trajectory (env default)")
    p.add_argument("--policy", default="random", help="random (uniform) or ou (correlated noise)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2, help="processes, this one included")
    p.add_argument("--out", type=Path, required=True, help="dataset folder (resumable)")
    p.set_defaults(func=_collect)

    p = sub.add_parser("train", help="train a TransformerWorldModel on a collected dataset")
    p.add_argument("--data", type=Path, required=True, help="dataset folder from `collect`")
    p.add_argument("--out", type=Path, required=True, help="checkpoint folder (cache, last.pt)")
    p.add_argument(
        "--preset",
        choices=["default", "paper"],
        default="default",
        help="paper: TransDynaMo's AdamW lr 0.1, 600 steps of 64",
    )
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument("--lr", type=float, default=None)
    p.add_argument("--kstep", type=int, default=0, help="k-step open-loop loss length (0: off)")
    p.add_argument("--context-length", type=int, default=48)
    p.add_argument("--n-layer", type=int, default=3)
    p.add_argument("--n-head", type=int, default=4)
    p.add_argument("--n-embd", type=int, default=128)
    p.add_argument("--layout", choices=["step", "interleaved"], default="step")
    p.add_argument("--pos", choices=["rope", "learned"], default="rope")
    p.add_argument("--split-seed", type=int, default=0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default=None)
    p.add_argument("--bf16", action="store_true", help="bfloat16 autocast")
    p.add_argument("--resume", action="store_true", help="continue from --out/last.pt")
    p.set_defaults(func=_train)

    p = sub.add_parser("evaluate", help="open-loop metrics of a checkpoint and the controls")
    p.add_argument("--checkpoint", type=Path, required=True)
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--split-seed", type=int, default=0, help="used if the checkpoint has none")
    p.add_argument("--device", default="cpu")
    p.set_defaults(func=_evaluate)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except (ValueError, FileNotFoundError, NotADirectoryError) as err:
        # User errors: one line, no traceback.
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
