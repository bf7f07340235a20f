"""Trajectory datasets from the real Gymnasium envs, stored as memory-mapped TensorDicts.

:func:`collect` rolls out fixed-horizon trajectories and returns a TensorDict with batch
``[N, T]`` and TorchRL keys:

============================  ===========  =======  ==========================================
key                           shape        dtype    meaning
============================  ===========  =======  ==========================================
``"observation"``             (N, T, O)    float32  x_t
``"action"``                  (N, T, A)    float32  u_t (Acrobot: one-hot of the 3 actions)
``("next", "observation")``   (N, T, O)    float32  x_{t+1}
``("next", "reward")``        (N, T, 1)    float32  r_t
``("next", "terminated")``    (N, T, 1)    bool     the env reached a terminal state
``("next", "truncated")``     (N, T, 1)    bool     True at the last step (the horizon)
``("next", "done")``          (N, T, 1)    bool     terminated | truncated
``"mask"``                    (N, T)       bool     True for real steps, False for padding
``"episode"``                 (N, T)       int64    trajectory index (a SliceSampler traj_key)
``"reset_seed"``              (N, T)       int64    the trajectory's reset seed, ``seed + i``
``"step"``                    (N, T)       int64    time step t
============================  ===========  =======  ==========================================

Every trajectory has exactly ``T`` steps so the dataset stays a dense ``[N, T]`` array. An
episode that terminates before the horizon (Acrobot swinging up) is not reset and continued,
which would splice two episodes into one trajectory. Its remaining steps are padding instead:
the terminal observation repeated as both ``observation`` and ``("next", "observation")``, a
zero action, zero reward, ``terminated``/``done`` kept True and ``mask`` False. Training code
drops padded steps with ``mask``.

Trajectory ``i`` depends only on ``(seed, i)``: its reset seed is ``seed + i`` and its action
noise comes from ``numpy.random.default_rng([seed, i])``. The data is therefore identical for
any ``num_workers``, ``chunk_size`` and across an interrupted and resumed collection.

With ``path``, the dataset is written to disk while it is collected, so memory stays bounded
at any scale (the paper uses 100k trajectories per system)::

    path/meta.json       env id, sizes, policy, seed, package versions, creation time
    path/progress.json   {"completed": k}: trajectories 0..k-1 are on disk
    path/data/           the memory-mapped TensorDict, preallocated at [N, T]

``progress.json`` is replaced atomically after the data files of a chunk are synced, so after
any interruption re-running :func:`collect` with the same arguments resumes at trajectory
``k`` and produces the same data as an uninterrupted run.

Parallelism: ``num_workers`` counts the calling process. It runs trajectories itself while
``num_workers - 1`` worker processes start and then take work from the same shared counter,
so a worker's startup never delays the collection and whoever is free does the next task.
Workers step numpy/MuJoCo envs and return numpy arrays; they never call torch. On Linux they
are forked (ready in milliseconds); elsewhere they are spawned, re-importing the caller's
``__main__``, so scripts need the usual ``if __name__ == "__main__":`` guard. Each process
steps the unwrapped Gymnasium env (the wrappers only check the API and count steps, which
the rollout loop does) with action sequences sampled up front: one process alone is several
times faster than the usual ``env.step(env.action_space.sample())`` loop on cheap envs such
as Pendulum. Callable and TensorDict policies run in the calling process only.
"""

from __future__ import annotations

import dataclasses
import datetime
import importlib.metadata
import json
import math
import multiprocessing as mp
import os
import queue
import shutil
import sys
import tempfile
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np

if TYPE_CHECKING:
    from tensordict import TensorDict

__all__ = [
    "OU_SIGMA",
    "OU_THETA",
    "check_dataset",
    "collect",
    "dataset_meta",
    "episodes_to_dataset",
    "gym_kwargs",
    "known_env_ids",
    "load_dataset",
    "split_dataset",
]

#: Mean reversion per step of the ``"ou"`` policy's noise, in actions scaled to [-1, 1].
#: 0.15 (the DDPG value) gives a correlation time of about 1 / 0.15 ~ 7 steps.
OU_THETA = 0.15
#: Per-step noise scale of the ``"ou"`` policy. The stationary standard deviation is
#: ``OU_SIGMA / sqrt(1 - (1 - OU_THETA) ** 2)`` ~ 0.57 of the half action range, so the
#: actions cover most of the range while staying correlated.
OU_SIGMA = 0.3

_FORMAT_VERSION = 1
# Most trajectories per task handed to a process: small enough to balance the processes to
# the end, large enough that sending results back is cheap (128 HalfCheetah ones: ~5 MB).
_MAX_TASK = 128
# Most envs a callable policy is called on at once.
_POLICY_BATCH = 64
_BUILTIN_POLICIES = ("random", "ou")
# The arguments that determine a dataset's content: resuming needs all of them to match.
_IDENTITY_FIELDS = ("env_id", "num_trajectories", "horizon", "policy", "seed", "env_kwargs")
_FLOAT_KEYS = ("observation", "action", ("next", "observation"), ("next", "reward"))


