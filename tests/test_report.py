"""benchmarks/report.py: the generated pages are up to date, and its rules hold."""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def report():
    import importlib.util

    spec = importlib.util.spec_from_file_location("report", ROOT / "benchmarks" / "report.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["report"] = module  # dataclasses resolve their module's annotations through it
    spec.loader.exec_module(module)
    return module


def test_pages_are_up_to_date(report):
    stale = report.out_of_date(report.render_pages())
    assert stale is None, f"{stale} is out of date: run python benchmarks/report.py"


def test_check_names_the_page_out_of_date(report, tmp_path, monkeypatch, capsys):
    pages = report.render_pages()
    for rel, text in pages.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    assert report.out_of_date(pages, tmp_path) is None
    (tmp_path / "docs" / "results.md").write_text(pages["docs/results.md"] + "edited\n")
    assert report.out_of_date(pages, tmp_path) == "docs/results.md"

    monkeypatch.setattr(report, "out_of_date", lambda pages: "docs/results.md")
    assert report.main(["--check"]) == 1
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1 and out[0].startswith("docs/results.md is out of date")


def test_every_result_json_is_a_valid_record_and_rendered(report):
    pages = report.render_pages()
    text = "\n".join(pages[rel] for rel in report.DOCS.values())
    for rel in report.result_files():
        assert report.problems(rel) == [], report.problems(rel)
        assert f"{report.RESULTS}/{rel}" in text or f"`{rel}`" in text, rel
    assert "## Not rendered" not in text


def test_a_record_is_rendered_from_its_blocks_alone(report, tmp_path, monkeypatch):
    rel = "probe/record.json"
    record = {
        "metric": 1.5,  # never read: the page shows the blocks
        "provenance": {"command": "python benchmarks/probe.py --x 1", "code_version": "abc"},
        "tables": [
            {"text": ["Worded by the run."], "columns": ["a", "b|c"], "rows": [["1", "2"]],
             "notes": ["- one", "- two"]},
            {"columns": ["seeds", "used for"], "rows": [["0-9", "evaluation"]],
             "topics": ["seeds"]},
        ],
    }  # fmt: skip
    monkeypatch.setattr(report, "load", lambda r: record)
    lines = report.block_lines(rel, record["tables"][0], "docs/results.md", set())
    assert lines[:2] == ["Worded by the run.", ""]
    assert (
        "| a | b\\|c |" in lines and "| 1 | 2 |" in lines and lines[-3:] == ["- one", "- two", ""]
    )
    assert [b.get("topics") for b in report.blocks(record, "seeds")] == [["seeds"]]
    assert "recorded command: `python benchmarks/probe.py --x 1`" in report.source_line(rel, record)
    unknown = {"provenance": {"command": None, "code_version": None}}
    assert "provenance unknown" in report.source_line(rel, unknown)


def test_an_invalid_record_fails_the_check_and_is_named(tmp_path):
    copy = _export(tmp_path / "export")
    bad = copy / "benchmarks" / "results" / "mbpo" / "broken.json"
    bad.write_text(json.dumps({"tables": [{"columns": ["a"], "rows": [["1", "2"]]}]}))
    out = _report(copy, "--check")
    assert out.returncode == 1
    assert "benchmarks/results/mbpo/broken.json: no provenance" in out.stdout
    assert "does not fit its 1 columns" in out.stdout


def test_check_runs_without_torch():
    code = (
        "import runpy, sys; sys.argv = ['report.py', '--check']\n"
        "try:\n    runpy.run_path('benchmarks/report.py', run_name='__main__')\n"
        "except SystemExit:\n    pass\n"
        "assert 'torch' not in sys.modules, 'report.py imported torch'\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


# What a source export (git archive, a release tarball) leaves out of a checkout.
_NOT_EXPORTED = {".git", ".venv", "outputs", "data", ".pytest_cache", ".ruff_cache"}


def _export(dest: Path) -> Path:
    """A copy of the project without git history (and without local build outputs)."""

    def ignore(folder: str, names: list[str]) -> set[str]:
        top = Path(folder) == ROOT
        return {n for n in names if (top and n in _NOT_EXPORTED) or n == "__pycache__"}

    shutil.copytree(ROOT, dest, ignore=ignore)
    return dest


def _report(cwd: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "benchmarks/report.py", *args],
        cwd=cwd, capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip


def test_the_pages_check_without_git_history_and_after_an_unrelated_change(tmp_path):
    copy = _export(tmp_path / "export")
    assert not (copy / ".git").exists()
    first = _report(copy, "--check")
    assert first.returncode == 0, first.stdout + first.stderr
    # A code change that touches no JSON and no page leaves the pages as they are.
    model = copy / "tdm_mbrl" / "world_model.py"
    model.write_text(model.read_text() + "# a comment\n")
    again = _report(copy, "--check")
    assert again.returncode == 0, again.stdout + again.stderr


def test_stale_lists_the_records_whose_measured_files_changed(tmp_path):
    copy = _export(tmp_path / "export")
    digest = lambda rel: hashlib.sha256((copy / rel).read_bytes()).hexdigest()[:16]  # noqa: E731
    measured = {rel: digest(rel) for rel in ("tdm_mbrl/world_model.py", "tdm_mbrl/train.py")}
    record = copy / "benchmarks" / "results" / "fast_decode" / "probe.json"  # a shown folder
    prov = {"command": None, "code_version": "abc", "measured": measured}
    record.write_text(json.dumps({"provenance": prov}))
    listed = lambda: [  # noqa: E731
        x for x in _report(copy, "--stale").stdout.splitlines() if "fast_decode/probe.json" in x
    ]
    assert listed() == []  # every file it measured is as it was
    model = copy / "tdm_mbrl" / "world_model.py"
    model.write_text(model.read_text() + "# a comment\n")
    (line,) = listed()
    assert "changed since: `tdm_mbrl/world_model.py`" in line and "train.py" not in line
