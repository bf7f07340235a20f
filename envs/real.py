"""The one real-env loop: :func:`rollout`, and :func:`collect` (rollout in a process pool).

:func:`rollout` steps real Gymnasium envs under a policy from seeded resets and records the
episodes as one flat TensorDict of steps in TorchRL's keys (see :mod:`tdm_mbrl.data`):
random data, planner episodes and evaluation episodes are all recorded by this loop, and
all land in the same :class:`~tdm_mbrl.data.EpisodeStore`.

:func:`collect` is that loop with a built-in random or Ornstein-Uhlenbeck policy, spread over
processes, writing a resumable store. Trajectory ``i`` depends only on ``(seed, i)``: its reset
seed is :func:`data_reset_seed` ``(seed, i)`` (from 10^9 up, so no evaluation or tuning start,
all below 10^9, is ever a training start) and its action noise comes from
``numpy.random.default_rng([seed, i])``.
The data is therefore identical for any ``num_workers`` and ``chunk_size`` and across an
interrupted and resumed collection.

Parallelism: ``num_workers`` counts the calling process. It runs trajectories itself while
``num_workers - 1`` worker processes start and then take work from the same shared counter,
so a worker's startup never delays the collection. Workers step numpy/MuJoCo envs and return
numpy arrays; they never call torch. On Linux they are forked (ready in milliseconds);
elsewhere they are spawned, re-importing the caller's ``__main__``, so scripts need the usual
``if __name__ == "__main__":`` guard. Every process steps the unwrapped Gymnasium env (the
wrappers only check the API and count steps, which this loop does) with action sequences
sampled up front: one process alone is several times faster than the usual
``env.step(env.action_space.sample())`` loop on cheap envs such as Pendulum.
"""

from __future__ import annotations

import ctypes
import math
import multiprocessing as mp
import os
import queue
import signal
import sys
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from tqdm.auto import tqdm

from tdm_mbrl.data import EpisodeStore
from tdm_mbrl.envs.tasks import Task, get_task
from tdm_mbrl.seeds import DATA_SEED_BASE as DATA_SEED_BASE  # re-exported from tdm_mbrl.seeds
from tdm_mbrl.seeds import DATA_SEED_STRIDE as DATA_SEED_STRIDE
from tdm_mbrl.seeds import data_reset_seed as data_reset_seed
from tdm_mbrl.seeds import seed_list as seed_list

__all__ = ["OU_SIGMA", "OU_THETA", "collect", "rollout", "seed_list"]

#: Mean reversion per step of the ``"ou"`` policy's noise, in actions scaled to [-1, 1].
#: 0.15 (the DDPG value) gives a correlation time of about 1 / 0.15 ~ 7 steps.
OU_THETA = 0.15
#: Per-step noise scale of the ``"ou"`` policy. The stationary standard deviation is
#: ``OU_SIGMA / sqrt(1 - (1 - OU_THETA) ** 2)`` ~ 0.57 of the half action range.
OU_SIGMA = 0.3
_BUILTIN_POLICIES = ("random", "ou")
# Most trajectories per task handed to a process: small enough to balance the processes to
# the end, large enough that sending results back is cheap (128 HalfCheetah ones: ~5 MB).
_MAX_TASK = 128
# The arguments that determine a collected dataset's content: resuming needs them to match.
_IDENTITY_FIELDS = ("env_id", "env_kwargs", "num_trajectories", "horizon", "policy", "seed")

Act = Callable[[int, np.ndarray], np.ndarray]  # act(t, obs (K, O)) -> model-space actions (K, A)


def _make_env(env_id: str, env_kwargs: dict) -> gym.Env:
    # The wrappers gym.make adds (step counting, API checks) cost more than a Pendulum step;
    # the horizon is enforced by the loop instead. The task may add its own (a one-hot
    # observation for a Discrete observation space).
    return get_task(env_id, env_kwargs).make_unwrapped_env()