@dataclasses.dataclass(frozen=True)
class _EnvEntry:
    horizon: int  # default trajectory length
    kwargs: dict[str, Any]  # passed to gym.make
    discrete: bool  # Discrete action space, stored one-hot


# The core does not import tdm_mbrl.envs, so it keeps its own small table. HalfCheetah keeps
# the x position in the observation (obs[0]) so that its forward reward is a function of
# (obs, next_obs), as in tdm_mbrl.envs.
_ENVS: dict[str, _EnvEntry] = {
    "Pendulum-v1": _EnvEntry(200, {}, False),
    "Acrobot-v1": _EnvEntry(500, {}, True),
    "HalfCheetah-v5": _EnvEntry(200, {"exclude_current_positions_from_observation": False}, False),
}


def known_env_ids() -> list[str]:
    """The env ids :func:`collect` supports."""
    return list(_ENVS)


def gym_kwargs(env_id: str) -> dict[str, Any]:
    """The keyword arguments :func:`collect` passes to ``gymnasium.make(env_id, ...)``."""
    return dict(_env_entry(env_id).kwargs)


def _env_entry(env_id: str) -> _EnvEntry:
    if env_id not in _ENVS:
        raise ValueError(f"unknown env id {env_id!r}; known ids: {', '.join(_ENVS)}")
    return _ENVS[env_id]


def _make_env(env_id: str) -> gym.Env:
    # The wrappers gym.make adds (step counting, API checks) cost more than a Pendulum step;
    # the horizon is enforced by the rollout loop instead.
    return gym.make(env_id, **_env_entry(env_id).kwargs).unwrapped


@dataclasses.dataclass(frozen=True)
class _Actions:
    """What the rollout needs to know about an env's action space."""

    discrete: bool
    dim: int  # stored action dimension (number of actions when discrete)
    low: np.ndarray  # (dim,) float32; [0, 1] per entry when discrete
    high: np.ndarray

    @staticmethod
    def of(env: gym.Env) -> _Actions:
        space = env.action_space
        if isinstance(space, gym.spaces.Discrete):
            n = int(space.n)
            return _Actions(True, n, np.zeros(n, np.float32), np.ones(n, np.float32))
        low = np.asarray(space.low, np.float32).reshape(-1)
        return _Actions(False, low.size, low, np.asarray(space.high, np.float32).reshape(-1))


def _builtin_actions(policy: str, actions: _Actions, seed: int, index: int, horizon: int):
    """The ``(T, A)`` float32 action sequence of trajectory ``index`` under a built-in policy."""
    rng = np.random.default_rng([seed, index])
    if policy == "random":
        if actions.discrete:
            return np.eye(actions.dim, dtype=np.float32)[rng.integers(actions.dim, size=horizon)]
        return rng.uniform(actions.low, actions.high, size=(horizon, actions.dim)).astype(
            np.float32
        )
    # Ornstein-Uhlenbeck noise in [-1, 1] units, started from its stationary distribution so
    # the first action is not always the centre of the range.
    decay = 1.0 - OU_THETA
    eps = rng.standard_normal((horizon, actions.dim))
    x = np.empty((horizon, actions.dim))
    x[0] = eps[0] * OU_SIGMA / math.sqrt(1.0 - decay**2)
    for t in range(1, horizon):
        x[t] = decay * x[t - 1] + OU_SIGMA * eps[t]
    if actions.discrete:
        # Correlated noise over the action logits: the argmax changes every few steps.
        return np.eye(actions.dim, dtype=np.float32)[x.argmax(-1)]
    centre, half = (actions.high + actions.low) / 2, (actions.high - actions.low) / 2
    return (centre + half * np.clip(x, -1.0, 1.0)).astype(np.float32)


