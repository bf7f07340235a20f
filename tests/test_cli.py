"""``python -m tdm_mbrl``: every user error is one ``error: ...`` line on stderr and exit 2,
with no traceback, no JSON result and no file written or changed."""

from __future__ import annotations

import dataclasses
import json
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from tdm_mbrl.__main__ import PRESETS, Collect, Evaluate, StoreFacts, Train, parse
from tdm_mbrl.__main__ import main as cli
from tdm_mbrl.baselines import MLPDynamics
from tdm_mbrl.data import EpisodeStore
from tdm_mbrl.envs import collect, rollout
from tdm_mbrl.train import TrainConfig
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
    (root / "results.json").write_text('{"models": {}}\n')  # what evaluate --out writes
    torch.save({"model": MLPDynamics(3, 1, hidden=8, layers=1)}, root / "pickled.pt")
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


TINY = ["--train.steps", "1", "--model.n-layer", "1", "--model.n-embd", "16"]
TINY += ["--model.context-length", "8"]
COLLECT = ["collect", "--num-trajectories", "3", "--horizon", "5", "--workers", "1"]


def train_argv(data: str, out: str, *flags: str) -> list[str]:
    return ["train", "--data", data, "--out", out, *TINY, *flags]


def evaluate_argv(checkpoint: str, data: str, *flags: str) -> list[str]:
    return ["evaluate", "--checkpoint", checkpoint, "--data", data, *flags]


def collect_argv(out: str, *flags: str) -> list[str]:
    return [*COLLECT, *flags, "--out", out]


