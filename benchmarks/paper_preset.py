"""TransDynaMo as its paper describes it against our defaults, on the same data and budget.

Every setting trains a paper-size transformer (3 layers, 4 heads, 128 wide) on whole 200-step
Pendulum-v1 trajectories (context 200) for 600 steps of 64:

- ``paper``: ``WorldModelConfig.paper`` (interleaved x_t, u_t tokens, each with the learned
  embedding of its env timestep, dropout 0.1) and ``TrainConfig.paper()`` (AdamW lr 0.1,
  weight decay 1e-4, Decision Transformer's linear warmup stepped every iteration);
- ``paper_constant_lr``: the same model at a constant lr 0.1 (the hyperparameter table read
  without a scheduler);
- ``ours``: our layout (one token per step, rotary positions, no dropout) and our schedule
  (lr 1e-3, warmup, cosine decay).

Every setting trains once per training seed (``--train-seeds``: its initial weights and
windows) on the one dataset and split of ``--seed``. Each (training seed) result is written to
``<results-dir>/seed<k>.json`` as soon as its settings are scored, a record
(:mod:`tdm_mbrl.records`: its settings ``key``, the ``result``, provenance and its own table),
and a rerun with the same settings resumes from those files. The merged record (every seed,
the means and intervals across them, provenance and :func:`tables`) is written to
``--results`` (default ``<results-dir>/summary.json``; neither: printed only), naming the
seeds' records in ``parts``.

Last stdout line: the merged record as JSON ``{"threads", "train_seeds", "setup",
"per_seed": [...], "across_seeds": {setting: {metric: {"values", "mean", "ci95"}}},
"provenance", "tables"}``.

    python benchmarks/paper_preset.py --preset quick --data-path /tmp/paper_preset_smoke  # smoke

Each setting is a WorldModelConfig and a TrainConfig, nested: ``--paper.model.*``,
``--paper.train.*``, ``--paper-constant-lr.*``, ``--ours.*``.
"""

from __future__ import annotations

import dataclasses
import itertools
import os
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch

from tdm_mbrl.cache import train_key
from tdm_mbrl.envs import collect
from tdm_mbrl.evaluate import METRIC_KEYS, across_seeds, evaluate_models
from tdm_mbrl.harness import run_benchmark
from tdm_mbrl.provenance import provenance
from tdm_mbrl.records import block, json_safe, read_result, write_record
from tdm_mbrl.seeds import parse_seeds
from tdm_mbrl.stats import g, overlap, pm, seed_ranges
from tdm_mbrl.train import TrainConfig, lr_at, train_world_model
from tdm_mbrl.world_model import TransformerWorldModel, WorldModelConfig

#: The task, and its split by trajectory (train, validation, test).
ENV = "Pendulum-v1"
SPLIT = (0.9, 0.05, 0.05)
#: The table's columns: (metric of a setting's result, heading).
COLUMNS = (
    ("paper_median", "paper median"),
    ("paper_p90", "paper p90"),
    ("paper_frac_below_5", "frac < 5"),
    ("mse_1", "MSE@1"),
    ("mse_10", "MSE@10"),
    ("mse_30", "MSE@30"),
    ("valid_horizon", "valid horizon"),
    ("train_s", "train s"),
)
#: The metrics on which every two settings are compared across seeds.
COMPARED = ("paper_median", "mse_1", "mse_10")


@dataclass
class Setting:
    """One setting: a model and its training."""

    model: WorldModelConfig
    """the transformer"""
    train: TrainConfig
    """its training"""


# Whole 200-step Pendulum-v1 trajectories (context 200), 600 steps of 64, validation every 100;
# each setting's training shows its tqdm bar (the paper's interleaved 400-token windows make a
# step seconds long on a CPU: the first setting had not finished after 29 minutes at 1 thread).
_RUN = dict(steps=600, val_every=100)