def _rollout(
    envs: Sequence[gym.Env],
    reset_seeds: Sequence[int],
    horizon: int,
    actions: _Actions,
    act: Callable[[int, np.ndarray], np.ndarray],
) -> dict[str, np.ndarray]:
    """Step ``len(envs)`` envs in lockstep for ``horizon`` steps; ``act(t, obs (K, O)) -> (K, A)``.

    ``act`` returns the actions to store (one-hot when discrete, within bounds otherwise).
    Returns numpy arrays with the dataset's keys (flattened names), batch ``(K, T)``.
    """
    k = len(envs)
    first = [
        np.asarray(env.reset(seed=int(s))[0], np.float32)
        for env, s in zip(envs, reset_seeds, strict=True)
    ]
    obs = np.empty((k, horizon + 1, first[0].shape[0]), np.float32)  # x_0..x_T
    obs[:, 0] = np.stack(first)
    action = np.zeros((k, horizon, actions.dim), np.float32)
    reward = np.zeros((k, horizon), np.float32)
    terminated = np.zeros((k, horizon), bool)
    truncated = np.zeros((k, horizon), bool)
    end = np.full(k, horizon)  # first padded step of each trajectory
    running, finished = list(range(k)), []
    for t in range(horizon):
        for j in finished:
            obs[j, t + 1] = obs[j, t]  # padding: the terminal observation, repeated
        a = act(t, obs[:, t])  # (K, A)
        still = []
        for j in running:
            env_action = int(a[j].argmax()) if actions.discrete else a[j]
            o, r, term, trunc, _ = envs[j].step(env_action)
            obs[j, t + 1] = o
            action[j, t] = a[j]
            reward[j, t] = r
            if term or trunc:
                terminated[j, t:] = term
                truncated[j, t:] = trunc and not term
                end[j] = t + 1
                finished.append(j)
            else:
                still.append(j)
        running = still
    truncated[running, horizon - 1] = True
    mask = np.arange(horizon)[None, :] < end[:, None]
    return {
        "observation": obs[:, :-1],
        "action": action,
        "next_observation": obs[:, 1:],
        "reward": reward[..., None],
        "terminated": terminated[..., None],
        "truncated": truncated[..., None],
        "mask": mask,
    }


_WORKER_ENV: dict[str, gym.Env] = {}


def _run_task(
    env_id: str,
    horizon: int,
    policy: str,
    seed: int,
    start: int,
    stop: int,
    env: gym.Env | None = None,
) -> dict[str, np.ndarray]:
    """Trajectories ``start..stop-1`` under a built-in policy, one after the other."""
    if env is None:
        if env_id not in _WORKER_ENV:
            _WORKER_ENV[env_id] = _make_env(env_id)
        env = _WORKER_ENV[env_id]
    actions = _Actions.of(env)
    parts = []
    for i in range(start, stop):
        seq = _builtin_actions(policy, actions, seed, i, horizon)[None]  # (1, T, A)
        parts.append(_rollout([env], [seed + i], horizon, actions, lambda t, _o, s=seq: s[:, t]))
    return {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}


def _take(counter: Any, num_tasks: int) -> int | None:
    with counter.get_lock():
        k = counter.value
        if k >= num_tasks:
            return None
        counter.value = k + 1
    return k


def _worker_main(tasks, counter, results, env_id, horizon, policy, seed) -> None:
    """Body of a worker process: take tasks from the shared counter until none are left."""
    try:
        env = None
        while (k := _take(counter, len(tasks))) is not None:
            if env is None:
                env = _make_env(env_id)
            results.put((k, _run_task(env_id, horizon, policy, seed, *tasks[k], env=env)))
    except Exception:  # sent to the parent, which raises it with the worker's traceback
        results.put((None, traceback.format_exc()))


def _mp_context():
    # Linux: fork, so a worker starts in milliseconds with everything already imported. It is
    # safe here because workers never call torch (the usual fork hazard: torch thread pools
    # and CUDA state inherited from the parent); they step numpy/MuJoCo envs and send numpy
    # arrays back. Elsewhere fork is unsafe (macOS) or missing (Windows): spawn, whose
    # workers re-import the caller's __main__ and this module before they join in.
    if sys.platform.startswith("linux"):
        return mp.get_context("fork")
    return mp.get_context("spawn")


def _execute(tasks, run_local, num_procs: int, worker_args: tuple):
    """Yield ``(task_index, result)`` for every task, in completion order.

    This process runs tasks with ``run_local(task)`` and ``num_procs`` worker processes take
    the others from a shared counter, so whoever is free does the next task and a worker that
    is still starting up holds nothing back.
    """
    if num_procs == 0:
        for k, task in enumerate(tasks):
            yield k, run_local(task)
        return
    ctx = _mp_context()
    counter = ctx.Value("q", 0)
    results = ctx.Queue()
    procs = [
        ctx.Process(target=_worker_main, args=(tasks, counter, results, *worker_args), daemon=True)
        for _ in range(num_procs)
    ]
    for p in procs:
        p.start()

    def receive(timeout: float | None):
        k, res = results.get(timeout=timeout) if timeout else results.get_nowait()
        if k is None:
            raise RuntimeError(f"a collection worker failed:\n{res}")
        return k, res

    try:
        received = 0
        while received < len(tasks):
            k = _take(counter, len(tasks))
            if k is not None:
                yield k, run_local(tasks[k])
                received += 1
                while True:  # hand over whatever the workers finished meanwhile
                    try:
                        item = receive(None)
                    except queue.Empty:
                        break
                    yield item
                    received += 1
                continue
            try:
                item = receive(1.0)
            except queue.Empty:
                # The remaining tasks are held by workers: they must still be running.
                if any(p.exitcode not in (None, 0) for p in procs) or all(
                    p.exitcode is not None for p in procs
                ):
                    codes = [p.exitcode for p in procs]
                    raise RuntimeError(
                        f"collection workers exited (exit codes {codes}) "
                        f"with {len(tasks) - received} tasks unfinished"
                    ) from None
                continue
            yield item
            received += 1
    finally:
        # Every task is done (or this is failing): a worker still starting up must not take
        # any, and nothing the workers hold is worth waiting for.
        with counter.get_lock():
            counter.value = len(tasks)
        for p in procs:
            p.join(timeout=0.05)
            if p.is_alive():
                p.terminate()
                p.join()
        results.close()


