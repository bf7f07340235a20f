"""``python -m tdm_mbrl collect|train|evaluate``: data, training and open-loop evaluation.

Each command prints its result as one line of JSON on stdout, for scripts, and what a person
reads (sizes, the checkpoint to use, the table of metrics) on stderr. Every user error (an
unknown env id, a missing or corrupt dataset, a bad checkpoint) ends the command with one
line on stderr and exit code 2, never a traceback. Ctrl-C in ``train`` ends it with one line
saying where it stopped and the command that continues it (``--train.resume``), and exit
code 130.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shlex
import shutil
import sys
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal, get_args

import torch
import tyro

from tdm_mbrl import cache, distributed
from tdm_mbrl.args import DATA_FIELDS, cli, registry
from tdm_mbrl.baselines import ConstantModel, ZeroDeltaModel
from tdm_mbrl.data import EpisodeStore, load_dataset
from tdm_mbrl.dynamics import load_checkpoint
from tdm_mbrl.envs.real import DATA_SEED_STRIDE, collect
from tdm_mbrl.envs.tasks import KNOWN_ENV_IDS, get_task
from tdm_mbrl.evaluate import evaluate_models, format_legend, format_results, head_errors
from tdm_mbrl.provenance import provenance
from tdm_mbrl.records import remove_orphans, write_json
from tdm_mbrl.train import TrainConfig, TrainingInterrupted
from tdm_mbrl.world_model import TransformerWorldModel, WorldModelConfig

PROG = "python -m tdm_mbrl"

#: The trained model ``train`` leaves in ``--out``: the file to use.
MODEL_FILE = "model.pt"

Preset = Literal["default", "paper"]
#: ``train --preset``'s choices (:func:`train_defaults`): ``default`` is the dataclasses'
#: defaults, ``paper`` their classmethods ``WorldModelConfig.paper`` and ``TrainConfig.paper``.
PRESETS: tuple[str, ...] = get_args(Preset)


@dataclass(kw_only=True)
class _Command:
    threads: int | None = None
    """torch threads of this process (None: torch's own, one per core); give 1 to each process when several share the machine"""


@dataclass(kw_only=True)
class Collect(_Command):
    """Collect trajectories from a Gymnasium env into an episode store.

    Re-running with the same arguments resumes an interrupted collection; with a larger
    number of trajectories (the rest the same) it extends the store, trajectory i keeping its
    reset seed. With the env's own horizon the default is large: 400k steps (~24 MB) on
    Pendulum-v1, 2M steps (~102 MB) on MountainCarContinuous-v0; collect says the size before
    it starts. For a first try: --num-trajectories 200.
    """

    out: Path
    """dataset folder (resumable, extendable)"""
    env: str = "Pendulum-v1"
    """any Gymnasium id with a Box action space (built-in tasks: Pendulum-v1, Acrobot-v1, HalfCheetah-v5; others get learned reward and termination)"""
    env_kwargs: str | None = None
    """gym.make keyword arguments as JSON, e.g. '{"g": 9.81}'"""
    num_trajectories: int = 2000
    """trajectories in the store; more than it holds extends it"""
    horizon: int | None = None
    """steps per trajectory at most (None: the env's time limit, e.g. 200 for Pendulum-v1, 999 for MountainCarContinuous-v0, 1000 for HalfCheetah-v5)"""
    policy: str = "random"
    """random (uniform) or ou (correlated noise)"""
    seed: int = 0
    """data seed: trajectory i resets with seed 10^9 + 10^6 seed + i"""
    workers: int = 2
    """processes, this one included"""
    chunk_size: int = 1000
    """trajectories per commit to disk: an interruption loses at most this many"""


@dataclass(kw_only=True)
class Train(_Command):
    """Train a TransformerWorldModel on the training split of a collected store.

    The preset is the base and the flags given override it; the model's dimensions are the
    store's, and an env without a known reward learns reward and termination heads. The
    default run is large: a 3-layer, 128-wide model with a context of 48 steps for 3000 steps
    of 64 windows (~11 min on a 2-core CPU); for a first try: --train.steps 300 (and, for a
    smaller model, --model.n-layer 1 --model.n-embd 64 --model.context-length 16). With a
    store (and a preset) given, --help shows the defaults for that store.
    """

    data: Path
    """dataset folder from `collect`"""
    out: Path
    """checkpoint folder. model.pt is the trained model to use (evaluate --checkpoint OUT/model.pt, TransformerWorldModel.load); TransformerWorldModel-<hash>.pt is the same model's train-or-load cache entry (a rerun of the same settings loads it); last.pt and best.pt are training checkpoints, for --train.resume"""
    preset: Preset = "default"
    """the settings the flags change. default: the library's defaults; paper: TransDynaMo's model (interleaved tokens, env-timestep embedding, whole trajectories) and training (AdamW lr 0.1 under a linear warmup, 600 steps of 64)"""
    split_seed: int = 0
    """seed of the train/val/test split"""
    model: WorldModelConfig = field(default_factory=lambda: WorldModelConfig(1, 1))
    """the transformer world model (its dimensions: the store's)"""
    train: TrainConfig = field(default_factory=TrainConfig)
    """its training (checkpoints and logs go to --out)"""


@dataclass(kw_only=True)
class Evaluate(_Command):
    """Open-loop metrics of a checkpoint and the controls on the test split of a store.

    The split is the one its training used; the controls are a constant and a zero-change
    model. A table on stderr, the JSON on stdout and in --out.
    """

    checkpoint: Path
    """the OUT/model.pt of `train`"""
    data: Path
    """dataset folder from `collect`"""
    split_seed: int = 0
    """used if the checkpoint has none"""
    device: str = "cpu"
    """torch device"""
    out: Path | None = None
    """also write the JSON to this file"""


@dataclass(frozen=True)
class StoreFacts:
    """What ``train``'s defaults take from its store: the dimensions, the longest episode (the
    paper preset's context) and whether the env's reward is known (else the heads are on).
    The defaults stand in where no store is given (``train --help``)."""

    obs_dim: int = 1
    action_dim: int = 1
    episode_steps: int = 200
    known_reward: bool = True


def train_defaults(preset: str, store: StoreFacts) -> Train:
    """``train``'s settings before its flags: the library's ``preset`` for ``store``, with the
    reward and termination heads on where its env has no known reward.

    Example:
        >>> args = train_defaults("paper", StoreFacts(3, 1, episode_steps=200, known_reward=False))
        >>> args.model.context_length, args.model.reward, args.train.lr
        (200, True, 0.1)
    """
    dims = {"obs_dim": store.obs_dim, "action_dim": store.action_dim}
    heads = {} if store.known_reward else {"reward": True, "termination": True}
    if preset == "paper":
        model = WorldModelConfig.paper(**dims, episode_steps=store.episode_steps, **heads)
        train = TrainConfig.paper()
    else:
        model, train = WorldModelConfig(**dims, **heads), TrainConfig()
    return Train(data=tyro.MISSING, out=tyro.MISSING, preset=preset, model=model, train=train)


class _BadFlag(Exception):
    """A library config refused the flags given: :func:`main` prints it as one line, exit 2
    (not a ValueError, which tyro would show as a parse error of its own)."""


def _checked(
    cls: type, group: str, at_least: dict[str, int], positive: tuple[str, ...] = ()
) -> Callable[..., Any]:
    """``cls(**fields)`` from the parsed flags ``--group.*``: each field of ``at_least`` at
    least its value and each of ``positive`` a positive number, or a :class:`_BadFlag` naming
    the flag, as is a refusal of ``cls`` itself."""

    def build(**fields: Any) -> Any:
        for name, value in fields.items():
            flag = f"--{group}.{name.replace('_', '-')}"
            if name in at_least and value is not None and value < at_least[name]:
                raise _BadFlag(f"{flag} must be >= {at_least[name]}, got {value}")
            if name in positive and not (math.isfinite(value) and value > 0):
                raise _BadFlag(f"{flag} must be a positive number, got {value}")
        try:
            return cls(**fields)
        except ValueError as err:
            raise _BadFlag(str(err)) from None

    return build


#: The CLI's tyro rules: the data's dimensions and ``--out``'s folders are no flags, and the
#: library configs refuse bad flags in one line.
_RULES = registry(
    DATA_FIELDS | {TrainConfig: ("checkpoint_dir", "log_dir")},
    build={
        WorldModelConfig: _checked(
            WorldModelConfig, "model", dict(context_length=1, n_layer=1, n_head=1, n_embd=1)
        ),
        TrainConfig: _checked(
            TrainConfig, "train", dict(steps=1, batch_size=1, val_every=1, kstep=0), ("lr",)
        ),
    },
)


def parse(argv: Sequence[str], store: StoreFacts | None = None) -> Collect | Train | Evaluate:
    """The command ``argv`` asks for. ``train``'s defaults are :func:`train_defaults` of its
    ``--preset`` and ``store`` (default: the facts of the store at ``--data``)."""
    argv = list(argv)
    preset = "default"
    if argv[:1] == ["train"]:
        pre = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
        pre.add_argument("--data", type=Path)
        pre.add_argument("--preset")
        known, _ = pre.parse_known_args(argv[1:])
        preset = known.preset if known.preset in PRESETS else preset  # tyro names a bad one
        store = _store_facts(known.data) if store is None else store
    default = train_defaults(preset, store or StoreFacts())
    commands = (
        Annotated[Collect, tyro.conf.subcommand("collect")]
        | Annotated[Train, tyro.conf.subcommand("train", default=default)]
        | Annotated[Evaluate, tyro.conf.subcommand("evaluate")]
    )
    return cli(commands, args=argv, prog=PROG, description=__doc__, registry=_RULES)


def _read_store(path: Path) -> EpisodeStore:
    """The episode store at ``path``; a damaged one is a one-line ValueError.

    ``EpisodeStore.open`` names the damage it checks for itself; a KeyError, TypeError or
    AttributeError from a kind of damage it does not check for is still reported as the
    damaged store it is, not as a traceback.
    """
    try:
        return load_dataset(path)
    except (KeyError, TypeError, AttributeError) as err:
        raise ValueError(
            f"episode store at {path} is corrupt: {type(err).__name__}: {err}"
        ) from None


def _store_facts(path: Path | None) -> StoreFacts | None:
    """The facts of the store at ``path``; None without a folder there (``train`` says so)."""
    if path is None or not path.is_dir():
        return None
    store = _read_store(path)
    identity = store.meta["identity"]
    env_id = identity.get("env_id")
    # An env without a built-in task (an id registered in another process included) or whose
    # kwargs change a built-in task's observation has no known reward.
    known = env_id in KNOWN_ENV_IDS and get_task(env_id, identity.get("env_kwargs")).known_reward
    steps = int(store.lengths.max())
    return StoreFacts(store.obs_dim, store.action_dim, steps, known)


def _say(*lines: str) -> None:
    """What a person reads: to stderr, so that stdout stays the one JSON line."""
    for line in lines:
        print(line, file=sys.stderr)


def _size(steps: int, obs_dim: int, action_dim: int) -> str:
    """``steps`` of a store in words, e.g. ``2.0M steps, ~102 MB``."""
    # float32 x_t, x_{t+1}, u_t and r_t, three bool flags, three int64 ids per step
    nbytes = steps * (8 * obs_dim + 4 * action_dim + 4 + 3 + 24)
    if steps >= 1e6:
        count = f"{steps / 1e6:.1f}M"
    elif steps >= 1e4:
        count = f"{steps / 1e3:.0f}k"
    else:
        count = str(steps)
    size = f"{nbytes / 1e6:.0f} MB" if nbytes >= 1e6 else f"{nbytes / 1e3:.0f} kB"
    return f"{count} steps, ~{size}"


def _env_kwargs(text: str | None) -> dict:
    """``--env-kwargs`` as a dict: a JSON object, or a one-line ValueError."""
    if text is None:
        return {}
    try:
        value = json.loads(text)
    except json.JSONDecodeError as err:
        raise ValueError(f"--env-kwargs is not JSON ({err}): {text!r}") from None
    if not isinstance(value, dict):
        raise ValueError(f"--env-kwargs must be a JSON object, got {text!r}")
    return value


def _grow_store(args: Collect, task: Any, horizon: int) -> int | None:
    """Let ``collect`` extend the store at ``--out`` when it was collected with the same
    arguments but fewer trajectories: raise its target count first (the new trajectories
    continue the reset-seed sequence; a kill after this resumes with the new count). Returns
    the episodes already stored (0 for a new or empty folder), or None where ``collect`` will
    refuse the folder (not a store, or one of another env, horizon, policy or seed), which it
    does naming why. A damaged store is named here, before anything is written."""
    out = args.out
    if not out.exists() or (out.is_dir() and not any(out.iterdir())):
        return 0
    if not (out / "meta.json").is_file():
        return None
    store = EpisodeStore.open(out)
    old = store.meta.get("identity", {})
    same = {
        "env_id": task.env_id,
        "env_kwargs": dict(task.env_kwargs),
        "horizon": horizon,
        "policy": args.policy,
        "seed": args.seed,
    }
    have = old.get("num_trajectories")
    if any(old.get(k) != v for k, v in same.items()) or not isinstance(have, int):
        return None
    if args.num_trajectories < have and args.num_trajectories >= 1:
        raise ValueError(
            f"{args.out} already holds a collection of {have} trajectories: collect can only "
            f"grow it (--num-trajectories >= {have}); use another --out for a smaller dataset"
        )
    # Only a request collect() will take grows the store: it refuses the rest unchanged.
    if have < args.num_trajectories <= DATA_SEED_STRIDE and min(args.workers, args.chunk_size) >= 1:
        EpisodeStore.open(args.out, writable=True).grow_collection(args.num_trajectories)
        _say(f"extending {args.out} from {have} to {args.num_trajectories} trajectories")
    return store.num_episodes


def _collect(args: Collect) -> None:
    task = get_task(args.env, _env_kwargs(args.env_kwargs))
    horizon = task.horizon if args.horizon is None else args.horizon
    before = _grow_store(args, task, horizon)
    valid = (
        isinstance(horizon, int)
        and min(horizon, args.num_trajectories, args.workers, args.chunk_size) >= 1
        and args.seed >= 0
        and args.policy in ("random", "ou")
    )
    # The size of what is to come, unless collect is about to refuse the request.
    if before is not None and valid and args.num_trajectories > before:
        new = args.num_trajectories - before
        more = f" more ({before} stored)" if before else ""
        _say(
            f"collect: {new} trajectories{more} x up to {horizon} steps = "
            f"{_size(new * horizon, task.obs_dim, task.action_dim)} into {args.out} "
            "(--num-trajectories, --horizon)"
        )
    # Resuming a damaged store fails inside collect(), with the store's own one-line error,
    # before anything is written.
    store = collect(
        task,
        args.num_trajectories,
        horizon=args.horizon,
        policy=args.policy,
        seed=args.seed,
        path=args.out,
        num_workers=args.workers,
        chunk_size=args.chunk_size,
    )
    added = store.num_episodes - (before or 0)
    result = {"path": str(args.out), "episodes": store.num_episodes, "steps": store.num_steps}
    print(json.dumps(result | {"added": added}), flush=True)
    _say(f"{store}: {added} trajectories added")


def _check_device(device: str | None, flag: str) -> None:
    if device is None:
        return
    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError):
        raise ValueError(f"{flag} {device!r} is not a torch device (e.g. cpu, cuda:0)") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"{flag} {device}: CUDA is not available on this machine")


