"""The one harness of the benchmark scripts: arguments, threads, seeds, timing, provenance and
the record, so that a benchmark is its measurement and nothing else.

A benchmark script defines its ``Args`` dataclass, a ``measure(args) -> dict`` that returns
its metrics, optionally ``tables(result) -> list`` (the blocks it wants shown, worded from its
own metrics with :func:`tdm_mbrl.records.block`) and a ``check(args)`` that raises
``ValueError`` on bad input, and calls :func:`run_benchmark` from ``main``:

.. code-block:: python

    def main(argv: Sequence[str] | Args | None = None) -> dict:
        return run_benchmark(measure, Args, argv, results=lambda a: a.results, tables=tables)

    if __name__ == "__main__":
        main()

:func:`run_benchmark` then

1. parses the command line with :func:`tdm_mbrl.args.parse_args` (or takes an ``Args``
   instance as it is, as tests do);
2. runs ``check``: its ``ValueError`` becomes one ``error: ...`` line and exit status 1,
   before anything is measured;
3. sets ``torch.set_num_threads(args.threads)`` where ``Args`` has ``threads``;
4. seeds ``torch``, ``numpy`` and ``random`` from ``args.seed`` where ``Args`` has ``seed``;
5. times ``measure(args)`` (wall seconds, recorded as the provenance's ``wall_s``);
6. builds the provenance (:func:`tdm_mbrl.provenance.provenance`: command, code version,
   the configuration tree ``{"args": args}``, threads, device, the machine's fingerprint and
   the project files the process imported) once the measurement is done;
7. writes the record (:func:`tdm_mbrl.records.write_record`) with ``tables(result)`` where a
   results path is given, and prints the record (or ``summary(record)``) as the last stdout
   line, one JSON object; it returns the record.

Example:
    >>> import json, tempfile
    >>> from dataclasses import dataclass
    >>> from tdm_mbrl.records import block
    >>> @dataclass
    ... class Args:
    ...     n: int = 3
    ...     '''how many numbers'''
    ...     seed: int = 0
    ...     threads: int = 1
    ...     quick: bool = True
    >>> def measure(args: Args) -> dict:
    ...     return {"total": float(torch.rand(args.n).sum())}
    >>> def tables(result: dict) -> list:
    ...     return [block(["total"], [[f"{result['total']:.3f}"]])]
    >>> with tempfile.TemporaryDirectory() as tmp:
    ...     path = Path(tmp) / "demo.json"
    ...     record = run_benchmark(measure, Args, ["--n", "2"], results=path, tables=tables)
    ...     saved = json.loads(path.read_text())
    {"total": ..., "provenance": {...}, "tables": [...]}
    >>> saved["tables"] == record["tables"], saved["provenance"]["config"]["args"]["n"]
    (True, 2)
    >>> saved["provenance"]["threads"], sorted(saved["provenance"])[-1]
    (1, 'wall_s')
"""

from __future__ import annotations

import json
import random
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import torch

from tdm_mbrl.args import parse_args
from tdm_mbrl.provenance import provenance
from tdm_mbrl.records import json_safe, write_record

__all__ = ["run_benchmark", "seed_everything"]

A = TypeVar("A")

#: A results path, or a function of the parsed arguments that gives one (None: print only).
Results = str | Path | Callable[[Any], str | Path | None] | None


def seed_everything(seed: int) -> None:
    """Seed torch's, numpy's and Python's global generators with ``seed``.

    Example:
        >>> seed_everything(3); a = torch.rand(1), np.random.rand(), random.random()
        >>> seed_everything(3); b = torch.rand(1), np.random.rand(), random.random()
        >>> bool(a[0] == b[0]) and a[1:] == b[1:]
        True
    """
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


def run_benchmark(
    measure: Callable[[A], Mapping[str, Any]],
    cls: type[A],
    argv: Sequence[str] | A | None = None,
    *,
    description: str | None = None,
    presets: Mapping[str, Callable[[], A]] | None = None,
    check: Callable[[A], None] | None = None,
    results: Results = None,
    tables: Callable[[Mapping[str, Any]], Sequence[Mapping[str, Any]]] | None = None,
    config: Callable[[A], Any] | None = None,
    summary: Callable[[Mapping[str, Any]], Any] | None = None,
) -> dict[str, Any]:
    """Run the benchmark ``measure`` on the arguments ``argv`` and return its record (see the
    module's docstring for the steps).

    Args:
        measure: the measurement: the parsed arguments to the result's metrics.
        cls: the script's ``Args`` dataclass.
        argv: the command-line arguments (default ``sys.argv[1:]``), or an instance of ``cls``.
        description: the ``--help`` text (default: ``cls``'s docstring).
        presets: named starting points for ``--preset NAME`` (:func:`parse_args`).
        check: raises ``ValueError`` on bad arguments: one ``error:`` line, nothing measured.
        results: where the record is written, or a function of the arguments giving that
            path; None (or a function returning None) writes nothing.
        tables: the blocks shown for the result, a function of its metrics.
        config: the configuration tree of the provenance (default ``{"args": args}``).
        summary: what the last stdout line shows, a function of the record (default: all).
    """
    if isinstance(argv, cls):
        args = argv
    else:
        args = parse_args(cls, argv, description=description, presets=presets)  # type: ignore[arg-type]
    if check is not None:
        try:
            check(args)
        except ValueError as e:  # bad input: one line, nothing run
            raise SystemExit(f"error: {e}") from None
    if hasattr(args, "threads"):
        torch.set_num_threads(int(args.threads))
    seed = getattr(args, "seed", None)
    if isinstance(seed, int) and not isinstance(seed, bool):
        seed_everything(seed)
    start = time.perf_counter()
    result = dict(measure(args))
    wall_s = time.perf_counter() - start
    prov = provenance(
        {"args": args} if config is None else config(args),
        getattr(args, "device", "cpu"),
        quick=bool(getattr(args, "quick", False)),
    )
    prov["wall_s"] = wall_s
    shown = list(tables(json_safe(result))) if tables is not None else []
    path = results(args) if callable(results) else results
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        record = write_record(path, result, prov, shown)
    else:
        record = json_safe({**result, "provenance": prov, "tables": shown})
    print(json.dumps(summary(record) if summary is not None else record), flush=True)
    return record