@dataclass
class Args:
    """TransDynaMo as its paper describes it against our defaults, on the same data and
    budget."""

    num_trajectories: int = 2000
    """random-action Pendulum-v1 trajectories (split 90/5/5 by trajectory)"""
    data_path: str = "outputs/paper_preset/data"
    """dataset folder (collected once, then reused)"""
    num_starts: int = 256
    """start points for the k-step errors"""
    settings: str = "paper,paper_constant_lr,ours"
    """comma-separated settings to run"""
    threads: int = 2
    """torch.set_num_threads"""
    device: str = "cpu"
    """torch device of the models"""
    seed: int = 0
    """seed of the data and its split"""
    train_seeds: str = "0-2"
    """training seeds (initial weights and windows): every setting trains once per seed"""
    results_dir: str | None = None
    """write each training seed's result to <results_dir>/seed<k>.json as it finishes and resume from those files (None: keep nothing)"""
    results: str | None = None
    """the merged record (None: <results_dir>/summary.json where --results-dir is given, else printed only)"""
    quick: bool = False
    """the smoke preset (recorded in the provenance)"""
    paper: Setting = field(
        default_factory=lambda: Setting(
            WorldModelConfig.paper(3, 1, episode_steps=200), TrainConfig.paper(**_RUN)
        )
    )
    """WorldModelConfig.paper and TrainConfig.paper"""
    paper_constant_lr: Setting = field(
        default_factory=lambda: Setting(
            WorldModelConfig.paper(3, 1, episode_steps=200),
            TrainConfig.paper(warmup_steps=0, **_RUN),
        )
    )
    """the same model at the constant lr 0.1"""
    ours: Setting = field(
        default_factory=lambda: Setting(
            WorldModelConfig(obs_dim=3, action_dim=1, context_length=200),
            TrainConfig(batch_size=64, warmup_steps=30, **_RUN),
        )
    )
    """our layout and schedule"""


def quick() -> Args:
    """The smoke run: 40 trajectories, 3 steps per setting, 8 starts."""
    base = Args()
    short = {
        name: dataclasses.replace(s, train=dataclasses.replace(s.train, steps=3))
        for name, s in (("paper", base.paper), ("paper_constant_lr", base.paper_constant_lr),
                        ("ours", base.ours))
    }  # fmt: skip
    return dataclasses.replace(
        base, num_trajectories=40, num_starts=8, train_seeds="0", quick=True, **short
    )


PRESETS = {"quick": quick}


def run_seed(args: Args, names: list[str], train_seed: int, train, val, test) -> dict:
    """Every setting of ``names`` trained with ``train_seed`` and scored on ``test``."""
    out: dict = {"train_seed": train_seed, "models": {}}
    for name in names:
        setting: Setting = getattr(args, name)
        model_cfg, cfg = setting.model, dataclasses.replace(setting.train, seed=train_seed)
        torch.manual_seed(train_seed)  # every setting starts from its model's same weights
        model = TransformerWorldModel(model_cfg).to(args.device)
        entry = {"model": asdict(model_cfg), "train": asdict(cfg)}
        t0 = time.perf_counter()
        try:
            hist = train_world_model(model, train, cfg, val_data=val)
        except FloatingPointError as err:  # a diverged run is a result too
            out["models"][name] = entry | {"error": str(err)}
            continue
        res = evaluate_models({"transformer": model.eval()}, test, num_starts=args.num_starts)
        out["models"][name] = entry | {
            "best_val": hist["best_val"],
            "final_train_loss": hist["train_loss"][-1][1],
            "train_s": time.perf_counter() - t0,
            **res["transformer"],
        }
        print(name, train_seed, {k: res["transformer"][k] for k in METRIC_KEYS},
              file=sys.stderr, flush=True)  # fmt: skip
    return out


def seed_key(args: Args, names: list[str], train_seed: int) -> dict:
    """What a seed's file must match to be reused: everything but the run's own plumbing."""
    settings = {
        n: {"model": asdict(getattr(args, n).model), "train": train_key(getattr(args, n).train)}
        for n in names
    }
    return json_safe(
        {"seed_of_data": args.seed, "train_seed": train_seed, "names": names,
         "num_trajectories": args.num_trajectories, "num_starts": args.num_starts, **settings}
    )  # fmt: skip


def merged_path(args: Args) -> Path | None:
    """Where the merged record goes: ``--results``, else ``<results_dir>/summary.json``, else
    nowhere (printed only)."""
    if args.results:
        return Path(args.results)
    return Path(args.results_dir) / "summary.json" if args.results_dir else None


