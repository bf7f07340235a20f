"""Paper scale on one machine: collect 100k trajectories, train from the on-disk store with
memory that does not grow with it, and data-parallel training with 2 gloo ranks.

1. ``collect`` 100k random-action Pendulum-v1 trajectories of 200 steps (and a 1k set) to
   disk; reused when already there (``collect`` resumes).
2. Train the paper-size transformer for ``--steps`` steps on each set, each in a fresh
   process: steps/s and the process's peak RSS (``VmHWM``). Windows are read from the
   store with ``pread``, so the ratio of the two peaks should stay near 1.
3. Tokens/s of ``train_world_model`` under DDP: 2 gloo ranks with 1 thread each against 1
   process with 2 threads (both use both cores), same model, global batch and data.

    python benchmarks/scale.py                                  # ~10 minutes on 2 cores
    python benchmarks/scale.py --num-trajectories 2000 --small 200 --train.steps 20 \\
        --train.val-every 20 --ddp.steps 20 --ddp.val-every 20   # smoke

Settings are the library's, nested: ``--model.*`` (WorldModelConfig), ``--train.*`` (TrainConfig
of the RSS and throughput runs) and ``--ddp.*`` (TrainConfig of the DDP runs; its batch_size is
the global batch).

The last stdout line is one JSON object: {"collect_s", "train_steps_per_s", "peak_rss_mb":
{"large", "small", "ratio"}, "ddp_speedup", "ddp_tokens_per_s": {"1", "2"}, ...}.
"""

from __future__ import annotations

import dataclasses
import json
import os
import resource
import socket
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.multiprocessing as mp

from tdm_mbrl.data import EpisodeStore
from tdm_mbrl.envs import collect
from tdm_mbrl.harness import run_benchmark
from tdm_mbrl.records import block, write_json
from tdm_mbrl.stats import f1, g
from tdm_mbrl.train import TrainConfig, train_world_model
from tdm_mbrl.world_model import TransformerWorldModel, WorldModelConfig


@dataclass
class Args:
    """Paper scale on one machine: 100k trajectories on disk, training memory, DDP."""

    env: str = "Pendulum-v1"
    """gymnasium id"""
    num_trajectories: int = 100_000
    """trajectories of the large set"""
    small: int = 1000
    """trajectories of the small set (peak-RSS reference)"""
    horizon: int = 200
    """steps per trajectory"""
    threads: int = 2
    """torch threads of the single-process runs (each DDP rank gets threads // 2)"""
    collect_workers: int = 2
    """processes for data collection"""
    quick: bool = False
    """a smoke run: the machine's fingerprint is the quick one (a 512 matmul), not comparable"""
    out_dir: str = "outputs/scale"
    """datasets go here"""
    model: WorldModelConfig = field(
        # the paper's size; the dimensions are --env's (no flags)
        default_factory=lambda: WorldModelConfig(obs_dim=3, action_dim=1, context_length=16)
    )
    """the transformer"""
    train: TrainConfig = field(
        default_factory=lambda: TrainConfig(
            steps=300, val_every=300, val_windows=256, progress=False
        )
    )
    """each RSS/throughput measurement's training"""
    ddp: TrainConfig = field(
        default_factory=lambda: TrainConfig(
            steps=100, val_every=100, val_windows=256, progress=False
        )
    )
    """each DDP measurement's training (batch_size: the global batch)"""


def model_for(args: Args, store: EpisodeStore) -> TransformerWorldModel:
    torch.manual_seed(0)
    dims = {"obs_dim": store.obs_dim, "action_dim": store.action_dim}  # --env's, not flags
    return TransformerWorldModel(dataclasses.replace(args.model, **dims))