# ----------------------------------------------------------------------------- the loop
def _loop(
    envs: Sequence[gym.Env],
    reset_seeds: Sequence[int],
    horizon: int,
    discrete: bool,
    act: Act,
    timing: dict | None = None,
) -> dict[str, np.ndarray]:
    """Step ``len(envs)`` envs in lockstep from seeded resets for at most ``horizon`` steps.

    ``act(t, obs (K, O))`` returns stored actions (one-hot when discrete, within bounds
    otherwise); only envs still running are stepped and recorded. Returns flat numpy arrays
    of the recorded steps, episode after episode (``"episode"``: index into ``envs``).
    With ``timing``, the wall time of every ``act`` call is appended to ``timing["ms"]``.
    """
    k = len(envs)
    obs = np.stack(
        [
            np.asarray(e.reset(seed=int(s))[0], np.float32)
            for e, s in zip(envs, reset_seeds, strict=True)
        ]
    )  # (K, O)
    rec: dict[str, list] = {
        n: [[] for _ in range(k)] for n in ("obs", "act", "next", "rew", "term")
    }
    lat: list[list[float]] = [[] for _ in range(k)]
    running = list(range(k))
    for t in range(horizon):
        start = time.perf_counter()
        a = act(t, obs)  # (K, A)
        ms = (time.perf_counter() - start) * 1e3
        still = []
        for j in running:
            o, r, term, trunc, _ = envs[j].step(int(a[j].argmax()) if discrete else a[j])
            rec["obs"][j].append(obs[j].copy())
            rec["act"][j].append(a[j])
            rec["rew"][j].append(r)
            rec["term"][j].append(term)
            lat[j].append(ms)
            obs[j] = o
            rec["next"][j].append(obs[j].copy())
            if not (term or trunc):
                still.append(j)
        running = still
        if not running:
            break
    lengths = np.array([len(x) for x in rec["rew"]])
    term = np.concatenate([np.asarray(x, bool) for x in rec["term"]])
    ends = np.cumsum(lengths) - 1
    truncated = np.zeros_like(term)
    truncated[ends] = ~term[ends]  # the time limit, or the env's own truncation
    if timing is not None:
        timing.setdefault("ms", []).extend(float(x) for row in lat for x in row)
        # The envs each call planned for, to turn a call's time into a per-env cost.
        timing.setdefault("envs", []).extend(k for row in lat for _ in row)
    return {
        "observation": np.concatenate([np.stack(x) for x in rec["obs"]]),
        "action": np.concatenate([np.stack(x) for x in rec["act"]]).astype(np.float32),
        "next_observation": np.concatenate([np.stack(x) for x in rec["next"]]),
        "reward": np.concatenate([np.asarray(x, np.float32) for x in rec["rew"]])[:, None],
        "terminated": term[:, None],
        "truncated": truncated[:, None],
        "episode": np.repeat(np.arange(k), lengths),
        "step": np.concatenate([np.arange(n) for n in lengths]),
        "reset_seed": np.repeat(np.asarray(reset_seeds, np.int64), lengths),
    }


def _to_tensordict(parts: Sequence[dict[str, np.ndarray]]) -> TensorDict:
    """Flat numpy episodes (episode ids local to each part) as one TensorDict in TorchRL keys."""
    offset, episode = 0, []
    for p in parts:
        episode.append(p["episode"] + offset)
        offset += int(p["episode"].max()) + 1 if p["episode"].size else 0

    def cat(name: str) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(np.concatenate([p[name] for p in parts])))

    term, trunc = cat("terminated"), cat("truncated")
    return TensorDict(
        {
            "observation": cat("observation"),
            "action": cat("action"),
            "next": {
                "observation": cat("next_observation"),
                "reward": cat("reward"),
                "terminated": term,
                "truncated": trunc,
                "done": term | trunc,
            },
            "episode": torch.from_numpy(np.concatenate(episode)),
            "step": cat("step"),
            "reset_seed": cat("reset_seed"),
        },
        batch_size=[sum(len(p["step"]) for p in parts)],
    )


# ----------------------------------------------------------------------------- policies
def _bounds(task: Task) -> tuple[np.ndarray, np.ndarray]:
    return task.action_low.numpy().astype(np.float32), task.action_high.numpy().astype(np.float32)


