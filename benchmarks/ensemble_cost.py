"""Training cost of a vectorized ensemble of E members against one member, in one run.

One training step is what ``train_world_model``'s loop does per step after drawing its batch:
the ``WorldModelLoss`` forward, the backward, the gradient clipping (per member for an
ensemble) and the AdamW step, on one fixed batch of ``--batch-size`` windows of ``--window``
steps (the batch's draw is the same for every model and is left out). Measured, each model
alone in a fresh process so that one's memory does not hide another's:

- ``member``: one standalone member (``MLPDynamics`` / ``GaussianMLPDynamics``);
- ``ensemble_1``: the vectorized ensemble with one member (its own overhead);
- ``ensemble_E``: the vectorized ensemble with ``--members`` members, bootstrap-weighted as
  ``MLPEnsemble.fit`` trains it;
- ``sequential_E``: ``--members`` standalone members stepped one after another, the layout the
  ensembles had before they were vectorized.

For each: the median seconds per step over ``--steps`` steps after ``--warmup`` steps, and
the peak resident memory of its process (``ru_maxrss``) above the process's peak before the
model was built (the interpreter, torch and the batch). The target: ``ensemble_E`` costs at
most 1.5x ``member``'s time.

    python benchmarks/ensemble_cost.py                  # writes the JSON below
    python benchmarks/ensemble_cost.py --preset quick   # smoke run (seconds), to --out-dir

Last stdout line: the JSON written to ``--results``
(``benchmarks/results/ensemble_cost/<env>.json``), with the run's ``settings`` and its
``tables`` (:func:`tables`): each model's time, its ratio to one member and its memory.
"""

from __future__ import annotations

import dataclasses
import json
import resource
import statistics
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import tyro

from tdm_mbrl.data import MASK_KEY
from tdm_mbrl.harness import run_benchmark
from tdm_mbrl.records import block
from tdm_mbrl.stats import f1, f2, g

KINDS = ("pets", "mlp")
#: What each kind trains, as the tables word it.
KIND_WORDS = {
    "pets": "Gaussian MLP members (PETS: ProbabilisticEnsemble, Gaussian NLL)",
    "mlp": "MLP members (MLPEnsemble, MSE)",
}


@dataclass
class Args:
    """Training cost of a vectorized ensemble against one member."""

    env: str = "Pendulum-v1"
    """the task whose dimensions the models take (random data: the cost does not depend on it)"""
    kind: str = "pets"
    """"pets" (ProbabilisticEnsemble, Gaussian NLL) or "mlp" (MLPEnsemble, MSE)"""
    members: int = 5
    """E, the ensemble's members"""
    hidden: int = 200
    """width of each member (PETS: 200)"""
    layers: int = 4
    """hidden layers of each member (PETS: 4)"""
    batch_size: int = 256
    """windows per step"""
    window: int = 4
    """steps per window (a Markov member predicts every step on its own)"""
    steps: int = 200
    """timed training steps per model"""
    warmup: int = 20
    """untimed steps before them"""
    threads: int = 1
    """torch.set_num_threads in every measuring process"""
    seed: int = 0
    """seed of the models' initial weights and of the batch"""
    results: str = ""
    """where the JSON is written (default: benchmarks/results/ensemble_cost/<env>.json; with
    --preset quick: <out-dir>/quick.json)"""
    out_dir: str = "outputs/ensemble_cost"
    """where a quick run writes its JSON"""
    quick: tyro.conf.Suppress[bool] = False
    """a smoke run (set by --preset quick)"""


def quick() -> Args:
    """The smoke run: a tiny model and a few steps."""
    return dataclasses.replace(
        Args(), members=3, hidden=16, layers=1, batch_size=8, steps=3, warmup=1, quick=True
    )


PRESETS = {"quick": quick}


