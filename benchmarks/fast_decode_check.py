"""The fast (folded) decode against the reference re-encoding on a trained model, with the
invariant observation dims (HalfCheetah's absolute x) shifted far outside the training data.

For each shift, every test history of ``--context`` real steps is rolled one step ahead
(``--horizon`` steps in all) with its true next actions, through ``imagine`` (the folded decode
of the ``"step"`` layout) and ``imagine(reference=True)``; the JSON gives their MSE per step.
A shift of an invariant dim must change neither path's prediction of the other dims.

    python benchmarks/fast_decode_check.py --checkpoint CKPT --data STORE
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch

from tdm_mbrl.data import EpisodeStore
from tdm_mbrl.harness import run_benchmark
from tdm_mbrl.records import block
from tdm_mbrl.stats import g
from tdm_mbrl.world_model import TransformerWorldModel


@dataclass
class Args:
    checkpoint: str = ""
    """a TransformerWorldModel checkpoint (e.g. HalfCheetah-v5's from reproduce_paper)"""
    data: str = ""
    """an episode store of that env; its last --episodes episodes are scored"""
    episodes: int = 50
    """episodes to take histories from"""
    context: int = 8
    """real steps in each history"""
    horizon: int = 5
    """imagined steps per history"""
    shifts: str = "0,3,10"
    """added to every invariant dim (metres along x for HalfCheetah)"""
    threads: int = 1
    """torch.set_num_threads"""
    out: str = "benchmarks/results/fast_decode/halfcheetah.json"
    """the result JSON ('' for none)"""
    quick: bool = False
    """a smoke run: the machine's fingerprint is the quick one (a 512 matmul), not comparable"""


def measure(args: Args) -> dict:
    model = TransformerWorldModel.load(args.checkpoint).eval()
    inv = list(model.normalizer.invariant_obs)
    store = EpisodeStore.open(args.data)
    ids = list(range(max(0, store.num_episodes - args.episodes), store.num_episodes))
    td = store.episodes(ids)
    c, h = args.context, args.horizon
    obs = td["observation"][:, :c]  # (E, C, O)
    act = td["action"][:, : c - 1]
    actions = td["action"][:, None, c - 1 : c - 1 + h]  # (E, 1, H, A): the true next actions
    rows = {}
    base = None
    for shift in [float(s) for s in args.shifts.split(",")]:
        x = obs.clone()
        x[..., inv] += shift
        fast = model.imagine(x, act, actions)[:, 0]  # (E, H, O)
        ref = model.imagine(x, act, actions, reference=True)[:, 0]
        if base is None:
            base = ref
        keep = [i for i in range(model.obs_dim) if i not in inv]
        rows[str(shift)] = {
            "fast_vs_reference_mse_per_step": ((fast - ref) ** 2).mean((0, 2)).tolist(),
            "fast_vs_reference_max_abs": float((fast - ref).abs().max()),
            "reference_moved_by_shift_max_abs": float((ref - base)[..., keep].abs().max()),
            "fast_moved_by_shift_max_abs": float((fast - base)[..., keep].abs().max()),
        }
    result = {
        "benchmark": "fast_decode_check",
        "checkpoint": args.checkpoint,
        "layout": model.config.layout,
        "pos": model.config.pos,
        "invariant_obs": inv,
        "histories": len(ids),
        "context": c,
        "horizon": h,
        "shifts": rows,
        "threads": torch.get_num_threads(),
        "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    return result


def tables(result: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The record's block, worded from ``result`` (what :func:`measure` returns): per shift,
    the fast decode's error against the reference, step by step, and how far each path's
    prediction of the other dims lies from the unshifted reference's (the reference's is 0
    for an exactly invariant model)."""
    h, inv = result["horizon"], result["invariant_obs"]
    text = [
        f"The {result['layout']}/{result['pos']} checkpoint `{result['checkpoint']}`: "
        f"{g(result['histories'])} test histories of {g(result['context'])} real steps, each "
        f"rolled {g(h)} steps ahead on its true next actions by the fast decode and by the "
        f"re-encoding reference, with the invariant observation dim(s) {inv} shifted by each "
        f"amount; {g(result['threads'])} thread(s)."
    ]
    columns = ["shift", *(f"MSE, fast vs reference, step {k + 1}" for k in range(h))]
    columns += ["max |fast − reference|", "reference − unshifted reference, other dims, max",
                "fast − unshifted reference, other dims, max"]  # fmt: skip
    rows = [
        [
            g(float(shift)),
            *(g(m) for m in r["fast_vs_reference_mse_per_step"]),
            g(r["fast_vs_reference_max_abs"]),
            g(r["reference_moved_by_shift_max_abs"]),
            g(r["fast_moved_by_shift_max_abs"]),
        ]  # fmt: skip
        for shift, r in result["shifts"].items()
    ]
    return [block(columns, rows, text=text)]


def main(argv: Sequence[str] | Args | None = None) -> dict:
    """Run the check on ``argv`` (default: the command line) or an ``Args``; the record goes
    to ``--out`` (none for '')."""
    return run_benchmark(
        measure,
        Args,
        argv,
        description=__doc__.splitlines()[0],
        results=lambda a: a.out,
        tables=tables,
    )


if __name__ == "__main__":
    main()
