"""Open-loop evaluation of dynamics models on held-out trajectories.

Every rollout feeds the TRUE recorded actions and goes through ``model.imagine`` (so the
transformer uses its KV cache). Two protocols:

* :func:`paper_protocol`, the TransDynaMo paper's metric: from x_0 of each test trajectory,
  roll the whole episode out open loop (200 steps on Pendulum-v1) and take the MSE over the
  predicted x_1..x_T in raw observation units, averaged over time and observation dims. The
  paper's threshold on it does not separate a model from no model (the dataset-mean constant
  has a median of 5.2 on Pendulum-v1, about the paper's "half below 5"), so it is reported
  for comparison, next to the constant's score.
* :func:`horizon_errors`: from many start points inside the episodes, with the real history of
  the last ``model.context_length`` steps, the MSE at 1, 10, 30... steps ahead, and the
  horizon at which the normalized error crosses a threshold ("valid horizon").

Steps with ``mask == False`` in the dataset (padding after a termination) never count.

An ensemble is scored by the mean over its members of each member's own rollout
(:func:`open_loop`): :class:`~tdm_mbrl.baselines.MLPEnsemble` averages inside ``imagine``,
and an ensemble whose ``imagine`` routes candidates to members for planning (the
:class:`~tdm_mbrl.transformer_ensemble.TransformerEnsemble`) gives its members' rollouts
through ``imagine_members``.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torch import Tensor
from tqdm.auto import tqdm

from tdm_mbrl.data import MASK_KEY
from tdm_mbrl.dynamics import DynamicsModel
from tdm_mbrl.stats import mean_ci95

#: Scalar metrics reported per model by :func:`evaluate_models`.
METRIC_KEYS = (
    "paper_median",
    "paper_mean",
    "paper_p90",
    "paper_frac_below_5",
    "mse_1",
    "mse_10",
    "mse_30",
    "valid_horizon",
)


#: The normalized error at which :func:`horizon_errors`' valid horizon ends.
VALID_HORIZON_THRESHOLD = 0.1


def _dataset_tensors(
    td: TensorDictBase, device: torch.device
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``obs (N,T,O)``, ``action (N,T,A)``, ``next_obs (N,T,O)``, ``mask (N,T)`` on ``device``."""
    if td.batch_dims != 2:
        raise ValueError(f"expected a dataset TensorDict [N, T], got batch_size {td.batch_size}")
    obs = td["observation"].to(device=device, dtype=torch.float32)
    act = td["action"].to(device=device, dtype=torch.float32)
    nxt = td["next", "observation"].to(device=device, dtype=torch.float32)
    mask = td.get(MASK_KEY, None)
    if mask is None:
        mask = torch.ones(obs.shape[:2], dtype=torch.bool, device=device)
    else:
        mask = mask.to(device).bool()
        if mask.ndim == 3:
            mask = mask.squeeze(-1)
        if mask.shape != obs.shape[:2]:
            raise ValueError(f"mask has shape {tuple(mask.shape)}, expected {tuple(obs.shape[:2])}")
    for name, x in (("observation", obs), ("action", act), ("next observation", nxt)):
        if not torch.isfinite(x[mask]).all():
            raise ValueError(f"test data: {name} contains NaN or inf on real (unmasked) steps")
    return obs, act, nxt, mask


class _EvalMode:
    """Put a model in eval mode for the duration of a block, then restore its mode."""

    def __init__(self, model: torch.nn.Module) -> None:
        self.model, self.was_training = model, model.training

    def __enter__(self) -> None:
        self.model.eval()

    def __exit__(self, *exc: object) -> None:
        self.model.train(self.was_training)


def _masked_mean(x: Tensor, mask: Tensor, dim: int) -> Tensor:
    """Mean of ``x`` over ``dim`` counting only entries where ``mask`` (NaN when none)."""
    m = mask.to(x.dtype)
    while m.ndim < x.ndim:
        m = m.unsqueeze(-1)
    total = torch.where(m.bool(), x, torch.zeros_like(x)).sum(dim)
    count = m.expand_as(x).sum(dim)
    return total / count  # 0/0 -> NaN marks "no real step"


