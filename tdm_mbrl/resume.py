"""Runs that survive interruption: the whole state of a loop in one file, resumed exactly.

An agent loop keeps much in memory between its real steps: the world model, the agent's
networks and optimizers, replay buffers, the episode store, the planner's warm start and
every random stream. :class:`LoopCheckpoint` writes all of it to one file at the points the
loop chooses (between episodes), atomically, and reads it back into freshly built objects, so
the same command run again continues where the last checkpoint left off and ends exactly where
an uninterrupted run ends. A checkpoint made with other settings is refused, in one line that
names the difference.

What a part may be: a ``torch.Generator`` (its state), an ``nn.Module`` (its ``state_dict``
and its train/eval mode), or anything with ``state_dict``/``load_state_dict``: torch
optimizers, TorchRL replay buffers (storage, sampler and writer; loaded with
``weights_only=True``, unlike ``ReplayBuffer.loads``, which unpickles), an in-memory
:class:`~tdm_mbrl.data.EpisodeStore`, a :class:`~tdm_mbrl.controllers.policy.PlanningPolicy`.
The global random streams (torch's, CUDA's, numpy's and Python's) are always saved, and
restored last, after every part is built and loaded.
"""

from __future__ import annotations

import dataclasses
import random
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from tdm_mbrl.dynamics import atomic_torch_save
from tdm_mbrl.provenance import config_tree

__all__ = [
    "LOOP_FORMAT",
    "LoopCheckpoint",
    "ResumeError",
    "rng_state",
    "set_rng_state",
    "settings_difference",
]

#: The format tag of a :class:`LoopCheckpoint` file; another tag is refused.
LOOP_FORMAT = "tdm_mbrl.loop_state/1"


class ResumeError(ValueError):
    """A checkpoint that cannot be resumed here: another format, settings or set of parts."""


def rng_state() -> dict[str, Any]:
    """The global random streams as plain values (``weights_only``-loadable): torch's (and
    every CUDA device's), numpy's legacy global one and Python's ``random``."""
    np_state = np.random.get_state(legacy=False)
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "numpy": {
            "key": torch.from_numpy(np_state["state"]["key"].astype(np.int64)),
            "pos": int(np_state["state"]["pos"]),
            "has_gauss": int(np_state["has_gauss"]),
            "gauss": float(np_state["gauss"]),
        },
        "python": random.getstate(),
    }


def set_rng_state(state: Mapping[str, Any]) -> None:
    """Restore what :func:`rng_state` returned."""
    torch.set_rng_state(state["torch"])
    if state["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    np_state = state["numpy"]
    np.random.set_state(
        {
            "bit_generator": "MT19937",
            "state": {"key": np_state["key"].numpy().astype(np.uint32), "pos": np_state["pos"]},
            "has_gauss": np_state["has_gauss"],
            "gauss": np_state["gauss"],
        }
    )
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))


def _capture(part: Any) -> Any:
    if isinstance(part, torch.Generator):
        return {"generator": part.get_state()}
    if isinstance(part, nn.Module):  # the mode matters too: dropout, the model's eval caches
        return {"state_dict": part.state_dict(), "training": part.training}
    return part.state_dict()


def _restore(part: Any, state: Any) -> None:
    if isinstance(part, torch.Generator):
        part.set_state(state["generator"])
    elif isinstance(part, nn.Module):
        part.load_state_dict(state["state_dict"])
        part.train(state["training"])
    else:
        part.load_state_dict(state)


def _flat(tree: Any, prefix: str = "") -> dict[str, Any]:
    """A settings tree as ``{"sac.utd": 5, ...}``."""
    if isinstance(tree, Mapping):
        out: dict[str, Any] = {}
        for k, v in tree.items():
            out |= _flat(v, f"{prefix}{k}.")
        return out
    return {prefix[:-1]: tree}


def settings_difference(saved: Any, current: Any) -> list[str]:
    """``"name: saved -> current"`` for every leaf of two settings trees that differs.

    Example:
        >>> settings_difference({"sac": {"utd": 5}, "env": "A"}, {"sac": {"utd": 2}, "env": "A"})
        ['sac.utd: 5 -> 2']
    """
    a, b = _flat(saved), _flat(current)
    missing = object()
    return [
        f"{k}: {a.get(k, 'unset')!s} -> {b.get(k, 'unset')!s}"
        for k in sorted(set(a) | set(b))
        if a.get(k, missing) != b.get(k, missing)
    ]


