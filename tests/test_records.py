from __future__ import annotations

import json

from tdm_mbrl.records import json_safe, read_result, write_json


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
