"""What a new user met (the project's issue), for the points whose home is no other test file:
the one mask key, the evaluation's honesty on small data, stdout kept for results."""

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
from tdm_mbrl.evaluate import format_results, head_errors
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
    ["import tdm_mbrl", "import torchrl\nimport tdm_mbrl"],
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
