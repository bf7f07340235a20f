"""KV-cached imagination against re-encoding the window at every imagined step.

Both paths roll the same N candidate action sequences H steps from the same L-step real
history, in the same run, and must agree to float tolerance. Last stdout line: JSON
``{"cache_ms": .., "recompute_ms": .., "speedup": .., ...}``.

    python benchmarks/imagine.py --history 4 --horizon 3 --num-samples 8 \
        --model.context-length 6 --model.n-layer 1 --model.n-embd 16 --repeats 1 --quick   # smoke run

The model is a WorldModelConfig, nested (``--model.*``); its window must hold the history and
every imagined step (``model.context_length >= history + horizon - 1``), so the cache never
slides.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import torch

from tdm_mbrl.harness import run_benchmark
from tdm_mbrl.world_model import TransformerWorldModel, WorldModelConfig


@dataclass
class Args:
    """KV-cached imagination against re-encoding the window at every imagined step."""

    history: int = 32
    """real steps of context L (the current observation included)"""
    horizon: int = 30
    """imagined steps H"""
    num_samples: int = 256
    """candidate action sequences N"""
    repeats: int = 5
    """timed calls of each path (after one warm-up call); the figure is their median"""
    threads: int = 2
    """torch.set_num_threads"""
    device: str = "cpu"
    """torch device"""
    seed: int = 0
    """seed of the random weights and inputs"""
    quick: bool = False
    """a smoke run: the machine's fingerprint is the quick one (a 512 matmul), not comparable"""
    model: WorldModelConfig = field(
        # The paper's size; Pendulum-v1's dimensions (no flags); a window of history + horizon - 1
        default_factory=lambda: WorldModelConfig(obs_dim=3, action_dim=1, context_length=61)
    )
    """the transformer (random weights)"""


def timed(fn, repeats: int, device: torch.device) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def check(args: Args) -> None:
    """The window holds the history and every imagined step, so the cache never has to slide."""
    cfg, need = args.model, args.history + args.horizon - 1
    if cfg.context_length < need:
        raise ValueError(
            f"model.context_length={cfg.context_length} cannot hold history {args.history} + "
            f"horizon {args.horizon} - 1 = {need} steps: pass --model.context-length {need}"
        )


def measure(args: Args) -> dict:
    device = torch.device(args.device)
    model = TransformerWorldModel(args.model).to(device).eval()
    obs = torch.randn(1, args.history, 3, device=device)
    act = torch.randn(1, args.history - 1, 1, device=device)
    actions = torch.randn(args.num_samples, args.horizon, 1, device=device)
    with torch.no_grad():
        fast = model.imagine(obs, act, actions)
        slow = model.imagine(obs, act, actions, reference=True)
    max_diff = (fast - slow).abs().max().item()
    if max_diff > 1e-3:
        raise AssertionError(f"cached and re-encoded rollouts differ by {max_diff}")
    cache_ms = timed(lambda: model.imagine(obs, act, actions), args.repeats, device)
    recompute_ms = timed(
        lambda: model.imagine(obs, act, actions, reference=True), args.repeats, device
    )
    result = {
        "cache_ms": cache_ms,
        "recompute_ms": recompute_ms,
        "speedup": recompute_ms / cache_ms,
        "max_abs_diff": max_diff,
        "threads": args.threads,
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
        "params": model.num_params(),
        "args": asdict(args),
    }
    return result


def main(argv: Sequence[str] | Args | None = None) -> dict:
    """Run the benchmark on ``argv`` (default: the command line) or an ``Args``."""
    return run_benchmark(measure, Args, argv, check=check)


if __name__ == "__main__":
    main()
