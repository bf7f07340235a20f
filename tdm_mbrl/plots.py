"""Figures for open-loop evaluation and training (matplotlib).

The paper's figures: predicted vs true trajectory (Fig. 1), their difference (6a), the loss
accumulated over the rollout (6b), the histogram of per-trajectory MSE (4b), plus error vs
horizon for several models and training/validation loss curves. Every function saves a PNG and
returns its path.

Importing this module leaves matplotlib's backend alone: figures are written with
``fig.savefig``, which works under any backend, and matplotlib falls back to Agg by itself when
there is no display. Observation labels come from the caller, usually ``task.obs_names``
(:class:`tdm_mbrl.envs.Task`); without them the axes read ``x[i]``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import numpy as np

ArrayLike = Any  # numpy array, torch tensor or nested list


def _np(x: ArrayLike) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def _as_dict(preds: ArrayLike | Mapping[str, ArrayLike], name: str = "predicted") -> dict:
    if isinstance(preds, Mapping):
        return {k: _np(v) for k, v in preds.items()}
    return {name: _np(preds)}


def _save(fig: plt.Figure, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _time_axis(n: int, dt: float | None, start: int = 1) -> tuple[np.ndarray, str]:
    steps = np.arange(start, start + n)
    return (steps * dt, "time [s]") if dt else (steps, "step")


def _obs_labels(obs_names: Sequence[str] | None, o: int) -> list[str]:
    """One label per observation dim: ``obs_names`` (e.g. ``task.obs_names``) or ``x[i]``."""
    if obs_names is None:
        return [f"x[{i}]" for i in range(o)]
    if len(obs_names) != o:
        raise ValueError(f"{len(obs_names)} obs_names for {o} observation dims")
    return list(obs_names)


def _panels(
    true: ArrayLike,
    preds: ArrayLike | Mapping[str, ArrayLike],
    obs_names: Sequence[str] | None,
    dt: float | None,
) -> tuple[np.ndarray, dict, list[str], np.ndarray, Any, np.ndarray]:
    """A trajectory plot's checked inputs, labels, time axis and one gridded panel per
    observation dim, the bottom one labelled: ``(true, preds, names, time, fig, axes)``."""
    true, preds = _np(true), _as_dict(preds)
    if true.ndim != 2:
        raise ValueError(f"true trajectory must be (T, O), got shape {true.shape}")
    for k, v in preds.items():
        if v.shape != true.shape:
            raise ValueError(f"prediction {k!r} has shape {v.shape}, true is {true.shape}")
    t, o = true.shape
    time, xlabel = _time_axis(t, dt)
    fig, axes = plt.subplots(o, 1, figsize=(8, 1.9 * o + 0.6), sharex=True, squeeze=False)
    for ax in axes[:, 0]:
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel(xlabel)
    return true, preds, _obs_labels(obs_names, o), time, fig, axes


def plot_trajectory(
    true: ArrayLike,
    preds: ArrayLike | Mapping[str, ArrayLike],
    path: str | Path,
    obs_names: Sequence[str] | None = None,
    dt: float | None = None,
    title: str | None = None,
    difference: bool = False,
) -> Path:
    """Predicted vs true open-loop trajectory, one panel per observation dim (paper Fig. 1),
    or with ``difference`` the prediction minus the truth (paper Fig. 6a).

    Args:
        true: ``(T, O)`` true x_1..x_T.
        preds: ``(T, O)`` prediction, or ``{model name: (T, O)}`` to overlay several models.
        obs_names: ``O`` axis labels, e.g. ``task.obs_names``; ``x[i]`` when None.
        difference: draw ``pred - true`` about a zero line instead of both.
    """
    true, preds, names, time, fig, axes = _panels(true, preds, obs_names, dt)
    for i, ax in enumerate(axes[:, 0]):
        if difference:
            ax.axhline(0.0, color="black", lw=0.8)
        else:
            ax.plot(time, true[:, i], color="black", lw=2, label="true")
        for name, p in preds.items():
            y = p[:, i] - true[:, i] if difference else p[:, i]
            ax.plot(time, y, lw=1.3, ls="-" if difference else "--", label=name)
        ax.set_ylabel(f"Δ {names[i]}" if difference else names[i])
    axes[0, 0].legend(loc="upper right", fontsize=8, ncol=len(preds) + (not difference))
    default = "prediction − truth" if difference else "open-loop prediction vs truth"
    axes[0, 0].set_title(title or default)
    return _save(fig, path)


def plot_accumulated_loss(
    step_mse: ArrayLike | Mapping[str, ArrayLike],
    path: str | Path,
    dt: float | None = None,
    title: str | None = None,
) -> Path:
    """Squared error summed over the rollout so far (paper Fig. 6b).

    Args:
        step_mse: per-step MSE (over obs dims) ``(T,)`` for one trajectory, or ``(N, T)`` for
            many (the mean curve is drawn with a 10-90 % band); a dict overlays models.
            NaN (masked) steps add nothing.
    """
    curves = _as_dict(step_mse, "model")
    fig, ax = plt.subplots(figsize=(7, 4))
    for name, e in curves.items():
        acc = np.cumsum(np.nan_to_num(np.atleast_2d(e), nan=0.0), axis=-1)  # (N, T)
        time, xlabel = _time_axis(acc.shape[-1], dt)
        (line,) = ax.plot(time, acc.mean(0), lw=1.6, label=name)
        if acc.shape[0] > 1:
            lo, hi = np.percentile(acc, [10, 90], axis=0)
            ax.fill_between(time, lo, hi, color=line.get_color(), alpha=0.15)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("accumulated MSE")
    ax.set_title(title or "accumulated open-loop loss")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def plot_mse_histogram(
    per_traj: ArrayLike | Mapping[str, ArrayLike],
    path: str | Path,
    bins: int = 30,
    log_bins: bool | None = None,
    threshold: float | None = 5.0,
    title: str | None = None,
) -> Path:
    """Histogram of per-trajectory open-loop MSE, models overlaid on shared bins (Fig. 4b).

    Args:
        log_bins: log-spaced bins and x axis; by default when the values span over two decades
            (a diverging model next to a good one).
        threshold: draw the paper's "loss < 5" line (None: no line).
    """
    data = {k: v[np.isfinite(v)] for k, v in _as_dict(per_traj, "model").items()}
    values = np.concatenate([v for v in data.values() if v.size] or [np.zeros(1)])
    lo, hi = float(values.min()), float(values.max())
    if log_bins is None:
        log_bins = lo > 0 and hi / lo > 100
    if log_bins:
        lo = max(lo, 1e-12)
        edges = np.geomspace(lo, max(hi, lo * 1.01), bins + 1)
    else:
        edges = np.linspace(lo, hi if hi > lo else lo + 1.0, bins + 1)
    fig, ax = plt.subplots(figsize=(7, 4))
    for name, v in data.items():
        med = np.median(v) if v.size else float("nan")
        ax.hist(
            v,
            bins=edges,
            histtype="stepfilled",
            alpha=0.35,
            lw=1.5,
            label=f"{name} (median {med:.3g})",
        )
    if threshold is not None and edges[0] < threshold < edges[-1]:
        ax.axvline(threshold, color="black", ls=":", lw=1, label=f"MSE = {threshold:g}")
    if log_bins:
        ax.set_xscale("log")
    ax.set_xlabel("per-trajectory open-loop MSE")
    ax.set_ylabel("trajectories")
    ax.set_title(title or "per-trajectory MSE over the full open-loop rollout")
    ax.legend(fontsize=8)
    return _save(fig, path)


def plot_error_vs_horizon(
    curves: Mapping[str, ArrayLike],
    path: str | Path,
    ylabel: str = "MSE (raw units)",
    threshold: float | None = None,
    dt: float | None = None,
    title: str | None = None,
) -> Path:
    """Open-loop error at step k = 1..R for several models, log y (e.g. ``mse_by_horizon``).

    Args:
        threshold: a horizontal line, e.g. the valid-horizon threshold on normalized errors.
    """
    fig, ax = plt.subplots(figsize=(7, 4))
    for name, c in curves.items():
        c = _np(c)
        time, xlabel = _time_axis(c.shape[0], dt)
        # Zero error (the exact model) has no place on a log axis; clip it to a floor.
        ax.plot(time, np.clip(c, 1e-12, None), lw=1.6, label=name)
    if threshold is not None:
        ax.axhline(threshold, color="black", ls=":", lw=1, label=f"threshold {threshold:g}")
    ax.set_yscale("log")
    ax.set_xlabel(xlabel if curves else "step")
    ax.set_ylabel(ylabel)
    ax.set_title(title or "open-loop error vs horizon")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    return _save(fig, path)


def _loss_series(history: Mapping[str, Any], kind: str) -> tuple[np.ndarray, np.ndarray] | None:
    """(steps, losses) of the ``kind`` ("train" or "val") curve of a training history.

    Reads ``history[f"{kind}_loss"]`` as ``train_world_model`` writes it, a list of
    ``(step, loss)`` pairs, or a plain list of losses (steps then count from 1, or come from
    ``history[f"{kind}_step"]``).
    """
    values = history.get(f"{kind}_loss")
    if values is None or len(values) == 0:
        return None
    arr = _np(values)
    if arr.ndim == 2 and arr.shape[1] == 2:
        return arr[:, 0], arr[:, 1]
    if arr.ndim != 1:
        raise ValueError(f"{kind}_loss must be losses or (step, loss) pairs, got shape {arr.shape}")
    steps = history.get(f"{kind}_step")
    if steps is not None and len(steps) == len(arr):
        return _np(steps), arr
    return np.arange(1, len(arr) + 1, dtype=np.float64), arr


def plot_training_curves(
    histories: Mapping[str, Any],
    path: str | Path,
    title: str | None = None,
    smooth: int = 1,
) -> Path:
    """Training (solid) and validation (markers) loss vs step, log y (paper Fig. 4a).

    Args:
        histories: one ``train_world_model`` history, or ``{model name: history}``.
        smooth: moving-average window for the training curve.
    """
    single = "train_loss" in histories or "val_loss" in histories
    hists = {"model": histories} if single else dict(histories)
    fig, ax = plt.subplots(figsize=(7, 4))
    drawn = False
    for name, h in hists.items():
        tr = _loss_series(h, "train")
        color = None
        if tr is not None:
            s, y = tr
            if smooth > 1 and y.size >= smooth:
                y = np.convolve(y, np.ones(smooth) / smooth, mode="valid")
                s = s[smooth - 1 :]
            (line,) = ax.plot(s, y, lw=1.2, label=f"{name} train")
            color, drawn = line.get_color(), True
        va = _loss_series(h, "val")
        if va is not None:
            ax.plot(*va, marker="o", ms=3, ls="--", color=color, label=f"{name} val")
            drawn = True
    if not drawn:
        raise ValueError("no train or val loss series found in the given histories")
    ax.set_yscale("log")
    ax.set_xlabel("optimizer step")
    ax.set_ylabel("loss (normalized delta MSE)")
    ax.set_title(title or "training curves")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    return _save(fig, path)


def plot_returns(
    returns: Mapping[str, ArrayLike],
    path: str | Path,
    title: str | None = None,
) -> Path:
    """Closed-loop return of every episode, one column of points per controller, with the mean."""
    fig, ax = plt.subplots(figsize=(1.6 * max(len(returns), 2) + 2, 4))
    for i, r in enumerate(returns.values()):
        r = _np(r).ravel()
        jitter = np.linspace(-0.15, 0.15, r.size) if r.size > 1 else np.zeros(1)
        ax.plot(i + jitter, r, "o", ms=4, alpha=0.7)
        ax.hlines(r.mean(), i - 0.3, i + 0.3, color="black", lw=2)
        ax.annotate(f"{r.mean():.1f}", (i + 0.32, r.mean()), fontsize=8, va="center")
    ax.set_xticks(range(len(returns)), list(returns))
    ax.set_ylabel("episode return")
    ax.set_title(title or "closed-loop return per episode (bar: mean)")
    ax.grid(alpha=0.3, axis="y")
    return _save(fig, path)


def plot_learning_curve(
    curves: Mapping[str, Mapping[str, ArrayLike]],
    path: str | Path,
    anchors: Sequence[Mapping[str, Any]] = (),
    env_id: str = "",
) -> Path:
    """Evaluation return against real env steps, mean with its 95 % CI band per curve.

    ``curves`` maps a label to ``{"steps": (P,), "mean": (P,), "ci95": (P,)}`` (half-widths;
    None or NaN draws no band) and optionally ``"per_seed": (P, S)``, drawn as thin lines. Each
    anchor (``{"label", "return", "steps", "env"}``, e.g. from
    :func:`tdm_mbrl.controllers.mbpo.published_anchors`) is a reference line labelled with the
    steps it took and the env version it was measured on: dashed, with a star at its step,
    where the curves reach those steps, and faint and dotted where it lies beyond them. The axis spans the seeds' returns
    and the anchors, so a wide interval over few seeds does not flatten the curves.
    """
    fig, ax = plt.subplots(figsize=(7, 4.2))
    shown: list[float] = []
    for label, c in curves.items():
        steps, mean, half = (_np(c[k]).astype(float) for k in ("steps", "mean", "ci95"))
        (line,) = ax.plot(steps, mean, "o-", ms=4, label=label)
        color = line.get_color()
        ok = np.isfinite(half)
        if ok.any():
            lo, hi = (mean - half)[ok], (mean + half)[ok]
            ax.fill_between(steps[ok], lo, hi, alpha=0.2, color=color, label="95 % CI")
        shown += list(mean)
        if c.get("per_seed") is not None:
            per_seed = _np(c["per_seed"]).astype(float)  # (P, S)
            ax.plot(steps, per_seed, "-", lw=0.8, alpha=0.5, color=color)
            shown += list(per_seed.ravel())
    last = max((float(_np(c["steps"]).max()) for c in curves.values()), default=0.0)
    for i, a in enumerate(anchors):
        # An anchor reached within this run's steps is a star at its step; one reached only
        # later is a faint dotted line, so it is not read as a return at these steps.
        color, within = f"C{(i + 3) % 10}", a["steps"] <= last
        label = f"{a['label']}: {a['return']:g} at {a['steps'] / 1000:g}k steps ({a['env']})"
        if within:
            ax.plot([a["steps"]], [a["return"]], "*", ms=10, color=color, label=label)
            ax.axhline(a["return"], ls="--", lw=1, color=color)
        else:
            ax.axhline(a["return"], ls=":", lw=1, alpha=0.6, color=color, label=label)
        shown.append(float(a["return"]))
    if shown:
        lo, hi = min(shown), max(shown)
        pad = 0.08 * (hi - lo or 1.0)
        ax.set_ylim(lo - pad, hi + pad)
    ax.set(xlabel="real env steps", ylabel="evaluation return (held-out starts)")
    title = f"{env_id} learning curve (mean, 95 % CI over training seeds, thin: each seed)"
    ax.set_title(title.strip(), fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best", framealpha=0.9)
    return _save(fig, path)


def plot_plan_cost(
    sweeps: Mapping[str, Mapping[int, float]],
    path: str | Path,
    bounds: Mapping[str, float] | None = None,
) -> Path:
    """Planning cost per env-step against the number of envs planned at once, one line per
    model (``{name: {num_envs: ms}}``), with each model's arithmetic bound (``{name: ms}``:
    its FLOPs at matmul speed) as a dashed line of the same colour."""
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, sweep in sweeps.items():
        envs = sorted(sweep)
        (line,) = ax.plot(envs, [sweep[b] for b in envs], "o-", label=name)
        if bounds and name in bounds:
            ax.axhline(bounds[name], ls="--", color=line.get_color(), lw=1)
            ax.annotate(
                f"{name} at matmul speed", (envs[0], bounds[name]), fontsize=7,
                va="bottom", color=line.get_color(),
            )  # fmt: skip
    ax.set(xscale="log", yscale="log", xlabel="envs planned at once", ylabel="ms per env-step")
    envs = sorted({b for sweep in sweeps.values() for b in sweep})
    ax.set_xticks(envs, [str(b) for b in envs])  # the measured env counts, as plain numbers
    ax.xaxis.set_minor_formatter(plt.NullFormatter())
    ax.yaxis.set_major_formatter(plt.FormatStrFormatter("%g"))
    ax.yaxis.set_minor_formatter(plt.FormatStrFormatter("%g"))
    ax.set_title("one MPPI control step (N=200, H=20) per env")
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    return _save(fig, path)


def plot_progress(
    task: Any, results: Mapping[str, Any], path: str | Path, title: str | None = None
) -> Path:
    """The task's progress signal (:meth:`~tdm_mbrl.envs.Task.progress`: cos θ, tip height or
    x position) over every closed-loop episode, thin lines in one colour per controller, with
    the task's goal (:attr:`~tdm_mbrl.envs.Task.progress_goal`) dotted.

    Args:
        task: the :class:`~tdm_mbrl.envs.Task` the episodes ran on.
        results: ``{controller: ClosedLoopResult}`` (anything with ``progress()``), or
            ``{controller: [trace, ...]}``, one progress trace per episode as
            ``ClosedLoopResult.progress`` gives them (a result file's); episodes may differ in
            length.
    """
    fig, ax = plt.subplots(figsize=(8, 4))
    for k, (name, res) in enumerate(results.items()):
        traces = res.progress() if hasattr(res, "progress") else res
        for i, trace in enumerate(traces):
            y = _np(trace).ravel()  # x_0..x_T
            time, _ = _time_axis(y.size, task.dt, start=0)
            ax.plot(time, y, color=f"C{k}", lw=1, alpha=0.7, label=name if i == 0 else None)
    goal = task.progress_goal
    if goal is not None:
        ax.axhline(goal, color="black", ls=":", lw=1, label=f"goal {goal:g}")
    ax.set_xlabel(_time_axis(1, task.dt)[1])
    ax.set_ylabel(task.progress_label)
    ax.set_title(title or f"{task.env_id}: closed-loop episodes")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def plot_open_loop_figures(
    true: ArrayLike,
    preds: Mapping[str, ArrayLike],
    results: Mapping[str, Mapping[str, Any]],
    fig_dir: str | Path,
    obs_names: Sequence[str] | None = None,
    dt: float | None = None,
    histories: Mapping[str, Any] | None = None,
    threshold: float = 0.1,
    raw_mse: bool = True,
    smooth: int = 10,
    trajectory_title: str | None = None,
) -> list[Path]:
    """The paper's open-loop figures for several models, in ``fig_dir``.

    Writes ``trajectory.png`` (Fig. 1), ``difference.png`` (6a), ``accumulated_loss.png`` (6b),
    ``per_traj_mse_hist.png`` (4b), ``nmse_vs_horizon.png`` (plus ``mse_vs_horizon.png`` in raw
    units with ``raw_mse``) and, for the histories that are not None, ``training.png`` (4a).

    Args:
        true, preds: one test trajectory ``(T, O)`` and each model's open-loop prediction of it.
        results: :func:`~tdm_mbrl.evaluate.evaluate_models` output with ``details=True``.
        obs_names: ``O`` axis labels, e.g. ``task.obs_names``; ``x[i]`` when None.
        threshold: the valid-horizon threshold drawn on the normalized error.
    """
    fig_dir = Path(fig_dir)
    paths = [
        plot_trajectory(
            true, preds, fig_dir / "trajectory.png", obs_names, dt, title=trajectory_title
        ),
        plot_trajectory(true, preds, fig_dir / "difference.png", obs_names, dt, difference=True),
        plot_accumulated_loss(
            {k: r["paper"]["step_mse"] for k, r in results.items()},
            fig_dir / "accumulated_loss.png",
            dt=dt,
        ),
        plot_mse_histogram(
            {k: r["per_traj"] for k, r in results.items()}, fig_dir / "per_traj_mse_hist.png"
        ),
    ]
    if raw_mse:
        paths.append(
            plot_error_vs_horizon(
                {k: r["mse_by_horizon"] for k, r in results.items()},
                fig_dir / "mse_vs_horizon.png",
            )
        )
    paths.append(
        plot_error_vs_horizon(
            {k: r["nmse_by_horizon"] for k, r in results.items()},
            fig_dir / "nmse_vs_horizon.png",
            ylabel="MSE / data variance",
            threshold=threshold,
        )
    )
    trained = {k: h for k, h in (histories or {}).items() if h is not None}
    if trained:
        paths.append(plot_training_curves(trained, fig_dir / "training.png", smooth=smooth))
    return paths
