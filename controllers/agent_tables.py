"""The tables and sentences an agent loop's record shows: ``examples/mbpo.py``'s learning
curve, and ``examples/plan_with_value.py``'s seeds together beside a like-for-like MBPO-style
run and the published returns. Each is built from the record's own data when the run writes
it, worded by the shared rules of :mod:`tdm_mbrl.stats`, so ``benchmarks/report.py`` renders
them without knowing either schema.
"""

from __future__ import annotations

import json
from pathlib import Path

from tdm_mbrl.records import block, figure
from tdm_mbrl.stats import f1, f2, g, in_interval, mean_ci95, overlap, pm, seed_ranges


def mbpo_tables(result: dict, learned_reward: bool) -> list[dict]:
    """The blocks of the record: the return per evaluation point (mean, 95 % CI and each
    seed's mean over the training seeds), what scores the imagined steps, the published
    returns against the last point (worded by :func:`tdm_mbrl.stats.in_interval`), what the
    first point measures, the policy's latency, the learning curve and the reset seeds."""
    ev, seeds, args = result["eval_returns"], result["seeds"], result["args"]
    over = (f"mean over training seeds {seed_ranges(seeds)}" if len(seeds) > 1
            else f"training seed {seed_ranges(seeds)}")  # fmt: skip
    rows = [
        [f"mean return over eval seeds {result['eval_seeds']}, {over}", *(f1(r["mean"]) for r in ev)],
        ["95 % CI over the seeds (±)", *(f1(r["ci95"]) for r in ev)],
        [f"seeds {' / '.join(map(str, seeds))}",
         *(" / ".join(f"{v:.0f}" for v in r["per_seed"]) for r in ev)],
    ]  # fmt: skip
    notes = [
        "- Imagined steps are scored by the model's learned reward and ended by its learned "
        "termination."
        if learned_reward
        else "- Imagined steps are scored by the task's exact reward (the model learns only the "
        "dynamics), while model-free agents learn from the reward they observe: a comparison "
        "with them is not like for like."
    ]
    last = ev[-1]
    if result["anchors"]:
        notes.append(
            f"- Published returns (the run's JSON) against the agent's "
            f"{pm(last['mean'], last['ci95'], f1)} at {last['steps']} real steps:"
        )
    for an in result["anchors"]:
        where = in_interval(an["return"], last["mean"], last["ci95"], "the agent's")
        notes.append(
            f"  - {an['label']} ({an['env']}, {an['steps']} steps): {g(an['return'], 4)}, {where}."
        )
    first = ev[0]
    if first["steps"] == args["init_random_steps"]:
        utd, frames = args["sac"]["utd"], args["frames_per_batch"]
        notes.append(
            f"- The {first['steps']}-step point is the actor after the {args['init_random_steps']} "
            f"random steps, one model fit ({args['first_fit']['steps']} steps) and the first "
            f"{utd * frames} SAC updates ({utd} per real step on the {frames}-step batch that "
            f"reached {first['steps']})."
        )
    threads = f"{result['threads']} thread{'s' if result['threads'] != 1 else ''}"
    notes.append(
        f"- The learned policy acts in {f2(result['ms_per_action'])} ms per step (median, one "
        f"observation, {threads}); the run took {result['wall_s']:.0f} s."
    )
    steps = ["real env steps", *(str(r["steps"]) for r in ev)]
    curve = figure("learning_curve.png", f"{result['env']} learning curve", embed=True)
    env = result["env"]
    seed_rows = [[result["eval_seeds"], f"reported: the {env} agent's evaluations"],
                 [result["train_reset_seeds"], f"the {env} agent's training resets"]]  # fmt: skip
    return [
        block(steps, rows if len(seeds) > 1 else rows[:1], notes=notes),
        block(figures=[curve]),
        block(["seeds", "used for"], seed_rows, topics=["seeds"]),
    ]


def like_for_like_mbpo(out_dir: str | Path, run: dict) -> tuple[str, dict] | None:
    """The MBPO-style record (``examples/mbpo.py``) beside ``out_dir`` (``../mbpo/*.json`` or
    ``../mbpo/<run>/results.json``) made like for like with ``run``, a seed's record: the
    same env, evaluation seeds, random steps and evaluation interval. Returns its path relative to ``out_dir``'s parent and the record,
    or None."""
    folder = Path(out_dir).parent / "mbpo"
    config = run["provenance"]["config"]
    # A record beside the others, or a run's own out-dir (its results.json and figure).
    for path in sorted([*folder.glob("*.json"), *folder.glob("*/results.json")]):
        other = json.loads(path.read_text())
        a = other.get("args") or {}
        same = (other.get("env"), other.get("eval_seeds"), a.get("init_random_steps"),
                a.get("eval_every")) == (run["env"], run["eval_seeds"],
                                         config["init_random_steps"], config["eval_every"])  # fmt: skip
        if same and other.get("eval_returns"):
            return path.relative_to(folder.parent).as_posix(), other
    return None