def _check_store_folder(path: Path) -> None:
    if not path.is_dir():
        raise ValueError(f"no episode store at {path}: the folder does not exist")


def _check_resumable(last: Path, model: TransformerWorldModel) -> None:
    """Refuse to resume from a ``last.pt`` of another model (a traceback deep in training
    otherwise), before anything is trained or written."""
    ckpt = load_checkpoint(last)
    kind, config = type(model).__name__, model.config_dict()
    if ckpt["kind"] != kind or ckpt["config"] != config:
        theirs = ckpt["config"] if isinstance(ckpt["config"], dict) else {}
        diffs = [
            f"{k} {theirs.get(k)!r} there, {v!r} now"
            for k, v in config.items()
            if theirs.get(k) != v
        ]
        detail = f"kind {ckpt['kind']!r}" if ckpt["kind"] != kind else "; ".join(diffs)
        raise ValueError(
            f"cannot resume from {last} (--train.resume): it was written by another model "
            f"({detail}); use another --out or drop --train.resume"
        )
    if "train_state" not in ckpt:
        raise ValueError(f"cannot resume from {last} (--train.resume): it holds no training state")


def _refuse_restart(last: Path) -> None:
    """Refuse to train from step 0 into an ``--out`` whose ``last.pt`` holds a run: that would
    write over its checkpoints."""
    try:
        step = load_checkpoint(last).get("train_state", {}).get("step")
    except ValueError:
        step = None
    held = f"a training run at step {step}" if isinstance(step, int) else "a training checkpoint"
    raise ValueError(
        f"{last} holds {held}: pass --train.resume to continue it, or another --out to start over"
    )