def _builtin_actions(policy: str, task_info: tuple, seed: int, index: int, horizon: int):
    """The ``(T, A)`` float32 action sequence of trajectory ``index`` under a built-in policy."""
    discrete, low, high = task_info
    dim = low.size
    rng = np.random.default_rng([seed, index])
    if policy == "random":
        if discrete:
            return np.eye(dim, dtype=np.float32)[rng.integers(dim, size=horizon)]
        return rng.uniform(low, high, size=(horizon, dim)).astype(np.float32)
    # Ornstein-Uhlenbeck noise in [-1, 1] units, started from its stationary distribution so
    # the first action is not always the centre of the range.
    decay = 1.0 - OU_THETA
    eps = rng.standard_normal((horizon, dim))
    x = np.empty((horizon, dim))
    x[0] = eps[0] * OU_SIGMA / math.sqrt(1.0 - decay**2)
    for t in range(1, horizon):
        x[t] = decay * x[t - 1] + OU_SIGMA * eps[t]
    if discrete:
        # Correlated noise over the action logits: the argmax changes every few steps.
        return np.eye(dim, dtype=np.float32)[x.argmax(-1)]
    centre, half = (high + low) / 2, (high - low) / 2
    return (centre + half * np.clip(x, -1.0, 1.0)).astype(np.float32)


def _batched(policy: Any) -> bool:
    """Whether a controller with ``act`` takes a batch of envs (``batched = True``)."""
    return bool(getattr(policy, "batched", False))


def _policy_act(policy: Any, task: Task) -> Act:
    """``act(t, obs (K, O)) -> (K, A)`` stored actions for a controller or a policy.

    Controllers with ``act`` control all envs at once when they say ``batched = True`` (the
    planners: ``act(obs (K, O)) -> (K, A)``), else one env (the CasADi MPC:
    ``act(obs (O,))``; :func:`rollout` then runs one env at a time). TensorDict policies (read
    ``"observation"``, write ``"action"``) and plain callables on numpy ``(K, O)`` batches
    control all envs at once.
    """
    low, high = _bounds(task)
    dim = task.action_dim
    if hasattr(policy, "act") and _batched(policy):
        batch_act = policy.act

        def raw(obs: np.ndarray) -> np.ndarray:
            return np.asarray(batch_act(obs), np.float32).reshape(obs.shape[0], -1)
    elif hasattr(policy, "act"):
        per_env = policy.act

        def raw(obs: np.ndarray) -> np.ndarray:
            if obs.shape[0] != 1:
                raise ValueError(
                    f"{type(policy).__name__} controls one env at a time; use num_envs=1"
                )
            return np.asarray(per_env(obs[0]), np.float32).reshape(1, -1)
    elif isinstance(policy, TensorDictModuleBase) or (
        hasattr(policy, "in_keys") and hasattr(policy, "out_keys")
    ):
        device = (
            next((p.device for p in policy.parameters()), torch.device("cpu"))
            if isinstance(policy, torch.nn.Module)
            else torch.device("cpu")
        )

        def raw(obs: np.ndarray) -> np.ndarray:
            td = TensorDict({"observation": torch.as_tensor(obs, device=device)}, [obs.shape[0]])
            with torch.no_grad():
                return policy(td).get("action").detach().cpu().numpy()
    elif callable(policy):

        def raw(obs: np.ndarray) -> np.ndarray:
            return np.asarray(policy(obs.copy()))
    else:
        raise ValueError(f"policy must be a name, a controller or a callable, got {policy!r}")

    def act(t: int, obs: np.ndarray) -> np.ndarray:
        k = obs.shape[0]
        a = raw(obs)
        if task.discrete and a.shape in ((k,), (k, 1)) and np.issubdtype(a.dtype, np.integer):
            a = np.eye(dim, dtype=np.float32)[a.reshape(k)]
        a = np.asarray(a, np.float32)
        if a.shape != (k, dim):
            raise ValueError(
                f"policy returned actions of shape {a.shape}, expected ({k}, {dim})"
                + (" or integer indices" if task.discrete else "")
            )
        if not np.isfinite(a).all():
            raise ValueError(f"policy returned non-finite actions at step {t}")
        if task.discrete:
            return np.eye(dim, dtype=np.float32)[a.argmax(-1)]
        return np.clip(a, low, high)

    return act


