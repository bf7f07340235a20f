"""``python -m tdm_mbrl collect|train|evaluate``: data, training and open-loop evaluation."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path


def _collect(args: argparse.Namespace) -> None:
    from tdm_mbrl.data import collect

    td = collect(
        args.env,
        args.num_trajectories,
        horizon=args.horizon,
        policy=args.policy,
        seed=args.seed,
        path=args.out,
        num_workers=args.workers,
    )
    print(json.dumps({"path": str(args.out), "batch_size": list(td.batch_size)}))


def _model_config(args: argparse.Namespace, obs_dim: int, action_dim: int):
    from tdm_mbrl.world_model import WorldModelConfig

    return WorldModelConfig(
        obs_dim=obs_dim,
        action_dim=action_dim,
        context_length=args.context_length,
        n_layer=args.n_layer,
        n_head=args.n_head,
        n_embd=args.n_embd,
        layout=args.layout,
        pos=args.pos,
    )


def _train(args: argparse.Namespace) -> None:
    from tdm_mbrl.data import dataset_meta, load_dataset, split_dataset
    from tdm_mbrl.train import TrainConfig, train_world_model
    from tdm_mbrl.world_model import TransformerWorldModel

    data = load_dataset(args.data)
    meta = dataset_meta(args.data)
    train, val, _ = split_dataset(data, seed=args.split_seed)
    model = TransformerWorldModel(_model_config(args, meta["obs_dim"], meta["action_dim"]))
    overrides = dict(
        checkpoint_dir=str(args.out),
        resume=args.resume,
        seed=args.seed,
        device=args.device,
        bf16=args.bf16,
        kstep=args.kstep,
        log_dir=str(args.out),
    )
    for name in ("steps", "batch_size", "lr"):
        if getattr(args, name) is not None:
            overrides[name] = getattr(args, name)
    cfg = TrainConfig.paper(**overrides) if args.preset == "paper" else TrainConfig(**overrides)
    history = train_world_model(model, train, cfg, val_dataset=val)
    best = Path(args.out) / "best.pt"
    # Provenance travels with the best checkpoint.
    best_model = TransformerWorldModel.load(best)
    best_model.save(
        best,
        env_id=meta["env_id"],
        data=str(args.data),
        split_seed=args.split_seed,
        **best_model.checkpoint_extra,
    )
    print(
        json.dumps(
            {
                "checkpoint": str(best),
                "best_val": history["best_val"],
                "best_step": history["best_step"],
                "seconds": history["seconds"],
            }
        )
    )


def _evaluate(args: argparse.Namespace) -> None:
    import torch

    from tdm_mbrl.baselines import ConstantModel, ZeroDeltaModel
    from tdm_mbrl.data import load_dataset, split_dataset
    from tdm_mbrl.evaluate import evaluate_models
    from tdm_mbrl.world_model import TransformerWorldModel

    model = TransformerWorldModel.load(args.checkpoint, map_location=args.device).eval()
    split_seed = model.checkpoint_extra.get("split_seed", args.split_seed)
    train, _, test = split_dataset(load_dataset(args.data), seed=split_seed)
    models = {
        "transformer": model,
        "constant": ConstantModel.fit(train).to(args.device),
        "zero_delta": ZeroDeltaModel(model.obs_dim, model.action_dim).to(args.device),
    }
    with torch.no_grad():
        results = evaluate_models(models, test.to(args.device), progress=True)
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
    p.add_argument("--out", type=Path, required=True, help="checkpoint folder (best.pt, last.pt)")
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
    p.add_argument("--device", default="cpu")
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


def main(argv: Sequence[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    args.func(args)


if __name__ == "__main__":
    sys.exit(main())
