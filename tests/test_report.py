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


def test_every_result_json_is_rendered(report):
    pages = report.render_pages()
    text = "\n".join(pages[rel] for rel in report.DOCS.values())
    for rel in report.result_files():
        assert f"{report.RESULTS}/{rel}" in text or f"`{rel}`" in text, rel


def test_sections_measure_files_that_exist(report):
    for section in report.SECTIONS:
        for path in section.measures:
            assert (ROOT / path).exists(), f"{section.title}: {path}"


def test_staleness_rules(report):
    assert report.freshness(None, ("envs/",)) == (False, "no recorded code version")
    fresh, why = report.freshness("0123456789ab-dirty", ("envs/",))
    assert fresh is False and "-dirty" in why
    fresh, why = report.freshness("tdm-mbrl 0.1.0", ("envs/",))
    assert fresh is None and "names no commit" in why
    assert report.code_version({"provenance": {"code_version": "abc"}}) == "abc"
    assert report.code_version({"code_version": "def"}) == "def"
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True)
    if head.returncode != 0:
        pytest.skip("no git checkout")
    fresh, why = report.freshness(head.stdout.strip()[:12], ("envs/",))
    assert fresh is True, why


def test_claim_wording(report):
    assert "not distinguishable" in report.verdict(-0.2, 7.7)
    assert "excludes 0" in report.verdict(0.1, 2.0)
    assert "within 2 % of exact" in report.ratio_claim(0.99)
    assert "within 2 %" not in report.ratio_claim(0.97)
    # A single value inside an interval is not distinguishable from it.
    assert "inside" in report.in_interval(5139.0, 5254.0, 3129.0)
    assert report.in_interval(1.0, 5.0, None) == "no interval (one seed)"


def test_models_are_compared_by_interval_overlap(report):
    def model(mean, ci, seeds=3):
        return (
            {"seeds": seeds}
            | {k: mean for k in ("paper_median", "mse_1", "mse_10", "mse_30")}
            | {f"{k}_ci95": ci for k in ("paper_median", "mse_1", "mse_10", "mse_30")}
        )

    d = {"systems": {"Acrobot-v1": {"models": {
        "transformer": model(1.0, 0.1), "mlp_ensemble": model(0.5, 0.1),
        "transformer_ensemble": model(0.55, 0.1), "constant": model(9.0, 0.0),
    }}}}  # fmt: skip
    rows = report.against(d, "transformer")
    assert {r[1] for r in rows} == {"mlp_ensemble", "transformer_ensemble"}  # no floors
    assert all(r[-1] == "below, intervals apart" for r in rows)
    pair = report.against(d, "mlp_ensemble", ("transformer_ensemble",))
    assert len(pair) == 4 and all(r[-1] == "intervals overlap" for r in pair)
    text = "\n".join(report.against_lines(d))
    assert "`transformer_ensemble` against `mlp_ensemble`" in text


def test_closed_loop_pairs_a_serial_run_only_with_its_own_model(report):
    def run(num_envs, checkpoint, returns):
        c = {"mean": -1.0, "median": -1.0, "std": 0.0, "min": -2.0, "ms_per_step": 9.0,
             "ms_per_env_step": 1.0, "episodes_per_s": 4.0, "wall_s": 1.0, "returns": returns,
             "serial_seeds": [0, 1], "serial_episodes_per_s": 2.0, "speedup": 2.0,
             "serial_max_abs_diff": 0.0}  # fmt: skip
        settings = {"seeds": "0-1", "n_layer": 2, "n_embd": 64, "real_context": 8}
        return {"num_envs": num_envs, "checkpoint": checkpoint, "settings": settings,
                "controllers": {"mppi_learned": c}, "wall_s": 2.0}  # fmt: skip

    page = report.Page("docs/results.md", set())
    same = report.render_closed_loop(
        {"a.json": run(2, "m.pt", [-1.0, -3.0]), "b.json": run(1, "m.pt", [-1.5, -3.0])}, page
    )
    assert "the `--num-envs 1` run." in same[0] and any("| 0.5 |" in x for x in same)
    other = report.render_closed_loop(
        {"a.json": run(2, "m.pt", [-1.0, -3.0]), "b.json": run(1, "old.pt", [-9.0, -9.0])}, page
    )
    # Another model's one-env run is named, not differenced against this run's returns.
    assert "episodes of seeds [0, 1]" in other[0] and any("| 0 |" in x for x in other)
    assert any("planned with another model (`old.pt`" in x for x in other)


def test_unknown_family_is_shown_as_key_values(report):
    page = report.Page("docs/results.md", set())
    lines = report.render_generic(
        {"new/thing.json": {"benchmark": "nope", "a": 1.23456, "b": {"c": [1, 2]}}}, page
    )
    text = "\n".join(lines)
    assert "`a` | 1.23" in text and "`b.c` | 1, 2" in text and "not recorded" in text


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
    record = copy / "benchmarks" / "results" / "probe" / "record.json"
    record.parent.mkdir()
    record.write_text(json.dumps({"provenance": {"code_version": "abc", "measured": measured}}))
    listed = lambda: [  # noqa: E731
        x for x in _report(copy, "--stale").stdout.splitlines() if "probe/record.json" in x
    ]
    assert listed() == []  # every file it measured is as it was
    model = copy / "tdm_mbrl" / "world_model.py"
    model.write_text(model.read_text() + "# a comment\n")
    (line,) = listed()
    assert "changed since: `tdm_mbrl/world_model.py`" in line and "train.py" not in line


def test_ratio_claim_is_two_sided(report):
    assert "learned above exact" in report.ratio_claim(1.5, {"low": 5.0, "high": 9.0})
    assert "within 2 %" in report.ratio_claim(1.01, {"low": -1.0, "high": 2.0})
    assert "not evidence" in report.ratio_claim(1.01, {"low": -1.0, "high": 2.0})
    worse = report.ratio_claim(0.9, {"low": -3.0, "high": 1.0})
    assert "more than 2 % worse" in worse and "includes 0" in worse


def test_one_seed_is_judged_by_the_prediction_interval_of_one_seed(report):
    # A 3-seed mean 0.00412 ± 0.00377: one more seed at 0.00827 lies outside the interval of
    # the mean but inside the prediction interval for one seed (± 0.00377 * 2).
    assert report.in_interval(0.00827, 0.00412, 0.00377).startswith("above the interval")
    got = report.in_interval(0.00827, 0.00412, 0.00377, seeds=3)
    assert got == "inside the prediction interval for one seed: not distinguishable"
    assert report.in_interval(0.02, 0.00412, 0.00377, seeds=3).startswith("above")
