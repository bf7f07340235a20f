"""The benchmark harness: arguments, threads, seeds, the record and the error line."""

from __future__ import annotations

import json
import random
from dataclasses import dataclass

import numpy as np
import pytest
import torch

from tdm_mbrl.harness import run_benchmark
from tdm_mbrl.records import block


@dataclass
class Args:
    n: int = 3
    """how many draws"""
    seed: int = 0
    """seed of every generator"""
    threads: int = 1
    """torch threads"""
    quick: bool = True
    """the quick machine fingerprint"""


def measure(args: Args) -> dict:
    if args.n < 0:
        raise ValueError("a bug in the measurement, not bad input")
    return {
        "torch": torch.rand(args.n).tolist(),
        "numpy": np.random.rand(args.n).tolist(),
        "random": [random.random() for _ in range(args.n)],
        "threads": torch.get_num_threads(),
    }


def check(args: Args) -> None:
    if args.n == 0:
        raise ValueError("--n must be positive")


def tables(result: dict) -> list:
    return [block(["draws"], [[len(result["torch"])]])]


def test_the_record_is_written_and_printed_with_its_tables(tmp_path, capsys):
    path = tmp_path / "sub" / "result.json"
    record = run_benchmark(measure, Args, ["--n", "2"], results=path, tables=tables)
    saved = json.loads(path.read_text())
    assert saved == record == json.loads(capsys.readouterr().out.splitlines()[-1])
    assert saved["tables"] == [{"columns": ["draws"], "rows": [["2"]]}]
    prov = saved["provenance"]
    assert prov["config"]["args"] == {"n": 2, "seed": 0, "threads": 1, "quick": True}
    assert prov["threads"] == saved["threads"] == 1 and prov["wall_s"] > 0
    assert prov["machine"]["matmul_size"] == 512  # quick
    assert "tdm_mbrl/harness.py" in prov["measured"]


def test_every_generator_is_seeded_from_the_seed():
    one = run_benchmark(measure, Args, ["--seed", "4"])
    two = run_benchmark(measure, Args, Args(seed=4))
    other = run_benchmark(measure, Args, Args(seed=5))
    for key in ("torch", "numpy", "random"):
        assert one[key] == two[key] != other[key]


def test_results_may_be_a_function_of_the_arguments_and_summary_is_printed(tmp_path, capsys):
    record = run_benchmark(
        measure, Args, Args(n=1), results=lambda a: tmp_path / f"n{a.n}.json",
        summary=lambda r: {"draws": len(r["torch"])},
    )  # fmt: skip
    assert json.loads((tmp_path / "n1.json").read_text()) == record
    assert capsys.readouterr().out.splitlines()[-1] == '{"draws": 1}'
    run_benchmark(measure, Args, Args(n=1), results=lambda a: None)  # writes nothing
    assert sorted(p.name for p in tmp_path.iterdir()) == ["n1.json"]


def test_bad_input_is_one_error_line_and_a_bug_is_a_traceback(tmp_path, capsys):
    with pytest.raises(SystemExit, match="^error: --n must be positive$") as exit_info:
        run_benchmark(measure, Args, ["--n", "0"], check=check, results=tmp_path / "r.json")
    assert exit_info.value.code != 0 and not list(tmp_path.iterdir())
    assert capsys.readouterr().out == ""  # nothing measured, nothing printed
    with pytest.raises(ValueError, match="a bug"):
        run_benchmark(measure, Args, Args(n=-1), check=check)
