from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import matplotlib.pyplot as plt
import numpy as np
import pytest

from tdm_mbrl import plots
from tdm_mbrl.envs import get_task

# Run in a fresh interpreter: in this one matplotlib is already imported and configured.
_IMPORT_CHECK = textwrap.dedent(
    """
    import sys
    from unittest import mock

    import matplotlib

    def backend():
        rc = matplotlib.rcParams
        if hasattr(rc, "_get_backend_or_none"):
            return rc._get_backend_or_none()
        return dict.__getitem__(rc, "backend")

    before = backend()
    with mock.patch.object(matplotlib, "use", side_effect=AssertionError("matplotlib.use called")):
        import tdm_mbrl.plots  # noqa: F401
    assert backend() == before, (before, backend())
    assert matplotlib.get_backend().lower() == sys.argv[1], matplotlib.get_backend()
    """
)


def test_import_leaves_the_matplotlib_backend_alone():
    # An explicit user choice other than Agg must survive the import.
    env = {**os.environ, "MPLBACKEND": "svg"}
    proc = subprocess.run(
        [sys.executable, "-c", _IMPORT_CHECK, "svg"], env=env, capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr


def test_plot_trajectory_writes_a_png_labelled_with_the_task_obs_names(tmp_path, monkeypatch):
    task = get_task("Pendulum-v1")
    rng = np.random.default_rng(0)
    true = rng.normal(size=(40, task.obs_dim))
    preds = {"a": true + 0.1, "b": true - 0.1}

    labels: list[list[str]] = []
    close = plt.close

    def record_labels_then_close(fig):
        labels.append([ax.get_ylabel() for ax in fig.axes])
        close(fig)

    monkeypatch.setattr(plots.plt, "close", record_labels_then_close)
    paths = [
        plots.plot_trajectory(true, preds, tmp_path / "traj.png", task.obs_names, dt=task.dt),
        plots.plot_trajectory(
            true, preds, tmp_path / "sub" / "diff.png", obs_names=task.obs_names, difference=True
        ),
        plots.plot_trajectory(true, true + 0.1, tmp_path / "default.png"),
    ]
    for path in paths:
        assert path.exists() and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert labels[0] == list(task.obs_names)
    assert labels[1] == [f"Δ {n}" for n in task.obs_names]
    assert labels[2] == ["x[0]", "x[1]", "x[2]"]  # no names: indices


def test_obs_names_of_the_wrong_length_are_refused(tmp_path):
    true = np.zeros((10, 3))
    with pytest.raises(ValueError, match="obs_names"):
        plots.plot_trajectory(true, true, tmp_path / "bad.png", obs_names=["a", "b"])
    assert not (tmp_path / "bad.png").exists()


def test_obs_names_table_is_gone():
    assert not hasattr(plots, "OBS_NAMES")  # names live on the Task: task.obs_names


def test_plot_progress_draws_the_task_signal_of_every_episode(tmp_path, monkeypatch):
    from tdm_mbrl.controllers import RandomPolicy, run_closed_loop

    task = get_task("Acrobot-v1")
    res = run_closed_loop(task.env_id, RandomPolicy(task, seed=0), "0-1", 6, progress=False)
    drawn: list = []
    close = plt.close

    def record_then_close(fig):
        ax = fig.axes[0]
        drawn.append((ax.get_ylabel(), [line.get_ydata() for line in ax.get_lines()]))
        close(fig)

    monkeypatch.setattr(plots.plt, "close", record_then_close)
    path = plots.plot_progress(task, {"random": res}, tmp_path / "p.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    ((ylabel, lines),) = drawn
    assert ylabel == "tip height" and len(lines) == 3  # two episodes and the goal line
    np.testing.assert_allclose(lines[0], task.tip_height(task_states(res.episode(0))).numpy())
    assert set(lines[2]) == {task.goal_height}
    # A result file's traces (JSON lists) draw the same lines as the episodes themselves.
    traces = json.loads(json.dumps([t.tolist() for t in res.progress()]))
    plots.plot_progress(task, {"random": traces}, tmp_path / "q.png")
    for a, b in zip(drawn[1][1], lines, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6)


def task_states(episode):
    import torch

    return torch.cat([episode["observation"][:1], episode["next", "observation"]])


def test_plot_plan_cost(tmp_path):
    sweeps = {"2x64": {1: 21.0, 10: 14.4, 50: 13.8}, "3x128": {1: 57.8, 50: 53.3}}
    path = plots.plot_plan_cost(sweeps, tmp_path / "cost.png", bounds={"2x64": 3.1})
    assert path.stat().st_size > 0