def open_loop(
    model: DynamicsModel,
    obs: Tensor,
    action: Tensor,
    actions: Tensor,
    mask: Tensor | None = None,
) -> Tensor:
    """The open-loop rollout a model is scored by (arguments as in ``model.imagine``).

    ``model.imagine``, except for an ensemble with ``imagine_members`` (every member's own
    rollout, ``(E, ..., H, O)``), whose ``imagine`` sends each candidate to one member for
    planning: it is scored by the mean over members of their rollouts.
    """
    members = getattr(model, "imagine_members", None)
    if members is None:
        return model.imagine(obs, action, actions, mask)
    return members(obs, action, actions, mask).mean(0)


@torch.no_grad()
def paper_protocol(
    model: DynamicsModel,
    test_td: TensorDictBase,
    horizon: int | None = None,
    batch_size: int = 128,
    device: torch.device | str | None = None,
) -> dict[str, Any]:
    """The paper's per-trajectory open-loop MSE from x_0 with the true actions.

    Args:
        model: any :class:`DynamicsModel`.
        test_td: dataset ``[N, T]`` (keys ``observation``, ``action``, ``("next",
            "observation")`` and optionally ``mask``).
        horizon: number of steps to roll out (default: the whole episode, T).
        batch_size: trajectories per ``imagine`` call.
        device: where to run (default: the model's device).
    Returns:
        ``per_traj`` ``(N,)`` MSE of each trajectory over its real predicted steps x_1..x_H
        (x_0 is given, so it is not counted), ``median``, ``mean``, ``p90``, ``frac_below_5``
        (fraction of trajectories with MSE < 5, the paper's reading of its Fig. 4b), and for the
        plots ``pred``/``true`` ``(N, H, O)``, ``mask`` ``(N, H)`` and ``step_mse`` ``(N, H)``
        (MSE over dims at each step) as numpy arrays. Trajectories without a single real
        step are NaN in ``per_traj`` and left out of the summaries.
    """
    device = torch.device(device) if device is not None else model.device
    obs, act, nxt, mask = _dataset_tensors(test_td, device)
    n, t, _ = obs.shape
    h = t if horizon is None else int(horizon)
    if not 1 <= h <= t:
        raise ValueError(f"horizon must be in [1, {t}] (the episode length), got {horizon}")
    preds = []
    with _EvalMode(model):
        for lo in range(0, n, batch_size):
            sl = slice(lo, lo + batch_size)
            # History is x_0 alone: obs (B, 1, O), no past actions (B, 0, A).
            preds.append(open_loop(model, obs[sl, :1], act[sl, :0], act[sl, :h]))
    pred = torch.cat(preds).float()  # (N, H, O)
    true, m = nxt[:, :h], mask[:, :h]
    step_mse = ((pred - true) ** 2).mean(-1)  # (N, H)
    per_traj = _masked_mean(step_mse, m, dim=1).cpu().numpy()  # (N,)
    ok = per_traj[np.isfinite(per_traj)]
    if ok.size == 0:
        raise ValueError("no test trajectory has a real step to evaluate")
    return {
        "per_traj": per_traj,
        "median": float(np.median(ok)),
        "mean": float(np.mean(ok)),
        "p90": float(np.percentile(ok, 90)),
        "frac_below_5": float(np.mean(ok < 5.0)),
        "pred": pred.cpu().numpy(),
        "true": true.cpu().numpy(),
        "mask": m.cpu().numpy(),
        "step_mse": step_mse.cpu().numpy(),
    }


def across_seeds(
    runs: Sequence[Mapping[str, Any]], keys: Sequence[str] | None = None
) -> dict[str, dict[str, dict[str, Any]]]:
    """Per model and metric over training seeds: each run's value, their mean and the 95 %
    CI half-width (:func:`mean_ci95`). ``runs`` holds one ``{"models": {name: metrics}}``
    per seed; a model counts the seeds that ran it, in first-seen order. ``keys``: the
    metrics (None: every key of the first run). A seed whose value is not a number (a
    diverged run's missing metric, a NaN stored as null) is left out of that metric, whose
    ``values`` are then fewer; a metric with no number at all (a per-trajectory list) is
    left out.

    Example:
        >>> runs = [{"models": {"m": {"mse_1": v}}} for v in (1.0, 2.0, 3.0)]
        >>> s = across_seeds(runs)["m"]["mse_1"]
        >>> s["values"], s["mean"], round(s["ci95"], 3)
        ([1.0, 2.0, 3.0], 2.0, 2.484)
        >>> runs[1]["models"]["m"] = {"error": "diverged"}
        >>> across_seeds(runs)["m"]["mse_1"]["values"]
        [1.0, 3.0]
    """
    out: dict[str, dict[str, dict[str, Any]]] = {}
    names = {name: None for r in runs for name in r["models"]}  # first-seen order
    for name in names:
        ran = [r["models"][name] for r in runs if name in r["models"]]
        for key in ran[0] if keys is None else keys:
            values = [m.get(key) for m in ran]
            values = [v for v in values if isinstance(v, int | float) and not isinstance(v, bool)]
            if values:
                mean, half = mean_ci95(values)
                out.setdefault(name, {})[key] = {"values": values, "mean": mean, "ci95": half}
    return out


