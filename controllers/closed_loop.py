"""Closed-loop evaluation of a controller on the real Gymnasium environment.

Every controller in a comparison runs the same seeded episodes (``env.reset(seed=s)``), so the
returns are paired: seed ``s`` starts from the same state for MPPI, CEM, CasADi or random.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from tdm_mbrl.args import parse_seeds
from tdm_mbrl.envs.tasks import get_task


@dataclass
class ClosedLoopResult:
    """Per-episode results of :func:`run_closed_loop`.

    Attributes:
        env_id: the Gymnasium id.
        seeds: reset seed of each episode, ``(E,)``.
        returns: undiscounted return of each episode, ``(E,)``.
        latencies_ms: per episode, the controller's wall time of each step in ms, ``(T,)``.
        trajectories: per episode, ``observations (T+1, O)``, ``actions (T, A)`` (the
            controller's output) and ``rewards (T,)``.
        failures: per episode, how many solver failures the controller reported (controllers
            with a ``failures`` attribute, such as the CasADi MPC), else ``None``.

    Example:
        >>> r = ClosedLoopResult("Pendulum-v1", np.array([0]), np.array([-120.0]),
        ...                      [np.array([1.0, 3.0])], [{}])
        >>> r.summary()["ms_per_step"]
        2.0
    """

    env_id: str
    seeds: np.ndarray
    returns: np.ndarray
    latencies_ms: list[np.ndarray]
    trajectories: list[dict[str, np.ndarray]]
    failures: np.ndarray | None = field(default=None)

    def summary(self) -> dict[str, Any]:
        """Mean, median, std and min return, median ms per step and the list of returns."""
        lat = np.concatenate(self.latencies_ms) if self.latencies_ms else np.zeros(0)
        out: dict[str, Any] = {
            "mean": float(np.mean(self.returns)),
            "median": float(np.median(self.returns)),
            "std": float(np.std(self.returns)),
            "min": float(np.min(self.returns)),
            "ms_per_step": float(np.median(lat)) if lat.size else float("nan"),
            "returns": [float(r) for r in self.returns],
        }
        if self.failures is not None:
            out["failures"] = int(np.sum(self.failures))
        return out


def seed_list(seeds: str | int | Iterable[int]) -> list[int]:
    """Seeds as a list from ``"0-99"`` or ``"1,5,9"`` (:func:`tdm_mbrl.args.parse_seeds`), an
    int, or an iterable of ints.

    Example:
        >>> seed_list("0-2,7")
        [0, 1, 2, 7]
    """
    if isinstance(seeds, str):
        return parse_seeds(seeds)
    if isinstance(seeds, int):
        return [seeds]
    out = [int(s) for s in seeds]
    if not out:
        raise ValueError("no seeds given")
    return out


def _action_fn(controller: Any) -> Callable[[np.ndarray], np.ndarray]:
    """``obs -> action`` for a controller with ``act`` or the TensorDict policy interface."""
    if hasattr(controller, "act"):
        return controller.act

    def act(obs: np.ndarray) -> np.ndarray:
        td = TensorDict({"observation": torch.as_tensor(obs, dtype=torch.float32)}, batch_size=[])
        return np.asarray(controller(td).get("action").detach().cpu(), dtype=np.float32)

    return act


def run_closed_loop(
    env_id: str,
    controller: Any,
    seeds: str | int | Iterable[int],
    max_steps: int | None = None,
    progress: bool = True,
) -> ClosedLoopResult:
    """Run one real episode per seed and record returns, per-step latency and trajectories.

    ``controller`` needs ``reset()`` (called at each episode start) and either
    ``act(obs: np.ndarray) -> np.ndarray`` or the TensorDict policy interface (reads
    ``"observation"``, writes ``"action"``). Latency is the wall time of that call alone.
    Actions are mapped to the gym action space with ``task.to_env_action``. An episode ends at
    termination, truncation (the env's time limit) or after ``max_steps``.

    Example:
        >>> from tdm_mbrl.controllers.policy import RandomPolicy
        >>> res = run_closed_loop("Pendulum-v1", RandomPolicy("Pendulum-v1"), "0-1",
        ...                       max_steps=5, progress=False)
        >>> res.returns.shape, res.trajectories[0]["observations"].shape
        ((2,), (6, 3))
    """
    task = get_task(env_id)
    episode_seeds = seed_list(seeds)
    if max_steps is not None and max_steps < 1:
        raise ValueError(f"max_steps must be >= 1 or None, got {max_steps}")
    act = _action_fn(controller)
    has_failures = hasattr(controller, "failures")
    env = task.make_env()
    returns = np.zeros(len(episode_seeds))
    latencies: list[np.ndarray] = []
    trajectories: list[dict[str, np.ndarray]] = []
    failures = np.zeros(len(episode_seeds), dtype=np.int64) if has_failures else None
    bar = tqdm(episode_seeds, desc=f"{env_id} closed loop", disable=not progress)
    try:
        for e, seed in enumerate(bar):
            obs, _ = env.reset(seed=int(seed))
            controller.reset()
            failures_before = int(controller.failures) if has_failures else 0
            observations, actions, rewards, lat = [np.asarray(obs, np.float32)], [], [], []
            t = 0
            while max_steps is None or t < max_steps:
                start = time.perf_counter()
                action = act(obs)
                lat.append((time.perf_counter() - start) * 1e3)
                action = np.asarray(action, dtype=np.float32).reshape(task.action_dim)
                obs, reward, terminated, truncated, _ = env.step(task.to_env_action(action))
                observations.append(np.asarray(obs, np.float32))
                actions.append(action)
                rewards.append(float(reward))
                t += 1
                if terminated or truncated:
                    break
            returns[e] = float(np.sum(rewards))
            latencies.append(np.asarray(lat))
            trajectories.append(
                {
                    "observations": np.stack(observations),  # (T+1, O)
                    "actions": np.stack(actions).reshape(-1, task.action_dim),  # (T, A)
                    "rewards": np.asarray(rewards, dtype=np.float64),  # (T,)
                }
            )
            if failures is not None:
                failures[e] = int(controller.failures) - failures_before
            bar.set_postfix(ret=f"{returns[e]:.1f}", ms=f"{np.median(lat):.1f}")
    finally:
        env.close()
    return ClosedLoopResult(
        env_id=env_id,
        seeds=np.asarray(episode_seeds, dtype=np.int64),
        returns=returns,
        latencies_ms=latencies,
        trajectories=trajectories,
        failures=failures,
    )
