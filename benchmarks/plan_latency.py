"""Latency of one MPPI control step through a transformer world model, against the FLOP bound.

For the example's 2x64 model and the paper-size 3x128 model, at the example's planner settings
(N=200 candidates, H=20 steps, real context 8, one env), this times ``MPPI.act`` on a real
Pendulum-v1 closed loop and sets it against the arithmetic the step needs:

- ``gflop_per_step``: the model's floating-point operations per control step (every linear
  layer and the attention over the fixed-size KV cache, for every imagined token of every
  candidate, plus the encoding of the real history; a multiply-add counts 2);
- ``achieved_flops``: ``gflop_per_step`` over the median step time, in GFLOP/s;
- ``matmul_flops``: a torch matmul of the planner's own largest linear-layer shape
  ``(N, D) @ (D, 4D)``, timed in the same run, in GFLOP/s;
- ``ratio``: ``achieved_flops / matmul_flops``.

It also times the same step on ``--num-envs`` envs at once (``ms_per_env_step_batched``, the
per-env cost of one batched call) and, with ``--compile``, the folded decode under
``torch.compile`` (with its compile time). Weights are random: the time does not depend on
them.

The ``imagine`` entry times ``imagine`` alone, for each model, ``--imagine-envs`` env counts and
``--imagine-horizons`` horizons at the planner's N. Each entry has the median (``ms``), the
call's ``gflop``, its achieved GFLOP/s and their fraction of ``peak_matmul_gflops``: a
(2048, 2048) fp32 matmul on the device, measured in the same run (on a CPU, the fingerprint of
:mod:`tdm_mbrl.provenance`).

    python benchmarks/plan_latency.py                     # both models, ~2 minutes on 2 cores
    python benchmarks/plan_latency.py --steps 3 --models 2x64 --num-envs 2 \
        --imagine-envs 1,2 --imagine-horizons 2,3  # smoke run
    python benchmarks/plan_latency.py --sweep 1,2,5,10,25,50 --figure plan_cost.png
    python benchmarks/plan_latency.py --results benchmarks/results/plan_latency.json

The planner's settings are MPPISettings, nested (``--planner.num-samples``, ``--planner.horizon``);
the two models are :data:`MODELS`.

``ms_per_env_step_batched_by_horizon`` times the batched step at the ``--horizons`` too, with
the same N (a short plan ended by a terminal value against the example's H=20). ``profile``
runs ``torch.profiler`` over ``imagine`` at ``--num-envs`` envs and each ``--imagine-horizons`` horizon, for
the ``--profile`` models: each op group's share of the time (the linear layers' GEMMs, the
attention's batched matmuls over each candidate's cache, softmax, GELU, layer norm, cache
writes and zeroing) and the GEMM groups' own GFLOP/s against the peak.

Last stdout line: JSON ``{"threads", "device", "settings", "models": {name: {...}},
"peak_matmul_gflops", "imagine": {name: {"<envs>x<H>": {...}}}, "profile", "provenance",
"tables"}``, also written to ``--results`` where given. The record's ``tables`` (:func:`tables`)
show what the run measured: the control step's table, the batched step by horizon,
``imagine`` alone and its profile, the sweep (with its figure where both ``--figure`` and
``--results`` are given) and the compiled step, each where its metrics are in the result.
"""

from __future__ import annotations

import dataclasses
import json
import os
import statistics
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch

from tdm_mbrl import TransformerWorldModel, WorldModelConfig, decode, plots
from tdm_mbrl.controllers import MPPI, run_closed_loop
from tdm_mbrl.controllers.optim import MPPISettings
from tdm_mbrl.envs import ModelBasedEnv
from tdm_mbrl.harness import run_benchmark
from tdm_mbrl.provenance import MATMUL_SIZE, machine_speed
from tdm_mbrl.records import block, figure
from tdm_mbrl.stats import f1, f2, g