def rollout(
    task: Task | str,
    policy: Any,
    seeds: str | int | Iterable[int],
    num_envs: int = 1,
    max_steps: int | None = None,
    progress: bool = False,
    timing: dict | None = None,
) -> TensorDict:
    """Real episodes from seeded resets, one per seed, as a flat TensorDict of steps.

    Args:
        task: a :class:`Task` or its gym id.
        policy: ``"random"``/``"ou"`` (seed ``s`` draws its actions from
            ``default_rng([0, s])``), a controller with ``reset()`` and ``act`` (a batched
            one, ``batched = True`` like the planners, takes ``(K, O)``; any other controls
            one env, ``act(obs (O,))``, and its episodes run one at a time whatever
            ``num_envs`` says), a TensorDict policy (reads ``"observation"``, writes
            ``"action"``, batch ``[K]``) or a callable on numpy ``(K, O)`` batches.
            A ``reset()`` method is called before every batch of episodes. Continuous actions
            are clipped to the bounds and the clipped action is recorded; discrete ones are
            recorded one-hot.
        seeds: reset seeds, ``"0-9"``, ``[3, 5]`` or an int.
        num_envs: envs stepped in lockstep, each from its own seeded reset; the policy sees
            their observations as one ``(K, O)`` batch. Episode ``i`` is the same whatever
            ``num_envs`` is (up to float rounding in a batched policy).
        max_steps: steps per episode at most (default: the env's time limit).
        progress: a tqdm bar over episodes.
        timing: a dict that receives ``"ms"``, the wall time of each policy call per step,
            and ``"envs"``, how many envs that call acted for.

    Returns:
        Steps ``[S]`` in TorchRL's keys (see :mod:`tdm_mbrl.data`); ``"episode"`` is the index
        of the seed, ``"reset_seed"`` the seed.

    Example:
        >>> td = rollout("Pendulum-v1", "random", seeds="0-1", max_steps=5)
        >>> td.batch_size, td["episode"].tolist()
        (torch.Size([10]), [0, 0, 0, 0, 0, 1, 1, 1, 1, 1])
    """
    task = get_task(task) if isinstance(task, str) else task
    episode_seeds = seed_list(seeds)
    horizon = task.max_episode_steps if max_steps is None else int(max_steps)
    if horizon < 1 or num_envs < 1:
        raise ValueError(f"max_steps and num_envs must be >= 1, got {max_steps} and {num_envs}")
    if hasattr(policy, "act") and not _batched(policy):
        num_envs = 1  # a controller of one env (the CasADi MPC) runs its episodes in turn
    envs = [task.make_unwrapped_env() for _ in range(min(num_envs, len(episode_seeds)))]
    info = (task.discrete, *_bounds(task))
    builtin = isinstance(policy, str)
    if builtin and policy not in _BUILTIN_POLICIES:
        raise ValueError(f"unknown policy {policy!r}; use one of {_BUILTIN_POLICIES} or a callable")
    act = None if builtin else _policy_act(policy, task)
    failures = hasattr(policy, "failures")
    parts, per_episode_failures = [], []
    bar = tqdm(total=len(episode_seeds), desc=f"{task.env_id} rollout", disable=not progress)
    try:
        for lo in range(0, len(episode_seeds), len(envs)):
            batch = episode_seeds[lo : lo + len(envs)]
            if builtin:
                seqs = np.stack([_builtin_actions(policy, info, 0, s, horizon) for s in batch])
                act = lambda t, _o, s=seqs: s[:, t]  # noqa: E731
            elif callable(getattr(policy, "reset", None)):
                policy.reset()
            before = int(policy.failures) if failures else 0
            parts.append(_loop(envs[: len(batch)], batch, horizon, task.discrete, act, timing))
            if failures:
                per_episode_failures.append(int(policy.failures) - before)
            bar.update(len(batch))
            if parts[-1]["reward"].size:
                ret = parts[-1]["reward"].sum() / len(batch)
                bar.set_postfix(ret=f"{ret:.1f}")
    finally:
        bar.close()
        for e in envs:
            e.close()
    td = _to_tensordict(parts)
    if failures and timing is not None:
        timing["failures"] = per_episode_failures
    return td


# ----------------------------------------------------------------------------- collect
_WORKER_ENV: dict[str, gym.Env] = {}


def _run_task(env_id, env_kwargs, info, horizon, policy, seed, start, stop, env=None):
    """Trajectories ``start..stop-1`` under a built-in policy, one after the other."""
    if env is None:
        if env_id not in _WORKER_ENV:
            _WORKER_ENV[env_id] = _make_env(env_id, env_kwargs)
        env = _WORKER_ENV[env_id]
    parts = []
    for i in range(start, stop):
        seq = _builtin_actions(policy, info, seed, i, horizon)[None]  # (1, T, A)
        part = _loop(
            [env], [data_reset_seed(seed, i)], horizon, info[0], lambda t, _o, s=seq: s[:, t]
        )
        part["episode"] = part["episode"] + (i - start)
        parts.append(part)
    return {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}


