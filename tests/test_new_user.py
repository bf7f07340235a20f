"""What a new user met (the project's issue), for the points whose home is no other test file:
the one mask key, the evaluation's honesty on small data and its legend, stdout kept for results."""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from tdm_mbrl.data import MASK_KEY
from tdm_mbrl.envs import rollout
from tdm_mbrl.evaluate import format_legend, format_results, head_errors
from tdm_mbrl.loss import WorldModelLoss
from tdm_mbrl.world_model import TransformerWorldModel, WorldModelConfig

ROOT = Path(__file__).resolve().parents[1]


def test_the_mask_key_is_written_out_once():
    """``("collector", "mask")`` as a value in code (docstrings may name it) only where
    :data:`tdm_mbrl.data.MASK_KEY` defines it."""
    found = []
    for folder in ("tdm_mbrl", "envs", "controllers"):
        for path in sorted((ROOT / folder).glob("*.py")):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.Tuple) and [
                    getattr(e, "value", None) for e in node.elts
                ] == ["collector", "mask"]:
                    found.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    assert len(found) == 1 and found[0].startswith("tdm_mbrl/data.py:"), found
    model = TransformerWorldModel(WorldModelConfig(3, 1, context_length=4, n_layer=1, n_embd=16))
    assert model.in_keys[-1] == MASK_KEY and WorldModelLoss(model).tensor_keys.mask == MASK_KEY


def test_termination_recall_without_a_terminal_step_is_none():
    torch.manual_seed(0)
    cfg = WorldModelConfig(3, 1, context_length=4, n_layer=1, n_embd=16, termination=True)
    steps = rollout("Pendulum-v1", "random", seeds="0", max_steps=10)  # never terminates
    assert not bool(steps["next", "terminated"].any())
    errors = head_errors(TransformerWorldModel(cfg).eval(), steps)
    assert errors["termination_recall"] is None  # not 1.0: there was nothing to recall
    assert "recall - (no terminal step" in format_results({}, 40, errors)


def test_the_table_counts_the_test_episodes_and_warns_when_they_are_few():
    metrics = {"transformer": {"paper_median": 1.0, "paper_p90": 1.0, "mse_1": 0.01}}
    few, enough = format_results(metrics, 1), format_results(metrics, 40)
    assert few.startswith("1 test episode\nwarning: only 1 test episode")
    assert enough.splitlines()[0] == "40 test episodes" and "warning" not in enough
    assert enough.splitlines()[1].split() == ["model", "paper", "median", "paper", "p90", "mse_1"]


def test_the_legend_says_which_way_is_better_and_why_two_metrics_can_disagree():
    constant = {"paper_median": 5.2, "paper_frac_below_5": 0.45, "mse_1": 1.5, "valid_horizon": 1}
    model = {"paper_median": 9.0, "paper_frac_below_5": 0.2, "mse_1": 0.01, "valid_horizon": 12}
    legend = format_legend({"transformer": model, "constant": constant}).splitlines()
    assert [line.split(": ", 1)[0] for line in legend[:4]] == [
        "paper median",
        "frac < 5",
        "mse_1",
        "valid horizon",
    ]
    assert [line.rsplit("; ", 1)[1] for line in legend[:4]] == [
        "lower is better",
        "higher is better",
        "lower is better",
        "higher is better",
    ]
    assert legend[4] == (
        "transformer beats constant on mse_1 but not on the paper median: the paper median is "
        "dominated by long-horizon drift (errors compound over the whole open-loop episode), "
        "mse_1 by one-step accuracy"
    )
    # Where both metrics rank the model the same way, there is nothing to explain.
    agree = format_legend({"transformer": {**model, "paper_median": 1.0}, "constant": constant})
    assert len(agree.splitlines()) == 4


# A LazyTensorStorage's first write logs "Initialized LazyTensorStorage ..." at INFO.
_STORAGE = """
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage
LazyTensorStorage(4).set(0, TensorDict({"x": torch.zeros(2)}, []))
print('{"result": 1}')
"""


@pytest.mark.parametrize(
    "imports",
    [
        "import tdm_mbrl",
        # A second interpreter of a few seconds: under -m slow.
        pytest.param("import torchrl\nimport tdm_mbrl", marks=pytest.mark.slow),
    ],
    ids=["tdm_mbrl first", "torchrl first"],
)
def test_torchrl_logs_go_to_stderr_and_stdout_keeps_the_result(imports):
    """TorchRL's INFO lines went to stdout, before a script's JSON line."""
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("TORCHRL_CONSOLE_STREAM", "RL_LOGGING_LEVEL")
    }
    proc = subprocess.run(
        [sys.executable, "-c", imports + _STORAGE],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout == '{"result": 1}\n'
    assert "Initialized LazyTensorStorage" in proc.stderr  # the log is still there, on stderr