def paired_difference(
    a: Sequence[float], b: Sequence[float], resamples: int = 10_000, seed: int = 0
) -> dict[str, float]:
    """Mean of the paired differences ``a[i] - b[i]`` (e.g. two controllers' returns on the
    same seeded starts) with a 95 % percentile-bootstrap interval over the pairs.

    Example:
        >>> d = paired_difference([-140.0, -120.0, -160.0], [-141.0, -121.5, -160.5])
        >>> d["mean"], d["low"] <= d["mean"] <= d["high"]
        (1.0, True)
    """
    x = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    if x.ndim != 1 or x.size < 2:
        raise ValueError(f"paired_difference needs two equal-length lists of >= 2, got {x.shape}")
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, x.size, size=(resamples, x.size))].mean(axis=1)
    low, high = np.percentile(means, [2.5, 97.5])
    return {"mean": float(x.mean()), "low": float(low), "high": float(high), "n": int(x.size)}


def median_trajectory(
    models: Mapping[str, DynamicsModel], test_td: TensorDictBase, per_traj: Sequence[float]
) -> tuple[int, np.ndarray, dict[str, np.ndarray]]:
    """The test trajectory whose error in ``per_traj`` (one model's :func:`paper_protocol`
    ``per_traj``) is the median, for the paper's figures.

    Returns its index, the true trajectory ``(T, O)`` and each model's open-loop prediction
    of it from x_0 ``{name: (T, O)}``.
    """
    per_traj = np.asarray(per_traj, dtype=np.float64)
    pick = int(np.nanargmin(np.abs(per_traj - np.nanmedian(per_traj))))
    rollouts = {k: paper_protocol(m, test_td[pick : pick + 1]) for k, m in models.items()}
    true = next(iter(rollouts.values()))["true"][0]
    return pick, true, {k: r["pred"][0] for k, r in rollouts.items()}


def sample_starts(
    test_td: TensorDictBase, num_starts: int, rollout_length: int, seed: int = 0
) -> tuple[Tensor, Tensor]:
    """Deterministic start points ``(traj_index (M,), start_step (M,))`` for k-step rollouts.

    A start ``s`` of trajectory ``i`` is a candidate when ``s + rollout_length <= T`` (the data
    holds every target x_{s+1}..x_{s+rollout_length}) and step ``s`` is real. ``num_starts``
    candidates are drawn without replacement with ``seed`` (all of them if there are fewer),
    sorted by (trajectory, step). The same arguments always give the same starts.
    """
    mask = test_td.get(MASK_KEY, None)
    n, t = test_td.batch_size
    if rollout_length > t:
        raise ValueError(f"rollout_length {rollout_length} is longer than the episodes ({t})")
    m = torch.ones(n, t, dtype=torch.bool) if mask is None else mask.reshape(n, t).bool().cpu()
    m = m[:, : t - rollout_length + 1]
    traj, step = m.nonzero(as_tuple=True)
    if traj.numel() == 0:
        raise ValueError("no start point has a real step")
    if num_starts < traj.numel():
        g = torch.Generator().manual_seed(seed)
        pick = torch.randperm(traj.numel(), generator=g)[:num_starts].sort().values
        traj, step = traj[pick], step[pick]
    return traj, step


def _fitted_obs_var(model: DynamicsModel) -> Tensor | None:
    """``obs_std**2`` of the model's normalizer, or None if it has none or an identity one."""
    norm = getattr(model, "normalizer", None)
    if norm is None or not hasattr(norm, "obs_std"):
        return None
    mean, std = norm.obs_mean.detach().float().cpu(), norm.obs_std.detach().float().cpu()
    if bool((mean == 0).all()) and bool((std == 1).all()):
        return None  # an unfitted (identity) normalizer says nothing about the data's scale
    return std**2


