"""Training throughput of the world model, as a fraction of the machine's matmul FLOP/s.

Both the training steps and a torch matmul of the size of the model's MLP layer are timed in
the same run, so the ratio does not depend on how fast this machine happens to be. Each step
draws its windows from an in-memory ``EpisodeStore`` and runs ``WorldModelLoss``, as
``train_world_model`` does. Last stdout line: JSON ``{"tokens_per_s": .., "achieved_flops": ..,
"matmul_flops": .., "ratio": .., ..., "tables": [...]}``; the tables (:func:`tables`) word this
run's own figures: the throughput per precision, what the ratio compares, threads and device.

    python benchmarks/train.py --train.batch-size 4 --model.context-length 8 \
        --model.n-layer 1 --model.n-embd 16 --train.steps 2 --quick   # smoke run

Settings are the library's, nested: ``--model.*`` (WorldModelConfig) and ``--train.*``
(TrainConfig: ``steps`` timed steps of ``batch_size`` windows with its optimizer settings;
``--train.bf16`` also times bfloat16 autocast).
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import torch
from tensordict import TensorDict

from tdm_mbrl.data import EpisodeStore
from tdm_mbrl.harness import run_benchmark
from tdm_mbrl.loss import WorldModelLoss
from tdm_mbrl.records import block
from tdm_mbrl.stats import g
from tdm_mbrl.train import TrainConfig
from tdm_mbrl.world_model import TransformerWorldModel, WorldModelConfig

WARMUP_STEPS = 5  # untimed optimizer steps before the timed ones
MATMUL_REPEATS = 50  # timed matmuls (after 5 untimed ones) of the machine's FLOP/s


@dataclass
class Args:
    """Training throughput of the world model against the machine's matmul FLOP/s."""

    threads: int = 2
    """torch.set_num_threads"""
    device: str = "cpu"
    """torch device"""
    quick: bool = False
    """a smoke run: the machine's fingerprint is the quick one (a 512 matmul), not comparable"""
    seed: int = 0
    """seed of the initial weights and of the windows"""
    # The paper's size (the defaults); Pendulum-v1's dimensions (no flags)
    model: WorldModelConfig = field(
        default_factory=lambda: WorldModelConfig(obs_dim=3, action_dim=1)
    )
    """the transformer"""
    train: TrainConfig = field(default_factory=lambda: TrainConfig(steps=30))
    """steps: timed optimizer steps (after 5 warm-up steps) of batch_size windows; bf16: also time bfloat16 autocast"""


def flops_per_token(cfg: WorldModelConfig, n_params: int) -> float:
    """Training FLOPs per token (forward + backward): 6 per weight plus attention (nanoGPT's)."""
    tokens = cfg.block_size
    return 6.0 * n_params + 12.0 * cfg.n_layer * cfg.n_embd * tokens