class LoopCheckpoint:
    """One loop's resumable state in ``directory/loop.pt``, written atomically.

    Args:
        directory: the loop's own folder (e.g. ``<out-dir>/state/seed<k>``).
        settings: the run's settings as a JSON-able tree (e.g. :func:`~tdm_mbrl.provenance.
            config_tree` of its arguments). A checkpoint is resumed only by a run with equal
            settings; otherwise :meth:`load` raises :class:`ResumeError` naming the first
            differences.

    :meth:`save` takes the loop's ``parts`` (objects with state, see the module docstring)
    and its ``loop`` values (plain ones: counters, the curve so far); :meth:`load` fills the
    same parts, built afresh by the resumed run, and returns the loop values.

    Example:
        >>> import tempfile
        >>> folder = Path(tempfile.mkdtemp()) / "state" / "seed0"
        >>> _ = torch.manual_seed(0)
        >>> net = nn.Linear(2, 1)
        >>> ckpt = LoopCheckpoint(folder, {"lr": 0.1})
        >>> ckpt.save({"net": net}, {"steps": 100})["bytes"] > 0
        True
        >>> expected = torch.rand(1)  # what the run draws next
        >>> again = nn.Linear(2, 1)  # a resumed run builds its parts afresh
        >>> LoopCheckpoint(folder, {"lr": 0.1}).load({"net": again})
        {'steps': 100}
        >>> torch.equal(again.weight, net.weight), torch.equal(torch.rand(1), expected)
        (True, True)
        >>> LoopCheckpoint(folder, {"lr": 0.2}).load({"net": again})
        Traceback (most recent call last):
        ...
        tdm_mbrl.resume.ResumeError: cannot resume ... it was made with other settings (lr: 0.1 -> 0.2); ...
    """

    def __init__(self, directory: str | Path, settings: Any) -> None:
        self.directory = Path(directory)
        self.settings = settings
        self.path = self.directory / "loop.pt"

    @classmethod
    def for_seed(
        cls, out_dir: str | Path, seed: int, args: Any, ignore: Mapping[str, Any]
    ) -> LoopCheckpoint:
        """Training seed ``seed``'s checkpoint of a script's loop, ``<out_dir>/state/seed<k>``,
        resumed only with the same seed and the same ``args`` (a dataclass) but for the fields
        in ``ignore``, which are set to the values given there before comparing: those that do
        not change the loop's results (threads, out-dir, the checkpoint interval) and the step
        budget, so that a finished seed can be continued to more steps."""
        kept = config_tree(dataclasses.replace(args, **ignore))
        return cls(Path(out_dir) / "state" / f"seed{seed}", {"seed": seed, "args": kept})

    def exists(self) -> bool:
        """Whether there is a checkpoint to resume from."""
        return self.path.is_file()

    def resume(
        self, parts: Mapping[str, Any], loop: dict[str, Any], max_steps: int
    ) -> dict[str, Any]:
        """``loop`` (a fresh loop's values) where there is no checkpoint; else :meth:`load`
        into ``parts`` and return the saved loop's values, with its ``steps`` appended to
        ``resumed_at``. Refuses a checkpoint past ``max_steps`` (the run's step budget)."""
        if not self.exists():
            return loop
        loop = self.load(parts)
        if loop["steps"] > max_steps:
            raise ResumeError(
                f"cannot resume from {self.path}: it is at {loop['steps']} steps, past the "
                f"{max_steps} asked for; ask for at least that many"
            )
        loop["resumed_at"].append(loop["steps"])
        print(f"resumed at {loop['steps']} steps from {self.path}", file=sys.stderr, flush=True)
        return loop

    def save(self, parts: Mapping[str, Any], loop: Mapping[str, Any]) -> dict[str, float]:
        """Write ``parts``' states, ``loop`` and the global random streams to :attr:`path`
        (a reader sees the previous file or this one, never a partial one); returns its
        ``bytes`` and the ``seconds`` the write took."""
        t0 = time.perf_counter()
        blob = {
            "format": LOOP_FORMAT,
            "settings": self.settings,
            "parts": {name: _capture(part) for name, part in parts.items()},
            "loop": dict(loop),
            "rng": rng_state(),
        }
        atomic_torch_save(blob, self.path)
        return {"bytes": self.path.stat().st_size, "seconds": time.perf_counter() - t0}

    def load(self, parts: Mapping[str, Any]) -> dict[str, Any]:
        """Load the checkpoint into ``parts`` (the same names :meth:`save` was given), then
        the global random streams; returns the loop values. Raises :class:`ResumeError` for
        another format, other settings or other parts, before anything is changed."""
        try:
            blob = torch.load(self.path, map_location="cpu", weights_only=True)
        except Exception as e:  # truncated, foreign or pickled: never half-loaded
            raise ResumeError(f"cannot resume from {self.path}: unreadable ({e})") from None
        where = f"cannot resume from {self.path}"
        fix = f"use another out-dir, or delete {self.directory} to start this seed over"
        if not isinstance(blob, dict) or blob.get("format") != LOOP_FORMAT:
            found = blob.get("format") if isinstance(blob, dict) else type(blob).__name__
            raise ResumeError(f"{where}: it is not a {LOOP_FORMAT} file ({found}); {fix}")
        differ = settings_difference(blob["settings"], self.settings)
        if differ:
            more = f" and {len(differ) - 3} more" if len(differ) > 3 else ""
            raise ResumeError(
                f"{where}: it was made with other settings ({'; '.join(differ[:3])}{more}); {fix}"
            )
        if set(blob["parts"]) != set(parts):
            raise ResumeError(
                f"{where}: it holds the parts {sorted(blob['parts'])}, this loop has "
                f"{sorted(parts)}; {fix}"
            )
        for name, part in parts.items():
            _restore(part, blob["parts"][name])
        set_rng_state(blob["rng"])
        return blob["loop"]
