from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from tdm_mbrl.records import atomic_write, json_safe, read_result, write_json


def test_write_json_is_strict_json_and_replaces_atomically(tmp_path):
    report = {"a": [1.0, float("nan")], "b": {"c": float("inf")}, "d": (2, "x")}
    assert json_safe(report) == {"a": [1.0, None], "b": {"c": None}, "d": [2, "x"]}
    path = tmp_path / "r.json"
    write_json(path, report)
    text = path.read_text()
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text) == json_safe(report)
    assert [p.name for p in tmp_path.iterdir()] == ["r.json"]  # no temporary file left


def test_read_result_needs_the_same_key_and_whole_json(tmp_path):
    path = tmp_path / "r.json"
    assert read_result(path, {"seed": 0}) is None  # not there
    write_json(path, {"key": {"seed": 0}, "mse": 1.0})
    assert read_result(path, {"seed": 0}) == {"key": {"seed": 0}, "mse": 1.0}
    assert read_result(path, {"seed": 1}) is None  # other settings
    path.write_text('{"key": ')
    assert read_result(path, {"seed": 0}) is None  # not JSON


def test_atomic_write_keeps_the_old_file_on_failure_and_removes_a_dead_writers(tmp_path):
    path = tmp_path / "r.json"
    write_json(path, {"a": 1})

    def fail(f):
        f.write(b"half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        atomic_write(path, fail)
    assert json.loads(path.read_text()) == {"a": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["r.json"]  # its temporary file is gone
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (tmp_path / f".r.json.{dead.pid}.0123abcd.tmp").write_bytes(b"half")  # a killed writer's
    (tmp_path / f".r.json.{os.getpid()}.0123abcd.tmp").write_bytes(b"")  # a live one's
    write_json(path, {"a": 2})
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        f".r.json.{os.getpid()}.0123abcd.tmp",
        "r.json",
    ]
    assert json.loads(path.read_text()) == {"a": 2}