# ----------------------------------------------------------------------------- policies


def _policy_name(policy: Any) -> str:
    if isinstance(policy, str):
        return policy
    return getattr(policy, "__qualname__", None) or type(policy).__qualname__


def _callable_act(policy: Any, actions: _Actions) -> Callable[[int, np.ndarray], np.ndarray]:
    """Wrap a user policy into ``act(t, obs (K, O)) -> (K, A)`` stored actions."""
    import torch
    from tensordict import TensorDict
    from tensordict.nn import TensorDictModuleBase

    is_td_policy = isinstance(policy, TensorDictModuleBase) or (
        hasattr(policy, "in_keys") and hasattr(policy, "out_keys")
    )
    device = torch.device("cpu")
    if isinstance(policy, torch.nn.Module):
        for p in policy.parameters():
            device = p.device
            break

    def act(t: int, obs: np.ndarray) -> np.ndarray:
        k = obs.shape[0]
        if is_td_policy:
            td = TensorDict({"observation": torch.as_tensor(obs, device=device)}, batch_size=[k])
            with torch.no_grad():
                out = policy(td)
            a = out.get("action").detach().cpu().numpy()
        else:
            a = np.asarray(policy(obs.copy()))
        if actions.discrete and a.shape in ((k,), (k, 1)) and np.issubdtype(a.dtype, np.integer):
            a = np.eye(actions.dim, dtype=np.float32)[a.reshape(k)]
        a = np.asarray(a, np.float32)
        if a.shape != (k, actions.dim):
            raise ValueError(
                f"policy returned actions of shape {a.shape}, expected ({k}, {actions.dim})"
                + (" or integer indices" if actions.discrete else "")
            )
        if not np.isfinite(a).all():
            raise ValueError(f"policy returned non-finite actions at step {t}")
        if actions.discrete:
            return np.eye(actions.dim, dtype=np.float32)[a.argmax(-1)]
        return np.clip(a, actions.low, actions.high)

    return act


# ----------------------------------------------------------------------------- storage


def _versions() -> dict[str, str | None]:
    out = {}
    for name, dist in [
        ("gymnasium", "gymnasium"),
        ("mujoco", "mujoco"),
        ("torch", "torch"),
        ("tensordict", "tensordict"),
        ("numpy", "numpy"),
        ("tdm_mbrl", "tdm-mbrl"),
    ]:
        try:
            out[name] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    return out


def _write_json(path: Path, obj: dict) -> None:
    """Write ``obj`` so that readers see either the old or the new file, never a partial one."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _read_json(path: Path) -> dict:
    try:
        with open(path) as f:
            return json.load(f)
    except FileNotFoundError:
        raise ValueError(
            f"{path.parent} is not a complete dataset: {path.name} is missing"
        ) from None
    except json.JSONDecodeError as err:
        raise ValueError(f"dataset file {path} is corrupt: {err}") from None


def _template(obs_dim: int, action_dim: int) -> TensorDict:
    """One step of the dataset, to expand to [N, T] without allocating."""
    import torch
    from tensordict import TensorDict

    f32, b, i64 = torch.float32, torch.bool, torch.int64
    return TensorDict(
        {
            "observation": torch.zeros(obs_dim, dtype=f32),
            "action": torch.zeros(action_dim, dtype=f32),
            "next": {
                "observation": torch.zeros(obs_dim, dtype=f32),
                "reward": torch.zeros(1, dtype=f32),
                "terminated": torch.zeros(1, dtype=b),
                "truncated": torch.zeros(1, dtype=b),
                "done": torch.zeros(1, dtype=b),
            },
            "mask": torch.zeros((), dtype=b),
            "episode": torch.zeros((), dtype=i64),
            "reset_seed": torch.zeros((), dtype=i64),
            "step": torch.zeros((), dtype=i64),
        },
        batch_size=[],
    )


def _fill(dst: TensorDict, start: int, res: dict[str, np.ndarray], seed: int) -> None:
    """Write a task's trajectories into rows ``start..`` of ``dst`` (in memory or memmap)."""
    import torch

    k, horizon = res["mask"].shape
    sl = slice(start, start + k)
    done = np.logical_or(res["terminated"], res["truncated"])
    for key, value in [
        ("observation", res["observation"]),
        ("action", res["action"]),
        (("next", "observation"), res["next_observation"]),
        (("next", "reward"), res["reward"]),
        (("next", "terminated"), res["terminated"]),
        (("next", "truncated"), res["truncated"]),
        (("next", "done"), done),
        ("mask", res["mask"]),
    ]:
        dst.get(key)[sl] = torch.from_numpy(np.ascontiguousarray(value))
    episode = torch.arange(start, start + k, dtype=torch.int64)[:, None].expand(k, horizon)
    dst.get("episode")[sl] = episode
    dst.get("reset_seed")[sl] = episode + seed
    dst.get("step")[sl] = torch.arange(horizon, dtype=torch.int64).expand(k, horizon)


