"""Per-run result files of a multi-seed experiment: their keys, reuse-or-run, and the
assembling of the runs across training seeds.

An experiment that trains several models on one dataset over several training seeds (such as
``examples/reproduce_paper.py``) writes each (system, model, training seed) result to a file
of its own as soon as it is scored, keyed by everything that made it: the data, its split and
the evaluation (:func:`data_key`), the model's full config and its training
(:func:`run_key`). A rerun with the same settings reads the file back (:func:`reuse_or_run`)
instead of training and scoring again; a changed setting runs again. The per-seed results are
then assembled: each model's metrics across the seeds that ran it (:func:`models_across_seeds`)
and each planning seed's closed loop next to its references (:func:`loops_across_seeds`).

Example:
    >>> import tempfile
    >>> with tempfile.TemporaryDirectory() as tmp:
    ...     path, key = Path(tmp) / "run.json", {"seed": 0}
    ...     first = reuse_or_run(path, key, lambda: {"mse_1": 0.5}, "run", quick=True)
    ...     again = reuse_or_run(path, key, lambda: {"mse_1": 9.0}, "run", quick=True)
    run: from ...run.json
    >>> first == again == {"mse_1": 0.5}
    True
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase

from tdm_mbrl.cache import train_key, train_or_load
from tdm_mbrl.data import EpisodeStore
from tdm_mbrl.evaluate import METRIC_KEYS, across_seeds, evaluate_models, paired_difference
from tdm_mbrl.provenance import provenance
from tdm_mbrl.records import block, figure, json_safe, read_result, write_json
from tdm_mbrl.stats import (
    f1,
    f2,
    g,
    in_interval,
    overlapping,
    pm,
    ratio_claim,
    seed_ranges,
    signed,
    verdict,
)
from tdm_mbrl.train import TrainConfig

__all__ = [
    "ModelRun",
    "closed_loop_key",
    "data_key",
    "keep_closed_loop",
    "loops_across_seeds",
    "models_across_seeds",
    "report_blocks",
    "reuse_or_run",
    "run_key",
    "run_version",
    "save_run",
    "scores_on_file",
    "train_and_score",
]


def data_key(
    env_id: str,
    data_seed: int,
    num_trajectories: int,
    episode_steps: int,
    split: Sequence[float],
    evaluation: Mapping[str, Any],
) -> dict[str, Any]:
    """What every result of one system shares in its key: the data, its split and the
    open-loop evaluation's settings.

    Example:
        >>> data_key("Pendulum-v1", 0, 2000, 200, [0.9, 0.05, 0.05], {"num_starts": 512})["env"]
        'Pendulum-v1'
    """
    return {
        "env": env_id, "data_seed": data_seed, "num_trajectories": num_trajectories,
        "episode_steps": episode_steps, "split": list(split), "evaluation": dict(evaluation),
    }  # fmt: skip


def run_key(dkey: Mapping[str, Any], model: Any, train: TrainConfig) -> dict[str, Any]:
    """The key of one (system, model, training seed) result file: the data key, the model's
    config (``model.config_dict()``) and its training (:func:`~tdm_mbrl.cache.train_key`,
    the training seed included)."""
    return json_safe(dict(dkey) | {"model": model.config_dict(), "train": train_key(train)})


def closed_loop_key(
    dkey: Mapping[str, Any],
    closed_loop: Mapping[str, Any],
    num_envs: int,
    runs: Sequence[ModelRun] | None = None,
    fine: TrainConfig | None = None,
) -> dict[str, Any]:
    """The key of a closed loop's file: the data key, the loop's settings and its envs per
    pass; for a loop through one training seed's models also their result keys (``runs``)
    and the refit rounds' training ``fine`` (without them: the references' file)."""
    models = (
        {} if runs is None else {"runs": {r.name: r.key for r in runs}, "fine": train_key(fine)}
    )
    return json_safe(dict(dkey) | models | {"closed_loop": dict(closed_loop), "num_envs": num_envs})


def save_run(
    path: str | Path,
    key: Any,
    result: Mapping[str, Any],
    device: str = "cpu",
    quick: bool = False,
    **extra: Any,
) -> None:
    """Write one run's file: its ``key``, its ``result``, any ``extra`` entries (a
    checkpoint's path, the training time) and its provenance."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    prov = provenance({"key": key}, device=device, quick=quick)
    write_json(path, {"key": key, "result": result, **extra, "provenance": prov})