ENV_ID = "Pendulum-v1"
MODELS = {
    # examples/mppi_pendulum.py's
    "2x64": WorldModelConfig(obs_dim=3, action_dim=1, context_length=32, n_layer=2, n_embd=64),
    "3x128": WorldModelConfig(obs_dim=3, action_dim=1),  # the paper's size (the defaults)
}


@dataclass
class Args:
    """Latency of one MPPI control step through a transformer world model."""

    models: str = ",".join(MODELS)
    """comma-separated subset of 2x64, 3x128"""
    real_context: int = 8
    """real steps of history the planner conditions on"""
    steps: int = 40
    """timed control steps per measurement (after 5 untimed ones)"""
    num_envs: int = 50
    """envs planned at once for the batched measurement (0: skip it)"""
    compile: bool = False
    """also time the folded decode under torch.compile (inductor), with its compile time"""
    sweep: str = ""
    """comma-separated env counts, e.g. 1,2,5,10,25,50: ms per env-step at each"""
    figure: str | None = None
    """with --sweep: write the plot of ms per env-step against env count here"""
    threads: int = 2
    """torch.set_num_threads"""
    imagine_envs: str = "1,50"
    """env counts at which ``imagine`` alone is timed ('': skip it)"""
    imagine_horizons: str = "5,20"
    """horizons at which ``imagine`` alone is timed (N is planner.num_samples)"""
    device: str = "cpu"
    """torch device"""
    seed: int = 0
    """seed of the random weights and of the closed loop's reset"""
    planner: MPPISettings = field(default_factory=lambda: MPPISettings(noise_sigma=2.0))
    """the planner (examples/mppi_pendulum.py's: N=200 candidates, H=20 steps)"""
    horizons: str = "5"
    """further horizons of the batched step, beside planner.horizon: ms per env-step at each, same N"""
    profile: str = "2x64"
    """models whose ``imagine`` at --num-envs envs and each --imagine-horizons horizon is profiled ('': none)"""
    quick: bool = False
    """a smoke run: the machine's fingerprint is the quick one (a 512 matmul), not comparable"""
    results: str = ""
    """where the record is written ('': printed only)"""


def model_flops(cfg: WorldModelConfig, n: int, h: int, real: int) -> float:
    """FLOPs of one ``imagine`` call of N candidates, H steps, from ``real`` real steps."""
    d, o, a = cfg.n_embd, cfg.obs_dim, cfg.action_dim
    linear = 2 * (3 * d * d + d * d + 2 * cfg.mlp_ratio * d * d)  # per token per layer
    prefix = real - 1  # real (x, u) tokens before the current step
    slots = prefix + h  # the fixed-size cache every imagined query attends over
    imagined = n * h * (cfg.n_layer * (linear + 4 * slots * d) + 2 * (o + a) * d + 2 * d * o)
    encoded = prefix * (cfg.n_layer * (linear + 4 * prefix * d) + 2 * (o + a) * d)
    return float(imagined + encoded)


def peak_matmul_gflops(device: torch.device, quick: bool = False) -> float:
    """GFLOP/s of a (2048, 2048) @ (2048, 2048) fp32 matmul on ``device``, near its peak
    (``quick``: the smoke runs' 512 matmul on CPU)."""
    if device.type == "cpu":
        return float(machine_speed(quick)["matmul_gflops"])  # the run's provenance fingerprint
    n = MATMUL_SIZE
    a, b = torch.randn(n, n, device=device), torch.randn(n, n, device=device)
    for _ in range(3):
        a @ b
    times = []
    for _ in range(20):
        torch.cuda.synchronize(device)
        t0 = time.perf_counter()
        a @ b
        torch.cuda.synchronize(device)
        times.append(time.perf_counter() - t0)
    return 2 * n**3 / statistics.median(times) / 1e9