def data_obs_var(td: TensorDictBase) -> Tensor:
    """Per-dimension variance ``(O,)`` of the observations over the real steps of ``td``."""
    obs = td["observation"].reshape(-1, td["observation"].shape[-1]).double()
    mask = td.get(MASK_KEY, None)
    if mask is not None:
        obs = obs[mask.reshape(-1).bool()]
    return obs.var(0, unbiased=False).float()


@torch.no_grad()
def horizon_errors(
    model: DynamicsModel,
    test_td: TensorDictBase,
    horizons: Sequence[int] = (1, 10, 30),
    max_horizon: int = 30,
    num_starts: int = 512,
    seed: int = 0,
    threshold: float = VALID_HORIZON_THRESHOLD,
    valid_horizon_steps: int = 100,
    batch_size: int = 256,
    obs_var: Tensor | None = None,
    starts: tuple[Tensor, Tensor] | None = None,
    device: torch.device | str | None = None,
) -> dict[str, Any]:
    """k-step open-loop errors from many start points inside the test episodes.

    From each start ``s`` the model gets the real history x_{s-L+1..s}, u_{s-L+1..s-1}
    (``L = model.context_length``; left-padded and masked out where ``s < L-1``), then rolls
    ``R = max(max_horizon, valid_horizon_steps)`` steps (at most the episode length) with the
    true actions u_s..u_{s+R-1}. Every model is scored on the same starts for the same
    arguments (see :func:`sample_starts`).

    Args:
        horizons: the k of the reported ``mse_k`` (NaN where k > R).
        max_horizon: the rollout covers at least this many steps.
        threshold: the normalized error that ends the valid horizon.
        valid_horizon_steps: the rollout covers at least this many steps too, so the valid
            horizon can be measured beyond ``max_horizon``.
        obs_var: ``(O,)`` variances for the normalized error. Default: ``obs_std**2`` of the
            model's fitted normalizer (the training data), else the test data's variance.
            Pass the same one for all models you compare (:func:`evaluate_models` does).
        starts: explicit ``(traj_index, start_step)``; default :func:`sample_starts`.
    Returns:
        ``mse_{k}`` for each k in ``horizons``; ``mse_by_horizon`` (R floats): raw-unit MSE at
        step k = 1..R, averaged over obs dims and over the starts whose step k is real;
        ``nmse_by_horizon``: the same with each dim's MSE divided by ``obs_var`` before the
        average over dims (1.0 is the error of predicting the data mean with the true
        per-dimension variance); ``valid_horizon``: the first k whose normalized error
        exceeds ``threshold``, or R+1 if it never does; ``rollout_length`` R;
        ``num_starts``; ``obs_var``; ``starts``.
    """
    device = torch.device(device) if device is not None else model.device
    obs, act, nxt, mask = _dataset_tensors(test_td, device)
    n, t, o = obs.shape
    r = min(max(int(max_horizon), int(valid_horizon_steps)), t)
    if starts is None:
        starts = sample_starts(test_td, num_starts, r, seed)
    traj, step = (s.to(device) for s in starts)
    if int(step.max()) + r > t:
        raise ValueError(f"a start leaves fewer than {r} steps before the episode end ({t})")
    if obs_var is None:
        obs_var = _fitted_obs_var(model)
    if obs_var is None:
        obs_var = data_obs_var(test_td)
    obs_var = torch.as_tensor(obs_var, dtype=torch.float32, device=device).clamp_min(1e-8)
    if obs_var.shape != (o,):
        raise ValueError(f"obs_var has shape {tuple(obs_var.shape)}, expected ({o},)")

    length = max(int(model.context_length), 1)
    hist_idx = step[:, None] - length + 1 + torch.arange(length, device=device)  # (M, L)
    fut_idx = step[:, None] + torch.arange(r, device=device)  # (M, R)
    ti = traj[:, None]
    hist_mask = (hist_idx >= 0) & mask[ti, hist_idx.clamp_min(0)]  # (M, L)
    # Padded history entries are zeroed: their values must not matter behind the mask.
    hist_obs = obs[ti, hist_idx.clamp_min(0)]  # (M, L, O)
    hist_obs = torch.where(hist_mask[..., None], hist_obs, torch.zeros_like(hist_obs))
    hist_act = act[ti, hist_idx[:, :-1].clamp_min(0)]  # (M, L-1, A)
    hist_act = torch.where(hist_mask[:, :-1, None], hist_act, torch.zeros_like(hist_act))
    fut_act = act[ti, fut_idx]  # (M, R, A)
    true = nxt[ti, fut_idx]  # (M, R, O)
    fut_mask = mask[ti, fut_idx]  # (M, R)

    preds = []
    with _EvalMode(model):
        for lo in range(0, traj.numel(), batch_size):
            sl = slice(lo, lo + batch_size)
            preds.append(open_loop(model, hist_obs[sl], hist_act[sl], fut_act[sl], hist_mask[sl]))
    pred = torch.cat(preds).float()  # (M, R, O)
    mse_dim = _masked_mean((pred - true) ** 2, fut_mask, dim=0)  # (R, O)
    mse = mse_dim.mean(-1)  # (R,)
    nmse = (mse_dim / obs_var).mean(-1)  # (R,)
    out: dict[str, Any] = {}
    for k in horizons:
        out[f"mse_{k}"] = float(mse[k - 1]) if 1 <= k <= r else float("nan")
    out["valid_horizon"] = valid_horizon(nmse.cpu().numpy(), threshold)
    out.update(
        mse_by_horizon=mse.cpu().tolist(),
        nmse_by_horizon=nmse.cpu().tolist(),
        rollout_length=r,
        num_starts=int(traj.numel()),
        obs_var=obs_var.cpu(),
        starts=(starts[0].cpu(), starts[1].cpu()),
    )
    return out


