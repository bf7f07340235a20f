"""``python -m tdm_mbrl``: every user error is one ``error: ...`` line on stderr and exit 2,
with no traceback, no JSON result and no file written or changed."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from tdm_mbrl.__main__ import main as cli
from tdm_mbrl.baselines import MLPDynamics
from tdm_mbrl.data import EpisodeStore
from tdm_mbrl.envs import collect, rollout
from tdm_mbrl.world_model import TransformerWorldModel, WorldModelConfig

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    """A complete Pendulum store, checkpoints, and the odd paths the cases point at."""
    root = tmp_path_factory.mktemp("cli")
    store = root / "store"
    collect("Pendulum-v1", 12, horizon=30, num_workers=1, progress=False, path=store)
    torch.manual_seed(0)
    cfg = WorldModelConfig(obs_dim=3, action_dim=1, context_length=8, n_layer=1, n_embd=16)
    TransformerWorldModel(cfg).save(root / "model.pt")
    MLPDynamics(3, 1, hidden=8, layers=1).save(root / "mlp.pt")
    (root / "text.pt").write_text("not a checkpoint\n")
    (root / "afile").write_text("x")
    (root / "empty").mkdir()
    (root / "other").mkdir()
    (root / "other" / "notes.txt").write_text("not a store")
    # A 2-dim store: the Pendulum checkpoint does not fit it.
    td = rollout("Pendulum-v1", "random", seeds="0-3", max_steps=10)
    td.set("observation", td.get("observation")[:, :2].contiguous())
    td.set(("next", "observation"), td.get(("next", "observation"))[:, :2].contiguous())
    EpisodeStore.create(root / "dims", 2, 1, {"num_trajectories": 4}, capacity=40).extend(td)
    # The store without a steps row: load_dataset names the truncated file.
    shutil.copytree(store, root / "corrupt")
    obs = root / "corrupt" / "steps" / "observation.npy"
    obs.write_bytes(obs.read_bytes()[: obs.stat().st_size // 2])
    # A store that claims more trajectories than it holds: an interrupted collect.
    shutil.copytree(store, root / "incomplete")
    meta = json.loads((root / "incomplete" / "meta.json").read_text())
    meta["identity"]["num_trajectories"] = 20
    (root / "incomplete" / "meta.json").write_text(json.dumps(meta))
    # A --out whose last.pt belongs to another model.
    (root / "stale").mkdir()
    big = WorldModelConfig(obs_dim=3, action_dim=1, context_length=8, n_layer=1, n_embd=32)
    TransformerWorldModel(big).save(root / "stale" / "last.pt", train_state={"step": 3})
    (root / "broken").mkdir()
    (root / "broken" / "last.pt").write_bytes(b"PK\x03\x04 truncated")
    return {p.stem: p for p in root.iterdir()} | {"root": root}


TINY = ["--steps", "1", "--n-layer", "1", "--n-embd", "16", "--context-length", "8"]
COLLECT = ["collect", "--num-trajectories", "3", "--horizon", "5", "--workers", "1"]

# (argv with {name} for a path of the fixture, {new} for a path that must stay absent,
#  a piece of the message)
CASES = {
    "collect unknown env": (
        ["collect", "--env", "Nope-v0", "--out", "{new}"],
        "unknown env id 'Nope-v0'",
    ),
    "collect zero trajectories": (
        [*COLLECT, "--num-trajectories", "0", "--out", "{new}"],
        "num_trajectories must be an integer >= 1, got 0",
    ),
    "collect negative trajectories": (
        [*COLLECT, "--num-trajectories", "-4", "--out", "{new}"],
        "num_trajectories must be an integer >= 1, got -4",
    ),
    "collect zero horizon": ([*COLLECT, "--horizon", "0", "--out", "{new}"], "horizon must be"),
    "collect negative horizon": (
        [*COLLECT, "--horizon", "-7", "--out", "{new}"],
        "horizon must be an integer >= 1, got -7",
    ),
    "collect absurd horizon": (
        [*COLLECT, "--horizon", "100000000000", "--out", "{new}"],
        "horizon 100000000000 is too long",
    ),
    "collect zero workers": ([*COLLECT, "--workers", "0", "--out", "{new}"], "num_workers must"),
    "collect zero chunk": ([*COLLECT, "--chunk-size", "0", "--out", "{new}"], "chunk_size must"),
    "collect negative seed": ([*COLLECT, "--seed", "-1", "--out", "{new}"], "seed must be"),
    "collect unknown policy": (
        [*COLLECT, "--policy", "greedy", "--out", "{new}"],
        "unknown policy 'greedy'",
    ),
    "collect into a folder that is not a store": (
        [*COLLECT, "--out", "{other}"],
        "is not a tdm_mbrl dataset",
    ),
    "collect into a file": ([*COLLECT, "--out", "{afile}"], "is not a tdm_mbrl dataset"),
    "collect under a file": ([*COLLECT, "--out", "{afile}/x"], "File exists|Not a directory"),
    "collect resumes with other arguments": (
        [*COLLECT, "--out", "{store}"],
        "different arguments .*num_trajectories: 12 on disk vs 3 requested",
    ),
    "collect resumes a corrupt store": (
        ["collect", "--num-trajectories", "12", "--horizon", "30", "--out", "{corrupt}"],
        "observation.npy cannot be read",
    ),
    "train missing data": (
        ["train", "--data", "{new}", "--out", "{new}", *TINY],
        "no episode store at .*the folder does not exist",
    ),
    "train data is a file": (
        ["train", "--data", "{afile}", "--out", "{new}", *TINY],
        "no episode store at",
    ),
    "train data is an empty folder": (
        ["train", "--data", "{empty}", "--out", "{new}", *TINY],
        "not an episode store: meta.json is missing",
    ),
    "train data is not a store": (
        ["train", "--data", "{other}", "--out", "{new}", *TINY],
        "not an episode store: meta.json is missing",
    ),
    "train corrupt store": (
        ["train", "--data", "{corrupt}", "--out", "{new}", *TINY],
        "observation.npy cannot be read",
    ),
    "train incomplete store": (
        ["train", "--data", "{incomplete}", "--out", "{new}", *TINY],
        "incomplete: 12 of 20 trajectories",
    ),
    "train zero steps": (
        ["train", "--data", "{store}", "--out", "{new}", *TINY, "--steps", "0"],
        "--steps must be >= 1, got 0",
    ),
    "train zero batch": (
        ["train", "--data", "{store}", "--out", "{new}", *TINY, "--batch-size", "0"],
        "--batch-size must be >= 1",
    ),
    "train zero val-every": (
        ["train", "--data", "{store}", "--out", "{new}", *TINY, "--val-every", "0"],
        "--val-every must be >= 1",
    ),
    "train zero context": (
        ["train", "--data", "{store}", "--out", "{new}", *TINY, "--context-length", "0"],
        "--context-length must be >= 1",
    ),
    "train negative kstep": (
        ["train", "--data", "{store}", "--out", "{new}", *TINY, "--kstep", "-2"],
        "--kstep must be >= 0",
    ),
    "train negative lr": (
        ["train", "--data", "{store}", "--out", "{new}", *TINY, "--lr", "-0.1"],
        "--lr must be a positive number",
    ),
    "train nan lr": (
        ["train", "--data", "{store}", "--out", "{new}", *TINY, "--lr", "nan"],
        "--lr must be a positive number",
    ),
    "train heads do not divide": (
        ["train", "--data", "{store}", "--out", "{new}", *TINY, "--n-head", "3"],
        "n_embd=16 is not divisible by n_head=3",
    ),
    "train unknown device": (
        ["train", "--data", "{store}", "--out", "{new}", *TINY, "--device", "gpu0"],
        "--device 'gpu0' is not a torch device",
    ),
    "train resumes another model": (
        ["train", "--data", "{store}", "--out", "{stale}", *TINY, "--resume"],
        "cannot --resume from .*another model \\(n_embd 32 there, 16 now\\)",
    ),
    "train resumes a broken last.pt": (
        ["train", "--data", "{store}", "--out", "{broken}", *TINY, "--resume"],
        "last.pt is not a readable checkpoint",
    ),
    "train out is a file": (
        ["train", "--data", "{store}", "--out", "{afile}", *TINY],
        "Not a directory|File exists",
    ),
    "evaluate missing checkpoint": (
        ["evaluate", "--checkpoint", "{new}", "--data", "{store}"],
        "no checkpoint at",
    ),
    "evaluate text checkpoint": (
        ["evaluate", "--checkpoint", "{text}", "--data", "{store}"],
        "text.pt is not a readable checkpoint",
    ),
    "evaluate folder checkpoint": (
        ["evaluate", "--checkpoint", "{empty}", "--data", "{store}"],
        "is a folder, not a checkpoint",
    ),
    "evaluate another kind": (
        ["evaluate", "--checkpoint", "{mlp}", "--data", "{store}"],
        "kind MLPDynamics, not TransformerWorldModel",
    ),
    "evaluate missing data": (
        ["evaluate", "--checkpoint", "{model}", "--data", "{new}"],
        "no episode store at",
    ),
    "evaluate corrupt data": (
        ["evaluate", "--checkpoint", "{model}", "--data", "{corrupt}"],
        "observation.npy cannot be read",
    ),
    "evaluate data of other dims": (
        ["evaluate", "--checkpoint", "{model}", "--data", "{dims}"],
        "models obs_dim=3, action_dim=1 but .* holds obs_dim=2",
    ),
    "evaluate unknown device": (
        ["evaluate", "--checkpoint", "{model}", "--data", "{store}", "--device", "tpu"],
        "--device 'tpu' is not a torch device",
    ),
}
if not torch.cuda.is_available():
    CASES["train on absent CUDA"] = (
        ["train", "--data", "{store}", "--out", "{new}", *TINY, "--device", "cuda"],
        "--device cuda: CUDA is not available",
    )


def _snapshot(root: Path) -> dict[str, bytes]:
    return {str(f.relative_to(root)): f.read_bytes() for f in root.rglob("*") if f.is_file()}


@pytest.mark.parametrize("case", list(CASES))
def test_user_error_is_one_line_and_exit_2(case, files, tmp_path, capsys):
    import re

    template, pattern = CASES[case]
    new = tmp_path / "new"
    argv = [a.format(new=new, **{k: str(v) for k, v in files.items()}) for a in template]
    before = _snapshot(files["root"])
    capsys.readouterr()
    code = cli(argv)
    out, err = capsys.readouterr()
    # tqdm may have drawn a bar on stderr before the error; the error is one line of its own.
    lines = [x for x in err.replace("\r", "\n").splitlines() if x.strip()]
    errors = [x for x in lines if x.startswith("error: ")]
    assert code == 2, f"exit {code}, stderr {err[-2000:]}"
    assert len(errors) == 1 and lines[-1] == errors[0], err[-2000:]
    assert "Traceback" not in err and re.search(pattern, errors[0]), errors[0]
    assert out == ""  # no JSON result
    assert not new.exists()  # nothing was created
    assert _snapshot(files["root"]) == before  # nor anything changed


@pytest.mark.parametrize(
    "argv",
    [
        ["collect", "--num-trajectories", "many", "--out", "x"],
        ["train", "--data", "d", "--out", "o", "--preset", "fast"],
        ["evaluate", "--data", "d"],  # --checkpoint is required
        ["fly"],
    ],
)
def test_usage_errors_exit_2_from_argparse(argv, capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli(argv)
    assert exit_info.value.code == 2
    assert "usage:" in capsys.readouterr().err


def test_user_error_from_the_real_command_line(tmp_path):
    """``python -m tdm_mbrl``, as a user runs it: one line, exit 2, and fast (the paths are
    checked before torch is imported)."""
    proc = subprocess.run(
        [sys.executable, "-m", "tdm_mbrl", "train", "--data", str(tmp_path / "nowhere")]
        + ["--out", str(tmp_path / "out")],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.splitlines() == [
        f"error: no episode store at {tmp_path / 'nowhere'}: the folder does not exist"
    ]
    assert not (tmp_path / "out").exists()