class _Interrupted(Exception):
    """Ctrl-C in ``train``: :func:`main` prints where to continue (on the main rank, whose
    KeyboardInterrupt this holds; None on the others) and exits 130, the shell's code for an
    interrupt, with no traceback."""


def _interrupted(args: Train, argv: list[str], err: KeyboardInterrupt) -> str:
    """The one line ``train`` ends with on Ctrl-C: where it stopped, and the command that was
    run, with ``--train.resume``: the one that continues it."""
    resume = [] if "--train.resume" in argv else ["--train.resume"]
    again = shlex.join(["python", "-m", "tdm_mbrl", *argv, *resume])
    last = args.out / "last.pt"
    if not isinstance(err, TrainingInterrupted):  # before the first step, or after the last
        return f"training interrupted; to continue: {again}"
    if err.checkpoint_step is None:
        return (
            f"training interrupted at step {err.step} of {err.steps}, before its first "
            f"checkpoint (--train.val-every); to start it again: {again}"
        )
    return (
        f"training interrupted at step {err.step} of {err.steps}; to continue from step "
        f"{err.checkpoint_step} ({last}): {again}"
    )


def _publish(cached: Path, out: Path) -> Path:
    """``out/model.pt``: the model ``train`` ended with, as a hard link to its cache entry
    (a copy where the file system has none), replaced atomically."""
    target = out / MODEL_FILE
    remove_orphans(out, f".{MODEL_FILE}.")
    tmp = out / f".{MODEL_FILE}.{os.getpid()}.tmp"
    tmp.unlink(missing_ok=True)
    try:
        os.link(cached, tmp)
    except OSError:
        shutil.copyfile(cached, tmp)
    os.replace(tmp, target)
    return target