def _sync(td: TensorDict) -> None:
    """Push the memory-mapped data files to disk before progress.json claims them."""
    for leaf in td.values(include_nested=True, leaves_only=True):
        filename = getattr(leaf, "filename", None)
        if filename:
            fd = os.open(filename, os.O_RDWR)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)


def _check_files(path: Path, meta: dict) -> None:
    """Raise ValueError unless ``path/data`` holds every leaf with its full size."""
    data = path / "data"
    n, horizon = meta["num_trajectories"], meta["horizon"]
    expected = _template(meta["obs_dim"], meta["action_dim"])
    for key in expected.keys(include_nested=True, leaves_only=True):
        parts = (key,) if isinstance(key, str) else key
        leaf = expected.get(key)
        file = data.joinpath(*parts[:-1], parts[-1] + ".memmap")
        size = n * horizon * leaf.numel() * leaf.element_size()
        if not file.is_file():
            raise ValueError(f"dataset at {path} is corrupt: data file {file} is missing")
        if file.stat().st_size != size:
            raise ValueError(
                f"dataset at {path} is corrupt: {file} has {file.stat().st_size} bytes, "
                f"expected {size} for {'/'.join(parts)} of shape "
                f"{[n, horizon, *leaf.shape]}"
            )
        if not data.joinpath(*parts[:-1], "meta.json").is_file():
            raise ValueError(f"dataset at {path} is corrupt: TensorDict metadata is missing")


def _open_data(path: Path, meta: dict) -> TensorDict:
    from tensordict import TensorDict

    _check_files(path, meta)
    try:
        td = TensorDict.load_memmap(path / "data")
    except (OSError, RuntimeError, ValueError, KeyError, TypeError) as err:
        raise ValueError(f"dataset at {path} is corrupt: {err}") from err
    if tuple(td.batch_size) != (meta["num_trajectories"], meta["horizon"]):
        raise ValueError(
            f"dataset at {path} is corrupt: data has batch size {list(td.batch_size)}, "
            f"meta.json says [{meta['num_trajectories']}, {meta['horizon']}]"
        )
    return td