def measure(args: Args) -> dict[str, Any]:
    """Every setting of ``--settings`` trained once per training seed and scored on the test
    split; each seed's record is written (or read back, when its key matches) as it finishes."""
    known = ("paper", "paper_constant_lr", "ours")  # the Setting fields of Args
    names = [n for n in args.settings.split(",") if n]
    unknown = sorted(set(names) - set(known))
    if unknown:
        raise ValueError(f"unknown settings {unknown}; known: {', '.join(known)}")
    store = collect(ENV, args.num_trajectories, seed=args.seed, path=args.data_path)
    train, val, test = store.split(SPLIT, seed=args.seed)
    test_episodes = test.episodes().to(args.device)
    setup = {
        "env": ENV,
        "data_seed": args.seed,
        "num_trajectories": args.num_trajectories,
        "split": list(SPLIT),
        "test_episodes": int(test_episodes.batch_size[0]),
        "num_starts": args.num_starts,
        "settings": names,
    }
    seeds = parse_seeds(args.train_seeds)
    merged = merged_path(args)
    per_seed, parts = [], []
    for train_seed in seeds:
        key = seed_key(args, names, train_seed)
        path = Path(args.results_dir) / f"seed{train_seed}.json" if args.results_dir else None
        done = read_result(path, key) if path is not None else None
        if done is not None:
            print(f"training seed {train_seed}: from {path}", file=sys.stderr, flush=True)
            per_seed.append(done["result"])
        else:
            t0 = time.perf_counter()
            result = run_seed(args, names, train_seed, train, val, test_episodes)
            per_seed.append(result)
            if path is not None:
                path.parent.mkdir(parents=True, exist_ok=True)
                record = {"key": key, "setup": setup, "result": result}
                prov = provenance({"args": args}, device=args.device, quick=args.quick)
                prov["wall_s"] = time.perf_counter() - t0
                write_record(path, record, prov, seed_tables(json_safe(record)))
        if path is not None and merged is not None:
            parts.append(Path(os.path.relpath(path, merged.parent)).as_posix())
    out: dict[str, Any] = {
        "threads": args.threads,
        "train_seeds": seeds,
        "setup": setup,
        "per_seed": per_seed,
        "across_seeds": across_seeds(per_seed, (*METRIC_KEYS, "best_val", "train_s")),
    }
    return out | ({"parts": parts} if parts else {})


# -- the tables: every figure from the result -----------------------------------------------


def _n(count: int, word: str, plural: str | None = None) -> str:
    """``count`` and ``word``, in the plural (default ``word + "s"``) unless one."""
    return f"{count} {word if count == 1 else plural or word + 's'}"


def _model_words(m: Mapping[str, Any]) -> str:
    """A WorldModelConfig (as its dict), in words."""
    layout = {"interleaved": "interleaved x_t, u_t tokens", "step": "one token per step"}
    pos = {"learned": "learned positions", "rope": "rotary positions"}
    return (
        f"{_n(m['n_layer'], 'layer')}, {_n(m['n_head'], 'head')}, {m['n_embd']} wide, context "
        f"{_n(m['context_length'], 'step')}; {layout.get(m['layout'], m['layout'])} with "
        f"{pos.get(m['pos'], m['pos'])}, dropout {g(m['dropout'])}"
    )


def _train_words(t: Mapping[str, Any]) -> str:
    """A TrainConfig (as its dict), in words: the optimizer and the lr schedule it runs."""
    cfg = TrainConfig(**{f.name: t[f.name] for f in dataclasses.fields(TrainConfig) if f.name in t})
    clip = f"gradient norm clipped at {g(cfg.grad_clip)}" if cfg.grad_clip else "no clipping"
    betas = ", ".join(g(b) for b in cfg.betas)
    head = (
        f"AdamW (weight decay {g(cfg.weight_decay)}, betas {betas}, {clip}), {cfg.steps} "
        f"steps of {cfg.batch_size} windows, "
    )
    first, last = lr_at(0, cfg), lr_at(cfg.steps - 1, cfg)
    if cfg.warmup_steps >= cfg.steps:
        return head + (
            f"a linear warm-up over {cfg.warmup_steps} steps, longer than the run: the lr "
            f"climbs from {g(first)} to {g(last)} and never reaches its peak {g(cfg.lr)}"
        )
    warm = f"a linear warm-up over {cfg.warmup_steps} steps to " if cfg.warmup_steps else ""
    if cfg.min_lr is None:
        return head + (
            f"{warm}lr {g(cfg.lr)}, then constant" if warm else f"constant lr {g(cfg.lr)}"
        )
    decay = f"a cosine decay to {g(cfg.min_lr)}"
    return head + (f"{warm}lr {g(cfg.lr)}, then {decay}" if warm else f"lr {g(cfg.lr)}, {decay}")


def _settings_text(setup: Mapping[str, Any], runs: Sequence[Mapping[str, Any]]) -> list[str]:
    """Each setting's model and training, from the first run that holds it."""
    out = []
    for name in setup["settings"]:
        entry = next((r["models"][name] for r in runs if name in r["models"]), None)
        if entry is not None:
            out.append(
                f"- `{name}`: {_model_words(entry['model'])}; {_train_words(entry['train'])}."
            )
    return out


def _data_words(setup: Mapping[str, Any]) -> str:
    split = "/".join(f"{100 * f:g}" for f in setup["split"])
    return (
        f"{setup['env']}, {setup['num_trajectories']} random-action trajectories of data seed "
        f"{setup['data_seed']} (split {split} by trajectory); every setting is scored open loop "
        f"on {_n(setup['test_episodes'], 'test trajectory', 'test trajectories')} from "
        f"{_n(setup['num_starts'], 'start point')}"
    )