def _take(counter: Any, num_tasks: int) -> int | None:
    with counter.get_lock():
        k = counter.value
        if k >= num_tasks:
            return None
        counter.value = k + 1
    return k


_PR_SET_PDEATHSIG = 1  # from <linux/prctl.h>


def _die_with_parent(parent: int) -> bool:
    """Have the kernel SIGKILL this worker when its parent dies; False if it is already gone.

    Checking ``os.getppid()`` between tasks alone lets the worker of a SIGKILLed ``collect``
    run on for the rest of its task, or for ever: a finished result waits in a pipe that only
    the dead parent read, and the worker's exit waits for that pipe to drain. Linux only;
    elsewhere the check between tasks is all there is.
    """
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            # The signal comes when the *thread* that forked this worker exits; that is the
            # thread running collect(), which stops the workers before it returns anyway.
            libc.prctl(_PR_SET_PDEATHSIG, ctypes.c_ulong(signal.SIGKILL))
        except (OSError, AttributeError):  # no usable libc: keep the getppid fallback
            pass
    # The parent may have died between the fork and prctl: then no signal will ever come.
    return os.getppid() == parent


def _worker_main(tasks, counter, results, parent, *args) -> None:
    """Body of a worker process: take tasks from the shared counter until none are left."""
    if not _die_with_parent(parent):
        return
    try:
        env = None
        while (k := _take(counter, len(tasks))) is not None:
            if os.getppid() != parent:  # the parent was killed: never outlive it
                # Nobody will read what this worker already sent: exit without waiting for
                # the queue's feeder thread, which may be stuck on a full pipe.
                results.cancel_join_thread()
                return
            if env is None:
                env = _make_env(args[0], args[1])
            results.put((k, _run_task(*args, *tasks[k], env=env)))
    except Exception:  # sent to the parent, which raises it with the worker's traceback
        results.put((None, traceback.format_exc()))


def _mp_context():
    # Linux: fork, so a worker starts in milliseconds with everything already imported. It is
    # safe here because workers never call torch (the usual fork hazard: torch thread pools
    # and CUDA state inherited from the parent); they step numpy/MuJoCo envs and send numpy
    # arrays back. Elsewhere fork is unsafe (macOS) or missing (Windows): spawn.
    if sys.platform.startswith("linux"):
        return mp.get_context("fork")
    return mp.get_context("spawn")