def valid_horizon(nmse_by_horizon: Sequence[float] | np.ndarray, threshold: float) -> int:
    """First horizon k (1-based) with normalized error above ``threshold``; len+1 if none.

    A NaN step (no start had a real target there) does not end the horizon.
    """
    err = np.asarray(nmse_by_horizon, dtype=np.float64)
    above = np.flatnonzero(err > threshold)
    return int(above[0]) + 1 if above.size else int(err.size) + 1


@torch.no_grad()
def head_errors(model: DynamicsModel, steps: TensorDictBase) -> dict[str, float | None]:
    """Errors of a model's learned reward and termination on true transitions ``[S]``.

    Returns ``reward_mse`` next to ``reward_var`` (the MSE of predicting the mean reward),
    and for a termination head its ``termination_accuracy``, ``termination_recall`` (of the
    real terminations; ``None`` where the steps hold no termination to find) and the share of
    terminal steps, ``terminal_fraction``.
    """
    heads = model.heads
    if heads is None:
        raise ValueError(f"{type(model).__name__} has no learned reward or termination heads")
    obs, act, nxt = steps["observation"], steps["action"], steps["next", "observation"]
    out: dict[str, float | None] = {}
    if heads.has_reward:
        r = steps["next", "reward"].reshape(-1).double()
        pred = model.predict_reward(obs, act, nxt).reshape(-1).double()
        out["reward_mse"] = float(((pred - r) ** 2).mean())
        out["reward_var"] = float(r.var(unbiased=False))
    if heads.has_termination:
        term = steps["next", "terminated"].reshape(-1).bool()
        pred = model.predict_terminated(obs, act, nxt).reshape(-1)
        out["termination_accuracy"] = float((pred == term).double().mean())
        recall = float((pred & term).sum() / term.sum()) if term.any() else None
        out["termination_recall"] = recall  # None: no positive to recall
        out["terminal_fraction"] = float(term.double().mean())
    return out


