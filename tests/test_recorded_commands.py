"""The records under benchmarks/results regenerate: every recorded command parses against its
script's own parser, and a writer that words its tables writes the committed ones again."""

from __future__ import annotations

import importlib.util
import json
import shlex
import sys
from pathlib import Path

import pytest

from tdm_mbrl.args import parse_args
from tdm_mbrl.controllers.agent_tables import like_for_like_mbpo, value_planner_tables
from tdm_mbrl.controllers.mbpo import published_anchors

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


def _records() -> dict[str, dict]:
    return {
        p.relative_to(RESULTS).as_posix(): json.loads(p.read_text())
        for p in sorted(RESULTS.rglob("*.json"))
        if "state" not in p.relative_to(RESULTS).parts
    }


def _script(rel: str):
    name = "recorded_" + rel.replace("/", "_").removesuffix(".py")
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, ROOT / rel)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module  # dataclasses resolve their annotations through it
        spec.loader.exec_module(module)
    return sys.modules[name]


def test_every_recorded_command_parses_against_its_scripts_parser():
    commands = {rel: r["provenance"]["command"] for rel, r in _records().items()
                if (r.get("provenance") or {}).get("command")}  # fmt: skip
    assert commands, "no record has a command"
    for rel, command in commands.items():
        argv = shlex.split(command)
        assert argv[0] == "python" and argv[1].endswith(".py"), f"{rel}: {command}"
        module = _script(argv[1])
        try:
            parse_args(module.Args, argv[2:], presets=getattr(module, "PRESETS", None))
        except SystemExit as err:
            pytest.fail(f"{rel}: `{command}` does not parse ({err})")


@pytest.mark.parametrize(
    "rel",
    [r for r in _records() if r.startswith("plan_with_value_") and r.endswith("summary.json")],
)
def test_plan_with_value_writes_the_committed_summary_tables(rel):
    summary = _records()[rel]
    folder = (RESULTS / rel).parent
    runs = [json.loads((folder / part).read_text()) for part in summary["parts"]]
    steps = runs[0]["provenance"]["config"]["episode_steps"]
    anchors = published_anchors(runs[0]["env"], episode_steps=steps)
    tables = value_planner_tables(runs, like_for_like_mbpo(folder, runs[0]), anchors, folder)
    assert tables == summary["tables"]


@pytest.mark.parametrize(
    ("script", "rel"),
    [("closed_loop", "closed_loop_pendulum.json"), ("closed_loop", "closed_loop_pendulum_serial.json"),
     ("fast_decode_check", "fast_decode/halfcheetah.json"),
     ("fast_decode_check", "fast_decode/halfcheetah_before_fix.json")],
)  # fmt: skip
def test_closed_loop_and_fast_decode_word_their_committed_records(script, rel):
    record = _records()[rel]
    assert _script(f"benchmarks/{script}.py").tables(record) == record["tables"]


def test_casadi_mpc_writes_the_committed_tables():
    record = _records()["casadi.json"]
    assert _script("benchmarks/casadi_mpc.py").tables(record) == record["tables"]


def test_open_loop_writes_the_committed_model_table():
    """open_loop's tables, worded from the committed record across training seeds, are the
    ones it wrote, and every committed open_loop record can be worded."""
    bench = _script("benchmarks/open_loop.py")
    rel = "open_loop_pendulum_seeds/summary.json"
    record = _records()[rel]
    assert bench.tables(record, (RESULTS / rel).parent) == record["tables"]
    for rel, other in _records().items():
        if rel.startswith("open_loop_"):
            assert len(bench.tables(other)[0]["rows"]) == len(other["models"]), rel