def _batch(obs_dim: int, action_dim: int, args: Args, episodes: int = 64):
    from tensordict import TensorDict

    g = torch.Generator().manual_seed(args.seed)
    b, t = args.batch_size, args.window
    obs = torch.randn(b, t, obs_dim, generator=g)
    return TensorDict(
        {
            "observation": obs,
            "action": torch.randn(b, t, action_dim, generator=g),
            ("next", "observation"): obs + 0.1 * torch.randn(b, t, obs_dim, generator=g),
            "episode": torch.randint(episodes, (b, 1), generator=g).expand(b, t),
            MASK_KEY: torch.ones(b, t, dtype=torch.bool),
        },
        batch_size=[b, t],
    )


def measure_model(spec: dict[str, Any]) -> dict[str, Any]:
    """Seconds per training step and peak memory of one model (run in its own process)."""
    from tdm_mbrl.baselines import (
        GaussianMLPDynamics,
        MLPDynamics,
        MLPEnsemble,
        ProbabilisticEnsemble,
    )
    from tdm_mbrl.envs import get_task
    from tdm_mbrl.loss import WorldModelLoss

    args = Args(**spec["args"])
    torch.set_num_threads(args.threads)
    task = get_task(args.env)
    batch = _batch(task.obs_dim, task.action_dim, args)
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
    torch.manual_seed(args.seed)
    pets = args.kind == "pets"
    dims = {"obs_dim": task.obs_dim, "action_dim": task.action_dim}
    size = {"hidden": args.hidden, "layers": args.layers}
    what, e = spec["what"], args.members
    if what in ("member", "sequential"):
        cls = GaussianMLPDynamics if pets else MLPDynamics
        models = [cls(**dims, **size) for _ in range(1 if what == "member" else e)]
    else:
        cls = ProbabilisticEnsemble if pets else MLPEnsemble
        models = [cls(members=1 if what == "ensemble_1" else e, **dims, **size)]
    loss = "gaussian_nll" if pets else "mse"
    runs = []
    for model in models:
        loss_fn = WorldModelLoss(model, loss=loss)
        opt = model.configure_optimizers(1e-4, 1e-3, (0.9, 0.95), "cpu")
        data = batch
        if what.startswith("ensemble"):  # bootstrap weights, as MLPEnsemble.fit sets them
            counts = model.bootstrap_counts(64, args.seed)  # (E, episodes)
            data = batch.clone(False)
            data.set(loss_fn.tensor_keys.member_weight, counts.T[batch["episode"]])
        runs.append((model, loss_fn, opt, data))

    def step() -> None:
        for model, loss_fn, opt, data in runs:
            out = loss_fn(data)
            total = sum(v for k, v in out.items() if k.startswith("loss_"))
            opt.zero_grad(set_to_none=True)
            total.backward()
            clip = getattr(model, "clip_grad_norm_", None)
            if clip is not None:
                clip(1.0)
            else:
                torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()

    for _ in range(args.warmup):
        step()
    times = []
    for _ in range(args.steps):
        t0 = time.perf_counter()
        step()
        times.append(time.perf_counter() - t0)
    rss_after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {
        "s_per_step": statistics.median(times),
        "s_per_step_min": min(times),
        "steps": args.steps,
        "params": sum(m.num_params() for m, *_ in runs),
        "peak_rss_mib": rss_after / 1024,
        "peak_rss_over_baseline_mib": (rss_after - rss_before) / 1024,
        "threads": torch.get_num_threads(),
    }


