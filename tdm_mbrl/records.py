"""Results and checkpoints on disk: atomic writes, strict JSON read back by its settings, and
the code version every record carries.

Every file a run leaves for later (a result JSON, a checkpoint, the episode store's
``progress.json``) is written by :func:`atomic_write`: into a temporary file next to the
target, named by the writer's pid, synced, then renamed over the target. A reader sees the old
file or the new one, never a partial one, and the next write removes what a writer killed
mid-way left (:func:`remove_orphans`).

A result is a *record*: its metrics, ``provenance`` (:func:`tdm_mbrl.provenance.provenance`:
the command, code version, configuration, machine and the files the process imported) and
``tables``, the blocks it wants shown, each worded by the run from its own data with the rules
of :mod:`tdm_mbrl.stats`. ``benchmarks/report.py`` renders the blocks as they are, so the page
knows no result's schema. A block (:func:`block`) holds any of: a ``title``, ``text``
(paragraphs; ``"- "`` items form a list), a table (``columns`` and ``rows`` of strings),
``notes`` (the sentences about the table), ``figures`` (:func:`figure`: files the run drew,
by path relative to the record's folder) and ``topics`` (where the block is shown:
``"results"`` unless named, e.g. ``"seeds"`` for the page of seeds). A result assembled from
other records names them in ``parts``, and each keeps its own provenance.

Example:
    >>> import tempfile
    >>> with tempfile.TemporaryDirectory() as tmp:
    ...     path = Path(tmp) / "result.json"
    ...     write_json(path, {"key": {"seed": 0}, "mse": float("nan")})
    ...     print(read_result(path, {"seed": 0}), read_result(path, {"seed": 1}))
    {'key': {'seed': 0}, 'mse': None} None
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import secrets
import shutil
import subprocess
from collections.abc import Callable, Mapping, Sequence
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any, BinaryIO

__all__ = [
    "atomic_write",
    "block",
    "code_version",
    "figure",
    "json_safe",
    "markdown",
    "paragraphs",
    "read_result",
    "remove_orphans",
    "table_lines",
    "write_json",
    "write_record",
]

#: The keys a block of a record's ``tables`` may hold (see the module's docstring).
BLOCK_KEYS = ("title", "text", "columns", "rows", "notes", "figures", "label", "topics")


def remove_orphans(parent: Path, prefix: str) -> None:
    """Remove the files or folders ``parent/<prefix><pid>...`` whose process ``pid`` is gone:
    what a job killed mid-write (SIGKILL: no cleanup runs) left next to its target."""
    for orphan in Path(parent).glob(f"{prefix}*"):
        pid = orphan.name[len(prefix) :].split(".", 1)[0].split("-", 1)[0]
        if not pid.isdigit():
            continue
        try:
            os.kill(int(pid), 0)
            continue  # still running
        except ProcessLookupError:
            pass
        except PermissionError:
            continue  # alive, another user's
        if orphan.is_dir():
            shutil.rmtree(orphan, ignore_errors=True)
        else:
            orphan.unlink(missing_ok=True)


def atomic_write(path: str | Path, write: Callable[[BinaryIO], None]) -> None:
    """Call ``write`` on a new binary file that replaces ``path`` once it is whole and synced,
    so that a reader sees the old file or the new one, never a partial one."""
    path = Path(path)
    # A job killed while writing left its temporary file (named by its pid): remove it.
    remove_orphans(path.parent, f".{path.name}.")
    # A unique name next to the target (so the rename stays on one file system), opened
    # with the umask's permissions, unlike mkstemp's owner-only ones.
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    try:
        with open(tmp, "xb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def json_safe(x: Any) -> Any:
    """``x`` with every non-finite float replaced by ``None`` and arrays, tensors and their
    scalars as lists and numbers, so it is strict JSON. (Anything with ``tolist``: this
    module imports neither, so that ``benchmarks/report.py`` reads blocks without torch.)"""
    if hasattr(x, "tolist"):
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
    root = Path(__file__).resolve().parent.parent
    try:
        out = subprocess.run(
            ["git", "describe", "--always", "--dirty", "--abbrev=12"],
            cwd=root, capture_output=True, text=True, timeout=10, check=True,
        )  # fmt: skip
        return out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        try:
            return f"tdm-mbrl {version('tdm-mbrl')}"
        except PackageNotFoundError:
            return "unknown"


def write_json(path: str | Path, obj: Mapping) -> None:
    """Write ``obj`` as strict JSON (NaN/inf as ``null``) with :func:`atomic_write`."""
    text = json.dumps(json_safe(obj), indent=1, allow_nan=False)
    atomic_write(path, lambda f: f.write(text.encode()))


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


def block(
    columns: Sequence[str] = (),
    rows: Sequence[Sequence[Any]] = (),
    *,
    title: str | None = None,
    text: Sequence[str] = (),
    notes: Sequence[str] = (),
    figures: Sequence[Mapping[str, Any]] = (),
    label: str | None = None,
    topics: Sequence[str] = (),
) -> dict[str, Any]:
    """One block of a record's ``tables``: only the parts given are kept, and every cell is
    written as text, so that the page shows what the run worded (``tdm_mbrl.stats`` formats
    the numbers) and no reader has to know the result's schema.

    Example:
        >>> block(["seeds", "used for"], [["0-9", "evaluation"]], topics=["seeds"])
        {'columns': ['seeds', 'used for'], 'rows': [['0-9', 'evaluation']], 'topics': ['seeds']}
    """
    if any(len(r) != len(columns) for r in rows):
        raise ValueError(f"every row needs {len(columns)} cells: {columns}")
    out: dict[str, Any] = {
        "title": title,
        "text": list(text),
        "columns": [str(c) for c in columns],
        "rows": [[str(c) for c in r] for r in rows],
        "notes": list(notes),
        "figures": [dict(f) for f in figures],
        "label": label,
        "topics": list(topics),
    }
    return {k: v for k, v in out.items() if v}


def figure(path: str | Path, caption: str, embed: bool = False) -> dict[str, Any]:
    """A file a run drew or saved, for a block's ``figures``: ``path`` relative to the
    record's folder (so a result folder can move), shown inline where ``embed``, else linked."""
    return {"path": Path(path).as_posix(), "caption": caption, "embed": embed}


