"""KV-cached imagination against re-encoding the window at every imagined step.

Both paths roll the same N candidate action sequences H steps from the same L-step real
history, in the same run, and must agree to float tolerance. Last stdout line: JSON
``{"cache_ms": .., "recompute_ms": .., "speedup": .., ..., "tables": [...]}``: the figures are
the medians of ``repeats`` timed calls (each call's time in ``cache_ms_runs`` and
``recompute_ms_runs``); the tables (:func:`tables`) word this run's own figures.

    python benchmarks/imagine.py --history 4 --horizon 3 --num-samples 8 \
        --model.context-length 6 --model.n-layer 1 --model.n-embd 16 --repeats 1 --quick   # smoke run

The model is a WorldModelConfig, nested (``--model.*``); its window must hold the history and
every imagined step (``model.context_length >= history + horizon - 1``), so the cache never
slides.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import torch

from tdm_mbrl.harness import run_benchmark
from tdm_mbrl.records import block
from tdm_mbrl.stats import f2, g
from tdm_mbrl.world_model import TransformerWorldModel, WorldModelConfig

TOLERANCE = 1e-3  # the largest difference allowed between the cached and re-encoded rollouts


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


def timed(fn, repeats: int, device: torch.device) -> list[float]:
    """Milliseconds of each of ``repeats`` calls of ``fn``, after one untimed call."""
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
    return times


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
    if max_diff > TOLERANCE:
        raise AssertionError(f"cached and re-encoded rollouts differ by {max_diff}")
    cache_runs = timed(lambda: model.imagine(obs, act, actions), args.repeats, device)
    recompute_runs = timed(
        lambda: model.imagine(obs, act, actions, reference=True), args.repeats, device
    )
    cache_ms, recompute_ms = statistics.median(cache_runs), statistics.median(recompute_runs)
    result = {
        "cache_ms": cache_ms,
        "recompute_ms": recompute_ms,
        "speedup": recompute_ms / cache_ms,
        "cache_ms_runs": cache_runs,
        "recompute_ms_runs": recompute_runs,
        "max_abs_diff": max_diff,
        "tolerance": TOLERANCE,
        "threads": args.threads,
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
        "params": model.num_params(),
        "args": asdict(args),
    }
    return result


def _count(n: int, what: str) -> str:
    return f"{g(n)} {what}" + ("" if n == 1 else "s")


def _spread(runs: Sequence[float]) -> str:
    """The range of the timed calls, or a dash where there was one call (no spread)."""
    return f"{f2(min(runs))}–{f2(max(runs))}" if len(runs) > 1 else "–"


def tables(result: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The record's block, worded from ``result`` (what :func:`measure` returns) alone: the
    median time of an ``imagine`` call with the KV cache and with the window re-encoded at
    every imagined step, the range of the timed calls, what ran (at how many threads on which
    device), what the speedup compares and how far apart the two paths' rollouts were."""
    args, model = result["args"], result["args"]["model"]
    paths = [("KV cache", "cache_ms"), ("re-encoding every step", "recompute_ms")]
    rows = [
        [name, f2(result[key]), _spread(result[f"{key}_runs"]), g(len(result[f"{key}_runs"]))]
        for name, key in paths
    ]
    columns = ["path", "median ms per call", "min–max ms", "timed calls"]
    text = [
        f"`benchmarks/imagine.py`: one `imagine` call of the {model['n_layer']}x{model['n_embd']} "
        f"world model ({g(result['params'])} parameters, random weights, {model['layout']} "
        f"layout) rolling N={g(args['num_samples'])} action sequences H={g(args['horizon'])} "
        f"steps from one L={g(args['history'])}-step real history, KV-cached against "
        "re-encoding the window at every imagined step; each path timed "
        f"{_count(args['repeats'], 'time')} after one untimed call (the cached path's calls "
        "first, then the other's), at "
        f"{_count(result['threads'], 'thread')} on {result['device']}:"
    ]
    notes = [
        f"- Speedup {f2(result['speedup'])}x: the re-encoding path's median ÷ the KV cache's "
        "median, both timed in this process on the same machine.",
        f"- The two paths' imagined states differ by at most {g(result['max_abs_diff'], 2)} "
        f"(the run stops above {g(result['tolerance'])}).",
    ]
    if args["repeats"] == 1:
        notes.append("- One timed call per path: a single timing each, no spread.")
    return [block(columns, rows, text=text, notes=notes)]


def main(argv: Sequence[str] | Args | None = None) -> dict:
    """Run the benchmark on ``argv`` (default: the command line) or an ``Args``."""
    return run_benchmark(measure, Args, argv, check=check, tables=tables)


if __name__ == "__main__":
    main()