def _create(path: Path, meta: dict) -> None:
    """Preallocate the dataset in a temporary folder and move it to ``path`` in one rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    try:
        n, horizon = meta["num_trajectories"], meta["horizon"]
        # Files are created sparse at their full size: disk fills as trajectories arrive.
        _template(meta["obs_dim"], meta["action_dim"]).expand(n, horizon).memmap_like(tmp / "data")
        _write_json(tmp / "progress.json", {"completed": 0})
        _write_json(tmp / "meta.json", meta)
        if path.exists():
            path.rmdir()  # only ever an empty folder here
        os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _prepare(path: Path, meta: dict) -> int:
    """Create or validate the dataset at ``path``; returns the completed trajectory count."""
    if not path.exists() or (path.is_dir() and not any(path.iterdir())):
        _create(path, meta)
        return 0
    if not (path / "meta.json").is_file():
        raise ValueError(
            f"{path} exists and is not a tdm_mbrl dataset (no meta.json); use an empty or new path"
        )
    old = _read_json(path / "meta.json")
    diffs = [
        f"{name}: {old.get(name)!r} on disk vs {meta[name]!r} requested"
        for name in _IDENTITY_FIELDS
        if old.get(name) != meta[name]
    ]
    if diffs:
        raise ValueError(
            f"{path} holds a dataset collected with different arguments ({'; '.join(diffs)}). "
            "Use another path, or delete it to collect again."
        )
    completed = int(_read_json(path / "progress.json").get("completed", -1))
    if not 0 <= completed <= meta["num_trajectories"]:
        raise ValueError(f"dataset at {path} is corrupt: progress.json says {completed}")
    _open_data(path, old)
    return completed


# ----------------------------------------------------------------------------- public API


def collect(
    env_id: str,
    num_trajectories: int,
    horizon: int | None = None,
    policy: str | Callable[..., Any] = "random",
    seed: int = 0,
    path: str | os.PathLike | None = None,
    num_workers: int = 2,
    progress: bool = True,
    chunk_size: int = 1000,
) -> TensorDict:
    """Collect ``num_trajectories`` fixed-horizon trajectories from a real Gymnasium env.

    Args:
        env_id: ``"Pendulum-v1"``, ``"Acrobot-v1"`` or ``"HalfCheetah-v5"`` (with the x
            position kept as ``obs[0]``).
        num_trajectories: N.
        horizon: steps per trajectory T; defaults to 200 (Pendulum, HalfCheetah) or 500
            (Acrobot).
        policy: ``"random"`` (uniform actions, the paper's data), ``"ou"`` (Ornstein-Uhlenbeck
            noise with :data:`OU_THETA`, :data:`OU_SIGMA`, clipped to the bounds; for Acrobot
            the argmax of correlated logits), a callable ``policy(obs (K, O)) -> (K, A)`` on
            numpy arrays (discrete envs: one-hot/logits or ``(K,)`` integer actions), or a
            TensorDict policy reading ``"observation"`` and writing ``"action"`` with batch
            ``[K]``. Callable and TensorDict policies run in this process on batches of
            ``K <= min(64, chunk_size)`` envs stepped in lockstep; if they have a ``reset()``
            method it is called before each batch. Continuous actions are clipped to the
            bounds and the clipped action is stored. A callable is recognised on resume by
            its qualified name only.
        seed: trajectory ``i`` is reset with seed ``seed + i``; its action noise is seeded
            with ``(seed, i)``.
        path: folder for a resumable memory-mapped dataset (see the module docstring).
            Re-running with the same arguments resumes; different arguments raise.
        num_workers: processes collecting, this one included (built-in policies only).
        progress: show a tqdm bar over trajectories.
        chunk_size: trajectories per progress checkpoint on disk: an interruption loses at
            most this much work. Does not change the data.

    Returns:
        TensorDict with batch ``[N, T]`` (keys in the module docstring), memory-mapped from
        ``path`` when given.

    Example:
        >>> td = collect("Pendulum-v1", 4, horizon=10, num_workers=1, progress=False)
        >>> td.batch_size, td["observation"].shape, td["next", "reward"].shape
        (torch.Size([4, 10]), torch.Size([4, 10, 3]), torch.Size([4, 10, 1]))
    """
    from tqdm.auto import tqdm

    entry = _env_entry(env_id)
    horizon = entry.horizon if horizon is None else horizon
    for name, value, low in [
        ("num_trajectories", num_trajectories, 1),
        ("horizon", horizon, 1),
        ("num_workers", num_workers, 1),
        ("chunk_size", chunk_size, 1),
        ("seed", seed, 0),
    ]:
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
            raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    num_trajectories, horizon, seed = int(num_trajectories), int(horizon), int(seed)
    if isinstance(policy, str) and policy not in _BUILTIN_POLICIES:
        raise ValueError(
            f"unknown policy {policy!r}; use one of {_BUILTIN_POLICIES} or a callable policy"
        )
    if not isinstance(policy, str) and not callable(policy):
        raise ValueError(f"policy must be a name or a callable, got {type(policy).__name__}")

    env = _make_env(env_id)
    actions = _Actions.of(env)
    obs_dim = int(np.prod(env.observation_space.shape))
    meta = {
        "format_version": _FORMAT_VERSION,
        "env_id": env_id,
        "env_kwargs": entry.kwargs,
        "num_trajectories": num_trajectories,
        "horizon": horizon,
        "policy": _policy_name(policy),
        "policy_params": {"theta": OU_THETA, "sigma": OU_SIGMA}
        if isinstance(policy, str) and policy == "ou"
        else {},
        "seed": seed,
        "obs_dim": obs_dim,
        "action_dim": actions.dim,
        "discrete": actions.discrete,
        "versions": _versions(),
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }

    if path is None:
        dst, completed = (
            _template(obs_dim, actions.dim).expand(num_trajectories, horizon).clone(),
            0,
        )
    else:
        path = Path(path)
        completed = _prepare(path, meta)
        dst = _open_data(path, _read_json(path / "meta.json"))

    remaining = num_trajectories - completed
    if remaining:
        if isinstance(policy, str):
            # Small tasks balance the processes; a trajectory is independent of its task.
            size = max(1, min(_MAX_TASK, math.ceil(remaining / (16 * num_workers))))
            num_procs = num_workers - 1
            envs = [env]

            def run_local(task):
                return _run_task(env_id, horizon, policy, seed, *task, env=env)
        else:
            size, num_procs = min(_POLICY_BATCH, chunk_size, remaining), 0
            envs = [env] + [_make_env(env_id) for _ in range(size - 1)]
            act = _callable_act(policy, actions)

            def run_local(task):
                if callable(getattr(policy, "reset", None)):
                    policy.reset()
                start, stop = task
                seeds = range(seed + start, seed + stop)
                return _rollout(envs[: stop - start], seeds, horizon, actions, act)

        bounds = list(range(completed, num_trajectories, size)) + [num_trajectories]
        tasks = list(zip(bounds[:-1], bounds[1:], strict=True))
        num_procs = min(num_procs, len(tasks) - 1)
        done = [False] * len(tasks)
        prefix, recorded = 0, completed  # tasks finished in order, trajectories on record
        bar = tqdm(
            total=num_trajectories,
            initial=completed,
            disable=not progress,
            desc=f"collect {env_id}",
            unit="traj",
        )
        results = _execute(tasks, run_local, num_procs, (env_id, horizon, policy, seed))
        try:
            for k, res in results:
                _fill(dst, tasks[k][0], res, seed)
                bar.update(tasks[k][1] - tasks[k][0])
                done[k] = True
                while prefix < len(tasks) and done[prefix]:
                    prefix += 1
                on_record = tasks[prefix - 1][1] if prefix else completed
                if path is not None and (
                    on_record >= recorded + chunk_size or on_record == num_trajectories
                ):
                    _sync(dst)
                    _write_json(path / "progress.json", {"completed": on_record})
                    recorded = on_record
        finally:
            results.close()  # stops the workers now, also when this loop raised
            bar.close()
            for e in envs:
                e.close()
    else:
        env.close()
    return dst if path is None else load_dataset(path)


def dataset_meta(path: str | os.PathLike) -> dict:
    """The ``meta.json`` of a dataset folder, plus ``"completed"`` from ``progress.json``."""
    path = Path(path)
    if not path.is_dir():
        raise ValueError(f"no dataset at {path}: the folder does not exist")
    meta = _read_json(path / "meta.json")
    meta["completed"] = int(_read_json(path / "progress.json").get("completed", 0))
    return meta


def load_dataset(path: str | os.PathLike) -> TensorDict:
    """Open a complete dataset written by :func:`collect` (memory-mapped, nothing is read yet).

    Raises ValueError when the folder is missing, incomplete (an interrupted collection: re-run
    :func:`collect` with the same arguments to finish it) or corrupt. Call ``.clone()`` on the
    result (or a slice of it) to load it into memory.
    """
    path = Path(path)
    meta = dataset_meta(path)
    if meta["completed"] != meta["num_trajectories"]:
        raise ValueError(
            f"dataset at {path} is incomplete: {meta['completed']} of "
            f"{meta['num_trajectories']} trajectories collected; re-run collect() with the "
            "same arguments and path to resume"
        )
    return _open_data(path, meta)


def split_dataset(
    td: TensorDict, fractions: Sequence[float] = (0.9, 0.05, 0.05), seed: int = 0
) -> tuple[TensorDict, ...]:
    """Split a ``[N, T]`` dataset by trajectory into ``len(fractions)`` disjoint parts.

    Trajectories are shuffled with ``seed`` (same seed, same split), then each part gets its
    fraction of N, at least one trajectory for every positive fraction. Within a part the
    trajectories keep their original order. The parts are in-memory copies.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"observation": torch.randn(20, 5, 3)}, batch_size=[20, 5])
        >>> [p.batch_size[0] for p in split_dataset(td)]
        [18, 1, 1]
    """
    import torch

    fractions = [float(f) for f in fractions]
    if not fractions or any(not math.isfinite(f) or f < 0 for f in fractions):
        raise ValueError(f"fractions must be non-negative numbers, got {fractions}")
    if abs(sum(fractions) - 1.0) > 1e-6:
        raise ValueError(f"fractions must sum to 1, got {fractions} (sum {sum(fractions)})")
    if td.batch_dims < 1:
        raise ValueError("split_dataset needs a dataset with a trajectory batch dimension")
    n = td.batch_size[0]
    positive = sum(f > 0 for f in fractions)
    if n < positive:
        raise ValueError(f"cannot split {n} trajectories into {positive} non-empty parts")
    # Largest remainder, then every positive fraction gets at least one trajectory.
    exact = [f * n for f in fractions]
    counts = [math.floor(x) for x in exact]
    order = sorted(range(len(exact)), key=lambda i: counts[i] - exact[i])
    for i in order[: n - sum(counts)]:
        counts[i] += 1
    for i, f in enumerate(fractions):
        if f > 0 and counts[i] == 0:
            counts[i] = 1
            counts[max(range(len(counts)), key=counts.__getitem__)] -= 1
    perm = torch.from_numpy(np.random.default_rng(seed).permutation(n))
    parts, start = [], 0
    for c in counts:
        idx, _ = torch.sort(perm[start : start + c])
        parts.append(td[idx])
        start += c
    return tuple(parts)


def episodes_to_dataset(
    episodes: Sequence[dict[str, np.ndarray]],
    horizon: int,
    terminated: Sequence[bool] | None = None,
    first_episode: int = 0,
) -> TensorDict:
    """Closed-loop episodes as a dataset ``[N, horizon]`` with :func:`collect`'s keys.

    Each episode (``"observations" (T+1, O)``, ``"actions" (T, A)``, ``"rewards" (T,)``, as in
    :attr:`~tdm_mbrl.controllers.ClosedLoopResult.trajectories`) is cut into consecutive
    pieces of ``horizon`` steps; the last piece is padded as :func:`collect` pads (the last
    observation repeated, zero action, ``mask`` False). So data gathered by a controller can
    be concatenated with random-policy data and trained on with the same loop.

    Args:
        episodes: the episodes, each at least one step long.
        horizon: steps per row of the dataset.
        terminated: per episode, whether its last step was a termination (default: none).
        first_episode: ``"episode"`` index given to the first episode's rows.

    Example:
        >>> ep = {"observations": np.zeros((6, 3)), "actions": np.zeros((5, 1)),
        ...       "rewards": np.zeros(5)}
        >>> td = episodes_to_dataset([ep], horizon=4)
        >>> td.batch_size, td["mask"].sum().item()
        (torch.Size([2, 4]), 5)
    """
    import torch

    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    if not episodes:
        raise ValueError("episodes_to_dataset needs at least one episode")
    terminated = [False] * len(episodes) if terminated is None else list(terminated)
    if len(terminated) != len(episodes):
        raise ValueError(f"{len(terminated)} terminated flags for {len(episodes)} episodes")
    rows: list[dict[str, np.ndarray]] = []
    for e, (ep, term) in enumerate(zip(episodes, terminated, strict=True)):
        obs = np.asarray(ep["observations"], dtype=np.float32)
        act = np.asarray(ep["actions"], dtype=np.float32)
        rew = np.asarray(ep.get("rewards", np.zeros(len(act))), dtype=np.float32)
        t = act.shape[0]
        if t < 1 or obs.ndim != 2 or act.ndim != 2 or obs.shape[0] != t + 1 or rew.shape != (t,):
            raise ValueError(
                f"episode {e}: expected observations (T+1, O), actions (T, A) and rewards (T,) "
                f"with T >= 1, got {obs.shape}, {act.shape} and {rew.shape}"
            )
        for name, x in (("observations", obs), ("actions", act), ("rewards", rew)):
            if not np.isfinite(x).all():
                raise ValueError(f"episode {e}: {name} contain NaN or inf")
        for lo in range(0, t, horizon):
            k = min(horizon, t - lo)
            pad = horizon - k
            last = obs[lo + k]
            cur = np.concatenate([obs[lo : lo + k], np.repeat(last[None], pad, 0)])
            nxt = np.concatenate([obs[lo + 1 : lo + k + 1], np.repeat(last[None], pad, 0)])
            ended = np.zeros(horizon, dtype=bool)
            ended[k - 1 :] = lo + k == t
            term_flags = ended & bool(term)
            rows.append(
                {
                    "observation": cur,
                    "action": np.concatenate([act[lo : lo + k], np.zeros((pad, act.shape[1]))]),
                    "next_observation": nxt,
                    "reward": np.concatenate([rew[lo : lo + k], np.zeros(pad)])[:, None],
                    "terminated": term_flags[:, None],
                    "truncated": (ended & ~term_flags)[:, None],
                    "mask": np.arange(horizon) < k,
                    "episode": np.full(horizon, first_episode + e),
                    "step": lo + np.arange(horizon),
                }
            )
    out = _template(obs.shape[1], act.shape[1]).expand(len(rows), horizon).clone()
    for key, name in [
        ("observation", "observation"),
        ("action", "action"),
        (("next", "observation"), "next_observation"),
        (("next", "reward"), "reward"),
        (("next", "terminated"), "terminated"),
        (("next", "truncated"), "truncated"),
        ("mask", "mask"),
        ("episode", "episode"),
        ("step", "step"),
    ]:
        value = np.stack([r[name] for r in rows])
        out.set(key, torch.from_numpy(value).to(out.get(key).dtype))
    out.set(("next", "done"), out.get(("next", "terminated")) | out.get(("next", "truncated")))
    out.set("reset_seed", torch.full((len(rows), horizon), -1, dtype=torch.int64))
    return out


def check_dataset(td: TensorDict) -> None:
    """Raise ValueError naming the key when observations, actions or rewards are not finite.

    Reads ``[N, T]`` datasets in blocks of trajectories, so memory-mapped datasets of any size
    are checked in bounded memory.
    """
    import torch

    block = 1024
    for key in _FLOAT_KEYS:
        if key not in td.keys(include_nested=True):
            if key == ("next", "reward"):
                continue
            raise ValueError(f"dataset is missing the key {key!r}")
        value = td.get(key)
        for start in range(0, max(value.shape[0], 1), block):
            finite = torch.isfinite(value[start : start + block])
            if not bool(finite.all()):
                bad = (~finite).reshape(finite.shape[0], -1).any(-1).nonzero().flatten()
                raise ValueError(
                    f"dataset key {key!r} has NaN/inf values "
                    f"(first in trajectory {start + int(bad[0])})"
                )