def _in_subprocess(args: Args, what: str) -> dict[str, Any]:
    spec = json.dumps({"args": dataclasses.asdict(args), "what": what})
    proc = subprocess.run(
        [sys.executable, str(Path(__file__).resolve()), "--measure", spec],
        capture_output=True,
        text=True,
        check=False,
    )
    if proc.returncode:
        raise RuntimeError(f"measuring {what} failed:\n{proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def check(args: Args) -> None:
    """``--kind`` is one of :data:`KINDS`."""
    if args.kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {args.kind!r}")


def results_path(args: Args) -> Path:
    """Where the record goes: ``--results``, ``<out-dir>/quick.json`` for a smoke run, else
    ``benchmarks/results/ensemble_cost/<env>.json``."""
    if args.quick:
        return Path(args.out_dir) / "quick.json"
    default = f"benchmarks/results/ensemble_cost/{args.env.split('-')[0].lower()}.json"
    return Path(args.results or default)


def measure(args: Args) -> dict[str, Any]:
    t_start = time.perf_counter()
    e = args.members
    names = {"member": "member", "ensemble_1": "ensemble_1", "ensemble": f"ensemble_{e}",
             "sequential": f"sequential_{e}"}  # fmt: skip
    models = {label: _in_subprocess(args, what) for what, label in names.items()}
    member = models["member"]["s_per_step"]
    report: dict[str, Any] = {
        "settings": dataclasses.asdict(args),
        "env": args.env,
        "kind": args.kind,
        "members": e,
        "models": models,
        "ratios_to_member": {k: v["s_per_step"] / member for k, v in models.items()},
        "target": f"ensemble_{e} at most 1.5x member",
        "meets_target": models[f"ensemble_{e}"]["s_per_step"] <= 1.5 * member,
        "memory": "peak resident set (ru_maxrss) of each model's own process, and its rise "
        "over the peak before the model was built",
        "wall_s": time.perf_counter() - t_start,
    }
    return report


def tables(result: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The run's table, worded from its result: per model its parameters, median and fastest
    ms per step, its median's ratio to one member's and its process's peak memory; then the
    ensemble of E against one member and against E members one after another, the target,
    and what the memory columns measure. (A record without ``settings``, from before they
    were recorded, is worded without the model's and the batch's sizes.)"""
    models, e = result["models"], result["members"]
    s = result.get("settings")
    ensemble, sequential = models[f"ensemble_{e}"], models[f"sequential_{e}"]
    ratios = result["ratios_to_member"]
    threads = sorted({m["threads"] for m in models.values()})
    steps = sorted({m["steps"] for m in models.values()})
    sizes = (
        f", each {s['layers']} hidden layer(s) of {s['hidden']} units; one training step on "
        f"{s['batch_size']} windows of {s['window']} step(s), median of {s['steps']} timed "
        f"steps after {s['warmup']} untimed"
        if s
        else f"; median of {', '.join(map(str, steps))} timed training steps"
    )
    text = (
        f"{result['env']}, E={e} {KIND_WORDS.get(result['kind'], result['kind'])}{sizes}; "
        f"{', '.join(map(str, threads))} thread(s), each model in its own process, on the "
        f"same batch:"
    )
    columns = ["model", "params", "ms per step (median)", "ms per step (fastest)",
               "÷ member: median ms per step, same batch", "peak memory, MiB",
               "peak memory over the process's baseline, MiB"]  # fmt: skip
    rows = [
        [name, f"{m['params']:,}", f1(1e3 * m["s_per_step"]), f1(1e3 * m["s_per_step_min"]),
         f2(ratios[name]), g(m["peak_rss_mib"]), g(m["peak_rss_over_baseline_mib"])]
        for name, m in models.items()
    ]  # fmt: skip
    met = "met" if result["meets_target"] else "not met"
    notes = [
        f"- {e} members vectorized (`ensemble_{e}`) ÷ one member: {f2(ratios[f'ensemble_{e}'])}×;"
        f" {e} standalone members one after another (`sequential_{e}`) ÷ one member: "
        f"{f2(ratios[f'sequential_{e}'])}×; vectorized ÷ one after another: "
        f"{f2(ensemble['s_per_step'] / sequential['s_per_step'])}× (median ms per step, same "
        f"batch, same run).",
        f"- The vectorized ensemble of one member ÷ one member: {f2(ratios['ensemble_1'])}× "
        f"(the vectorized layout's own overhead).",
        f"- Target ({result['target']}): {met}.",
        f"- Memory: the {result['memory']}.",
    ]
    return [block(columns, rows, text=[text], notes=notes)]


def main(argv: Sequence[str] | Args | None = None) -> dict[str, Any]:
    """Run the benchmark on ``argv`` (default: the command line) or an ``Args``."""
    return run_benchmark(
        measure, Args, argv, description=__doc__, presets=PRESETS, check=check,
        results=results_path, tables=tables,
    )  # fmt: skip


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--measure":
        print(json.dumps(measure_model(json.loads(sys.argv[2]))))
    else:
        main()