# (argv with {name} for a path of the fixture, {new} for a path that must stay absent,
#  a piece of the message)
# fmt: off
CASES = {
    "collect unknown env": (["collect", "--env", "Nope-v0", "--out", "{new}"], "unknown env id 'Nope-v0'"),
    "collect zero trajectories": (collect_argv("{new}", "--num-trajectories", "0"), "num_trajectories must be an integer >= 1, got 0"),
    "collect negative trajectories": (collect_argv("{new}", "--num-trajectories", "-4"), "num_trajectories must be an integer >= 1, got -4"),
    "collect zero horizon": (collect_argv("{new}", "--horizon", "0"), "horizon must be"),
    "collect negative horizon": (collect_argv("{new}", "--horizon", "-7"), "horizon must be an integer >= 1, got -7"),
    "collect absurd horizon": (collect_argv("{new}", "--horizon", "100000000000"), "horizon 100000000000 is too long"),
    "collect zero workers": (collect_argv("{new}", "--workers", "0"), "num_workers must"),
    "collect zero chunk": (collect_argv("{new}", "--chunk-size", "0"), "chunk_size must"),
    "collect negative seed": (collect_argv("{new}", "--seed", "-1"), "seed must be"),
    "collect unknown policy": (collect_argv("{new}", "--policy", "greedy"), "unknown policy 'greedy'"),
    "collect into a folder that is not a store": (collect_argv("{other}"), "is not a tdm_mbrl dataset"),
    "collect into a file": (collect_argv("{afile}"), "is not a tdm_mbrl dataset"),
    "collect under a file": (collect_argv("{afile}/x"), "File exists|Not a directory"),
    "collect resumes with other arguments": (collect_argv("{store}"), "different arguments .*num_trajectories: 12 on disk vs 3 requested"),
    "collect fewer trajectories into a store": (collect_argv("{store}", "--num-trajectories", "5", "--horizon", "30"), "already holds a collection of 12 trajectories: collect can only grow it"),
    "collect resumes a corrupt store": (["collect", "--num-trajectories", "12", "--horizon", "30", "--out", "{corrupt}"], "observation.npy cannot be read"),
    "train missing data": (train_argv("{new}", "{new}"), "no episode store at .*the folder does not exist"),
    "train data is a file": (train_argv("{afile}", "{new}"), "no episode store at"),
    "train data is an empty folder": (train_argv("{empty}", "{new}"), "not an episode store: meta.json is missing"),
    "train data is not a store": (train_argv("{other}", "{new}"), "not an episode store: meta.json is missing"),
    "train corrupt store": (train_argv("{corrupt}", "{new}"), "observation.npy cannot be read"),
    "train incomplete store": (train_argv("{incomplete}", "{new}"), "incomplete: 12 of 20 trajectories"),
    "train zero steps": (train_argv("{store}", "{new}", "--train.steps", "0"), "--train.steps must be >= 1, got 0"),
    "train zero batch": (train_argv("{store}", "{new}", "--train.batch-size", "0"), "--train.batch-size must be >= 1"),
    "train zero val-every": (train_argv("{store}", "{new}", "--train.val-every", "0"), "--train.val-every must be >= 1"),
    "train zero context": (train_argv("{store}", "{new}", "--model.context-length", "0"), "--model.context-length must be >= 1"),
    "train zero heads": (train_argv("{store}", "{new}", "--model.n-head", "0"), "--model.n-head must be >= 1, got 0"),
    "train negative kstep": (train_argv("{store}", "{new}", "--train.kstep", "-2"), "--train.kstep must be >= 0"),
    "train negative lr": (train_argv("{store}", "{new}", "--train.lr", "-0.1"), "--train.lr must be a positive number"),
    "train nan lr": (train_argv("{store}", "{new}", "--train.lr", "nan"), "--train.lr must be a positive number"),
    "train floor above the lr": (train_argv("{store}", "{new}", "--train.lr", "1e-6"), "min_lr=1e-05 is above lr=1e-06"),
    "train heads do not divide": (train_argv("{store}", "{new}", "--model.n-head", "3"), "n_embd=16 is not divisible by n_head=3"),
    "train unknown device": (train_argv("{store}", "{new}", "--train.device", "gpu0"), "--train.device 'gpu0' is not a torch device"),
    "train resumes another model": (train_argv("{store}", "{stale}", "--train.resume"), "cannot resume from .*another model \\(n_embd 32 there, 16 now\\)"),
    "train resumes a broken last.pt": (train_argv("{store}", "{broken}", "--train.resume"), "last.pt is not a readable checkpoint"),
    "train zero threads": (train_argv("{store}", "{new}", "--threads", "0"), "--threads must be >= 1, got 0"),
    "collect negative threads": (collect_argv("{new}", "--threads", "-1"), "--threads must be >= 1, got -1"),
    "train out is a file": (train_argv("{store}", "{afile}"), "Not a directory|File exists"),
    "evaluate missing checkpoint": (evaluate_argv("{new}", "{store}"), "no checkpoint at"),
    "evaluate text checkpoint": (evaluate_argv("{text}", "{store}"), "text.pt is not a readable checkpoint"),
    "evaluate a JSON file as checkpoint": (evaluate_argv("{results}", "{store}"), "results.json is not a readable checkpoint: it is a JSON file .*not a torch file"),
    "evaluate a pickled object": (evaluate_argv("{pickled}", "{store}"), "pickled.pt is not a readable checkpoint .*holds pickled Python objects"),
    "evaluate folder checkpoint": (evaluate_argv("{empty}", "{store}"), "is a folder, not a checkpoint"),
    "evaluate another kind": (evaluate_argv("{mlp}", "{store}"), "kind MLPDynamics, not TransformerWorldModel"),
    "evaluate missing data": (evaluate_argv("{model}", "{new}"), "no episode store at"),
    "evaluate corrupt data": (evaluate_argv("{model}", "{corrupt}"), "observation.npy cannot be read"),
    "evaluate data of other dims": (evaluate_argv("{model}", "{dims}"), "models obs_dim=3, action_dim=1 but .* holds obs_dim=2"),
    "evaluate unknown device": (evaluate_argv("{model}", "{store}", "--device", "tpu"), "--device 'tpu' is not a torch device"),
}
# fmt: on
if not torch.cuda.is_available():
    CASES["train on absent CUDA"] = (
        train_argv("{store}", "{new}", "--train.device", "cuda"),
        "--train.device cuda: CUDA is not available",
    )


def _snapshot(root: Path) -> dict[str, bytes]:
    return {str(f.relative_to(root)): f.read_bytes() for f in root.rglob("*") if f.is_file()}


@pytest.mark.parametrize("case", list(CASES))
def test_user_error_is_one_line_and_exit_2(case, files, tmp_path, capsys):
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
    assert "weights_only" not in err  # never torch's advice to load unsafely
    assert out == ""  # no JSON result
    assert not new.exists()  # nothing was created
    assert _snapshot(files["root"]) == before  # nor anything changed