def reuse_or_run(
    path: str | Path,
    key: Any,
    run: Callable[[], dict[str, Any]],
    label: str,
    device: str = "cpu",
    quick: bool = False,
) -> dict[str, Any]:
    """The result at ``path`` if it was made with the settings ``key`` (saying so under
    ``label``), else ``run()``'s, written there with :func:`save_run`."""
    done = read_result(path, key)
    if done is not None:
        print(f"{label}: from {path}", flush=True)
        return done["result"]
    result = run()
    save_run(path, key, result, device=device, quick=quick)
    return result


@dataclass
class ModelRun:
    """One (system, model, training seed) run: its untrained model, its training and its
    result file.

    Example:
        >>> from tdm_mbrl.world_model import TransformerWorldModel, WorldModelConfig
        >>> model, train = TransformerWorldModel(WorldModelConfig(3, 1)), TrainConfig(seed=0)
        >>> key = run_key({"env": "Pendulum-v1"}, model, train)
        >>> run = ModelRun("transformer", model, train, key, Path("runs/transformer_seed0.json"))
        >>> run.key["train"]["seed"], run.fit
        (0, {})
    """

    name: str
    model: Any
    """the untrained model (a DynamicsModel), its initial weights part of its checkpoint's key"""
    train: TrainConfig
    key: dict[str, Any]
    """the result file's key (:func:`run_key`)"""
    path: Path
    """the result file"""
    fit: dict[str, Any] = field(default_factory=dict)
    """more arguments of :func:`~tdm_mbrl.cache.train_or_load` (an ensemble's ``fit``)"""
    rng: torch.Tensor | None = None
    """the torch RNG state the run trains from (None: as it is)"""


def train_and_score(
    runs: Sequence[ModelRun],
    train_data: EpisodeStore,
    val_data: EpisodeStore,
    test_td: TensorDictBase,
    eval_kw: Mapping[str, Any],
    model_dir: str | Path,
    train_seed: int,
    need_models: bool = True,
    seconds: dict[str, float] | None = None,
    device: str = "cpu",
    quick: bool = False,
    controls: Mapping[str, Any] | None = None,
) -> dict[str, dict[str, Any]]:
    """One training seed's runs, each trained or reused from ``model_dir``
    (:func:`~tdm_mbrl.cache.train_or_load`), then scored open loop on ``test_td``
    (:func:`~tdm_mbrl.evaluate.evaluate_models` with ``eval_kw``) and written to its result
    file (:func:`save_run`) as soon as it is scored, so a run cut short resumes from the files.
    A run whose result is on file is read back, and its model loaded only where
    ``need_models``. ``seconds`` gets each run's training and scoring time. The ``controls``
    (fitted models such as the constant predictor) are cheap to score: they are scored again
    every time, beside the runs.

    Returns ``models`` and ``histories`` (of the loaded models), ``checkpoints`` and
    ``results`` (of every run), each by run name."""
    seconds = {} if seconds is None else seconds
    out: dict[str, dict[str, Any]] = {"models": {}, "histories": {}, "checkpoints": {},
                                      "results": {}}  # fmt: skip
    for run in runs:
        label = f"{run.name} (training seed {train_seed})"
        if run.rng is not None:
            torch.set_rng_state(run.rng)
        done = read_result(run.path, run.key)
        if done is not None and not need_models:
            print(f"{label}: from {run.path}", flush=True)
            out["results"][run.name], out["checkpoints"][run.name] = (
                done["result"], done["checkpoint"],
            )  # fmt: skip
            seconds[f"train_{run.name}_s{train_seed}"] = done["train_seconds"]
            continue
        t0 = time.perf_counter()
        model, info = train_or_load(run.model.to(device), train_data, run.train, model_dir,
                                    val_data=val_data, **run.fit)  # fmt: skip
        train_s = 0.0 if info["reused"] else time.perf_counter() - t0
        seconds[f"train_{run.name}_s{train_seed}"] = train_s
        print(f"{label}: {'reused' if info['reused'] else 'trained'} {info['path']}", flush=True)
        out["models"][run.name], history = model.eval(), info["history"]
        checkpoint = {"path": info["path"], "reused": info["reused"]}
        out["checkpoints"][run.name] = checkpoint
        # A vectorized ensemble trains as one model with one history (an ensemble cached
        # before that kept one per member: the first member's stands for it). The
        # transformer ensemble's history holds its members' mean curves.
        out["histories"][run.name] = (
            history[0] if isinstance(history, list) and history else history
        )
        if done is not None:
            out["results"][run.name] = done["result"]
            continue
        t0 = time.perf_counter()
        result = evaluate_models({run.name: model}, test_td, **eval_kw)[run.name]
        out["results"][run.name] = result | {"params": model.num_params()}
        seconds[f"evaluate_{run.name}_s{train_seed}"] = time.perf_counter() - t0
        save_run(run.path, run.key, scores_on_file(out["results"][run.name]), device=device,
                 quick=quick, checkpoint=checkpoint, train_seconds=train_s)  # fmt: skip
    controls = dict(controls or {})
    for name, r in evaluate_models(controls, test_td, **eval_kw).items() if controls else ():
        out["results"][name] = r | {"params": controls[name].num_params()}
    out["models"] |= controls
    return out