def _train(args: Train) -> None:
    _check_store_folder(args.data)
    _check_device(args.train.device, "--train.device")
    # Before any work, so that under torchrun every rank has joined the group (a no-op for one
    # process); only the argument checks come first, and they fail alike on every rank.
    distributed.init_from_env()
    try:
        try:
            result = _train_model(args)
        except KeyboardInterrupt as err:
            raise _Interrupted(err if distributed.is_main() else None) from None
        if distributed.is_main():  # one line of JSON, not one per rank
            print(json.dumps(result), flush=True)
            _say(
                f"model: {result['checkpoint']}  (the one to use: evaluate --checkpoint "
                f"{result['checkpoint']}, or TransformerWorldModel.load)",
                f"  {Path(result['cache']).name} is the same model, the train-or-load cache "
                "entry; last.pt and best.pt are training checkpoints (--train.resume)",
            )
    finally:
        distributed.cleanup()


def _train_model(args: Train) -> dict:
    store = _read_store(args.data)
    split, val, _ = store.split(seed=args.split_seed)
    cfg = dataclasses.replace(args.train, checkpoint_dir=str(args.out), log_dir=str(args.out))
    torch.manual_seed(cfg.seed)
    model = TransformerWorldModel(args.model)
    last = args.out / "last.pt"
    if cfg.resume and last.exists():
        _check_resumable(last, model)
    env_id = store.meta["identity"].get("env_id")
    heads = [h for h in ("reward", "termination") if getattr(args.model, h)]
    if heads and distributed.is_main():  # on by default for an env without a known reward
        _say(f"the model also learns {' and '.join(heads)} (learned heads); "
             f"{' '.join(f'--model.no-{h}' for h in heads)} to train without")  # fmt: skip
    entry = {"val_data": val, "split_seed": args.split_seed, "env_id": env_id}
    # Only a run that trains (not one the cache holds) writes last.pt: over a run it would
    # restart from step 0 without --train.resume, and with it may have nothing to resume.
    if cache.cached_path(model, split, cfg, args.out, **entry) is None:
        if last.exists() and not cfg.resume:
            _refuse_restart(last)
        if cfg.resume and not last.exists() and distributed.is_main():
            _say(f"no checkpoint at {last}: starting from step 0")
    model, info = cache.train_or_load(model, split, cfg, args.out, **entry)
    history = info["history"] or {}
    checkpoint = info["path"]
    if distributed.is_main():
        checkpoint = str(_publish(Path(info["path"]), args.out))
    return {
        "checkpoint": checkpoint,
        "cache": info["path"],
        "reused": info["reused"],
        "best_val": history.get("best_val"),
        "seconds": history.get("seconds"),
    }