def _text(out: str) -> str:
    """tyro's help or error text as one line: its boxes' borders dropped, whitespace joined."""
    return " ".join(out.translate({ord(c): " " for c in "│╭╮╰╯─"}).split())


@pytest.mark.parametrize(
    "argv, message",
    [
        (["collect", "--num-trajectories", "many", "--out", "x"], "--num-trajectories"),
        (
            ["train", "--data", "d", "--out", "o", "--preset", "fast"],
            "'fast' for argument '--preset'",
        ),
        (["train", "--data", "d", "--out", "o", "--n-layer", "2"], "--model.n-layer"),  # nested
        (["evaluate", "--data", "d"], "--checkpoint PATH"),  # --checkpoint is required
        (["fly"], "Available subcommands: collect, train, evaluate"),
    ],
    ids=["not a number", "unknown preset", "flat flag", "missing flag", "unknown command"],
)
def test_usage_errors_exit_2_from_the_parser(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli(argv)
    assert exit_info.value.code == 2
    captured = capsys.readouterr()
    assert message in _text(captured.err) and captured.out == ""


def test_user_error_from_the_real_command_line(tmp_path):
    """``python -m tdm_mbrl``, as a user runs it: one line, exit 2, nothing written."""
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


# --- train --preset: the preset is the base, and only the flags given override it -------------

# Each preset the CLI offers, as the library writes it (the classmethods), for (obs_dim,
# action_dim, episode_steps): what the command's defaults must equal.
LIBRARY_PRESETS = {
    "default": lambda o, a, steps: (WorldModelConfig(o, a), TrainConfig()),
    "paper": lambda o, a, steps: (
        WorldModelConfig.paper(o, a, episode_steps=steps),
        TrainConfig.paper(),
    ),
}
HEADS = {"reward": True, "termination": True}  # an env without a known reward learns both

# argv pieces, and the model and training fields they set
FLAGS = {
    "no flags": ([], {}, {}),
    "model and training flags": (
        ["--model.layout", "step", "--model.pos", "rope", "--model.context-length", "7"]
        + ["--model.n-embd", "32", "--model.reward", "--train.lr", "0.01", "--train.steps", "5"]
        + ["--train.kstep", "2", "--train.seed", "3"],
        {"layout": "step", "pos": "rope", "context_length": 7, "n_embd": 32, "reward": True},
        {"lr": 0.01, "steps": 5, "kstep": 2, "seed": 3},
    ),
    "heads off": (
        ["--model.no-reward", "--model.no-termination", "--train.bf16"],
        {"reward": False, "termination": False},
        {"bf16": True},
    ),
}


def _train_args(*argv: str, store: StoreFacts | None = None) -> Train:
    store = store or StoreFacts(3, 1, episode_steps=30)
    args = parse(["train", "--data", "d", "--out", "o", *argv], store=store)
    assert isinstance(args, Train)
    return args


def test_the_tests_cover_every_preset_the_cli_offers(files, capsys):
    with pytest.raises(SystemExit):
        cli(["train", "--help"])
    text = _text(capsys.readouterr().out)
    offered = re.search(r"--preset \{([^}]*)\}", text).group(1).split(",")
    assert offered == list(PRESETS) and set(LIBRARY_PRESETS) == set(PRESETS)

    def default(flag: str, text: str) -> str:
        return re.search(rf"{re.escape(flag)} INT .*?\(default: ([^)]*)\)", text).group(1)

    # --help shows the library's defaults, and the preset's for a store given
    assert (default("--model.context-length", text), default("--train.steps", text)) == (
        "48",
        "3000",
    )
    with pytest.raises(SystemExit):
        cli(["train", "--data", str(files["store"]), "--preset", "paper", "--help"])
    text = _text(capsys.readouterr().out)
    assert (default("--model.context-length", text), default("--train.steps", text)) == (
        "30",  # the store's episodes: the paper's model sees whole trajectories
        "600",
    )


@pytest.mark.parametrize("known_reward", [True, False], ids=["known reward", "learned reward"])
@pytest.mark.parametrize("flags", list(FLAGS))
@pytest.mark.parametrize("preset", [None, *PRESETS], ids=lambda p: f"preset {p}")
def test_train_configs_are_the_preset_plus_the_given_flags(preset, flags, known_reward):
    argv, model_flags, train_flags = FLAGS[flags]
    store = StoreFacts(3, 1, episode_steps=30, known_reward=known_reward)
    args = _train_args(*(["--preset", preset] if preset else []), *argv, store=store)
    lib_model, lib_train = LIBRARY_PRESETS[preset or "default"](3, 1, 30)
    heads = {} if known_reward else HEADS
    assert args.model == dataclasses.replace(lib_model, **(heads | model_flags))
    # A preset that holds its lr (paper: min_lr=None) holds the given --train.lr.
    assert args.train == dataclasses.replace(lib_train, **train_flags)
    if "lr" in train_flags:
        assert args.train.lr == train_flags["lr"] and args.train.floor_lr <= args.train.lr


def test_paper_preset_is_the_papers_model_and_training():
    args = _train_args("--preset", "paper", store=StoreFacts(3, 1, episode_steps=200))
    model, train = args.model, args.train
    assert (model.layout, model.pos, model.context_length) == ("interleaved", "learned", 200)
    assert (model.n_layer, model.n_head, model.n_embd, model.dropout) == (3, 4, 128, 0.1)
    assert (model.reward, model.termination) == (False, False)
    assert (train.steps, train.batch_size, train.lr, train.warmup_steps) == (600, 64, 0.1, 10_000)


def test_the_datas_facts_and_the_outs_folders_are_no_flags(capsys):
    for flag in ("--model.obs-dim", "--train.checkpoint-dir", "--train.log-dir"):
        with pytest.raises(SystemExit):
            _train_args(flag, "4")
        assert "Unrecognized options" in _text(capsys.readouterr().err)


@pytest.mark.parametrize("preset", [None, *PRESETS], ids=lambda p: f"preset {p}")
def test_heads_stay_on_for_an_env_without_a_known_reward(preset):
    store = StoreFacts(4, 1, episode_steps=5, known_reward=False)
    args = _train_args(*(["--preset", preset] if preset else []), store=store)
    assert (args.model.reward, args.model.termination) == (True, True)
    # only a flag typed turns one off
    args = _train_args(
        *(["--preset", preset] if preset else []), "--model.no-termination", store=store
    )
    assert (args.model.reward, args.model.termination) == (True, False)


@pytest.fixture(scope="module")
def pendulum_v5(tmp_path_factory) -> Path:
    """An InvertedPendulum-v5 store: a GymTask, whose reward and termination are unknown."""
    path = tmp_path_factory.mktemp("cli_v5") / "store"
    collect("InvertedPendulum-v5", 3, horizon=5, num_workers=1, progress=False, path=path)
    return path


@pytest.fixture
def built(monkeypatch) -> list:
    """What the real ``train`` command hands to training, with the training itself skipped."""
    import tdm_mbrl.cache

    seen = []

    def fake_train_or_load(model, data, cfg, cache_dir, **kwargs):
        seen.append((model.config, cfg))
        path = Path(cache_dir) / "TransformerWorldModel-fake.pt"
        model.save(path)
        return model, {"path": str(path), "reused": False, "history": {}}

    monkeypatch.setattr(tdm_mbrl.cache, "train_or_load", fake_train_or_load)
    return seen


@pytest.mark.parametrize(
    "env, argv, expected",
    [
        (
            "Pendulum-v1",
            ["--preset", "paper"],
            dict(
                layout="interleaved",
                pos="learned",
                context_length=30,
                reward=False,
                termination=False,
            ),
        ),
        (
            "Pendulum-v1",
            ["--preset", "paper", "--model.context-length", "8", "--model.reward"],
            dict(
                layout="interleaved",
                pos="learned",
                context_length=8,
                reward=True,
                termination=False,
            ),
        ),
        (
            "InvertedPendulum-v5",
            ["--preset", "paper"],
            dict(
                layout="interleaved", pos="learned", context_length=5, reward=True, termination=True
            ),
        ),
        (
            "InvertedPendulum-v5",
            [],
            dict(layout="step", pos="rope", context_length=48, reward=True, termination=True),
        ),
    ],
    ids=["paper", "paper with flags", "paper, learned reward", "no preset, learned reward"],
)
def test_train_command_builds_the_preset(
    env, argv, expected, files, pendulum_v5, built, tmp_path, capsys
):
    data = files["store"] if env == "Pendulum-v1" else pendulum_v5
    out = tmp_path / "out"
    code = cli(["train", "--data", str(data), "--out", str(out), *argv])
    assert code == 0
    # The heads a run learns are said, with the flags that turn them off.
    heads = [h for h in ("reward", "termination") if expected[h]]
    said = f"the model also learns {' and '.join(heads)} (learned heads); "
    assert (said in capsys.readouterr().err) == bool(heads)
    ((model, train),) = built
    assert {k: getattr(model, k) for k in expected} == expected
    assert (model.obs_dim, model.action_dim) == (3 if env == "Pendulum-v1" else 4, 1)
    assert train.steps == (600 if "paper" in argv else TrainConfig().steps)
    assert train.checkpoint_dir == train.log_dir == str(out)


def test_train_paper_preset_end_to_end(files, tmp_path, capsys):
    """One real (tiny) run: the checkpoint holds the paper's model."""
    out = tmp_path / "out"
    argv = ["--preset", "paper", "--train.steps", "1", "--train.batch-size", "4"]
    argv += ["--model.n-layer", "1", "--model.n-embd", "16"]
    assert cli(["train", "--data", str(files["store"]), "--out", str(out), *argv]) == 0
    result = json.loads(capsys.readouterr().out)
    cfg = TransformerWorldModel.load(result["checkpoint"]).config
    assert (cfg.layout, cfg.pos, cfg.context_length, cfg.n_layer) == (
        "interleaved",
        "learned",
        30,
        1,
    )


# --- what a new user met -----------------------------------------------------------------------
COMMANDS = {"collect": Collect, "train": Train, "evaluate": Evaluate}


@pytest.mark.parametrize("command", list(COMMANDS))
def test_help_shows_every_default(command, capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli([command, "--help"])
    assert exit_info.value.code == 0
    # Each option's entry: its first line starts with the flag, its help follows; a rule or a
    # group's title ends it.
    entries: list[str] = []
    for line in map(_text, capsys.readouterr().out.splitlines()):
        if not line.strip("- ") or line.endswith("options"):
            entries.append("")
        elif line.startswith("-"):
            entries.append(line)
        elif entries:
            entries[-1] += " " + line
    entries = [e for e in entries if e.startswith("--")]
    assert len(entries) >= len(dataclasses.fields(COMMANDS[command]))
    for entry in entries:
        assert "(default: " in entry or "(required)" in entry, f"{command}: {entry!r}"


def test_help_says_what_the_large_defaults_cost(capsys):
    from tdm_mbrl.__main__ import _size

    # what collect prints before it starts, for the sizes its help quotes
    assert _size(2000 * 200, 3, 1) == "400k steps, ~24 MB"  # Pendulum-v1
    assert _size(2000 * 999, 2, 1) == "2.0M steps, ~102 MB"  # MountainCarContinuous-v0
    for command, cost in (
        ("collect", "2M steps (~102 MB) on MountainCarContinuous-v0"),
        ("train", "for 3000 steps of 64 windows (~11 min on a 2-core CPU)"),
    ):
        with pytest.raises(SystemExit):
            cli([command, "--help"])
        text = _text(capsys.readouterr().out)
        assert cost in text, text
        if command == "train":
            assert "model.pt is the trained model to use" in text


def test_a_mistyped_flag_gets_the_commands_own_flags(capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli(["collect", "--nmu-trajectories", "5", "--out", "x"])
    err = _text(capsys.readouterr().err)
    assert exit_info.value.code == 2
    assert "Unrecognized options: --nmu-trajectories" in err
    assert "Perhaps you meant: --num-trajectories INT" in err


def test_train_leaves_one_model_to_use_and_says_which(files, tmp_path, capsys):
    out = tmp_path / "out"
    argv = train_argv(str(files["store"]), str(out), "--train.batch-size", "4")
    assert cli(argv) == 0
    captured = capsys.readouterr()
    result = json.loads(captured.out.splitlines()[-1])
    assert result["checkpoint"] == str(out / "model.pt")
    assert (out / "model.pt").read_bytes() == Path(result["cache"]).read_bytes()
    assert f"model: {out / 'model.pt'}" in captured.err
    assert TransformerWorldModel.load(out / "model.pt").num_params() > 0
    assert cli(argv) == 0  # the cached run: model.pt again
    assert json.loads(capsys.readouterr().out.splitlines()[-1])["reused"]
    assert sorted(p.name for p in out.glob("*.pt")) == sorted(
        ["best.pt", "last.pt", "model.pt", Path(result["cache"]).name]
    )


def test_evaluate_prints_a_table_with_the_number_of_test_episodes_and_writes_json(
    files, tmp_path, capsys
):
    report, checkpoint = tmp_path / "eval" / "report.json", tmp_path / "model.pt"
    # A context that holds the 30-step test episode: the rollouts stay on the KV cache (fast).
    cfg = WorldModelConfig(obs_dim=3, action_dim=1, context_length=32, n_layer=1, n_embd=16)
    TransformerWorldModel(cfg).save(checkpoint)
    argv = ["evaluate", "--checkpoint", str(checkpoint), "--data", str(files["store"])]
    assert cli([*argv, "--out", str(report)]) == 0
    captured = capsys.readouterr()
    printed = json.loads(captured.out.splitlines()[-1])
    written = json.loads(report.read_text())
    assert printed["test_episodes"] == 1 and written["test_episodes"] == 1
    assert set(written["models"]) == {"transformer", "constant", "zero_delta"}
    assert written["provenance"]["config"]["evaluate"]["checkpoint"] == str(checkpoint)
    err = captured.err.replace("\r", "\n")
    assert "1 test episode\n" in err
    assert "warning: only 1 test episode: the paper's median and p90" in err
    header = next(line for line in err.splitlines() if line.startswith("model "))
    assert "paper median" in header and "valid horizon" in header
    # Under the table, a legend: what each column means and which way is better.
    lines = err.splitlines()
    legend = {x.split(": ", 1)[0]: x for x in lines[lines.index(header) + 4 :] if ": " in x}
    for column, better in (
        ("paper median", "lower"),
        ("frac < 5", "higher"),
        ("mse_1, mse_10, mse_30", "lower"),
        ("valid horizon", "higher"),
    ):
        assert legend[column].endswith(f"; {better} is better"), legend
    assert "a constant predictor scores about 5" in legend["paper median"]
    assert set(printed) == {
        "checkpoint",
        "data",
        "split_seed",
        "test_episodes",
        "test_steps",
        "models",
    }


def test_collect_extends_a_store_and_an_interrupted_extension_resumes(
    tmp_path, monkeypatch, capsys
):
    out = tmp_path / "store"
    base = ["collect", "--horizon", "5", "--workers", "1", "--chunk-size", "1", "--out", str(out)]
    assert cli([*base, "--num-trajectories", "2"]) == 0
    commit, calls = EpisodeStore.commit, []

    def dies_on_the_second_commit(self):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt  # killed once one new trajectory is on disk
        commit(self)

    monkeypatch.setattr(EpisodeStore, "commit", dies_on_the_second_commit)
    with pytest.raises(KeyboardInterrupt):
        cli([*base, "--num-trajectories", "5"])
    monkeypatch.setattr(EpisodeStore, "commit", commit)
    assert EpisodeStore.open(out).num_episodes == 3
    capsys.readouterr()
    assert cli([*base, "--num-trajectories", "5"]) == 0
    assert json.loads(capsys.readouterr().out.splitlines()[-1])["added"] == 2
    fresh = collect("Pendulum-v1", 5, horizon=5, num_workers=1, progress=False).steps
    grown = EpisodeStore.open(out).steps
    for key in fresh.keys(include_nested=True, leaves_only=True):
        assert torch.equal(grown[key], fresh[key]), key


def _stderr_lines(err: str) -> list[str]:
    """stderr as its lines, tqdm's redrawn bars split off."""
    return [x for x in err.replace("\r", "\n").splitlines() if x.strip()]


def test_train_refuses_to_restart_over_a_run_without_resume(files, tmp_path, capsys):
    """The same --out again without --train.resume restarted from step 0 over last.pt, silently."""
    out, last = tmp_path / "out", tmp_path / "out" / "last.pt"
    argv = train_argv(str(files["store"]), str(out), "--train.batch-size", "4")
    assert cli([*argv, "--train.steps", "2"]) == 0
    before = last.read_bytes()
    capsys.readouterr()
    assert cli([*argv, "--train.steps", "4"]) == 2  # a run the cache does not hold: it would train
    assert _stderr_lines(capsys.readouterr().err) == [
        f"error: {last} holds a training run at step 2: pass --train.resume to continue it, "
        "or another --out to start over"
    ]
    assert last.read_bytes() == before
    assert cli([*argv, "--train.steps", "4", "--train.resume"]) == 0
    assert TransformerWorldModel.load(last).checkpoint_extra["step"] == 4


def test_resume_without_a_checkpoint_says_it_starts_from_step_0(files, tmp_path, capsys):
    out = tmp_path / "out"
    argv = ["train", "--data", str(files["store"]), "--out", str(out), *TINY, "--train.resume"]
    assert cli([*argv, "--train.batch-size", "4"]) == 0
    assert f"no checkpoint at {out / 'last.pt'}: starting from step 0" in _stderr_lines(
        capsys.readouterr().err
    )


def test_ctrl_c_in_train_ends_with_one_line_and_the_command_that_continues(
    files, tmp_path, monkeypatch, capsys
):
    """Ctrl-C printed a 26-line traceback; now one line that says where training stopped and
    the command that continues it, and exit code 130. Rerunning without --train.resume refuses."""
    import tdm_mbrl.train

    out, last = tmp_path / "out", tmp_path / "out" / "last.pt"
    argv = ["train", "--data", str(files["store"]), "--out", str(out), *TINY]
    argv += ["--train.steps", "5", "--train.val-every", "2", "--train.batch-size", "4"]
    lr_at = tdm_mbrl.train.lr_at

    def ctrl_c_at_step_3(step, cfg):
        if step == 3:
            raise KeyboardInterrupt
        return lr_at(step, cfg)

    monkeypatch.setattr(tdm_mbrl.train, "lr_at", ctrl_c_at_step_3)
    capsys.readouterr()
    assert cli(argv) == 130
    printed, err = capsys.readouterr()
    again = shlex.join(["python", "-m", "tdm_mbrl", *argv, "--train.resume"])
    assert _stderr_lines(err)[-1] == (
        f"training interrupted at step 3 of 5; to continue from step 2 ({last}): {again}"
    )
    assert "Traceback" not in err and printed == ""
    monkeypatch.setattr(tdm_mbrl.train, "lr_at", lr_at)

    # The same command again, without --train.resume, would restart from step 0 over last.pt.
    before = last.read_bytes()
    assert cli(argv) == 2
    assert _stderr_lines(capsys.readouterr().err) == [
        f"error: {last} holds a training run at step 2: pass --train.resume to continue it, "
        "or another --out to start over"
    ]
    assert last.read_bytes() == before

    # The command it printed continues the run to the end.
    assert cli(shlex.split(again)[3:]) == 0
    assert json.loads(capsys.readouterr().out.splitlines()[-1])["reused"] is False
    assert TransformerWorldModel.load(last).checkpoint_extra["step"] == 5


def test_ctrl_c_before_the_first_checkpoint_says_so(files, tmp_path, monkeypatch, capsys):
    import tdm_mbrl.train

    def ctrl_c(step, cfg):
        raise KeyboardInterrupt

    monkeypatch.setattr(tdm_mbrl.train, "lr_at", ctrl_c)
    argv = ["train", "--data", str(files["store"]), "--out", str(tmp_path / "out"), *TINY]
    assert cli(argv) == 130
    assert _stderr_lines(capsys.readouterr().err)[-1] == (
        "training interrupted at step 0 of 1, before its first checkpoint (--train.val-every); to "
        f"start it again: {shlex.join(['python', '-m', 'tdm_mbrl', *argv, '--train.resume'])}"
    )


@pytest.mark.parametrize("command", ["collect", "train", "evaluate"])
def test_threads_sets_torchs_threads_on_every_command(command, monkeypatch):
    """--threads N is torch.set_num_threads(N) before the command runs; without it torch keeps
    its own default."""
    import tdm_mbrl.__main__

    seen: list[int] = []
    ran: list[list[int]] = []
    monkeypatch.setattr(torch, "set_num_threads", seen.append)
    monkeypatch.setattr(tdm_mbrl.__main__, f"_{command}", lambda args: ran.append(list(seen)))
    argv = {
        "collect": ["collect", "--out", "o"],
        "train": ["train", "--data", "d", "--out", "o"],
        "evaluate": ["evaluate", "--checkpoint", "c", "--data", "d"],
    }[command]
    assert cli([*argv, "--threads", "3"]) == 0
    assert cli(argv) == 0
    assert ran == [[3], [3]] and seen == [3]  # set before the command; not set without it
