"""Result records on disk: strict JSON written atomically, read back by its settings, and the
code version every record carries.

Example:
    >>> import tempfile
    >>> with tempfile.TemporaryDirectory() as tmp:
    ...     path = Path(tmp) / "result.json"
    ...     write_json(path, {"key": {"seed": 0}, "mse": float("nan")})
    ...     print(read_result(path, {"seed": 0}), read_result(path, {"seed": 1}))
    {'key': {'seed': 0}, 'mse': None} None
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = ["code_version", "json_safe", "read_result", "write_json"]


def json_safe(x: Any) -> Any:
    """``x`` with every non-finite float replaced by ``None`` and arrays and tensors as lists,
    so it is strict JSON."""
    if isinstance(x, (np.ndarray, np.generic, torch.Tensor)):
        return json_safe(x.tolist())
    if isinstance(x, Mapping):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def code_version() -> str:
    """The git commit of the project's source (``-dirty`` with uncommitted changes), or the
    installed package's version outside a git checkout: recorded with every result."""
    import subprocess

    root = Path(__file__).resolve().parent.parent
    try:
        out = subprocess.run(
            ["git", "describe", "--always", "--dirty", "--abbrev=12"],
            cwd=root, capture_output=True, text=True, timeout=10, check=True,
        )  # fmt: skip
        return out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        from importlib.metadata import PackageNotFoundError, version

        try:
            return f"tdm-mbrl {version('tdm-mbrl')}"
        except PackageNotFoundError:
            return "unknown"


def write_json(path: str | Path, obj: Mapping) -> None:
    """Write ``obj`` as strict JSON (NaN/inf as ``null``) so that readers see either the old
    or the new file, never a partial one."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        json.dump(json_safe(obj), f, indent=1, allow_nan=False)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def read_result(path: str | Path, key: Any) -> dict[str, Any] | None:
    """The result JSON at ``path`` if it was made with the settings ``key`` (its ``"key"``
    entry), else None: a missing file, another key or a file that is not JSON (write_json
    never leaves a partial one, so a hand-edited file) means the run is done again."""
    path = Path(path)
    if not path.exists():
        return None
    try:
        done = json.loads(path.read_text())
    except json.JSONDecodeError:
        return None
    return done if isinstance(done, dict) and done.get("key") == key else None