def evaluate_models(
    models: Mapping[str, DynamicsModel],
    test_td: TensorDictBase,
    horizons: Sequence[int] = (1, 10, 30),
    max_horizon: int = 30,
    valid_horizon_steps: int = 100,
    num_starts: int = 512,
    seed: int = 0,
    threshold: float = VALID_HORIZON_THRESHOLD,
    paper_horizon: int | None = None,
    batch_size: int = 256,
    obs_var: Tensor | None = None,
    details: bool = False,
    progress: bool = False,
) -> dict[str, dict[str, Any]]:
    """Both protocols for several models on the same trajectories and the same starts.

    The normalized error of every model uses one ``obs_var``: the given one, else that of the
    first model with a fitted normalizer, else the test data's (so valid horizons compare).

    Returns:
        ``{name: {"paper_median", "paper_mean", "paper_p90", "paper_frac_below_5", "mse_1",
        "mse_10", "mse_30", "valid_horizon", "eval_seconds"}}`` (one ``mse_k`` per k in
        ``horizons``). With ``details`` each entry also has the lists ``per_traj``,
        ``mse_by_horizon`` and ``nmse_by_horizon``.
    """
    if not models:
        raise ValueError("evaluate_models needs at least one model")
    t = test_td.batch_size[1]
    r = min(max(int(max_horizon), int(valid_horizon_steps)), t)
    starts = sample_starts(test_td, num_starts, r, seed)
    if obs_var is None:
        obs_var = next(
            (v for v in map(_fitted_obs_var, models.values()) if v is not None),
            None,
        )
    if obs_var is None:
        obs_var = data_obs_var(test_td)
    results: dict[str, dict[str, Any]] = {}
    for name, model in tqdm(models.items(), desc="evaluate", disable=not progress):
        t0 = time.perf_counter()
        paper = paper_protocol(model, test_td, horizon=paper_horizon, batch_size=batch_size)
        hor = horizon_errors(
            model,
            test_td,
            horizons=horizons,
            max_horizon=max_horizon,
            valid_horizon_steps=valid_horizon_steps,
            threshold=threshold,
            batch_size=batch_size,
            obs_var=obs_var,
            starts=starts,
        )
        res: dict[str, Any] = {
            "paper_median": paper["median"],
            "paper_mean": paper["mean"],
            "paper_p90": paper["p90"],
            "paper_frac_below_5": paper["frac_below_5"],
            **{f"mse_{k}": hor[f"mse_{k}"] for k in horizons},
            "valid_horizon": hor["valid_horizon"],
            "eval_seconds": time.perf_counter() - t0,
        }
        if details:
            res["per_traj"] = paper["per_traj"].tolist()
            res["mse_by_horizon"] = hor["mse_by_horizon"]
            res["nmse_by_horizon"] = hor["nmse_by_horizon"]
            res["paper"] = paper
        results[name] = res
    return results


#: Test episodes below which :func:`format_results` warns: the paper's median and p90 are
#: percentiles over test episodes (with fewer than 10, p90 is the worst episode; with one,
#: median = mean = p90).
MIN_TEST_EPISODES = 20

#: Column headings of :func:`format_results`, per metric of :data:`METRIC_KEYS`.
_HEADINGS = {
    "paper_median": "paper median",
    "paper_mean": "paper mean",
    "paper_p90": "paper p90",
    "paper_frac_below_5": "frac < 5",
    "valid_horizon": "valid horizon",
}