#: What each part of a value-guided seed's ``cost_s`` is, in the loop's order.
COST_LABELS = {
    "random": "random-action steps",
    "planner": "planner steps (training episodes)",
    "refit": "world-model fits (the first fit and the refits)",
    "branches": "imagined branches",
    "sac": "SAC updates",
    "checkpoint": "checkpoints",
    "eval_planner": "evaluation: planner",
    "eval_actor": "evaluation: actor",
}


def seed_cost_tables(run: dict) -> list[dict]:
    """The block of one value-guided seed's record (``examples/plan_with_value.py``): the
    loop's time by part (``cost_s``, summed over every process that ran it), each part's
    share, per 1000 of its real steps or per evaluation, and its last checkpoint's size."""
    config, cost = run["provenance"]["config"], run["cost_s"]
    random_steps = min(config["init_random_steps"], run["real_steps"])
    per = {"random": random_steps, "planner": run["real_steps"] - random_steps}
    evaluations, total = len(run["curve"]), sum(cost.values())
    seed = run["seed"]
    text = [
        f"{run['env']}, training seed {seed}{' (a tuning seed)' if seed >= 1000 else ''}: "
        f"{g(run['real_steps'])} real steps of which {g(random_steps)} random, "
        f"{g(evaluations)} evaluation(s) on reset seeds {run['eval_seeds']}, "
        f"{g(run['provenance'].get('threads'))} thread(s); the loop's own time {total:.0f} s."
    ]
    rows = []
    for part, label in COST_LABELS.items():
        if part not in cost:
            continue
        if part in per:
            unit = f"{1000 * cost[part] / per[part]:.1f} per 1000 steps" if per[part] else "–"
        elif part.startswith("eval_") and evaluations:
            unit = f"{cost[part] / evaluations:.1f} per evaluation"
        else:
            unit = "–"
        rows.append([label, f"{cost[part]:.1f}", f"{100 * cost[part] / total:.1f} %", unit])
    notes = []
    if run.get("checkpoints"):
        last = run["checkpoints"][-1]
        notes.append(f"- The loop's checkpoint at {last['steps']} real steps: "
                     f"{last['bytes'] / 2**20:.1f} MiB, written in {last['seconds']:.2f} s.")  # fmt: skip
    if run.get("resumed_at"):
        notes.append(f"- Resumed at real steps {run['resumed_at']}: the time of every process "
                     "is summed, the killed ones' unsaved work excluded.")  # fmt: skip
    return [block(["part", "seconds", "share of the loop", "seconds per unit"], rows,
                  text=text, notes=notes)]  # fmt: skip


def value_planner_tables(
    runs: list[dict],
    reference: tuple[str, dict] | None,
    anchors: list[dict],
    folder: str | Path,
) -> list[dict]:
    """The blocks of the seeds together (``summary.json``): planner and actor per evaluation
    point, mean and 95 % CI over the training seeds and each seed's mean, the reference
    MBPO-style run's and the published returns at the same real steps, the sentences about
    them (worded by the rules of :mod:`tdm_mbrl.stats`), the learning curve and the saved
    models (paths relative to ``folder``, the out-dir), and each seed's reset seeds."""
    runs = sorted(runs, key=lambda r: r["seed"])
    env, points = runs[0]["env"], min(len(r["curve"]) for r in runs)
    steps = [runs[0]["curve"][i]["steps"] for i in range(points)]
    per = {
        name: [[r["curve"][i][name]["mean"] for r in runs] for i in range(points)]
        for name in ("planner", "actor")
    }
    rel, ref = reference or ("", {})
    ref_at = {e["steps"]: e for e in ref.get("eval_returns", [])}
    rows = _value_rows(runs, steps, per, (rel, ref_at), anchors)
    st = runs[0]["planner_settings"]
    over = (f"mean ± 95 % CI over training seeds {seed_ranges([r['seed'] for r in runs])}"
            if len(runs) > 1 else f"training seed {runs[0]['seed']} alone (no interval yet)")  # fmt: skip
    text = (
        f"Mean return over eval seeds {runs[0]['eval_seeds']} (never used in training), {over}, "
        f"each {len(runs[0]['curve'][0]['planner']['returns'])} episodes; the planner: MPPI, "
        f"H={st['horizon']}, N={st['num_samples']}, gamma {st.get('gamma', 1.0)}, "
        f"{st.get('prior_samples', 0)} prior candidates:"
    )
    notes = _value_notes(runs, steps, per, ref_at)
    folder = Path(folder)
    saved = [figure(path, f"seed {r['seed']} {what.replace('_', ' ')}")
             for r in runs for what, path in r.get("models", {}).items()
             if (folder / path).is_file()]  # fmt: skip
    out = [block(["real env steps", *(str(x) for x in steps)], rows, text=[text], notes=notes)]
    if saved:
        out.append(block(figures=saved, label="Saved, to replay the planner"))
    if (folder / "learning_curve.png").is_file():
        curve = figure("learning_curve.png", "planner and actor learning curves", embed=True)
        out.append(block(figures=[curve]))
    seed_rows = []
    for r in runs:
        seed_rows += [
            [r["eval_seeds"], f"reported: the {env} value-guided planner's and actor's evaluations"],
            [r["train_reset_seeds"], f"the {env} value-guided run's training resets (its seed {r['seed']})"],
        ]  # fmt: skip
    return [*out, block(["seeds", "used for"], seed_rows, topics=["seeds"])]