def peak_rss_kb() -> int:
    """This process's peak resident set (VmHWM). Not ``ru_maxrss``: Linux carries that over
    ``exec`` from the parent, so a child would report its parent's peak."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # no /proc: an upper bound


def train_child(args: Args, path: str, out: str) -> None:
    """One training run in this (fresh, spawned) process: throughput and peak RSS, written
    to ``out`` as JSON."""
    torch.set_num_threads(args.threads)
    store = EpisodeStore.open(path)
    train, val = store.split((0.95, 0.05), seed=0)
    model = model_for(args, store)
    t0 = time.perf_counter()
    history = train_world_model(model, train, args.train, val_data=val)
    seconds = time.perf_counter() - t0  # includes fitting the normalizer on every step
    # What reading the windows costs per step, alone: the case for a prefetch thread.
    gen, n = torch.Generator().manual_seed(1), 200
    keys = ("observation", "action", ("next", "observation"))
    t1 = time.perf_counter()
    for _ in range(n):
        train.sample_windows(args.train.batch_size, args.model.context_length, gen, keys=keys)
    sample_ms = (time.perf_counter() - t1) / n * 1e3
    peak_kb = peak_rss_kb()
    steps = args.train.steps
    write_json(
        Path(out),
        {
            "episodes": store.num_episodes,
            "steps_per_s": steps / history["seconds"],
            "sample_ms_per_batch": sample_ms,
            "step_ms": history["seconds"] / steps * 1e3,
            "seconds_with_normalizer_fit": seconds,
            "peak_rss_mb": peak_kb / 1024,
        },
    )


def measure_training(args: Args, path: Path) -> dict:
    """:func:`train_child` in a fresh process (spawned: nothing of this one's memory)."""
    out = Path(args.out_dir) / f"child_{path.name}.json"
    child = mp.get_context("spawn").Process(target=train_child, args=(args, str(path), str(out)))
    child.start()
    child.join()
    if child.exitcode:
        raise RuntimeError(f"training child on {path} failed with exit code {child.exitcode}")
    return json.loads(out.read_text())


def _ddp_rank(rank: int, world: int, port: int, args: Args, path: str, out: str) -> None:
    os.environ.update(
        RANK=str(rank), WORLD_SIZE=str(world), MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port)
    )
    from tdm_mbrl import distributed

    torch.set_num_threads(max(1, args.threads // world))
    distributed.init_from_env(backend="gloo")
    try:
        store = EpisodeStore.open(path)
        history = train_world_model(model_for(args, store), store, args.ddp, val_data=store)
        if rank == 0:
            write_json(Path(out), {"tokens_per_s": history["tokens_per_s"]})
    finally:
        distributed.cleanup()


def ddp_tokens_per_s(args: Args, path: Path, world: int) -> float:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = Path(args.out_dir) / f"ddp_{world}.json"
    mp.start_processes(
        _ddp_rank, args=(world, port, args, str(path), str(out)), nprocs=world,
        start_method="spawn", join=True,
    )  # fmt: skip
    return json.loads(out.read_text())["tokens_per_s"]


def measure(args: Args) -> dict:
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {}
    collect_s, collected = {}, {}
    for name, n in (("large", args.num_trajectories), ("small", args.small)):
        paths[name] = out / f"{args.env}_n{n}_T{args.horizon}"
        had = EpisodeStore.open(paths[name]).num_episodes if paths[name].exists() else 0
        t0 = time.perf_counter()
        collect(
            args.env, n, horizon=args.horizon, seed=0, path=paths[name],
            num_workers=args.collect_workers,
        )  # fmt: skip
        collect_s[name] = time.perf_counter() - t0
        collected[name] = n - had
    large = measure_training(args, paths["large"])
    small = measure_training(args, paths["small"])
    ddp = {str(w): ddp_tokens_per_s(args, paths["small"], w) for w in (1, 2)}
    bytes_on_disk = sum(f.stat().st_size for f in paths["large"].rglob("*.npy"))
    return {
        "env": args.env,
        "threads": args.threads,
        "num_trajectories": args.num_trajectories,
        "horizon": args.horizon,
        "store_gb": bytes_on_disk / 1e9,
        "collect_s": collect_s["large"],
        "collected_trajectories": collected["large"],  # fewer than asked: resumed or reused
        "train_steps_per_s": large["steps_per_s"],
        "train": {"large": large, "small": small},
        "peak_rss_mb": {
            "large": large["peak_rss_mb"],
            "small": small["peak_rss_mb"],
            "ratio": large["peak_rss_mb"] / small["peak_rss_mb"],
            "compares": f"training on {args.num_trajectories} against {args.small} trajectories",
        },
        "ddp_tokens_per_s": ddp,
        "ddp_speedup": ddp["2"] / ddp["1"],
        "ddp_compares": f"2 gloo ranks x {max(1, args.threads // 2)} thread against "
        f"1 process x {args.threads} threads, global batch {args.ddp.batch_size}",
        "args": asdict(args),
    }


def tables(result: Mapping[str, Any]) -> list[dict[str, Any]]:
    """One block of items: the collection, the training speed from the on-disk store, its
    peak memory on the large set against the small one and DDP's tokens/s against one
    process's. Each figure is one run's, so no interval."""
    a, large, rss = result["args"], result["train"]["large"], result["peak_rss_mb"]
    n, made = result["num_trajectories"], result["collected_trajectories"]
    ddp = result["ddp_tokens_per_s"]
    kind = f"random-action {result['env']} trajectories of {g(result['horizon'])} steps"
    where = (
        f"({g(result['store_gb'])} GB on disk) in {g(result['collect_s'])} s with "
        f"{g(a['collect_workers'])} process(es)"
    )
    if made == n:
        collected = f"- `collect` wrote {g(n)} {kind} {where}."
    else:  # resumed or reused: the time is not that of the whole set
        collected = (
            f"- `collect` found {g(n - made)} of {g(n)} {kind} on disk and wrote {g(made)} {where}."
        )
    model = a["model"]
    return [
        block(
            text=[
                collected,
                f"- The {g(model['n_layer'])}x{g(model['n_embd'])} transformer trained from that "
                f"on-disk store at {f1(large['steps_per_s'])} steps/s over "
                f"{g(a['train']['steps'])} steps ({g(a['train']['batch_size'])} windows of "
                f"{g(a['train']['window'] or model['context_length'])}); "
                f"reading one batch takes {g(large['sample_ms_per_batch'])} ms of a "
                f"{g(large['step_ms'])} ms step.",
                f"- Peak RSS (VmHWM), {rss['compares']}: {g(rss['large'])} MB against "
                f"{g(rss['small'])} MB (large ÷ small: {g(rss['ratio'])}×).",
                f"- Data-parallel training, {result['ddp_compares']}: {g(ddp['2'] / 1e3)}k against "
                f"{g(ddp['1'] / 1e3)}k tokens/s (2 ranks ÷ 1 process: "
                f"{g(result['ddp_speedup'])}×).",
                f"- One run of each at {g(result['threads'])} thread(s), so no interval.",
            ]
        )
    ]


def main(argv: Sequence[str] | Args | None = None) -> dict:
    """Run the benchmark on ``argv`` (default: the command line) or an ``Args``."""
    return run_benchmark(measure, Args, argv, description=__doc__.splitlines()[0], tables=tables)


if __name__ == "__main__":
    main()
