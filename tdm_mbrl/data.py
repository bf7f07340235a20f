"""The episode store: every trajectory of the project, flat on disk, in TorchRL's keys.

An :class:`EpisodeStore` holds whole episodes of any length as one flat TensorDict of steps
(batch ``[S]``), the keys of a TorchRL rollout:

============================  ========  =======  ==========================================
key                           shape     dtype    meaning
============================  ========  =======  ==========================================
``"observation"``             (S, O)    float32  x_t
``"action"``                  (S, A)    float32  u_t (discrete envs: one-hot)
``("next", "observation")``   (S, O)    float32  x_{t+1}
``("next", "reward")``        (S, 1)    float32  r_t
``("next", "terminated")``    (S, 1)    bool     the env reached a terminal state
``("next", "truncated")``     (S, 1)    bool     the episode was cut (time limit)
``("next", "done")``          (S, 1)    bool     terminated | truncated
``"episode"``                 (S,)      int64    episode id in this store (a SliceSampler traj_key)
``"step"``                    (S,)      int64    t, the index in its episode
``"reset_seed"``              (S,)      int64    the seed the episode was reset with (-1: none)
============================  ========  =======  ==========================================

Episodes are stored whole, one after the other, so a window never needs padding except
where an episode is shorter than the window, and never crosses an episode boundary. Random
data and on-policy data live in the same store; every episode carries a ``tag`` (``0`` for
the first source, e.g. random actions), and training mixes sources with a sampling weight
per tag instead of duplicating rows.

On disk (``path``)::

    path/meta.json      obs/action dims and the identity of what was stored (env, policy...)
    path/progress.json  {"steps": S, "episodes": E}: what is committed
    path/steps/*.npy    one preallocated array per key, rows 0..S-1 valid
    path/episodes/*.npy start, length and tag of each episode, rows 0..E-1 valid

``progress.json`` is replaced atomically after the arrays it covers are synced, so a killed
writer leaves the store exactly as it was after its last commit, and the next
:meth:`EpisodeStore.open` sees no half-written episode. Stores are opened read-only by
default: the arrays are mapped copy-on-write, so an in-place edit of a loaded tensor changes
memory only, never the files.
"""

from __future__ import annotations

import datetime
import hashlib
import importlib.metadata
import json
import os
import shutil
import tempfile
import weakref
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import ReplayBuffer, TensorStorage
from torchrl.data.replay_buffers import SliceSampler

from tdm_mbrl.records import remove_orphans, write_json

__all__ = [
    "MASK_KEY",
    "EpisodeStore",
    "load_dataset",
    "split_episodes",
]

#: TorchRL's mask key: True on real steps of a window or a padded episode.
MASK_KEY = ("collector", "mask")

_FORMAT = "tdm_mbrl.episodes/1"
#: Step keys of the store: (key, file stem, trailing shape name, dtype).
_STEP_KEYS: tuple[tuple[Any, str, str, np.dtype], ...] = (
    ("observation", "observation", "obs", np.float32),
    ("action", "action", "act", np.float32),
    (("next", "observation"), "next_observation", "obs", np.float32),
    (("next", "reward"), "next_reward", "one", np.float32),
    (("next", "terminated"), "next_terminated", "one", np.bool_),
    (("next", "truncated"), "next_truncated", "one", np.bool_),
    (("next", "done"), "next_done", "one", np.bool_),
    ("episode", "episode", "scalar", np.int64),
    ("step", "step", "scalar", np.int64),
    ("reset_seed", "reset_seed", "scalar", np.int64),
)
_EPISODE_KEYS = ("start", "length", "tag")
_FLOAT_KEYS = ("observation", "action", ("next", "observation"), ("next", "reward"))


def _versions() -> dict[str, str | None]:
    out = {}
    for dist in ("gymnasium", "mujoco", "torch", "tensordict", "torchrl", "numpy", "tdm-mbrl"):
        try:
            out[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            out[dist] = None
    return out


def _read_json(path: Path) -> dict:
    """The JSON object in ``path`` (a ValueError naming the file if it is not one)."""
    try:
        with open(path) as f:
            obj = json.load(f)
    except FileNotFoundError:
        raise ValueError(f"{path.parent} is not an episode store: {path.name} is missing") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"episode store file {path} is corrupt: {err}") from None
    if not isinstance(obj, dict):
        raise ValueError(f"episode store file {path} is corrupt: not a JSON object")
    return obj


def _counts(obj: dict, path: Path, keys: Sequence[str]) -> None:
    """Check that ``obj[key]`` (read from ``path``) is a non-negative integer for each key."""
    for key in keys:
        value = obj.get(key)
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise ValueError(
                f"episode store file {path} is corrupt: {key!r} must be a non-negative "
                f"integer, got {value!r}"
            )


