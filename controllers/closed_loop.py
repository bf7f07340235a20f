"""Closed-loop evaluation of a controller on the real Gymnasium environment.

Every controller in a comparison runs the same seeded episodes (``env.reset(seed=s)``), so the
returns are paired: seed ``s`` starts from the same state for MPPI, CEM, CasADi or random.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from tensordict import TensorDict

from tdm_mbrl.envs.real import rollout, seed_list
from tdm_mbrl.envs.tasks import Task, get_task

__all__ = ["ClosedLoopResult", "run_closed_loop", "seed_list"]


@dataclass
class ClosedLoopResult:
    """Real episodes of :func:`run_closed_loop`, with per-episode returns and latency.

    Attributes:
        env_id: the Gymnasium id.
        seeds: reset seed of each episode, ``(E,)``.
        returns: undiscounted return of each episode, ``(E,)``.
        latencies_ms: per episode, the controller's wall time of each step in ms, ``(T,)``
            (with several envs per call, the time of the call that acted for all of them).
        episodes: every step of every episode, flat ``[S]`` in TorchRL's keys
            (:func:`~tdm_mbrl.envs.rollout`); ``"episode"`` indexes ``seeds``.
        failures: per episode, how many solver failures the controller reported (controllers
            with a ``failures`` attribute, such as the CasADi MPC), else ``None``.
        envs_per_call: per episode and step, how many envs the controller's call acted for
            (1 when envs run one at a time), ``(T,)``.
        task: the :class:`~tdm_mbrl.envs.Task` the episodes ran on (default: ``env_id``'s).

    Example:
        >>> from tdm_mbrl.controllers.policy import RandomPolicy
        >>> r = run_closed_loop("Pendulum-v1", RandomPolicy("Pendulum-v1"), "0-1", max_steps=3,
        ...                     progress=False)
        >>> r.episode(1)["observation"].shape, r.summary()["returns"] == list(r.returns)
        (torch.Size([3, 3]), True)
    """

    env_id: str
    seeds: np.ndarray
    returns: np.ndarray
    latencies_ms: list[np.ndarray]
    episodes: TensorDict
    failures: np.ndarray | None = field(default=None)
    envs_per_call: list[np.ndarray] | None = field(default=None)
    task: Task | None = field(default=None)

    def episode(self, i: int) -> TensorDict:
        """The steps ``[T]`` of episode ``i`` (the one reset with ``seeds[i]``)."""
        return self.episodes[self.episodes["episode"] == i]

    def progress(self) -> list[np.ndarray]:
        """Per episode, the task's progress signal over its visited states x_0..x_T
        (:meth:`~tdm_mbrl.envs.Task.progress`), ``(T + 1,)`` each: what a result file keeps
        to redraw the episodes without them."""
        task = self.task or get_task(self.env_id)
        return [
            task.progress(self.episode(i)).detach().cpu().numpy().ravel()
            for i in range(len(self.seeds))
        ]

    def summary(self) -> dict[str, Any]:
        """Mean, median, std and min return, median ms per step (a call's latency) and per
        env-step (a call's time over the envs it acted for), the list of returns, each
        episode's length and the success rate under the task's :meth:`~Task.success` rule."""
        lat = np.concatenate(self.latencies_ms) if self.latencies_ms else np.zeros(0)
        envs = np.concatenate(self.envs_per_call) if self.envs_per_call else np.ones_like(lat)
        task = self.task or get_task(self.env_id)
        episodes = [self.episode(i) for i in range(len(self.seeds))]
        success = [task.success(ep) for ep in episodes]
        out: dict[str, Any] = {
            "mean": float(np.mean(self.returns)),
            "median": float(np.median(self.returns)),
            "std": float(np.std(self.returns)),
            "min": float(np.min(self.returns)),
            "ms_per_step": float(np.median(lat)) if lat.size else float("nan"),
            "ms_per_env_step": float(np.median(lat / envs)) if lat.size else float("nan"),
            "returns": [float(r) for r in self.returns],
            "episode_steps": [int(ep.batch_size[0]) for ep in episodes],
            # None where the task has no success rule (a GymTask).
            "success_rate": None if None in success else float(np.mean(success)),
        }
        if self.failures is not None:
            out["failures"] = int(np.sum(self.failures))
        return out


def run_closed_loop(
    env_id: str | Task,
    controller: Any,
    seeds: str | int | Iterable[int],
    max_steps: int | None = None,
    progress: bool = True,
    num_envs: int = 1,
) -> ClosedLoopResult:
    """One real episode per seed through :func:`~tdm_mbrl.envs.rollout`, plus a summary.

    ``controller`` needs ``reset()`` (called at each start of a batch of episodes) and either
    ``act(obs: np.ndarray) -> np.ndarray`` or the TensorDict policy interface (reads
    ``"observation"``, writes ``"action"``). Latency is the wall time of that call alone (with
    ``num_envs > 1``, of one call for all the envs). An episode ends at termination, at the
    env's time limit or after ``max_steps``.

    ``num_envs`` real envs run in lockstep, each from its own seeded reset, and a batched
    controller (the planners) plans for all of them in one pass; each seed's episode and
    return are those of the serial run (``num_envs=1``) up to float rounding. Controllers
    that control one env (the CasADi MPC) run their episodes one at a time.
    """
    task = get_task(env_id) if isinstance(env_id, str) else env_id
    episode_seeds = seed_list(seeds)
    if max_steps is not None and max_steps < 1:
        raise ValueError(f"max_steps must be >= 1 or None, got {max_steps}")
    timing: dict = {}
    episodes = rollout(
        task,
        controller,
        episode_seeds,
        num_envs=num_envs,
        max_steps=max_steps,
        progress=progress,
        timing=timing,
    )
    ep = episodes["episode"].numpy()
    reward = episodes["next", "reward"].reshape(-1).double().numpy()
    returns = np.bincount(ep, weights=reward, minlength=len(episode_seeds))
    lat, envs = np.asarray(timing["ms"]), np.asarray(timing["envs"])
    latencies = [lat[ep == i] for i in range(len(episode_seeds))]
    failures = timing.get("failures")
    return ClosedLoopResult(
        env_id=task.env_id,
        seeds=np.asarray(episode_seeds, dtype=np.int64),
        returns=returns,
        latencies_ms=latencies,
        episodes=episodes,
        failures=None if failures is None else np.asarray(failures, dtype=np.int64),
        envs_per_call=[envs[ep == i] for i in range(len(episode_seeds))],
        task=task,
    )