def _evaluate(args: Evaluate) -> None:
    if not args.checkpoint.exists():
        raise FileNotFoundError(f"no checkpoint at {args.checkpoint}")
    _check_store_folder(args.data)
    _check_device(args.device, "--device")
    if args.out is not None and args.out.is_dir():
        raise ValueError(f"--out {args.out} is a folder; give the JSON file to write")
    model = TransformerWorldModel.load(args.checkpoint, map_location=args.device).eval()
    key = model.checkpoint_extra.get("cache_key", {})
    split_seed = key.get("extra", {}).get("split_seed", args.split_seed)
    store = _read_store(args.data)
    if (store.obs_dim, store.action_dim) != (model.obs_dim, model.action_dim):
        raise ValueError(
            f"{args.checkpoint} models obs_dim={model.obs_dim}, action_dim={model.action_dim} "
            f"but {args.data} holds obs_dim={store.obs_dim}, action_dim={store.action_dim}"
        )
    train, _, test = store.split(seed=split_seed)
    models = {
        "transformer": model,
        "constant": ConstantModel.fit(train).to(args.device),
        "zero_delta": ZeroDeltaModel(model.obs_dim, model.action_dim).to(args.device),
    }
    episodes = test.episodes().to(args.device)
    with torch.no_grad():
        results = evaluate_models(models, episodes, progress=True)
        out = {
            "checkpoint": str(args.checkpoint),
            "data": str(args.data),
            "split_seed": split_seed,
            "test_episodes": test.num_episodes,
            "test_steps": test.num_steps,
            "models": results,
        }
        if model.heads is not None:
            out["heads"] = head_errors(model, test.steps.to(args.device))
    print(json.dumps(out), flush=True)
    if args.out is not None:
        # A result file carries what produced it (a quick machine fingerprint: ~1 s, not 15).
        config = {"evaluate": {k: str(v) for k, v in dataclasses.asdict(args).items()}}
        config["model"] = model.config_dict()
        out["provenance"] = provenance(config, device=args.device, quick=True)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        write_json(args.out, out)
    table = format_results(results, test.num_episodes, out.get("heads"))
    where = f"; written to {args.out}" if args.out is not None else " (--out FILE writes it)"
    _say(
        f"{args.checkpoint} on the test split of {args.data} (split seed {split_seed}), "
        f"open loop; JSON on stdout{where}",
        table,
        format_legend(results),
    )


def _show_warning(message: Warning | str, *args: Any, **kwargs: Any) -> None:
    text = " ".join(str(message).split())
    print(f"warning: {text.removeprefix('train_world_model: ')}", file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command ``argv`` (default ``sys.argv[1:]``); returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args = parse(argv)
        if args.threads is not None:
            if args.threads < 1:
                raise ValueError(f"--threads must be >= 1, got {args.threads}")
            torch.set_num_threads(args.threads)
        run = {Collect: _collect, Train: _train, Evaluate: _evaluate}[type(args)]
        with warnings.catch_warnings():
            # The library's warnings (a clipped window, an unfitted normalizer) as one line
            # each, like the errors, without the source line Python adds.
            warnings.showwarning = _show_warning
            run(args)
    except _Interrupted as stop:
        if stop.args[0] is not None:
            print(_interrupted(args, argv, stop.args[0]), file=sys.stderr)
        return 130
    except (ValueError, OSError, FloatingPointError, _BadFlag) as err:
        # User errors (bad values, missing or corrupt files, unwritable paths, a diverged
        # run): one line, no traceback. Some messages quote a library's multi-line text.
        message = " ".join(line.strip() for line in str(err).splitlines() if line.strip())
        print(f"error: {message or type(err).__name__}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