def _seed_rows(runs: Sequence[Mapping[str, Any]], names: Sequence[str]) -> list[list[str]]:
    """One row per (setting, training seed): the seed's own values (a diverged run: dashes)."""
    return [
        [name, str(r["train_seed"]), *(g(r["models"][name].get(k)) for k, _ in COLUMNS)]
        for name in names
        for r in runs
        if name in r["models"]
    ]


def _diverged(runs: Sequence[Mapping[str, Any]], names: Sequence[str]) -> list[str]:
    return [
        f"- `{name}` diverged at training seed {r['train_seed']} ({r['models'][name]['error']}): "
        "no metrics; it counts in no mean."
        for name in names
        for r in runs
        if "error" in r["models"].get(name, {})
    ]


def _comparisons(across: Mapping[str, Any], names: Sequence[str]) -> list[str]:
    """Every two settings with intervals, compared on :data:`COMPARED` by the shared
    two-sided rule (:func:`tdm_mbrl.stats.overlap`); a setting of one seed is named once."""
    heading, ran = dict(COLUMNS), [n for n in names if n in across]
    single = [n for n in ran if any(s["ci95"] is None for s in across[n].values())]
    out = []
    for a, b in itertools.combinations([n for n in ran if n not in single], 2):
        said = [
            f"{heading[k]} {pm(across[a][k]['mean'], across[a][k]['ci95'])} against "
            f"{pm(across[b][k]['mean'], across[b][k]['ci95'])}"
            + overlap(across[a][k]["mean"], across[a][k]["ci95"],
                      across[b][k]["mean"], across[b][k]["ci95"])
            for k in COMPARED
            if k in across[a] and k in across[b]
        ]  # fmt: skip
        if said:
            out.append(f"- `{a}` against `{b}`: " + " ".join(said))
    if single:
        listed = ", ".join(f"`{n}`" for n in single)
        out.append(
            f"- {listed}: one training seed's values only, so no interval: compared with no "
            "other setting."
        )
    return out


def tables(result: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The blocks of the merged record, worded from ``result`` alone: one row per setting
    with each metric's mean ± 95 % CI half-width over the training seeds (the value alone for
    one seed), the settings as they ran, every two settings compared across seeds with the
    shared two-sided rule (:func:`tdm_mbrl.stats.overlap`), the per-seed values where there
    are several seeds, and the seeds used."""
    setup, runs, across = result["setup"], result["per_seed"], result["across_seeds"]
    names, seeds = setup["settings"], result["train_seeds"]

    def cell(name: str, key: str) -> str:
        s = across.get(name, {}).get(key)
        return g(None) if s is None else pm(s["mean"], s["ci95"])

    rows = [[name, *(cell(name, k) for k, _ in COLUMNS)] for name in names]
    text = [
        f"{_data_words(setup)}, once per training seed ({seed_ranges(seeds)}). Each cell is "
        "the mean over the seeds ± the half-width of its 95 % confidence interval (Student's "
        "t); a single seed shows its value alone. Every error is lower-better, the valid "
        "horizon higher-better. The settings:",
        *_settings_text(setup, runs),
    ]
    notes = _comparisons(across, names) + _diverged(runs, names)
    cols = ["setting", *(h for _, h in COLUMNS)]
    out = [block(cols, rows, text=text, notes=notes)]
    if len(runs) > 1:
        out.append(
            block(["setting", "training seed", *(h for _, h in COLUMNS)],
                  _seed_rows(runs, names), text=["Per training seed:"])
        )  # fmt: skip
    out.append(
        block(
            ["seeds", "used for"],
            [[seed_ranges(seeds), "training seeds: initial weights and windows"],
             [str(setup["data_seed"]), "the data and its split"]],
            topics=["seeds"],
        )
    )  # fmt: skip
    return out


def seed_tables(record: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The block of one training seed's record (``key``, ``setup``, ``result``): one row per
    setting with that seed's values, and the settings as they ran."""
    setup, run = record["setup"], record["result"]
    names = setup["settings"]
    text = [
        f"{_data_words(setup)}; training seed {run['train_seed']}. The settings:",
        *_settings_text(setup, [run]),
    ]
    rows = [row[:1] + row[2:] for row in _seed_rows([run], names)]
    cols = ["setting", *(h for _, h in COLUMNS)]
    return [block(cols, rows, text=text, notes=_diverged([run], names))]


def main(argv: Sequence[str] | Args | None = None) -> dict[str, Any]:
    """Parse ``argv`` (or take ``Args`` as they are), measure, write the merged record where
    :func:`merged_path` says and print it as the last stdout line; returns the record."""
    return run_benchmark(measure, Args, argv, presets=PRESETS, results=merged_path, tables=tables)


if __name__ == "__main__":
    main()
