"""README.md: short, and its quick start runs as written."""

from __future__ import annotations

import contextlib
import io
import re
import shlex
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
MAX_LINES = 250


def python_blocks(text: str) -> list[str]:
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


def quick_start() -> str:
    section = README.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    (block,) = python_blocks(section)
    return block


def test_readme_is_short():
    assert len(README.splitlines()) <= MAX_LINES


def test_quick_start_runs_and_reruns_from_the_cache(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one thread: the test machine may be shared
    try:
        outputs = []
        for _ in range(2):
            out, names = io.StringIO(), {"__name__": "__main__"}
            with contextlib.redirect_stdout(out):
                exec(compile(quick_start(), "README.md", "exec"), names)
            outputs.append(out.getvalue())
    finally:
        torch.set_num_threads(threads)
    assert outputs[0].startswith("trained") and outputs[1].startswith("loaded"), outputs
    assert outputs[0].splitlines()[-1] == outputs[1].splitlines()[-1]  # the same returns
    # Its plans stay on the KV cache: the real history and the plan fit in the model's context.
    env, mppi, model = names["env"], names["mppi"], names["model"]
    assert env.real_context + mppi.horizon - 1 <= model.context_length


def test_api_block_imports():
    blocks = python_blocks(README.split("## The API in a page", 1)[1].split("\n## ", 1)[0])
    exec(compile(blocks[0], "README.md", "exec"), {})


def test_command_line_block_parses():
    """Every ``python -m tdm_mbrl`` command the README shows is one the CLI takes as written."""
    from tdm_mbrl.__main__ import parse

    section = README.split("## Command line", 1)[1].split("\n## ", 1)[0]
    (block,) = re.findall(r"```bash\n(.*?)```", section, flags=re.S)
    commands = [shlex.split(line.split("#")[0]) for line in block.splitlines()]
    commands = [c[3:] for c in commands if c[:3] == ["python", "-m", "tdm_mbrl"]]
    assert [c[0] for c in commands if "--help" not in c] == ["collect", "train", "evaluate"]
    for argv in commands:
        if "--help" not in argv:
            assert type(parse(argv)).__name__.lower() == argv[0]
