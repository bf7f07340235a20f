"""Training throughput of the world model, as a fraction of the machine's matmul FLOP/s.

Both the training steps and a torch matmul of the size of the model's MLP layer are timed in
the same run, so the ratio does not depend on how fast this machine happens to be. Each step
draws its windows from an in-memory ``EpisodeStore`` and runs ``WorldModelLoss``, as
``train_world_model`` does. Last stdout line: JSON ``{"tokens_per_s": .., "achieved_flops": ..,
"matmul_flops": .., "ratio": .., ...}``.

    python benchmarks/train.py --batch-size 4 --context-length 8 --n-layer 1 --n-embd 16 \
        --steps 2                                                     # smoke run
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass

import torch
from tensordict import TensorDict

from tdm_mbrl.args import config_from, parse_args
from tdm_mbrl.data import EpisodeStore
from tdm_mbrl.loss import WorldModelLoss
from tdm_mbrl.world_model import TransformerWorldModel, WorldModelConfig


@dataclass
class Args:
    batch_size: int = 64
    """windows per step"""
    context_length: int = 48
    """steps per window"""
    n_layer: int = 3
    n_embd: int = 128
    n_head: int = 4
    layout: str = "step"
    """token layout: step or interleaved"""
    steps: int = 30
    """timed optimizer steps (after 5 warm-up steps)"""
    bf16: bool = False
    """also time bfloat16 autocast"""
    threads: int = 2
    device: str = "cpu"
    seed: int = 0


def flops_per_token(cfg: WorldModelConfig, n_params: int) -> float:
    """Training FLOPs per token (forward + backward): 6 per weight plus attention (nanoGPT's)."""
    tokens = cfg.block_size
    return 6.0 * n_params + 12.0 * cfg.n_layer * cfg.n_embd * tokens


def time_training(
    model: TransformerWorldModel, data: EpisodeStore, args: Args, bf16: bool
) -> float:
    device = torch.device(args.device)
    loss_fn = WorldModelLoss(model)
    opt = model.configure_optimizers(1e-4, 1e-3, (0.9, 0.95), device.type)
    gen = torch.Generator().manual_seed(args.seed)
    autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16)

    def step() -> None:
        batch = data.sample_windows(args.batch_size, model.context_length, gen).to(device)
        with autocast:
            loss = loss_fn(batch)["loss_world_model"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()

    for _ in range(5):
        step()
    sync(device)
    t0 = time.perf_counter()
    for _ in range(args.steps):
        step()
    sync(device)
    seconds = time.perf_counter() - t0
    return args.steps * args.batch_size * args.context_length / seconds  # steps of data per second


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def matmul_flops(
    m: int, k: int, n: int, device: torch.device, dtype: torch.dtype, repeats: int = 50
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


def main(args: Args) -> dict:
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    device = torch.device(args.device)
    cfg = config_from(WorldModelConfig, args, obs_dim=3, action_dim=1)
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
    rows = args.batch_size * cfg.block_size
    result: dict = {
        "threads": args.threads,
        "device": args.device,
        "params": model.num_params(),
        "tokens_per_step": cfg.tokens_per_step,
        "args": asdict(args),
    }
    variants = [("fp32", False, torch.float32)] + (
        [("bf16", True, torch.bfloat16)] if args.bf16 else []
    )
    for name, bf16, dtype in variants:
        steps_per_s = time_training(model, data, args, bf16)
        tokens_per_s = steps_per_s * cfg.tokens_per_step
        achieved = per_token * tokens_per_s
        peak = matmul_flops(rows, cfg.n_embd, 4 * cfg.n_embd, device, dtype)
        result[name] = {
            "tokens_per_s": tokens_per_s,
            "transitions_per_s": steps_per_s,
            "achieved_flops": achieved,
            "matmul_flops": peak,
            "ratio": achieved / peak,
        }
    result.update(result["fp32"])
    return result


if __name__ == "__main__":
    print(json.dumps(main(parse_args(Args))))
