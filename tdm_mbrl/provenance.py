"""What produced a result: the configuration tree, the code version, threads, device and the
machine's speed measured in the same run.

Machines of one kind differ (matmul speed has varied 4x between them), so a timing means little
without the speed of the machine that produced it. Every result JSON of the project carries
:func:`provenance`; a reader compares only figures whose ``machine`` entries agree.

Example:
    >>> from tdm_mbrl.train import TrainConfig
    >>> p = provenance({"train": TrainConfig(steps=10)}, quick=True)
    >>> sorted(p)
    ['code_version', 'command', 'config', 'device', 'machine', 'measured', 'threads', 'torch']
    >>> p["config"]["train"]["steps"], p["machine"]["matmul_size"]
    (10, 512)
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import platform
import shlex
import statistics
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from tdm_mbrl.records import code_version, json_safe

#: fp32 matmul size of the speed fingerprint: (2048, 2048) @ (2048, 2048) is large enough to run
#: near the processor's peak (a (200, D) matmul is overhead-bound and varies more).
MATMUL_SIZE = 2048
#: Floats copied by the memory-bandwidth probe (256 MiB), far past any cache.
COPY_FLOATS = 64 * 2**20


def _median_seconds(fn, repeats: int) -> float:
    fn()  # warm-up: allocation, thread pool start
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


@functools.cache
def _machine_speed(threads: int, quick: bool) -> dict[str, Any]:
    n = 512 if quick else MATMUL_SIZE
    a, b = torch.randn(n, n), torch.randn(n, n)
    mm = _median_seconds(lambda: a @ b, 3 if quick else 5)
    floats = COPY_FLOATS // 16 if quick else COPY_FLOATS
    src, dst = torch.randn(floats), torch.empty(floats)
    copy = _median_seconds(lambda: dst.copy_(src), 3)
    return {
        "matmul_size": n,
        "matmul_gflops": round(2 * n**3 / mm / 1e9, 2),
        "copy_mib": floats * 4 // 2**20,
        "memory_gbps": round(2 * floats * 4 / copy / 1e9, 2),  # read + write
        "threads": threads,
        "processor": platform.processor() or platform.machine(),
    }


def machine_speed(quick: bool = False) -> dict[str, Any]:
    """fp32 matmul GFLOP/s at :data:`MATMUL_SIZE` and memory bandwidth (GB/s, a 256 MiB
    copy), at the current ``torch.get_num_threads()``; measured once per process.

    ``quick`` (for smoke runs) measures a 512 matmul and a 16 MiB copy instead: its figures
    are recorded as such and are not comparable with a full fingerprint.
    """
    return dict(_machine_speed(torch.get_num_threads(), quick))


def config_tree(config: Any) -> Any:
    """A JSON-able tree of (possibly nested) dataclasses, mappings and sequences."""
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        return {f.name: config_tree(getattr(config, f.name)) for f in dataclasses.fields(config)}
    if isinstance(config, Mapping):
        return {str(k): config_tree(v) for k, v in config.items()}
    if isinstance(config, list | tuple):
        return [config_tree(v) for v in config]
    return json_safe(config) if isinstance(config, float) else config


#: The project's root: the folder that holds ``tdm_mbrl/``, ``envs/``, ``examples/``...
ROOT = Path(__file__).resolve().parents[1]


def command(argv: Sequence[str] | None = None) -> str:
    """The command that started this process, as one pasteable line run from the project's
    root: ``python examples/mbpo.py --env Hopper-v5`` for a script, ``python -m tdm_mbrl
    train ...`` for the CLI.

    Example:
        >>> command([str(ROOT / "examples" / "mbpo.py"), "--env", "Hopper v5"])
        "python examples/mbpo.py --env 'Hopper v5'"
    """
    argv = list(sys.argv if argv is None else argv)
    script = Path(argv[0]).resolve() if argv and argv[0] else None
    if script is not None and script.is_relative_to(ROOT):
        rel = script.relative_to(ROOT).as_posix()
        head = ["-m", "tdm_mbrl"] if rel == "tdm_mbrl/__main__.py" else [rel]
    else:
        head = argv[:1]
    return shlex.join(["python", *head, *argv[1:]])


def measured_files() -> dict[str, str]:
    """The project's source files this process has imported (the script run included), each
    with the SHA-256 of its contents (16 hex digits): what a result measured. A figure is
    stale once one of them differs in the working tree (``benchmarks/report.py --stale``).

    Example:
        >>> files = measured_files()
        >>> "tdm_mbrl/provenance.py" in files, len(files["tdm_mbrl/provenance.py"])
        (True, 16)
    """
    out = {}
    for module in list(sys.modules.values()):
        path = getattr(module, "__file__", None)
        if not path or not path.endswith(".py"):
            continue
        path = Path(path).resolve()
        if not path.is_relative_to(ROOT) or ".venv" in path.parts or not path.is_file():
            continue
        rel = path.relative_to(ROOT).as_posix()
        out[rel] = hashlib.sha256(path.read_bytes()).hexdigest()[:16]
    return dict(sorted(out.items()))


def provenance(config: Any = None, device: str | torch.device = "cpu", quick: bool = False) -> dict:
    """The provenance entry of a result JSON: ``config`` (the full configuration tree),
    ``code_version`` (``-dirty`` when the tree had uncommitted changes), the ``command`` that
    ran (:func:`command`), ``torch``, ``threads``, ``device``, ``machine``
    (:func:`machine_speed`) and ``measured`` (:func:`measured_files`: call it once the work
    is done, or refresh that entry then, so that late imports count)."""
    return {
        "config": config_tree(config) if config is not None else None,
        "code_version": code_version(),
        "command": command(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "device": str(device),
        "machine": machine_speed(quick),
        "measured": measured_files(),
    }