def _execute(tasks, run_local, num_procs: int, worker_args: tuple):
    """Yield ``(task_index, result)`` for every task, in completion order.

    This process runs tasks with ``run_local(task)`` and ``num_procs`` worker processes take
    the others from a shared counter, so whoever is free does the next task.
    """
    if num_procs == 0:
        for k, task in enumerate(tasks):
            yield k, run_local(task)
        return
    ctx = _mp_context()
    counter = ctx.Value("q", 0)
    results = ctx.Queue()
    procs = [
        ctx.Process(
            target=_worker_main,
            args=(tasks, counter, results, os.getpid(), *worker_args),
            daemon=True,
        )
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


def _policy_name(policy: Any) -> str:
    if isinstance(policy, str):
        return policy
    return getattr(policy, "__qualname__", None) or type(policy).__qualname__


def _check_int(name: str, value: Any, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    return int(value)


def _check_fits_in_memory(horizon: int, task: Task, processes: int) -> None:
    """Refuse a horizon whose trajectories cannot be held in memory while they are collected
    (a MemoryError from deep inside the loop otherwise, after the store was created)."""
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, OSError, ValueError):  # not every platform says
        return
    # Measured peak of one recorded step in _run_task: ~600 bytes of numpy row copies in
    # lists, plus 16 per observation and action dimension.
    need = horizon * (600 + 16 * (task.obs_dim + task.action_dim)) * processes
    if need > total:
        raise ValueError(
            f"horizon {horizon} is too long: each process holds a whole trajectory in memory "
            f"while collecting it, about {need / 2**30:.1f} GiB for {processes} processes, "
            f"more than this machine's {total / 2**30:.1f} GiB"
        )


def collect(
    env_id: Task | str,
    num_trajectories: int,
    horizon: int | None = None,
    policy: str | Callable[..., Any] = "random",
    seed: int = 0,
    path: str | os.PathLike | None = None,
    num_workers: int = 2,
    progress: bool = True,
    chunk_size: int = 1000,
) -> EpisodeStore:
    """Collect ``num_trajectories`` episodes of at most ``horizon`` steps into an episode store.

    Args:
        env_id: a gym id known to :func:`~tdm_mbrl.envs.get_task`, or a :class:`Task`.
        num_trajectories: N.
        horizon: steps per trajectory at most; default ``task.horizon``. An episode that
            terminates earlier (Acrobot reaching the goal) is stored with its real length.
        policy: ``"random"`` (uniform actions, the paper's data), ``"ou"`` (Ornstein-Uhlenbeck
            noise with :data:`OU_THETA`, :data:`OU_SIGMA`, clipped to the bounds; for Acrobot
            the argmax of correlated logits), or any policy :func:`rollout` takes (run in this
            process, ``min(64, chunk_size)`` envs in lockstep; recognised on resume by its
            qualified name only).
        seed: trajectory ``i`` is reset with seed :func:`data_reset_seed` ``(seed, i)``,
            10^9 and up, so never with an evaluation seed; its action noise is seeded with
            ``(seed, i)``.
        path: folder of a resumable on-disk store; re-running with the same arguments resumes,
            different arguments raise. Without it the store is in memory.
        num_workers: processes collecting, this one included (built-in policies only).
        progress: a tqdm bar over trajectories.
        chunk_size: trajectories per commit to disk: an interruption loses at most this much.

    Example:
        >>> store = collect("Pendulum-v1", 4, horizon=10, num_workers=1, progress=False)
        >>> store.num_episodes, store.steps["observation"].shape
        (4, torch.Size([40, 3]))
    """
    task = get_task(env_id) if isinstance(env_id, str) else env_id
    horizon = task.horizon if horizon is None else horizon
    num_trajectories = _check_int("num_trajectories", num_trajectories, 1)
    horizon = _check_int("horizon", horizon, 1)
    num_workers = _check_int("num_workers", num_workers, 1)
    chunk_size = _check_int("chunk_size", chunk_size, 1)
    seed = _check_int("seed", seed, 0)
    if num_trajectories > DATA_SEED_STRIDE:
        raise ValueError(
            f"num_trajectories={num_trajectories} is more than the {DATA_SEED_STRIDE} reset "
            "seeds one data seed has"
        )
    _check_fits_in_memory(horizon, task, min(num_workers, num_trajectories))
    if isinstance(policy, str) and policy not in _BUILTIN_POLICIES:
        raise ValueError(f"unknown policy {policy!r}; use one of {_BUILTIN_POLICIES} or a callable")
    if not isinstance(policy, str) and not callable(policy):
        raise ValueError(f"policy must be a name or a callable, got {type(policy).__name__}")
    identity = _identity(task, num_trajectories, horizon, policy, seed)
    store = _open_or_create(path, task, identity, num_trajectories * horizon, num_trajectories)
    completed = store.num_episodes
    if (remaining := num_trajectories - completed) > 0:
        plan = _Plan(task, horizon, policy, seed, num_workers, chunk_size, remaining)
        bar = tqdm(total=num_trajectories, initial=completed, disable=not progress,
                   desc=f"collect {task.env_id}", unit="traj")  # fmt: skip
        try:
            _store_in_order(store, plan, completed, num_trajectories, chunk_size, bar)
        finally:
            bar.close()
            plan.close()
    return EpisodeStore.open(path) if path is not None else store


def _identity(task: Task, num_trajectories: int, horizon: int, policy: Any, seed: int) -> dict:
    """What a resumed store must have been collected with (``meta.json``'s ``identity``)."""
    identity = {
        "env_id": task.env_id,
        "env_kwargs": dict(task.env_kwargs),
        "num_trajectories": num_trajectories,
        "horizon": horizon,
        "policy": _policy_name(policy),
        "seed": seed,
        "reset_seeds": f"{DATA_SEED_BASE} + {DATA_SEED_STRIDE} * seed + i",
        "policy_params": {"theta": OU_THETA, "sigma": OU_SIGMA} if policy == "ou" else {},
        "discrete": task.discrete,
    }
    if task.invariant_obs:  # read by fit_normalizer: models never see these dims' values
        identity["invariant_obs"] = list(task.invariant_obs)
    return identity


class _Plan:
    """How :func:`collect` runs its ``remaining`` trajectories: :attr:`size`, the trajectories
    of a task (a range of trajectory indices), the worker processes besides this one, and
    :meth:`run_local`, a task run here. A built-in policy runs one env per process, over small
    tasks that balance the processes (a trajectory is independent of its task); a callable
    policy runs here only, up to 64 envs in lockstep."""

    def __init__(self, task: Task, horizon: int, policy: Any, seed: int, workers: int,
                 chunk_size: int, remaining: int) -> None:  # fmt: skip
        self.task, self.horizon, self.policy, self.seed = task, horizon, policy, seed
        self.info = (task.discrete, *_bounds(task))
        self.builtin = isinstance(policy, str)
        self.workers = workers
        if self.builtin:
            self.size = max(1, min(_MAX_TASK, math.ceil(remaining / (16 * workers))))
        else:
            self.size = min(64, chunk_size, remaining)
        self.envs = [task.make_unwrapped_env() for _ in range(1 if self.builtin else self.size)]
        self.act = None if self.builtin else _policy_act(policy, task)

    def processes(self, tasks: int) -> int:
        """Worker processes besides this one, for ``tasks`` tasks."""
        return min(self.workers - 1, tasks - 1) if self.builtin else 0

    def worker_args(self) -> tuple:
        t = self.task
        return (t.env_id, t.env_kwargs, self.info, self.horizon, self.policy, self.seed)

    def run_local(self, task_range: tuple[int, int]) -> dict:
        if self.builtin:
            return _run_task(*self.worker_args(), *task_range, env=self.envs[0])
        if callable(getattr(self.policy, "reset", None)):
            self.policy.reset()
        start, stop = task_range
        seeds = [data_reset_seed(self.seed, i) for i in range(start, stop)]
        return _loop(self.envs[: stop - start], seeds, self.horizon, self.task.discrete, self.act)

    def close(self) -> None:
        for e in self.envs:
            e.close()


def _store_in_order(store: EpisodeStore, plan: _Plan, completed: int, total: int,
                    chunk_size: int, bar: Any) -> None:  # fmt: skip
    """Run trajectories ``completed..total`` by ``plan`` and append them to ``store`` in
    trajectory order (so a resumed store is the same store), committing every
    ``chunk_size`` trajectories and at the end."""
    bounds = list(range(completed, total, plan.size)) + [total]
    tasks = list(zip(bounds[:-1], bounds[1:], strict=True))
    pending: dict[int, dict] = {}
    nxt, recorded = 0, completed  # next task to append, trajectories committed
    results = _execute(tasks, plan.run_local, plan.processes(len(tasks)), plan.worker_args())
    try:
        for k, res in results:
            pending[k] = res
            bar.update(tasks[k][1] - tasks[k][0])
            while nxt in pending:
                store.extend(_to_tensordict([pending.pop(nxt)]), commit=False)
                nxt += 1
                if store.num_episodes >= recorded + chunk_size or store.num_episodes == total:
                    store.commit()
                    recorded = store.num_episodes
    finally:
        results.close()  # stops the workers now, also when this loop raised


def _open_or_create(path, task: Task, identity: dict, capacity: int, episodes: int) -> EpisodeStore:
    if path is None:
        return EpisodeStore.in_memory(task.obs_dim, task.action_dim, identity, capacity)
    path = Path(path)
    if not path.exists() or (path.is_dir() and not any(path.iterdir())):
        return EpisodeStore.create(
            path, task.obs_dim, task.action_dim, identity, capacity, episodes
        )
    if not (path / "meta.json").is_file():
        raise ValueError(
            f"{path} exists and is not a tdm_mbrl dataset (no meta.json); use an empty or new path"
        )
    store = EpisodeStore.open(path, writable=True)  # damage is named before anything is written
    old = store.meta.get("identity", {})
    diffs = [
        f"{name}: {old.get(name)!r} on disk vs {identity[name]!r} requested"
        for name in _IDENTITY_FIELDS
        if old.get(name) != identity[name]
    ]
    if diffs:
        raise ValueError(
            f"{path} holds a dataset collected with different arguments ({'; '.join(diffs)}). "
            "Use another path, or delete it to collect again."
        )
    return store