def scores_on_file(result: Mapping[str, Any]) -> dict[str, Any]:
    """A model's scores (:func:`~tdm_mbrl.evaluate.evaluate_models`'s, with ``details``) as
    its result file keeps them: everything tables and figures read, without the rollouts
    themselves (``paper``'s ``pred``, ``true`` and ``mask``: megabytes per model, which the
    figures redraw from the models)."""
    paper = {k: v for k, v in result["paper"].items() if k not in ("pred", "true", "mask")}
    return dict(result) | {"paper": paper}


def models_across_seeds(per_seed: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per model: :func:`~tdm_mbrl.evaluate.across_seeds` flattened into a table's keys: each
    metric's mean over the seeds that ran it, ``"<metric>_ci95"`` (None for one seed),
    ``"<metric>_per_seed"``, the seed count and the parameter count.

    Example:
        >>> runs = [{"models": {"m": {"mse_1": v, "params": 10}}} for v in (1.0, 3.0)]
        >>> m = models_across_seeds(runs)["m"]
        >>> m["seeds"], m["params"], m["mse_1"], m["mse_1_per_seed"]
        (2, 10, 2.0, [1.0, 3.0])
    """
    stats = across_seeds(per_seed, METRIC_KEYS)
    out: dict[str, dict[str, Any]] = {}
    for name, metrics in stats.items():
        ran = [r["models"][name] for r in per_seed if name in r["models"]]
        out[name] = {"seeds": len(ran), "params": ran[0]["params"]}
        for key, st in metrics.items():
            out[name] |= {
                key: st["mean"],
                f"{key}_ci95": st["ci95"],
                f"{key}_per_seed": st["values"],
            }
    return out


def loops_across_seeds(
    loops: Sequence[Mapping[str, Any]], reference: Mapping[str, Any]
) -> dict[str, Any]:
    """Each planning seed's closed loop next to the references on the same reset seeds (``exact``
    dynamics, or None, and ``random``): the loops and references without their progress traces
    (the loop files keep them), the mean return and success rate over the planning seeds with
    their 95 % CI, and learned − exact return paired by reset seed, per planning seed and for
    the mean over planning seeds. Each loop holds its ``train_seed`` and its ``learned``
    summary (:meth:`~tdm_mbrl.controllers.closed_loop.ClosedLoopResult.summary`)."""
    bare = lambda r: r and {k: v for k, v in r.items() if k != "progress"}  # noqa: E731
    out: dict[str, Any] = {
        "train_seeds": [r["train_seed"] for r in loops],
        "per_seed": [dict(r) | {"learned": bare(r["learned"])} for r in loops],
        **{name: bare(r) for name, r in reference.items()},
    }
    if not loops:
        return out
    keys = ("mean", "success_rate", "ms_per_env_step")
    rows = [{"models": {"learned": {k: r["learned"][k] for k in keys}}} for r in loops]
    out["across_seeds"] = across_seeds(rows)["learned"]
    exact = reference.get("exact")
    if exact is not None and len(exact["returns"]) > 1:
        # Returns are negative on Pendulum: exact / learned >= 0.98 is "within 2 % of exact".
        seed_mean = np.mean([r["learned"]["returns"] for r in loops], axis=0)
        out["paired_learned_minus_exact"] = {
            "per_seed": {
                str(r["train_seed"]): paired_difference(r["learned"]["returns"], exact["returns"])
                for r in loops
            },
            "seed_mean": paired_difference(seed_mean, exact["returns"]),
            "exact_over_learned": exact["mean"] / float(seed_mean.mean()),
        }
    return out


def keep_closed_loop(
    system: dict[str, Any], before: Mapping[str, Any], version: str | None = None
) -> dict[str, Any]:
    """``system`` (a report's entry for one system, rerun for its open loop alone) with the
    closed loop of its earlier entry ``before`` where that had one, named as carried over
    from the code version that ran it (``version`` where the entry names none), and that
    loop's figures.

    Example:
        >>> before = {"closed_loop": {"mean": -1.0}, "figures": ["f/closed_loop_returns.png"],
        ...           "provenance": {"code_version": "abc"}}
        >>> kept = keep_closed_loop({"figures": []}, before)
        >>> kept["closed_loop"], kept["figures"]
        ({'mean': -1.0, 'carried_over_from': 'abc'}, ['f/closed_loop_returns.png'])
    """
    if not before.get("closed_loop"):
        return system
    version = (before.get("provenance") or {}).get("code_version") or before.get(
        "code_version", version
    )
    loop = before["closed_loop"]
    loop_figures = ("closed_loop_", "refit_rounds")
    figures = [f for f in before.get("figures", []) if Path(f).name.startswith(loop_figures)]
    return system | {
        "closed_loop": loop | {"carried_over_from": loop.get("carried_over_from", version)},
        "figures": system["figures"] + figures,
    }


def run_version(path: str | Path) -> str | None:
    """The code version a result file records (None where it names none)."""
    try:
        return (json.loads(Path(path).read_text()).get("provenance") or {}).get("code_version")
    except (OSError, ValueError):
        return None


def _closed_loop_block(env_id: str, cl: Mapping[str, Any]) -> dict[str, Any]:
    settings = cl.get("settings") or {}
    rows, notes = [], []

    def row(name: str, c: Mapping[str, Any]) -> list[str]:
        return [name, f1(c.get("mean")), f1(c.get("median")), f1(c.get("min")),
                f2(c.get("success_rate")), f1(c.get("ms_per_step")),
                str(len(c.get("returns", [])))]  # fmt: skip

    for p in cl.get("per_seed", []):
        rows.append(row(f"learned, training seed {p['train_seed']}", p["learned"]))
    across = cl.get("across_seeds")
    if across and len(cl["per_seed"]) > 1:
        seeds = seed_ranges(cl["train_seeds"])
        rows.append([f"learned, mean over training seeds {seeds}",
                     pm(across["mean"]["mean"], across["mean"]["ci95"], f1), "", "",
                     pm(across["success_rate"]["mean"], across["success_rate"]["ci95"], f2),
                     "", ""])  # fmt: skip
    for name, label in (("exact", "exact dynamics, same planner"), ("random", "random actions")):
        if cl.get(name):
            rows.append(row(label, cl[name]))
    paired = cl.get("paired_learned_minus_exact") or {}
    for seed, d in paired.get("per_seed", {}).items():
        notes.append(f"- Learned (training seed {seed}) − exact, paired by reset seed: "
                     f"{signed(d['mean'])} ({signed(d['low'])} to {signed(d['high'])}): "
                     f"{verdict(d['low'], d['high'])}.")  # fmt: skip
    if "seed_mean" in paired:
        d, ratio = paired["seed_mean"], paired["exact_over_learned"]
        notes.append(f"- The mean over training seeds − exact, paired by reset seed: "
                     f"{signed(d['mean'])} ({signed(d['low'])} to {signed(d['high'])}): "
                     f"{verdict(d['low'], d['high'])}; exact ÷ learned {ratio:.3f}, "
                     f"{ratio_claim(ratio, d)}.")  # fmt: skip
    plan = [str(settings.get("planner", "")).upper()] + [
        f"{k.replace('_', ' ')} {settings[k]}"
        for k in ("horizon", "num_samples", "refit_rounds") if k in settings
    ]  # fmt: skip
    text = (f"{env_id} closed loop on the real env from reset seeds {settings.get('seeds', '–')} "
            f"({', '.join(x for x in plan if x)}; success: {cl.get('success', '–')}); the ± is "
            "the 95 % CI over training seeds:")  # fmt: skip
    cols = ["controller", "mean return", "median", "worst", "success rate", "ms/step", "episodes"]
    return block(cols, rows, text=[text], notes=notes)


def _against(env_id: str, r: Mapping[str, Any]) -> list[list[str]]:
    """Each model's metrics against the transformer's: a model of one training seed is set
    against the prediction interval of one more transformer seed, others by their intervals."""
    base = r["models"].get("transformer")
    out = []
    for name, m in r["models"].items() if base else ():
        if name == "transformer":
            continue
        for key, label in (("paper_median", "paper median"), ("mse_1", "MSE@1"),
                           ("mse_10", "MSE@10"), ("mse_30", "MSE@30")):  # fmt: skip
            a, ha, b, hb = base[key], base.get(f"{key}_ci95"), m[key], m.get(f"{key}_ci95")
            if a is None or b is None:
                continue
            if m.get("seeds", 1) == 1:
                where = in_interval(b, a, ha, "the transformer's", seeds=base.get("seeds"))
            elif ha is None or hb is None:
                where = "no interval (one seed)"
            elif overlapping(a, ha, b, hb):
                where = "intervals overlap: not distinguishable"
            else:
                where = f"{'above' if b > a else 'below'}, intervals apart"
            out.append([env_id, name, label, pm(a, ha), pm(b, hb), g(b / a) if a else "–", where])
    return out


def report_blocks(report: Mapping[str, Any], folder: str | Path) -> list[dict[str, Any]]:
    """The blocks of a report of systems (``{"systems": {env_id: system}}``) for its record
    in ``folder``: the open-loop table (cells: the mean ± the 95 % half-width over training
    seeds, and the code versions of each row's runs), then per system its closed loop with
    learned − exact paired by reset seed, each model's error on the first planning seed's
    episodes next to that on random data (also as sentences, topic ``on_policy``), and its
    figures."""
    keys = ("paper_median", "mse_1", "mse_10", "mse_30", "valid_horizon")
    rows, out, on_policy = [], [], []
    for env_id, r in report["systems"].items():
        for name, m in r["models"].items():
            versions = sorted({v for p in r["per_seed"]
                               for v in [(p.get("code_versions") or {}).get(name)] if v})  # fmt: skip
            reported = g(r["paper_reported_median"]) if name == "transformer" else ""
            cells = [pm(m[k], m.get(f"{k}_ci95") if m.get("seeds", 1) > 1 else None) for k in keys]
            rows.append([env_id, name, m.get("seeds", 1), reported, *cells,
                         ", ".join(v[:7] for v in versions) or "unknown"])  # fmt: skip
    cols = ["system", "model", "seeds", "paper median (reported)", "paper median", "MSE@1",
            "MSE@10", "MSE@30", "valid horizon", "code versions of its runs"]  # fmt: skip
    out.append(block(cols, rows))
    comparisons = [row for env_id, r in report["systems"].items() for row in _against(env_id, r)]
    if comparisons:
        cols = ["system", "model", "metric", "transformer", "model", "model ÷ transformer (means)",
                "model against the transformer"]  # fmt: skip
        text = "Each other model against the transformer (lower is better):"
        out.append(block(cols, comparisons, text=[text]))
    for env_id, r in report["systems"].items():
        cl = r.get("closed_loop") or {}
        if cl.get("carried_over_from"):
            out.append(block(text=[f"> **{env_id}'s closed loop was not rerun** with its open "
                                   f"loop: it is the run of code version "
                                   f"`{cl['carried_over_from'][:12]}`."]))  # fmt: skip
        loops = cl.get("per_seed") or []
        scores = loops[0].get("on_policy") if loops else None
        if scores:
            seed = loops[0]["train_seed"]
            metrics = ("mse_1", "mse_10", "mse_30", "valid_horizon")
            table = [[name, *[f"{g(on[k])} / {g(scores['random_test'][name][k])}" for k in metrics]]
                     for name, on in scores["planner_episodes"].items()]  # fmt: skip
            out.append(block(
                ["model", "MSE@1 planner / random", "MSE@10 planner / random",
                 "MSE@30 planner / random", "valid horizon planner / random"], table,
                text=[f"{env_id}, each model's error on the planner's closed-loop episodes "
                      f"(training seed {seed}) next to that on the random-action test set:"],
            ))  # fmt: skip
            for name, on in scores["planner_episodes"].items():
                off = scores["random_test"][name]
                times = on["mse_1"] / off["mse_1"] if off["mse_1"] else None
                on_policy.append(f"- {env_id}, {name} (training seed {seed}): MSE@1 "
                                 f"{g(on['mse_1'])} on the planner's states against "
                                 f"{g(off['mse_1'])} on random data ({g(times)}x); MSE@30 "
                                 f"{g(on['mse_30'])} against {g(off['mse_30'])}; valid horizon "
                                 f"{g(on['valid_horizon'])} against {g(off['valid_horizon'])}.")  # fmt: skip
        if cl.get("per_seed") or cl.get("random"):
            out.append(_closed_loop_block(env_id, cl))
        figs = [figure(Path(os.path.relpath(f, folder)), Path(f).stem.replace("_", " "))
                for f in r.get("figures", [])]  # fmt: skip
        if figs:
            out.append(block(figures=figs, text=[f"Figures, {env_id}:"]))
    if on_policy:
        out.append(block(text=on_policy, topics=["on_policy"]))
    return [*out, _seeds_block(report)]


def _seeds_block(report: Mapping[str, Any]) -> dict[str, Any]:
    """Per system, the data and training seeds of its models and its closed loops' reset
    seeds, for the page of seeds: a data seed >= 1000 is tuning data, never reported."""
    rows = []
    for env_id, r in report["systems"].items():
        data_seed = r["settings"]["data_seed"]
        what = ("a `reproduce_paper.py` run on tuning data, never reported" if data_seed >= 1000
                else "the models of the reported `reproduce_paper.py` tables")  # fmt: skip
        seeds = r["train_seeds"]
        rows.append([f"{env_id}: training seed{'s' if len(seeds) > 1 else ''} "
                     f"{seed_ranges(seeds)} on data seed {data_seed}", what])  # fmt: skip
        cl = r.get("closed_loop") or {}
        if cl.get("per_seed") or cl.get("random"):
            rows.append([f"{env_id}: reset seeds {cl['settings']['seeds']}",
                         "reported: `reproduce_paper.py` closed loops"])  # fmt: skip
    return block(["seeds", "used for"], rows, topics=["seeds"])