def _value_rows(
    runs: list[dict],
    steps: list[int],
    per: dict[str, list[list[float]]],
    reference: tuple[str, dict],
    anchors: list[dict],
) -> list[list[str]]:
    """The rows of :func:`value_planner_tables`: planner and actor (with each seed's mean),
    the reference run at the same real steps and the published returns."""
    rel, ref_at = reference
    seeds = " / ".join(str(r["seed"]) for r in runs)
    rows = []
    for name, label in (("planner", "MPPI + value + prior"), ("actor", "SAC actor alone")):
        rows.append([label, *(pm(*mean_ci95(v), f1) for v in per[name])])
        if len(runs) > 1:
            rows.append(
                [f"  seeds {seeds}", *(" / ".join(f"{x:.0f}" for x in v) for v in per[name])]
            )
    if ref_at:
        rows.append([f"MBPO-style SAC (`{rel}`)", *(pm(ref_at[s]["mean"], ref_at[s]["ci95"], f1)
                                                    if s in ref_at else "" for s in steps)])  # fmt: skip
    for label in sorted({a["label"] for a in anchors if a["steps"] in steps}):
        at = {a["steps"]: a["return"] for a in anchors if a["label"] == label}
        rows.append([f"{label} (published)", *(g(at[s], 4) if s in at else "" for s in steps)])
    return rows


def _value_notes(
    runs: list[dict], steps: list[int], per: dict[str, list[list[float]]], ref_at: dict
) -> list[str]:
    """The sentences under :func:`value_planner_tables`'s table: planner against its actor
    and against the reference run at the last point, cut branches, checkpoints and time."""
    ahead = [s for s, p, a in zip(steps, per["planner"], per["actor"], strict=True)
             if mean_ci95(p)[0] > mean_ci95(a)[0]]  # fmt: skip
    notes = [
        f"- The planner's mean is above its own actor's at {len(ahead)} of {len(steps)} points"
        + (f" ({', '.join(map(str, ahead))})." if ahead else ".")
    ]
    if steps[-1] in ref_at:
        mean, half = mean_ci95(per["planner"][-1])
        at = ref_at[steps[-1]]
        side = "at or above" if mean >= at["mean"] else "below"
        against = (
            overlap(mean, half, at["mean"], at.get("ci95"))
            if len(runs) > 1
            else "; the one seed is "
            + in_interval(mean, at["mean"], at.get("ci95"), "MBPO's", len(at["per_seed"]))
            + "."
        )
        notes.append(
            f"- At {steps[-1]} real steps: planner {pm(mean, half, f1)}, MBPO-style "
            f"{pm(at['mean'], at['ci95'], f1)}: the planner's mean is {side} MBPO's" + against
        )
    if all("cut_branches" in r for r in runs):
        cut = " / ".join(str(r["cut_branches"]) for r in runs)
        notes.append(f"- Branches cut by a non-finite prediction, per seed: {cut}.")
    sizes = [r["checkpoints"][-1] for r in runs if r.get("checkpoints")]
    if sizes:
        notes.append(
            f"- The loop's checkpoint at {sizes[0]['steps']} real steps: "
            + " / ".join(f"{c['bytes'] / 2**20:.1f} MiB in {c['seconds']:.2f} s" for c in sizes)
            + " per seed."
        )
    if all("cost_s" in r for r in runs):
        walls = " / ".join(f"{r['wall_s']:.0f}" for r in runs)
        notes.append(f"- The loop's own time per seed (every process that ran it): {walls} s.")
    else:
        walls_ = [r["wall_s"] for r in runs]
        threads = sorted({r["provenance"].get("threads") for r in runs})
        each = (
            f" ({threads[0]} thread{'s' if threads[0] != 1 else ''} each)"
            if len(threads) == 1
            else ""
        )
        notes.append(f"- One training seed took {min(walls_):.0f}–{max(walls_):.0f} s{each}.")
    return notes
