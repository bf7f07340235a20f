"""The speed benchmarks (train, imagine, collect) word their own figures: each record's
``tables`` are :func:`tables` of the record as printed (the saved JSON), every row is as wide
as its columns, the cells are the metrics formatted, and no record words another script's."""

from __future__ import annotations

import json

import pytest
from conftest import load_module

from tdm_mbrl.stats import f2, g

SCRIPTS = ("train", "imagine", "collect")


def _run(name: str, argv: list[str], capsys) -> tuple[object, dict, dict]:
    """The script, the record ``main`` returned and the record as its last stdout line (what
    a saved record holds)."""
    bench = load_module("benchmarks", name)
    capsys.readouterr()
    record = bench.main(argv)
    saved = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    return bench, record, saved


def _check_blocks(name: str, bench, record: dict, saved: dict) -> list[dict]:
    assert record["tables"], f"{name} words no block"
    assert saved["tables"] == record["tables"] == bench.tables(saved)
    for b in saved["tables"]:
        assert all(len(row) == len(b["columns"]) for row in b["rows"]), b
    words = " ".join(" ".join(b.get("text", []) + b.get("notes", [])) for b in saved["tables"])
    assert f"`benchmarks/{name}.py`" in words
    others = [s for s in SCRIPTS if s != name]
    assert not any(f"benchmarks/{s}.py" in words for s in others), words  # its own figures only
    threads = saved["threads"]
    assert f"at {threads} thread" in words or f"at {threads} torch thread" in words
    assert f"on {saved['device']}" in words
    return saved["tables"]


def test_train_words_its_own_throughput(capsys):
    argv = ["--train.batch-size", "2", "--model.context-length", "4", "--model.n-layer", "1",
            "--model.n-embd", "8", "--model.n-head", "2", "--train.steps", "1", "--train.bf16",
            "--threads", "1", "--quick"]  # fmt: skip
    bench, record, saved = _run("train", argv, capsys)
    (table,) = _check_blocks("train", bench, record, saved)
    rows = {row[0]: row for row in table["rows"]}
    assert list(rows) == ["fp32", "bf16 autocast"]
    ratio = table["columns"].index("ratio")
    assert rows["fp32"][ratio] == g(saved["fp32"]["ratio"], 2) == g(saved["ratio"], 2)
    assert rows["bf16 autocast"][ratio] == g(saved["bf16"]["ratio"], 2)
    m, k, n = saved["matmul_shape"]
    assert f"{m}x{k} @ {k}x{n} matmul" in table["notes"][0]


def test_imagine_words_its_own_medians_and_spread(capsys):
    argv = ["--history", "3", "--horizon", "2", "--num-samples", "4", "--model.context-length",
            "4", "--model.n-layer", "1", "--model.n-embd", "8", "--model.n-head", "2",
            "--repeats", "3", "--threads", "1", "--quick"]  # fmt: skip
    bench, record, saved = _run("imagine", argv, capsys)
    (table,) = _check_blocks("imagine", bench, record, saved)
    cache, recompute = table["rows"]
    assert cache[1] == f2(saved["cache_ms"]) and recompute[1] == f2(saved["recompute_ms"])
    runs = saved["cache_ms_runs"]
    assert len(runs) == 3 and cache[2] == f"{f2(min(runs))}–{f2(max(runs))}"
    assert table["notes"][0].startswith(f"- Speedup {f2(saved['speedup'])}x: ")
    assert saved["speedup"] == pytest.approx(saved["recompute_ms"] / saved["cache_ms"])


def test_collect_words_its_own_ratio(capsys):
    argv = ["--envs", "Pendulum-v1", "--num-trajectories", "2", "--horizon", "5",
            "--num-workers", "1", "--repeats", "2", "--threads", "1", "--quick"]  # fmt: skip
    bench, record, saved = _run("collect", argv, capsys)
    (table,) = _check_blocks("collect", bench, record, saved)
    (row,) = table["rows"]
    pendulum = saved["Pendulum-v1"]
    assert row[0] == "Pendulum-v1" and row[1] == "2"
    assert row[table["columns"].index("ratio")] == f2(pendulum["ratio"])
    assert len(pendulum["collect_runs"]) == len(pendulum["plain_runs"]) == 2