def time_training(
    model: TransformerWorldModel, data: EpisodeStore, args: Args, bf16: bool
) -> float:
    device, cfg = torch.device(args.device), args.train
    loss_fn = WorldModelLoss(model)
    opt = model.configure_optimizers(cfg.weight_decay, cfg.lr, cfg.betas, device.type)
    gen = torch.Generator().manual_seed(args.seed)
    autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16)
    window = cfg.window or model.context_length

    def step() -> None:
        batch = data.sample_windows(cfg.batch_size, window, gen).to(device)
        with autocast:
            loss = loss_fn(batch)["loss_world_model"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        opt.step()

    for _ in range(WARMUP_STEPS):
        step()
    sync(device)
    t0 = time.perf_counter()
    for _ in range(cfg.steps):
        step()
    sync(device)
    seconds = time.perf_counter() - t0
    return cfg.steps * cfg.batch_size * window / seconds  # steps of data per second


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def matmul_flops(
    m: int, k: int, n: int, device: torch.device, dtype: torch.dtype, repeats: int = MATMUL_REPEATS
) -> float:
    a = torch.randn(m, k, device=device, dtype=dtype)
    b = torch.randn(k, n, device=device, dtype=dtype)
    for _ in range(5):
        a @ b
    sync(device)
    t0 = time.perf_counter()
    for _ in range(repeats):
        a @ b
    sync(device)
    return 2.0 * m * k * n * repeats / (time.perf_counter() - t0)


def measure(args: Args) -> dict:
    device = torch.device(args.device)
    cfg = args.model
    model = TransformerWorldModel(cfg).to(device).train()
    n, t = 256, 200  # throughput does not depend on the values, only on the shapes
    data = EpisodeStore.in_memory(obs_dim=3, action_dim=1, capacity=n * t)
    data.extend(
        TensorDict(
            {
                "observation": torch.randn(n * t, 3),
                "action": torch.randn(n * t, 1),
                ("next", "observation"): torch.randn(n * t, 3),
                "episode": torch.arange(n).repeat_interleave(t),
            },
            batch_size=[n * t],
        )
    )
    per_token = flops_per_token(cfg, model.num_params())
    rows = args.train.batch_size * cfg.block_size
    shape = [rows, cfg.n_embd, 4 * cfg.n_embd]  # the MLP layer's (m, k, n) on a batch
    result: dict = {
        "threads": args.threads,
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
        "params": model.num_params(),
        "tokens_per_step": cfg.tokens_per_step,
        "window": args.train.window or cfg.context_length,
        "warmup_steps": WARMUP_STEPS,
        "matmul_shape": shape,
        "matmul_repeats": MATMUL_REPEATS,
        "args": asdict(args),
    }
    variants = [("fp32", False, torch.float32)] + (
        [("bf16", True, torch.bfloat16)] if args.train.bf16 else []
    )
    for name, bf16, dtype in variants:
        steps_per_s = time_training(model, data, args, bf16)
        tokens_per_s = steps_per_s * cfg.tokens_per_step
        achieved = per_token * tokens_per_s
        peak = matmul_flops(*shape, device, dtype)
        result[name] = {
            "tokens_per_s": tokens_per_s,
            "transitions_per_s": steps_per_s,
            "achieved_flops": achieved,
            "matmul_flops": peak,
            "ratio": achieved / peak,
        }
    result.update(result["fp32"])
    return result


def _count(n: int, what: str) -> str:
    return f"{g(n)} {what}" + ("" if n == 1 else "s")


def _rate(x: float) -> str:
    """A rate: whole numbers from 100 up (no exponent), else 3 significant figures."""
    return f"{x:.0f}" if abs(x) >= 100 else g(x)


def tables(result: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The record's block, worded from ``result`` (what :func:`measure` returns) alone: one
    row per precision timed (fp32, and bf16 autocast where ``--train.bf16``) with its
    throughput, achieved and matmul FLOP/s and their ratio; the text says what ran, at how
    many threads on which device; the notes say what the ratio compares and that each figure
    is one timing."""
    model, train = result["args"]["model"], result["args"]["train"]
    m, k, n = result["matmul_shape"]
    names = {"fp32": "fp32", "bf16": "bf16 autocast"}
    rows = [
        [names[key], _rate(v["transitions_per_s"]), _rate(v["tokens_per_s"]),
         _rate(v["achieved_flops"] / 1e9), _rate(v["matmul_flops"] / 1e9), g(v["ratio"], 2)]
        for key, v in ((key, result[key]) for key in names if key in result)
    ]  # fmt: skip
    columns = ["precision", "transitions/s", "tokens/s", "achieved GFLOP/s",
               "same-size matmul GFLOP/s", "ratio"]  # fmt: skip
    text = [
        f"`benchmarks/train.py`: training throughput of the {model['n_layer']}x{model['n_embd']} "
        f"world model ({g(result['params'])} parameters, {model['layout']} layout: "
        f"{_count(result['tokens_per_step'], 'token')} per env step), "
        f"{_count(train['batch_size'], 'window')} of {g(result['window'])} env steps per "
        "optimizer step (AdamW, WorldModelLoss), drawn from random data in an in-memory "
        f"EpisodeStore: {_count(train['steps'], 'timed optimizer step')} after "
        f"{g(result['warmup_steps'])} untimed ones, at {_count(result['threads'], 'thread')} "
        f"on {result['device']}:"
    ]
    notes = [
        "- ratio: the training's achieved FLOP/s (6 per weight and token plus attention, "
        "nanoGPT's count, forward and backward) ÷ the FLOP/s of a "
        f"{g(m)}x{g(k)} @ {g(k)}x{g(n)} matmul (the MLP layer's shape on one optimizer "
        "step's tokens) in the row's dtype (fp32; bf16 for bf16 autocast), "
        f"{g(result['matmul_repeats'])} of them timed together; both in this process on the "
        "same machine.",
        "- Each row is one timing of the optimizer steps and one of the matmuls (no repeats), "
        "so no spread is measured.",
    ]
    return [block(columns, rows, text=text, notes=notes)]


def main(argv: Sequence[str] | Args | None = None) -> dict:
    """Run the benchmark on ``argv`` (default: the command line) or an ``Args``."""
    return run_benchmark(measure, Args, argv, tables=tables)


if __name__ == "__main__":
    main()