def _trailing(kind: str, obs_dim: int, action_dim: int) -> tuple[int, ...]:
    return {"obs": (obs_dim,), "act": (action_dim,), "one": (1,), "scalar": ()}[kind]


class EpisodeStore:
    """Whole episodes of any length, flat in TorchRL's keys, in memory or memory-mapped on disk.

    Create one with :meth:`create` (on disk) or :meth:`in_memory`, add episodes with
    :meth:`extend` (a flat TensorDict of steps such as :func:`tdm_mbrl.envs.rollout` returns;
    episode ids are renumbered to follow the ones already stored), and read it back as
    :attr:`steps` (the flat TensorDict), :meth:`episodes` (a padded ``[n, T]`` view for
    open-loop evaluation) or :meth:`sample_windows` (training windows that never cross an
    episode). :meth:`replay_buffer` wraps the steps in a TorchRL ``ReplayBuffer`` with a
    ``SliceSampler(traj_key="episode")``.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> store = EpisodeStore.in_memory(obs_dim=3, action_dim=1)
        >>> steps = TensorDict({"observation": torch.randn(7, 3), "action": torch.randn(7, 1),
        ...                     ("next", "observation"): torch.randn(7, 3),
        ...                     "episode": torch.tensor([0, 0, 0, 0, 1, 1, 1])}, batch_size=[7])
        >>> ids = store.extend(steps)
        >>> store.num_episodes, store.num_steps, store.lengths.tolist()
        (2, 7, [4, 3])
        >>> store.sample_windows(5, 3, torch.Generator().manual_seed(0)).batch_size
        torch.Size([5, 3])
    """

    def __init__(
        self,
        path: Path | None,
        meta: dict,
        arrays: dict[str, np.ndarray],
        episodes: dict[str, np.ndarray],
        num_steps: int,
        num_episodes: int,
        writable: bool,
    ) -> None:
        self.path = path
        self.meta = meta
        self._arrays = arrays
        self._episodes = episodes
        self._num_steps = num_steps
        self._num_episodes = num_episodes
        self.writable = writable
        self._subset: np.ndarray | None = None  # episode ids of a view, see subset()
        self._files: dict[str, _RowFile] = {}  # pread readers of a read-only store, shared
        self._window_index: tuple | None = None  # see sample_windows

    # ------------------------------------------------------------------ construction
    @classmethod
    def in_memory(
        cls, obs_dim: int, action_dim: int, meta: Mapping | None = None, capacity: int = 1024
    ) -> EpisodeStore:
        """An empty store in RAM (grows as episodes arrive)."""
        meta = cls._meta(obs_dim, action_dim, meta)
        arrays = {
            stem: np.zeros((capacity, *_trailing(kind, obs_dim, action_dim)), dtype)
            for _, stem, kind, dtype in _STEP_KEYS
        }
        episodes = {k: np.zeros(max(1, capacity // 8), np.int64) for k in _EPISODE_KEYS}
        return cls(None, meta, arrays, episodes, 0, 0, writable=True)

    @classmethod
    def create(
        cls,
        path: str | os.PathLike,
        obs_dim: int,
        action_dim: int,
        meta: Mapping | None = None,
        capacity: int = 1 << 16,
        max_episodes: int | None = None,
    ) -> EpisodeStore:
        """An empty store at ``path`` (a new or empty folder), preallocated for ``capacity`` steps.

        The folder is built under a hidden name and appears in one rename, so ``path`` never
        holds half a store. A ``create`` killed before the rename leaves its hidden folder,
        named after its process id; the next ``create`` of the same path removes it. Files are
        created sparse: the disk fills as episodes arrive.
        """
        path = Path(path)
        if path.exists() and (not path.is_dir() or any(path.iterdir())):
            raise ValueError(f"{path} exists and is not empty; use a new path or open() it")
        meta = cls._meta(obs_dim, action_dim, meta)
        path.parent.mkdir(parents=True, exist_ok=True)
        remove_orphans(path.parent, f".{path.name}.creating-")
        prefix = f".{path.name}.creating-{os.getpid()}-"
        tmp = Path(tempfile.mkdtemp(prefix=prefix, dir=path.parent))
        try:
            _allocate(tmp, meta, capacity, max_episodes or max(1, capacity // 8))
            write_json(tmp / "meta.json", meta)
            write_json(tmp / "progress.json", {"steps": 0, "episodes": 0})
            if path.exists():
                path.rmdir()  # only ever an empty folder here
            os.replace(tmp, path)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return cls.open(path, writable=True)

    @classmethod
    def open(cls, path: str | os.PathLike, writable: bool = False) -> EpisodeStore:
        """Open the store at ``path``: read-only (copy-on-write) unless ``writable``.

        Raises ValueError naming the problem when the folder is missing, is not a store, or
        its files are truncated or do not match ``meta.json``.
        """
        path = Path(path)
        if not path.is_dir():
            raise ValueError(f"no episode store at {path}: the folder does not exist")
        meta = _read_json(path / "meta.json")
        if meta.get("format") != _FORMAT:
            raise ValueError(
                f"{path} is not an episode store of this version (format "
                f"{meta.get('format')!r}, expected {_FORMAT!r}); collect it again"
            )
        _counts(meta, path / "meta.json", ("obs_dim", "action_dim"))
        progress = _read_json(path / "progress.json")
        _counts(progress, path / "progress.json", ("steps", "episodes"))
        steps, eps = progress["steps"], progress["episodes"]
        mode = "r+" if writable else "c"
        arrays = {}
        for _, stem, kind, dtype in _STEP_KEYS:
            arrays[stem] = _open_array(
                path / "steps" / f"{stem}.npy",
                mode,
                dtype,
                _trailing(kind, meta["obs_dim"], meta["action_dim"]),
                steps,
            )
        episodes = {
            k: _open_array(path / "episodes" / f"{k}.npy", mode, np.int64, (), eps)
            for k in _EPISODE_KEYS
        }
        store = cls(path, meta, arrays, episodes, steps, eps, writable)
        # Episodes lie end to end from row 0: anything else would let a window read another
        # episode's steps.
        starts, lengths = store.starts, store.lengths
        ends = np.cumsum(lengths)
        if eps and (
            (lengths < 1).any()
            or starts[0] != 0
            or (starts[1:] != ends[:-1]).any()
            or ends[-1] != steps
        ):
            raise ValueError(
                f"episode store at {path} is corrupt: episode index and steps disagree"
            )
        return store

    @staticmethod
    def _meta(obs_dim: int, action_dim: int, meta: Mapping | None) -> dict:
        for name, value in (("obs_dim", obs_dim), ("action_dim", action_dim)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        return {
            "format": _FORMAT,
            "obs_dim": int(obs_dim),
            "action_dim": int(action_dim),
            "identity": dict(meta or {}),
            "versions": _versions(),
            "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        }

    def __repr__(self) -> str:
        """What the store holds, e.g. ``EpisodeStore(env='Pendulum-v1', episodes=6, steps=180,
        obs_dim=3, action_dim=1, path='data/pendulum')``; a view says which store it is of."""
        identity = self.meta.get("identity", {})
        parts = [f"env={identity.get('env_id')!r}"] if identity.get("env_id") else []
        parts += [f"episodes={self.num_episodes}", f"steps={self.num_steps}"]
        wanted = identity.get("num_trajectories")
        if self._subset is None and wanted is not None and wanted != self.num_episodes:
            parts.append(f"collecting={wanted}")  # an interrupted or growing collection
        parts += [f"obs_dim={self.obs_dim}", f"action_dim={self.action_dim}"]
        where = "in memory" if self.path is None else str(self.path)
        parts.append(f"path={where!r}" if self._subset is None else f"view_of={where!r}")
        return f"{type(self).__name__}({', '.join(parts)})"

    def grow_collection(self, num_trajectories: int) -> None:
        """Raise the number of trajectories the collection that wrote this store aims at
        (its identity's ``num_trajectories``) to ``num_trajectories``, so that ``collect``
        with the same arguments and the larger count extends the store instead of refusing
        it. The stored episodes are untouched; trajectory ``i`` keeps its reset seed, and the
        new ones continue the sequence. ``meta.json`` is replaced atomically: a collect killed
        after this resumes with the larger count.
        """
        if not self.writable:
            raise ValueError(
                f"episode store at {self.path} is open read-only; open(path, writable=True)"
            )
        identity = self.meta.setdefault("identity", {})
        have = identity.get("num_trajectories")
        if not isinstance(have, int) or isinstance(have, bool):
            raise ValueError(
                f"episode store at {self.path} was not written by collect (no num_trajectories)"
            )
        if num_trajectories < have:
            raise ValueError(
                f"{self.path} is a collection of {have} trajectories; collect can only grow it "
                f"(got {num_trajectories}); use another path for a smaller dataset"
            )
        if num_trajectories == have:
            return
        identity["num_trajectories"] = int(num_trajectories)
        if self.path is not None:
            write_json(self.path / "meta.json", self.meta)

    # ------------------------------------------------------------------ sizes
    @property
    def obs_dim(self) -> int:
        return int(self.meta["obs_dim"])

    @property
    def action_dim(self) -> int:
        return int(self.meta["action_dim"])

    @property
    def num_episodes(self) -> int:
        return self._num_episodes if self._subset is None else len(self._subset)

    def __len__(self) -> int:
        return self.num_steps

    def _episode_array(self, name: str) -> np.ndarray:
        arr = np.asarray(self._episodes[name][: self._num_episodes])
        return arr if self._subset is None else arr[self._subset]

    @property
    def starts(self) -> np.ndarray:
        """First step of every episode, ``(E,)``."""
        return self._episode_array("start")

    @property
    def lengths(self) -> np.ndarray:
        """Steps of every episode, ``(E,)``."""
        return self._episode_array("length")

    @property
    def tags(self) -> np.ndarray:
        """Source tag of every episode, ``(E,)`` (0: the first source, e.g. random actions)."""
        return self._episode_array("tag")

    def subset(self, ids: Sequence[int] | np.ndarray) -> EpisodeStore:
        """A read-only view of episodes ``ids`` (ids of this store or view); nothing is copied."""
        ids = np.asarray(ids, np.int64)
        if ids.size and (ids.min() < 0 or ids.max() >= self.num_episodes):
            raise ValueError(f"episode ids must be in 0..{self.num_episodes - 1}")
        view = EpisodeStore(
            self.path,
            self.meta,
            self._arrays,
            self._episodes,
            self._num_steps,
            self._num_episodes,
            writable=False,
        )
        view._subset = ids if self._subset is None else self._subset[ids]
        view._files = self._files
        return view

    def split(
        self, fractions: Sequence[float] = (0.9, 0.05, 0.05), seed: int = 0
    ) -> tuple[EpisodeStore, ...]:
        """Disjoint views by episode (:func:`split_episodes`): same seed, same split."""
        return tuple(self.subset(ids) for ids in split_episodes(self.num_episodes, fractions, seed))

    def to_memory(self) -> EpisodeStore:
        """A writable copy in RAM of this store or view: same episodes, order, tags and
        identity (for a refit loop that adds episodes to a read-only dataset)."""
        out = EpisodeStore.in_memory(
            self.obs_dim, self.action_dim, self.meta["identity"], capacity=max(1, self.num_steps)
        )
        tags = self.tags
        # extend() tags a whole call, so consecutive episodes with one tag go in together.
        cuts = np.flatnonzero(np.diff(tags)) + 1
        for ids in np.split(np.arange(self.num_episodes), cuts) if self.num_episodes else []:
            out.extend(self.subset(ids).steps, tag=int(tags[ids[0]]))
        return out

    def identity(self) -> dict:
        """What the store (or view) holds, for cache keys: its identity metadata and sizes."""
        out = {
            "identity": self.meta["identity"],
            "steps": int(self.lengths.sum()),
            "episodes": self.num_episodes,
            "tags": np.bincount(self.tags, minlength=1).tolist() if self.num_episodes else [],
        }
        if self._subset is not None:
            out["subset"] = hashlib.sha1(self._subset.tobytes()).hexdigest()
        return out

    # ------------------------------------------------------------------ reading
    @property
    def num_steps(self) -> int:
        return self._num_steps if self._subset is None else int(self.lengths.sum())

    @property
    def steps(self) -> TensorDict:
        """All steps as a flat TensorDict ``[S]``: memory-mapped for a store (nothing is read
        yet), gathered into memory for a view."""
        if self._subset is None:
            return self._steps(slice(0, self._num_steps))
        return self._steps(self._rows())

    def _rows(self) -> np.ndarray:
        """Flat step indices of every episode, in order."""
        return _episode_rows(self.starts, self.lengths)

    def _row_blocks(self, block: int) -> Iterator[np.ndarray]:
        """:meth:`_rows` in blocks of whole episodes, about ``block`` rows each (an episode
        longer than that is a block of its own), so memory stays bounded by the block."""
        starts, lengths = self.starts, self.lengths
        ends = np.cumsum(lengths)
        i = 0
        while i < len(lengths):
            j = max(i + 1, int(np.searchsorted(ends, (ends[i] - lengths[i]) + block, "right")))
            yield _episode_rows(starts[i:j], lengths[i:j])
            i = j

    def _steps(self, index: Any, keys: Sequence[Any] | None = None) -> TensorDict:
        """Steps ``index`` (a slice: memory-mapped; an index array: read into memory)."""
        out, rows = TensorDict(batch_size=[]), 0
        for key, stem, _, _ in _STEP_KEYS:
            if keys is not None and key not in keys:
                continue
            if isinstance(index, np.ndarray) and not self.writable and self.path is not None:
                # Read with pread, not through the mapping: pages a read touches stay in the
                # OS page cache instead of this process's memory, so training memory does not
                # grow with the dataset however many windows it draws.
                value = self._row_file(stem).gather(index)
            else:
                value = np.asarray(self._arrays[stem][index])
            out.set(key, torch.from_numpy(value))
            rows = value.shape[0]
        out.batch_size = [rows]
        return out

    def _row_file(self, stem: str) -> _RowFile:
        if stem not in self._files:
            self._files[stem] = _RowFile(self._arrays[stem])
        return self._files[stem]

    def episodes(self, ids: Sequence[int] | np.ndarray | None = None) -> TensorDict:
        """Episodes ``ids`` (default: all) as a padded ``[n, T_max]`` TensorDict in memory.

        Adds :data:`MASK_KEY` (True on real steps). Padding sits after the end of a shorter episode:
        its last observation repeated, zero action and reward, flags of the last step kept.
        This is the layout of open-loop evaluation (:mod:`tdm_mbrl.evaluate`).
        """
        ids = np.arange(self.num_episodes) if ids is None else np.asarray(ids, np.int64)
        if ids.size == 0:
            raise ValueError("episodes() needs at least one episode id")
        if ids.min() < 0 or ids.max() >= self.num_episodes:
            raise ValueError(f"episode ids must be in 0..{self.num_episodes - 1}")
        lengths = self.lengths[ids]
        t_max = int(lengths.max())
        offs = np.arange(t_max)
        mask = offs[None, :] < lengths[:, None]  # (n, T)
        rows = self.starts[ids][:, None] + np.minimum(offs[None, :], lengths[:, None] - 1)
        td = self._steps(rows.reshape(-1)).reshape(len(ids), t_max)
        m = torch.from_numpy(mask)
        for key in ("action", ("next", "reward")):
            td.set(key, td.get(key) * m[..., None])
        pad_obs = td.get(("next", "observation"))
        td.set("observation", torch.where(m[..., None], td.get("observation"), pad_obs))
        td.set(MASK_KEY, m)
        return td

    def sample_windows(
        self,
        batch_size: int,
        length: int,
        generator: torch.Generator,
        episodes: np.ndarray | None = None,
        tag_weights: Mapping[int, float] | None = None,
        keys: Sequence[Any] | None = None,
        shard: tuple[int, int] | None = None,
    ) -> TensorDict:
        """``batch_size`` windows ``[B, length]`` of consecutive steps, each inside one episode.

        A window is drawn uniformly over all (episode, start) pairs of ``episodes`` (default:
        all), each episode weighted by ``tag_weights[tag]`` (default 1): the mixing weight of
        random and on-policy data. An episode shorter than ``length`` gives a window padded on
        the left with :data:`MASK_KEY` False (the model sees the start of that episode).

        ``keys`` limits the keys read (default: all). ``shard=(rank, world)`` draws the same
        ``batch_size`` windows as without it but reads and returns only this rank's contiguous
        ``batch_size // world`` of them, so data-parallel ranks together see one global batch.
        A read-only store on disk reads windows with ``pread``, so memory does not grow with
        the dataset.
        """
        cdf, starts_per, ep_start, ep_len = self._index(length, episodes, tag_weights)
        u = torch.rand(batch_size, generator=generator, dtype=torch.float64)
        pick = torch.searchsorted(cdf, u).clamp_max(len(cdf) - 1).numpy()  # (B,)
        off = torch.rand(batch_size, generator=generator, dtype=torch.float64).numpy()
        if shard is not None:
            rank, world = shard
            if batch_size % world or not 0 <= rank < world:
                raise ValueError(f"batch_size {batch_size} does not split into {world} shards")
            part = slice(rank * batch_size // world, (rank + 1) * batch_size // world)
            pick, off, batch_size = pick[part], off[part], batch_size // world
        off = (off * starts_per[pick]).astype(np.int64)
        start, lens = ep_start[pick], ep_len[pick]
        first = start + off - np.maximum(length - lens, 0)  # left padding
        rows = first[:, None] + np.arange(length)[None, :]  # (B, L)
        mask = rows >= start[:, None]
        rows = np.maximum(rows, start[:, None])
        td = self._steps(rows.reshape(-1), keys).reshape(batch_size, length)
        td.set(MASK_KEY, torch.from_numpy(mask))
        return td

    def _index(
        self, length: int, episodes: np.ndarray | None, tag_weights: Mapping[int, float] | None
    ) -> tuple[torch.Tensor, np.ndarray, np.ndarray, np.ndarray]:
        """The sampling CDF over the episodes, and each one's number of window starts, first
        row and length; cached for the whole store or view, so that a training step costs
        O(batch), not O(episodes)."""
        weights = tuple(sorted((tag_weights or {}).items()))
        key = (length, weights, self.num_episodes)
        if episodes is None and self._window_index is not None and self._window_index[0] == key:
            return self._window_index[1]
        ids = np.arange(self.num_episodes) if episodes is None else np.asarray(episodes)
        if ids.size == 0:
            raise ValueError("no episodes to sample windows from")
        lengths = self.lengths[ids]
        starts_per = np.maximum(lengths - length + 1, 1)  # valid window starts per episode
        weight = starts_per.astype(np.float64)
        if tag_weights:
            weight = weight * np.array([tag_weights.get(int(t), 1.0) for t in self.tags[ids]])
        if not weight.sum() > 0:
            raise ValueError("the sampling weights of every episode are zero")
        cdf = torch.from_numpy(np.cumsum(weight) / weight.sum())
        out = cdf, starts_per, self.starts[ids], lengths
        if episodes is None:
            self._window_index = (key, out)
        return out

    def replay_buffer(self, slice_len: int, batch_size: int, **sampler_kwargs: Any):
        """A TorchRL ``ReplayBuffer`` over the stored steps, sampling with
        ``SliceSampler(slice_len=..., traj_key="episode")``: flat ``[batch_size]`` samples of
        ``batch_size // slice_len`` windows, each inside one episode."""
        sampler = SliceSampler(slice_len=slice_len, traj_key="episode", **sampler_kwargs)
        return ReplayBuffer(
            storage=TensorStorage(self.steps), sampler=sampler, batch_size=batch_size
        )

    # ------------------------------------------------------------------ writing
    def extend(self, steps: TensorDictBase, tag: int = 0, commit: bool = True) -> np.ndarray:
        """Append the whole episodes in ``steps`` (flat ``[S]``, grouped by ``"episode"``).

        Episode ids are renumbered to follow the stored ones, in order of appearance; missing
        ``("next", ...)`` flags, ``"step"`` and ``"reset_seed"`` are filled in. Returns the new
        episode ids. With a path, the new data is synced and committed before this returns
        (``commit=False`` leaves the commit to a later :meth:`commit`).
        """
        if not self.writable:
            raise ValueError(
                f"episode store at {self.path} is open read-only; open(path, writable=True)"
            )
        if steps.batch_dims != 1:
            raise ValueError(f"extend takes flat steps [S], got batch_size {steps.batch_size}")
        n = steps.batch_size[0]
        if n == 0:
            return np.zeros(0, np.int64)
        for key, dim in (("observation", self.obs_dim), ("action", self.action_dim)):
            x = steps.get(key, None)
            if x is None or x.shape != (n, dim):
                got = None if x is None else tuple(x.shape)
                raise ValueError(f"steps {key!r} must have shape ({n}, {dim}), got {got}")
        for key in _FLOAT_KEYS:
            if key in steps.keys(include_nested=True) and not bool(
                torch.isfinite(steps.get(key)).all()
            ):
                raise ValueError(f"steps {key!r} contain NaN or inf; nothing was stored")
        if "episode" not in steps.keys():
            raise ValueError("steps need an 'episode' key to be grouped into episodes")
        ep = steps.get("episode").reshape(n).cpu().numpy()
        change = np.flatnonzero(ep[1:] != ep[:-1]) + 1
        seg_starts = np.concatenate([[0], change])
        seg_lengths = np.diff(np.concatenate([seg_starts, [n]]))
        if len(np.unique(ep[seg_starts])) != len(seg_starts):
            raise ValueError("the steps of an episode must be contiguous in 'episode'")
        k = len(seg_starts)
        new_ids = np.arange(self._num_episodes, self._num_episodes + k)
        self._reserve(self._num_steps + n, self._num_episodes + k)
        s0 = self._num_steps
        ids = np.repeat(new_ids, seg_lengths)
        local_step = np.arange(n) - np.repeat(seg_starts, seg_lengths)
        nxt = steps.get("next", None)
        for key, stem, _, _ in _STEP_KEYS:
            if key == "episode":
                value = ids
            elif key == "step":
                value = local_step
            elif key == "reset_seed" and "reset_seed" not in steps.keys():
                value = np.full(n, -1)
            elif key == ("next", "done") and (nxt is None or "done" not in nxt.keys()):
                value = self._flag(steps, "terminated", n) | self._flag(steps, "truncated", n)
            elif key[0] == "next" and key[1] in ("reward", "terminated", "truncated"):
                value = self._flag(steps, key[1], n)
            else:
                value = steps.get(key).detach().cpu().numpy()
            self._arrays[stem][s0 : s0 + n] = np.asarray(value).reshape(
                n, *self._arrays[stem].shape[1:]
            )
        e0 = self._num_episodes
        self._episodes["start"][e0 : e0 + k] = s0 + seg_starts
        self._episodes["length"][e0 : e0 + k] = seg_lengths
        self._episodes["tag"][e0 : e0 + k] = int(tag)
        self._num_steps += n
        self._num_episodes += k
        if commit:
            self.commit()
        return new_ids

    def state_dict(self) -> dict[str, Any]:
        """The store's contents as tensors, for a loop's checkpoint
        (:class:`~tdm_mbrl.resume.LoopCheckpoint`): its metadata, every step and every
        episode's start, length and tag. Of an in-memory store only: a store on disk is its
        own checkpoint (:meth:`open` it again), and a view has no contents of its own."""
        if self.path is not None or self._subset is not None:
            raise ValueError("state_dict is for an in-memory store; a store on disk is reopened")
        n, e = self._num_steps, self._num_episodes
        return {
            "meta": json.dumps(self.meta),
            "steps": {k: torch.from_numpy(a[:n].copy()) for k, a in self._arrays.items()},
            "episodes": {k: torch.from_numpy(a[:e].copy()) for k, a in self._episodes.items()},
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Replace this in-memory store's contents with :meth:`state_dict`'s."""
        if self.path is not None or self._subset is not None or not self.writable:
            raise ValueError("load_state_dict is for a writable in-memory store")
        meta = json.loads(state["meta"])
        if (meta["obs_dim"], meta["action_dim"]) != (self.obs_dim, self.action_dim):
            raise ValueError(
                f"the saved store holds obs_dim={meta['obs_dim']}, action_dim="
                f"{meta['action_dim']}; this one {self.obs_dim}, {self.action_dim}"
            )
        self.meta = meta
        self._arrays = {k: v.numpy().copy() for k, v in state["steps"].items()}
        self._episodes = {k: v.numpy().copy() for k, v in state["episodes"].items()}
        self._num_steps = int(next(iter(self._arrays.values())).shape[0])
        self._num_episodes = int(self._episodes["start"].shape[0])
        self._reserve(max(1, self._num_steps), max(1, self._num_episodes))
        self._window_index = None

    @staticmethod
    def _flag(steps: TensorDictBase, name: str, n: int) -> np.ndarray:
        value = steps.get(("next", name), None)
        if value is None:
            return np.zeros((n, 1), np.float32 if name == "reward" else np.bool_)
        return value.detach().cpu().numpy().reshape(n, 1)

    def commit(self) -> None:
        """Sync the arrays and record the current sizes in ``progress.json`` (atomic)."""
        if self.path is None:
            return
        for arr in (*self._arrays.values(), *self._episodes.values()):
            arr.flush()
        write_json(
            self.path / "progress.json", {"steps": self._num_steps, "episodes": self._num_episodes}
        )

    def _reserve(self, steps: int, episodes: int) -> None:
        """Grow the arrays (doubling) so they hold ``steps`` steps and ``episodes`` episodes."""
        for group, needed, names in (
            (self._arrays, steps, [s for _, s, _, _ in _STEP_KEYS]),
            (self._episodes, episodes, list(_EPISODE_KEYS)),
        ):
            capacity = next(iter(group.values())).shape[0]
            if needed <= capacity:
                continue
            new_capacity = max(needed, 2 * capacity)
            for name in names:
                old = group[name]
                if self.path is None:
                    grown = np.zeros((new_capacity, *old.shape[1:]), old.dtype)
                    grown[: old.shape[0]] = old
                else:
                    grown = _grow_file(old, new_capacity)
                group[name] = grown


def _episode_rows(starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """The rows ``start .. start + length - 1`` of each episode, concatenated."""
    lengths = np.asarray(lengths, np.int64)
    if lengths.size == 0:
        return np.zeros(0, np.int64)
    before = np.cumsum(lengths) - lengths  # where each episode begins in the output
    return np.arange(int(lengths.sum())) + np.repeat(np.asarray(starts) - before, lengths)


class _RowFile:
    """Rows of one ``.npy`` file read with ``os.pread``: nothing is mapped into memory."""

    def __init__(self, arr: np.memmap) -> None:
        self.filename, self.offset = arr.filename, int(arr.offset)
        self.dtype, self.trailing = arr.dtype, arr.shape[1:]
        self.row_bytes = self.dtype.itemsize * int(np.prod(self.trailing, dtype=np.int64))
        self.fd = os.open(self.filename, os.O_RDONLY)
        # Closed when the reader goes, or at interpreter exit before modules are torn down
        # (a __del__ run then finds ``os`` gone and prints an ignored exception).
        weakref.finalize(self, os.close, self.fd)

    def gather(self, rows: np.ndarray) -> np.ndarray:
        """``rows`` (any shape) of the file. Runs of rows that each step by 0 or 1 (windows,
        episodes) are read as one contiguous span each."""
        flat = rows.reshape(-1).astype(np.int64, copy=False)
        out = np.empty((flat.size, *self.trailing), self.dtype)
        if flat.size:
            step = np.diff(flat)
            cuts = np.flatnonzero((step < 0) | (step > 1)) + 1
            bounds = np.concatenate([[0], cuts, [flat.size]])
            for a, b in zip(bounds[:-1], bounds[1:], strict=True):
                lo, hi = int(flat[a]), int(flat[b - 1]) + 1
                buf = os.pread(
                    self.fd, (hi - lo) * self.row_bytes, self.offset + lo * self.row_bytes
                )
                if len(buf) != (hi - lo) * self.row_bytes:
                    raise ValueError(f"episode store is corrupt: {self.filename} is truncated")
                span = np.frombuffer(buf, self.dtype).reshape(hi - lo, *self.trailing)
                out[a:b] = span[flat[a:b] - lo]
        return out.reshape(*rows.shape, *self.trailing)


def _allocate(root: Path, meta: dict, capacity: int, max_episodes: int) -> None:
    (root / "steps").mkdir()
    (root / "episodes").mkdir()
    for _, stem, kind, dtype in _STEP_KEYS:
        shape = (capacity, *_trailing(kind, meta["obs_dim"], meta["action_dim"]))
        np.lib.format.open_memmap(root / "steps" / f"{stem}.npy", "w+", dtype, shape).flush()
    for k in _EPISODE_KEYS:
        np.lib.format.open_memmap(root / "episodes" / f"{k}.npy", "w+", np.int64, (max_episodes,))


def _grow_file(old: np.memmap, capacity: int) -> np.memmap:
    """A copy of ``old`` with ``capacity`` rows, swapped into place with one rename."""
    filename = Path(old.filename)
    tmp = filename.with_name(filename.name + ".grow")
    new = np.lib.format.open_memmap(tmp, "w+", old.dtype, (capacity, *old.shape[1:]))
    block = 1 << 20
    for i in range(0, old.shape[0], block):
        j = min(i + block, old.shape[0])
        new[i:j] = old[i:j]
    new.flush()
    del new
    os.replace(tmp, filename)
    return np.load(filename, mmap_mode="r+")


def _open_array(file: Path, mode: str, dtype: Any, trailing: tuple, rows: int) -> np.ndarray:
    try:
        # A writable mapping ("r+") of a truncated file would silently extend it with zeros,
        # and the damage would then pass for data: map it read-only first, which refuses.
        if mode == "r+":
            np.load(file, mmap_mode="r")
        arr = np.load(file, mmap_mode=mode)
    except FileNotFoundError:
        raise ValueError(f"episode store is corrupt: {file} is missing") from None
    except (ValueError, OSError) as err:
        raise ValueError(f"episode store is corrupt: {file} cannot be read ({err})") from None
    if arr.dtype != np.dtype(dtype) or arr.shape[1:] != trailing or arr.shape[0] < rows:
        raise ValueError(
            f"episode store is corrupt: {file} holds {arr.dtype} {arr.shape}, expected "
            f"{np.dtype(dtype)} with at least {rows} rows of shape {trailing}"
        )
    if rows < 0:
        raise ValueError(f"episode store is corrupt: progress.json gives {rows} rows")
    return arr


def load_dataset(path: str | os.PathLike) -> EpisodeStore:
    """Open the episode store at ``path`` read-only (edits never reach the files)."""
    store = EpisodeStore.open(path)
    identity = store.meta["identity"]
    wanted = identity.get("num_trajectories")
    if wanted is not None and store.num_episodes != wanted:
        raise ValueError(
            f"dataset at {path} is incomplete: {store.num_episodes} of {wanted} trajectories "
            "collected; re-run collect() with the same arguments and path to resume"
        )
    return store


def split_episodes(
    num_episodes: int, fractions: Sequence[float] = (0.9, 0.05, 0.05), seed: int = 0
) -> tuple[np.ndarray, ...]:
    """Split episode ids ``0..num_episodes-1`` into ``len(fractions)`` disjoint sorted parts.

    Episodes are shuffled with ``seed`` (same seed, same split); each part gets its fraction
    of the episodes, at least one for every positive fraction. Nothing is copied: train on
    ``store.sample_windows(..., episodes=train_ids)`` and evaluate on ``store.episodes(ids)``.

    Example:
        >>> [len(p) for p in split_episodes(20)]
        [18, 1, 1]
    """
    fractions = [float(f) for f in fractions]
    if not fractions or any(not np.isfinite(f) or f < 0 for f in fractions):
        raise ValueError(f"fractions must be non-negative numbers, got {fractions}")
    if abs(sum(fractions) - 1.0) > 1e-6:
        raise ValueError(f"fractions must sum to 1, got {fractions} (sum {sum(fractions)})")
    n = int(num_episodes)
    positive = sum(f > 0 for f in fractions)
    if n < positive:
        raise ValueError(f"cannot split {n} episodes into {positive} non-empty parts")
    # Largest remainder, then every positive fraction gets at least one episode.
    exact = [f * n for f in fractions]
    counts = [int(np.floor(x)) for x in exact]
    order = sorted(range(len(exact)), key=lambda i: counts[i] - exact[i])
    for i in order[: n - sum(counts)]:
        counts[i] += 1
    for i, f in enumerate(fractions):
        if f > 0 and counts[i] == 0:
            counts[i] = 1
            counts[max(range(len(counts)), key=counts.__getitem__)] -= 1
    perm = np.random.default_rng(seed).permutation(n)
    bounds = np.cumsum([0, *counts])
    return tuple(np.sort(perm[a:b]) for a, b in zip(bounds[:-1], bounds[1:], strict=True))