def matmul_flops(n: int, d: int, ratio: int, device: torch.device) -> float:
    """GFLOP/s of a ``(n, d) @ (d, ratio * d)`` fp32 matmul, median of 200 runs."""
    x, w = torch.randn(n, d, device=device), torch.randn(d, ratio * d, device=device)
    for _ in range(20):
        x @ w
    times = []
    for _ in range(200):
        t0 = time.perf_counter()
        x @ w
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    return 2 * n * d * ratio * d / statistics.median(times) / 1e9


def step_times(policy: MPPI, num_envs: int, steps: int, seed: int) -> list[float]:
    """ms of each ``policy.act`` call on ``num_envs`` real Pendulum-v1 envs, run closed loop
    by the project's real-env loop (the first 5 calls, which allocate and fold, left out)."""
    res = run_closed_loop(
        ENV_ID,
        policy,
        range(seed, seed + num_envs),
        max_steps=steps + 5,
        progress=False,
        num_envs=num_envs,
    )
    return [float(ms) for ms in res.latencies_ms[0][5:]]  # one call acts for every env


def measure_model(name: str, args: Args, device: torch.device) -> dict[str, Any]:
    cfg, n, h = MODELS[name], args.planner.num_samples, args.planner.horizon
    torch.manual_seed(args.seed)
    model = TransformerWorldModel(cfg).to(device).eval()
    env = ModelBasedEnv(model, ENV_ID, device=device, real_context=args.real_context)
    policy = MPPI(env, **dataclasses.asdict(args.planner))
    ms = statistics.median(step_times(policy, 1, args.steps, args.seed))
    gflop = model_flops(cfg, n, h, args.real_context) / 1e9
    mm = matmul_flops(n, cfg.n_embd, cfg.mlp_ratio, device)
    out: dict[str, Any] = {
        "params": model.num_params(),
        "ms_per_step": ms,
        "gflop_per_step": gflop,
        "achieved_flops": gflop / (ms / 1e3),
        "matmul_flops": mm,
        "ratio": gflop / (ms / 1e3) / mm,
    }
    if args.num_envs > 0:
        steps = max(3, args.steps // 4)
        batched = statistics.median(step_times(policy, args.num_envs, steps, args.seed))
        out["num_envs"] = args.num_envs
        out["ms_per_call_batched"] = batched
        out["ms_per_env_step_batched"] = batched / args.num_envs
        out["ratio_batched"] = gflop / (batched / args.num_envs / 1e3) / mm
        # The same N at other horizons: what a short plan (a terminal value's) saves.
        by_h = {h: batched / args.num_envs}
        for other in (int(x) for x in args.horizons.split(",") if x.strip()):
            if other == h:
                continue
            short = MPPI(env, **(dataclasses.asdict(args.planner) | {"horizon": other}))
            by_h[other] = statistics.median(step_times(short, args.num_envs, steps, args.seed))
            by_h[other] /= args.num_envs
        out["ms_per_env_step_batched_by_horizon"] = by_h
    if args.sweep:
        steps = max(3, args.steps // 4)
        out["sweep_ms_per_env_step"] = {
            b: statistics.median(step_times(policy, b, steps, args.seed)) / b
            for b in (int(x) for x in args.sweep.split(","))
        }
    if args.compile:
        torch._dynamo.reset()  # a fresh cache: each model gets its own compiled variants
        eager = decode.decode_steps
        # One variant per cache size: the first real_context steps of an episode have
        # shorter histories, so compile_s counts several compilations.
        decode.decode_steps = torch.compile(eager, dynamic=False)
        t0 = time.perf_counter()
        step_times(policy, 1, args.real_context, args.seed)  # compiles every variant
        out["compile_s"] = time.perf_counter() - t0
        out["ms_per_step_compiled"] = statistics.median(
            step_times(policy, 1, args.steps, args.seed)
        )
        decode.decode_steps = eager
    return out


def time_imagine(
    name: str, args: Args, device: torch.device, peak: float
) -> dict[str, dict[str, Any]]:
    """``imagine`` of N candidates per env, per env count and horizon: the ms median over
    ``args.steps`` calls (after one untimed call, which allocates and folds) and the fraction
    of ``peak``."""
    cfg, n, real = MODELS[name], args.planner.num_samples, args.real_context
    torch.manual_seed(args.seed)
    model = TransformerWorldModel(cfg).to(device).eval()
    sync = torch.cuda.synchronize if device.type == "cuda" else lambda: None
    out: dict[str, dict[str, Any]] = {}
    for envs in (int(x) for x in args.imagine_envs.split(",")):
        for h in (int(x) for x in args.imagine_horizons.split(",")):
            g = torch.Generator().manual_seed(args.seed)
            obs = torch.randn(envs, real, cfg.obs_dim, generator=g).to(device)
            act = torch.randn(envs, real - 1, cfg.action_dim, generator=g).to(device)
            actions = torch.randn(envs, n, h, cfg.action_dim, generator=g).to(device)
            times: list[float] = []
            for i in range(args.steps + 1):
                sync()
                t0 = time.perf_counter()
                with torch.no_grad():
                    model.imagine(obs, act, actions)
                sync()
                if i > 0:  # the first call allocates and folds
                    times.append((time.perf_counter() - t0) * 1e3)
            gflop = envs * model_flops(cfg, n, h, real) / 1e9
            ms = statistics.median(times)
            out[f"{envs}x{h}"] = {
                "envs": envs,
                "horizon": h,
                "num_samples": n,
                "gflop": gflop,
                "ms": ms,
                "gflops": gflop / (ms / 1e3),
                "peak_fraction": gflop / (ms / 1e3) / peak,
            }
    return out


#: Profiler categories of ``imagine``'s ops: the linear layers' GEMMs, the attention's batched
#: matmuls over each candidate's cache, and the elementwise and memory ops around them.
OP_GROUPS = {
    "linear (addmm, baddbmm, mm)": ("aten::addmm", "aten::baddbmm", "aten::mm"),
    "attention matmuls (bmm)": ("aten::bmm",),
    "softmax": ("aten::_softmax",),
    "gelu": ("aten::gelu",),
    "layer_norm": ("aten::native_layer_norm",),
    "cache writes and copies (copy_, cat)": ("aten::copy_", "aten::cat", "aten::index_put_"),
    "cache zeroing (fill_, zero_)": ("aten::fill_", "aten::zero_"),
}


def profile_imagine(
    name: str, args: Args, device: torch.device, peak: float
) -> dict[str, dict[str, Any]]:
    """Where ``imagine``'s time goes at ``--num-envs`` envs, per horizon: each op group's share
    of the profiled self time and, for the matmul groups, their own GFLOP/s (the profiler's
    FLOP counts over their self time) against ``peak``."""
    from torch.profiler import ProfilerActivity, profile

    cfg, n, real, b = MODELS[name], args.planner.num_samples, args.real_context, args.num_envs
    torch.manual_seed(args.seed)
    model = TransformerWorldModel(cfg).to(device).eval()
    out: dict[str, dict[str, Any]] = {}
    for h in (int(x) for x in args.imagine_horizons.split(",")):
        g = torch.Generator().manual_seed(args.seed)
        obs = torch.randn(b, real, cfg.obs_dim, generator=g).to(device)
        act = torch.randn(b, real - 1, cfg.action_dim, generator=g).to(device)
        actions = torch.randn(b, n, h, cfg.action_dim, generator=g).to(device)
        calls = max(1, args.steps // 4)
        with torch.no_grad():
            model.imagine(obs, act, actions)  # allocates and folds, untimed
            activities = [ProfilerActivity.CPU] + (
                [ProfilerActivity.CUDA] if device.type == "cuda" else []
            )
            with profile(activities=activities, with_flops=True) as prof:
                for _ in range(calls):
                    model.imagine(obs, act, actions)
        events = prof.key_averages()
        total = sum(
            e.self_device_time_total if device.type == "cuda" else e.self_cpu_time_total
            for e in events
        )
        groups: dict[str, Any] = {}
        for group, ops in OP_GROUPS.items():
            sel = [e for e in events if e.key in ops]
            us = sum(
                e.self_device_time_total if device.type == "cuda" else e.self_cpu_time_total
                for e in sel
            )
            flop = sum(e.flops or 0 for e in sel)
            groups[group] = {"share": us / total if total else 0.0}
            if flop:
                groups[group]["gflops"] = flop / (us / 1e6) / 1e9 if us else 0.0
                groups[group]["peak_fraction"] = groups[group]["gflops"] / peak
        groups["other"] = {"share": 1.0 - sum(v["share"] for v in groups.values())}
        out[f"{b}x{h}"] = {
            "envs": b,
            "horizon": h,
            "num_samples": n,
            "calls": calls,
            "ms_per_call_profiled": total / calls / 1e3,
            "groups": groups,
        }
    return out


def model_names(args: Args) -> tuple[list[str], list[str]]:
    """The models timed (``--models``) and profiled (``--profile``), checked against MODELS."""
    names = [n.strip() for n in args.models.split(",") if n.strip()]
    profiled = [n.strip() for n in args.profile.split(",") if n.strip()]
    unknown = sorted((set(names) | set(profiled)) - set(MODELS))
    if unknown:
        raise ValueError(f"unknown models {unknown}; known: {', '.join(MODELS)}")
    return names, profiled


def measure(args: Args) -> dict[str, Any]:
    device = torch.device(args.device)
    names, profiled = model_names(args)
    result: dict[str, Any] = {
        "threads": torch.get_num_threads(),
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
        "settings": asdict(args),
        "models": {},
    }
    for name in names:
        result["models"][name] = measure_model(name, args, device)
        print(name, json.dumps(result["models"][name]), flush=True)
    if args.imagine_envs and args.imagine_horizons:
        peak = peak_matmul_gflops(device, args.quick)
        result["peak_matmul_gflops"] = peak
        result["imagine"] = {}
        for name in names:
            result["imagine"][name] = time_imagine(name, args, device, peak)
            print(name, "imagine", json.dumps(result["imagine"][name]), flush=True)
    if profiled and args.num_envs > 0 and args.imagine_horizons:
        if "peak_matmul_gflops" not in result:  # the profile's fractions are of it: recorded
            result["peak_matmul_gflops"] = peak_matmul_gflops(device, args.quick)
        peak = result["peak_matmul_gflops"]
        result["profile"] = {}
        for name in profiled:
            result["profile"][name] = profile_imagine(name, args, device, peak)
            print(name, "profile", json.dumps(result["profile"][name]), flush=True)
    if args.sweep and args.figure:
        models = result["models"]
        plots.plot_plan_cost(
            {n: m["sweep_ms_per_env_step"] for n, m in models.items()},
            args.figure,
            bounds={n: m["gflop_per_step"] / m["matmul_flops"] * 1e3 for n, m in models.items()},
        )
    return result


def _by_int(d: Mapping[Any, Any]) -> list[tuple[int, Any]]:
    """``d``'s items by integer key (ints in the run, strings once read back from JSON)."""
    return sorted((int(k), v) for k, v in d.items())


def _share(group: Mapping[str, Any]) -> str:
    """An op group's share of the profiled time, with its GEMMs' fraction of the peak."""
    share = f"{100 * group['share']:.0f}%"
    pf = group.get("peak_fraction")
    return share if pf is None else f"{share} ({g(pf, 2)} of peak)"


def tables(result: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The blocks of a run, worded from its own result, each where its metrics are present:

    - the control step (one env; and ``--num-envs`` at once where measured): FLOPs, ms,
      achieved GFLOP/s and their ratio to the same run's matmul of the planner's own largest
      layer shape. Shown where the run measured more than a sweep's or a compile's base step
      (a batched step, ``imagine`` or a profile), or measured no sweep and no compile;
    - ms per env-step of the batched step at each horizon;
    - ``imagine`` alone and its profile, against the same run's peak matmul;
    - the sweep over env counts, with its arithmetic bound and, where the record's path and
      the figure's are both known, the figure (by path relative to the record's folder);
    - the compiled decode against eager, in the same run.
    """
    s, models = result["settings"], result["models"]
    n, h = s["planner"]["num_samples"], s["planner"]["horizon"]
    peak = result.get("peak_matmul_gflops")
    peak_words = (
        f"the same run's peak fp32 matmul (a square matmul on the device; on a CPU the "
        f"machine's fingerprint of the provenance), {g(peak)} GFLOP/s"
    )
    on = f"{result['threads']} thread(s), {result['device']}"
    out: list[dict[str, Any]] = []

    batched = any("ms_per_env_step_batched" in m for m in models.values())
    swept = any("sweep_ms_per_env_step" in m for m in models.values())
    compiled = any("compile_s" in m for m in models.values())
    main_run = batched or "imagine" in result or "profile" in result or not (swept or compiled)
    if models and main_run:
        b = s["num_envs"]
        columns = ["model", "params", "GFLOP/step", "ms/step, 1 env", "achieved GFLOP/s",
                   "matmul GFLOP/s, same run", "ratio: achieved ÷ matmul"]  # fmt: skip
        if batched:
            columns += [f"ms per call, {b} envs", f"ms per env-step, {b} envs",
                        f"ratio, {b} envs: achieved per env-step ÷ matmul",
                        f"ms per env-step, 1 env ÷ {b} envs, same run"]  # fmt: skip
        rows = []
        for name, m in models.items():
            row = [name, f"{m['params']:,}", g(m["gflop_per_step"]), f1(m["ms_per_step"]),
                   g(m["achieved_flops"]), g(m["matmul_flops"]), g(m["ratio"], 2)]  # fmt: skip
            if batched:
                per_env = m.get("ms_per_env_step_batched")
                row += [f1(m.get("ms_per_call_batched")), f1(per_env), g(m.get("ratio_batched"), 2),
                        f2(m["ms_per_step"] / per_env if per_env else None)]  # fmt: skip
            rows.append(row)
        text = (
            f"One MPPI control step (N={n} candidates, horizon {h}, real context "
            f"{s['real_context']}) on a real {ENV_ID} closed loop, median of {s['steps']} timed "
            f"steps, {on}. Achieved GFLOP/s is the model's FLOPs per step over the median step "
            f"time; the ratio divides it by a matmul of the planner's own largest linear-layer "
            f"shape, timed in the same run:"
        )
        out.append(block(columns, rows, text=[text]))

    by_h = {k: m["ms_per_env_step_batched_by_horizon"] for k, m in models.items()
            if "ms_per_env_step_batched_by_horizon" in m}  # fmt: skip
    if by_h:
        hs = sorted({hh for d in by_h.values() for hh, _ in _by_int(d)})
        others = [hh for hh in hs if hh != h]
        columns = ["model", *(f"H={hh}" for hh in hs), *(f"H={hh} ÷ H={h}" for hh in others)]
        rows = []
        for name, d in by_h.items():
            ms = dict(_by_int(d))
            ratios = [f2(ms[hh] / ms[h] if hh in ms and ms.get(h) else None) for hh in others]
            rows.append([name, *(f1(ms.get(hh)) for hh in hs), *ratios])
        text = (
            f"ms per env-step of the batched step ({s['num_envs']} envs) at each horizon, the "
            f"same N={n} candidates, in one run; the ratios divide a horizon's ms by the "
            f"planner's H={h}:"
        )
        out.append(block(columns, rows, text=[text]))

    if result.get("imagine"):
        columns = ["model", "envs", "H", "N", "GFLOP/call", "ms/call", "achieved GFLOP/s",
                   "peak fraction: achieved ÷ peak matmul"]  # fmt: skip
        rows = [
            [name, e["envs"], e["horizon"], e["num_samples"], g(e["gflop"]), f1(e["ms"]),
             g(e["gflops"]), g(e["peak_fraction"], 2)]
            for name, cells in result["imagine"].items() for e in cells.values()
        ]  # fmt: skip
        text = (
            f"`imagine` alone, N candidates per env from {s['real_context']} real steps, median "
            f"of {s['steps']} calls after one untimed, {on}; the peak fraction divides the "
            f"achieved GFLOP/s by {peak_words}:"
        )
        out.append(block(columns, rows, text=[text]))

    if result.get("profile"):
        groups = list(next(iter(next(iter(result["profile"].values())).values()))["groups"])
        columns = ["model", "envs", "H", "N", "calls", "ms/call (profiled)", *groups]
        rows = [
            [name, e["envs"], e["horizon"], e["num_samples"], e["calls"],
             f1(e["ms_per_call_profiled"]), *(_share(e["groups"][k]) for k in groups)]
            for name, cells in result["profile"].items() for e in cells.values()
        ]  # fmt: skip
        text = (
            f"Where `imagine`'s time goes (`torch.profiler`, each op group's share of the self "
            f"time; in brackets, the GEMM groups' own GFLOP/s ÷ {peak_words}):"
        )
        out.append(block(columns, rows, text=[text]))

    if swept:
        sweeps = {k: dict(_by_int(m["sweep_ms_per_env_step"])) for k, m in models.items()
                  if "sweep_ms_per_env_step" in m}  # fmt: skip
        envs = sorted({e for d in sweeps.values() for e in d})
        lo, hi = envs[0], envs[-1]
        columns = ["model", *(f"{e} env{'s' * (e != 1)}" for e in envs),
                   "bound: FLOPs at matmul speed, ms"]  # fmt: skip
        columns += [f"ms per env-step, {lo} ÷ {hi} envs, same run"] if hi != lo else []
        rows = []
        for name, d in sweeps.items():
            bound = models[name]["gflop_per_step"] / models[name]["matmul_flops"] * 1e3
            row = [name, *(f1(d.get(e)) for e in envs), g(bound)]
            if hi != lo:
                row.append(f2(d[lo] / d[hi] if lo in d and d.get(hi) else None))
            rows.append(row)
        text = (
            f"ms per env-step against the number of envs planned in one call (N={n}, H={h}, "
            f"{on}); the bound is each model's FLOPs per step at the same run's matmul speed "
            f"of its largest layer shape:"
        )
        figs = []
        if s.get("figure") and s.get("results"):
            rel = os.path.relpath(Path(s["figure"]).resolve(), Path(s["results"]).resolve().parent)
            figs.append(figure(rel, "ms per env-step against the number of envs planned at once; "
                               "dashed: each model at matmul speed", embed=True))  # fmt: skip
        out.append(block(columns, rows, text=[text], figures=figs))

    if compiled:
        columns = ["model", "compile s", "ms/step eager", "ms/step compiled",
                   "eager ÷ compiled ms/step, same run"]  # fmt: skip
        rows = [
            [name, g(m["compile_s"]), f1(m["ms_per_step"]), f1(m["ms_per_step_compiled"]),
             f2(m["ms_per_step"] / m["ms_per_step_compiled"])]
            for name, m in models.items() if "compile_s" in m
        ]  # fmt: skip
        text = (
            f"`torch.compile` (inductor) of the folded decode, `--compile`: one env, median of "
            f"{s['steps']} steps eager and then compiled in the same run, {on}; the compile "
            f"time counts one variant per cache size (the episode's first {s['real_context']} "
            f"steps):"
        )
        out.append(block(columns, rows, text=[text]))
    return out


def main(argv: Sequence[str] | Args | None = None) -> dict[str, Any]:
    """Run the benchmark on ``argv`` (default: the command line) or an ``Args``."""
    return run_benchmark(
        measure, Args, argv, check=model_names, results=lambda a: a.results or None,
        tables=tables,
    )  # fmt: skip


if __name__ == "__main__":
    main()