def table_lines(columns: Sequence[Any], rows: Sequence[Sequence[Any]]) -> list[str]:
    """A Markdown table, then a blank line (a ``|`` in a cell is escaped)."""
    line = lambda cells: "| " + " | ".join(str(c).replace("|", "\\|") for c in cells) + " |"  # noqa: E731
    return [line(columns), "|" + "---|" * len(columns), *(line(r) for r in rows), ""]


def paragraphs(items: Sequence[str]) -> list[str]:
    """Text items as Markdown: consecutive ``- `` items form one list, any other item is a
    paragraph of its own."""
    out: list[str] = []
    for i, item in enumerate(items):
        out.append(item)
        bullet = item.lstrip().startswith("- ")
        if not (bullet and i + 1 < len(items) and items[i + 1].lstrip().startswith("- ")):
            out.append("")
    return out


def markdown(blocks: Sequence[Mapping[str, Any]]) -> str:
    """Blocks as plain Markdown, for a terminal: each one's title, text, table and notes, and
    its figures by path (``benchmarks/report.py`` renders them with links and provenance).

    Example:
        >>> print(markdown([block(["seeds"], [["0-9"]], text=["Where:"], notes=["- ok"])]))
        Where:
        <BLANKLINE>
        | seeds |
        |---|
        | 0-9 |
        <BLANKLINE>
        - ok
    """
    lines: list[str] = []
    for b in blocks:
        lines += [f"### {b['title']}", ""] if b.get("title") else []
        lines += paragraphs(b.get("text", []))
        lines += table_lines(b["columns"], b.get("rows", [])) if b.get("columns") else []
        lines += paragraphs(b.get("notes", []))
        lines += paragraphs([f"- {f['caption']}: {f['path']}" for f in b.get("figures", [])])
    return "\n".join(lines).rstrip()


def write_record(
    path: str | Path,
    result: Mapping[str, Any],
    provenance: Mapping[str, Any],
    tables: Sequence[Mapping[str, Any]] = (),
    parts: Sequence[str] = (),
) -> dict[str, Any]:
    """Write a result record (see the module's docstring): ``result``'s metrics with its
    ``provenance`` (``tdm_mbrl.provenance.provenance``: command, code version, configuration,
    machine, measured files), the ``tables`` it wants shown and, for a result assembled from
    others, their paths relative to this one's folder in ``parts``. Returns the record."""
    record = {**result, "provenance": dict(provenance), "tables": [dict(b) for b in tables]}
    if parts:
        record["parts"] = list(parts)
    write_json(path, record)
    return json_safe(record)