def _columns(models: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """The metrics :func:`format_results` shows, in :func:`evaluate_models`' order (one
    ``mse_k`` per horizon asked for)."""
    present = dict.fromkeys(k for m in models.values() for k in m)
    return [k for k in present if k in METRIC_KEYS or k.startswith("mse_")]


def _cell(value: Any) -> str:
    if value is None or (isinstance(value, float) and not np.isfinite(value)):
        return "-"
    if isinstance(value, int) and not isinstance(value, bool):
        return str(value)
    return f"{value:.4g}"


def format_results(
    models: Mapping[str, Mapping[str, Any]],
    test_episodes: int,
    heads: Mapping[str, Any] | None = None,
) -> str:
    """:func:`evaluate_models`'s results (and :func:`head_errors`'), as a table to read.

    Says how many test episodes were scored, and warns when they are fewer than
    :data:`MIN_TEST_EPISODES`.

    Example:
        >>> print(format_results({"constant": {"mse_1": 0.5, "valid_horizon": 3}}, 40))
        40 test episodes
        model     mse_1  valid horizon
        constant    0.5              3
    """
    word = "episode" if test_episodes == 1 else "episodes"
    lines = [f"{test_episodes} test {word}"]
    if test_episodes < MIN_TEST_EPISODES:
        lines.append(
            f"warning: only {test_episodes} test {word}: the paper's median and p90 are "
            f"percentiles over test episodes and need at least {MIN_TEST_EPISODES} (with one, "
            "median = mean = p90); collect more trajectories (the test split is 5% of them)"
        )
    keys = _columns(models)
    rows = [["model", *(_HEADINGS.get(k, k) for k in keys)]]
    rows += [[name, *(_cell(m.get(k)) for k in keys)] for name, m in models.items()]
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for r in rows:
        cells = [r[0].ljust(widths[0])] + [
            c.rjust(w) for c, w in zip(r[1:], widths[1:], strict=True)
        ]
        lines.append("  ".join(cells).rstrip())
    if heads:
        if "reward_mse" in heads:
            lines.append(
                f"reward head: mse {_cell(heads['reward_mse'])} (the mean reward's: "
                f"{_cell(heads.get('reward_var'))})"
            )
        if "termination_accuracy" in heads:
            recall = heads.get("termination_recall")
            lines.append(
                f"termination head: accuracy {_cell(heads['termination_accuracy'])}, recall "
                + (
                    _cell(recall)
                    if recall is not None
                    else "- (no terminal step among the test steps to recall)"
                )
                + f", terminal fraction {_cell(heads.get('terminal_fraction'))}"
            )
    return "\n".join(lines)


#: What each column of :func:`format_results` measures and which way is better, worded from
#: :func:`paper_protocol` and :func:`horizon_errors` (``{mse_k}``, ``{threshold}``: filled in).
_LEGEND = {
    "paper_median": "median over test trajectories of the MSE of the open-loop rollout of the "
    "whole episode from x_0 (the paper's metric; a constant predictor scores about 5 on "
    "Pendulum-v1); lower is better",
    "paper_mean": "mean over test trajectories of that MSE; lower is better",
    "paper_p90": "90th percentile over test trajectories of that MSE; lower is better",
    "paper_frac_below_5": "share of test trajectories with that MSE below 5 (the paper's "
    "reading); higher is better",
    "mse_k": "MSE k steps ahead (k = {mse_k}), open loop from start points inside the test episodes "
    "after their real history; lower is better",
    "valid_horizon": "steps ahead until the error normalized by the observation variance "
    "first exceeds {threshold}; higher is better",
}


def format_legend(
    models: Mapping[str, Mapping[str, Any]],
    reference: str = "constant",
    threshold: float = VALID_HORIZON_THRESHOLD,
) -> str:
    """What the columns of :func:`format_results` (for the same ``models``) mean and which way
    is better, one line per column. Where models and the ``reference`` (the constant
    predictor) rank in opposite directions on the paper median and on ``mse_1``, one more line
    says why that can happen. ``threshold``: that of the valid horizons shown.

    Example:
        >>> print(format_legend({"model": {"paper_median": 6.0, "mse_1": 0.01},
        ...                      "constant": {"paper_median": 5.0, "mse_1": 0.9}}))
        ... # doctest: +ELLIPSIS
        paper median: median over test trajectories ...; lower is better
        mse_1: MSE k steps ahead (k = 1), ...; lower is better
        model beats constant on mse_1 but not on the paper median: the paper median is ...
    """
    keys = _columns(models)
    mse = [k for k in keys if k.startswith("mse_")]
    lines = []
    for key in keys:
        if key in mse:  # one line for every mse_k
            if key == mse[0]:
                k = ", ".join(m.removeprefix("mse_") for m in mse)
                lines.append(f"{', '.join(mse)}: {_LEGEND['mse_k'].format(mse_k=k)}")
        elif key in _LEGEND:
            lines.append(f"{_HEADINGS[key]}: {_LEGEND[key].format(threshold=threshold)}")
    ref = models.get(reference, {})
    split: dict[bool, list[str]] = {}  # True: better on mse_1, worse on the paper median
    for name, m in models.items():
        paper, one = (_difference(m, ref, k) for k in ("paper_median", "mse_1"))
        if name != reference and paper is not None and one is not None and paper * one < 0:
            split.setdefault(one < 0, []).append(name)
    clauses = [
        f"{' and '.join(names)} {'beats' if len(names) == 1 else 'beat'} {reference} on "
        + (
            "mse_1 but not on the paper median"
            if one_better
            else "the paper median but not on mse_1"
        )
        for one_better, names in split.items()
    ]
    if clauses:
        lines.append(
            "; ".join(clauses) + ": the paper median is dominated by long-horizon drift (errors "
            "compound over the whole open-loop episode), mse_1 by one-step accuracy"
        )
    return "\n".join(lines)


def _difference(model: Mapping[str, Any], reference: Mapping[str, Any], key: str) -> float | None:
    """``model[key] - reference[key]``, or None where either is not a finite number."""
    a, b = model.get(key), reference.get(key)
    if not all(isinstance(v, int | float) and np.isfinite(v) for v in (a, b)):
        return None
    return float(a - b)
