"""``python -m tdm_mbrl collect|train|evaluate``: data, training and open-loop evaluation.

Each command prints its result as one line of JSON on stdout, for scripts, and what a person
reads (sizes, the checkpoint to use, the table of metrics) on stderr. Every user error (an
unknown env id, a missing or corrupt dataset, a bad checkpoint) ends the command with one
line on stderr and exit code 2, never a traceback. Ctrl-C in ``train`` ends it with one line
saying where it stopped and the command that continues it (``--resume``), and exit code 130.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import shlex
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from tdm_mbrl.train import TrainConfig
    from tdm_mbrl.world_model import WorldModelConfig


def _read_store(path: Path) -> Any:
    """The episode store at ``path``; a damaged one is a one-line ValueError.

    ``EpisodeStore.open`` names the damage it checks for itself; a KeyError, TypeError or
    AttributeError from a kind of damage it does not check for is still reported as the
    damaged store it is, not as a traceback.
    """
    from tdm_mbrl.data import load_dataset

    try:
        return load_dataset(path)
    except (KeyError, TypeError, AttributeError) as err:
        raise ValueError(
            f"episode store at {path} is corrupt: {type(err).__name__}: {err}"
        ) from None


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


def _grow_store(args: argparse.Namespace, task: Any, horizon: int) -> int | None:
    """Let ``collect`` extend the store at ``--out`` when it was collected with the same
    arguments but fewer trajectories: raise its target count first (the new trajectories
    continue the reset-seed sequence; a kill after this resumes with the new count). Returns
    the episodes already stored (0 for a new or empty folder), or None where ``collect`` will
    refuse the folder (not a store, or one of another env, horizon, policy or seed), which it
    does naming why. A damaged store is named here, before anything is written."""
    from tdm_mbrl.data import EpisodeStore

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
    from tdm_mbrl.envs.real import DATA_SEED_STRIDE

    # Only a request collect() will take grows the store: it refuses the rest unchanged.
    if have < args.num_trajectories <= DATA_SEED_STRIDE and min(args.workers, args.chunk_size) >= 1:
        EpisodeStore.open(args.out, writable=True).grow_collection(args.num_trajectories)
        _say(f"extending {args.out} from {have} to {args.num_trajectories} trajectories")
    return store.num_episodes


def _collect(args: argparse.Namespace) -> None:
    from tdm_mbrl.envs.real import collect
    from tdm_mbrl.envs.tasks import get_task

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
    print(
        json.dumps(
            {
                "path": str(args.out),
                "episodes": store.num_episodes,
                "steps": store.num_steps,
                "added": added,
            }
        ),
        flush=True,
    )
    _say(f"{store}: {added} trajectories added")


def _at_least(args: argparse.Namespace, low: int, *names: str) -> None:
    """Raise a one-line ValueError naming the flag when an integer option is below ``low``."""
    for name in names:
        value = getattr(args, name)
        if value is not None and value < low:
            raise ValueError(f"--{name.replace('_', '-')} must be >= {low}, got {value}")


def _check_device(device: str | None) -> None:
    if device is None:
        return
    import torch

    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError):
        raise ValueError(f"--device {device!r} is not a torch device (e.g. cpu, cuda:0)") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"--device {device}: CUDA is not available on this machine")


def _check_store_folder(path: Path) -> None:
    # Before the slow imports, so that a mistyped path fails at once.
    if not path.is_dir():
        raise ValueError(f"no episode store at {path}: the folder does not exist")


def _check_resumable(last: Path, model: Any) -> None:
    """Refuse to resume from a ``last.pt`` of another model (a traceback deep in training
    otherwise), before anything is trained or written."""
    from tdm_mbrl.dynamics import load_checkpoint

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
            f"cannot --resume from {last}: it was written by another model ({detail}); "
            "use another --out or drop --resume"
        )
    if "train_state" not in ckpt:
        raise ValueError(f"cannot --resume from {last}: it holds no training state")


def _train(args: argparse.Namespace) -> None:
    _at_least(args, 1, "steps", "batch_size", "val_every", "context_length")
    _at_least(args, 1, "n_layer", "n_head", "n_embd")
    _at_least(args, 0, "kstep")
    if args.lr is not None and not (math.isfinite(args.lr) and args.lr > 0):
        raise ValueError(f"--lr must be a positive number, got {args.lr}")
    _check_store_folder(args.data)
    _check_device(args.device)

    from tdm_mbrl import distributed

    # Before any work, so that under torchrun every rank has joined the group (a no-op for one
    # process); only the argument checks come first, and they fail alike on every rank.
    distributed.init_from_env()
    try:
        try:
            result = _train_model(args)
        except KeyboardInterrupt as err:
            raise _Interrupted(_interrupted(args, err) if distributed.is_main() else "") from None
        if distributed.is_main():  # one line of JSON, not one per rank
            print(json.dumps(result), flush=True)
            _say(
                f"model: {result['checkpoint']}  (the one to use: evaluate --checkpoint "
                f"{result['checkpoint']}, or TransformerWorldModel.load)",
                f"  {Path(result['cache']).name} is the same model, the train-or-load cache "
                "entry; last.pt and best.pt are training checkpoints (--resume)",
            )
    finally:
        distributed.cleanup()


class _Interrupted(Exception):
    """Ctrl-C in a command: :func:`main` prints the message (where to continue) and exits 130,
    the shell's code for an interrupt, with no traceback."""


def _again(args: argparse.Namespace) -> str:
    """The command that was run, with ``--resume``: the one that continues it."""
    argv = list(args.argv)
    if "--resume" not in argv:
        argv.append("--resume")
    return shlex.join(["python", "-m", "tdm_mbrl", *argv])


def _interrupted(args: argparse.Namespace, err: KeyboardInterrupt) -> str:
    """The one line ``train`` ends with on Ctrl-C: where it stopped, and how to continue."""
    from tdm_mbrl.train import TrainingInterrupted

    last = Path(args.out) / "last.pt"
    if not isinstance(err, TrainingInterrupted):  # before the first step, or after the last
        return f"training interrupted; to continue: {_again(args)}"
    if err.checkpoint_step is None:
        return (
            f"training interrupted at step {err.step} of {err.steps}, before its first "
            f"checkpoint (--val-every); to start it again: {_again(args)}"
        )
    return (
        f"training interrupted at step {err.step} of {err.steps}; to continue from step "
        f"{err.checkpoint_step} ({last}): {_again(args)}"
    )


def _refuse_restart(last: Path) -> None:
    """Refuse to train from step 0 into an ``--out`` whose ``last.pt`` holds a run: that would
    write over its checkpoints."""
    from tdm_mbrl.dynamics import load_checkpoint

    try:
        step = load_checkpoint(last).get("train_state", {}).get("step")
    except ValueError:
        step = None
    held = f"a training run at step {step}" if isinstance(step, int) else "a training checkpoint"
    raise ValueError(
        f"{last} holds {held}: pass --resume to continue it, or another --out to start over"
    )


#: The trained model ``train`` leaves in ``--out``: the file to use.
MODEL_FILE = "model.pt"


def _publish(cached: Path, out: Path) -> Path:
    """``out/model.pt``: the model ``train`` ended with, as a hard link to its cache entry
    (a copy where the file system has none), replaced atomically."""
    import os

    from tdm_mbrl.records import remove_orphans

    target = out / MODEL_FILE
    remove_orphans(out, f".{MODEL_FILE}.")
    tmp = out / f".{MODEL_FILE}.{os.getpid()}.tmp"
    tmp.unlink(missing_ok=True)
    try:
        os.link(cached, tmp)
    except OSError:
        import shutil

        shutil.copyfile(cached, tmp)
    os.replace(tmp, target)
    return target


PRESETS = ("default", "paper")
"""``train --preset``'s choices; :func:`_preset` builds each from the library's classmethods."""


def _preset(
    name: str, obs_dim: int, action_dim: int, episode_steps: int
) -> tuple[WorldModelConfig, TrainConfig]:
    """The library's ``(WorldModelConfig, TrainConfig)`` of the preset ``name``."""
    from tdm_mbrl.train import TrainConfig
    from tdm_mbrl.world_model import WorldModelConfig

    if name == "default":
        return WorldModelConfig(obs_dim, action_dim), TrainConfig()
    if name == "paper":
        model = WorldModelConfig.paper(obs_dim, action_dim, episode_steps=episode_steps)
        return model, TrainConfig.paper()
    raise ValueError(f"unknown preset {name!r}: one of {', '.join(PRESETS)}")


def _known_reward(identity: dict) -> bool:
    """Whether the store's env has a known reward and termination. An env without a built-in
    task (an id registered in another process included) or whose kwargs change a built-in
    task's observation has neither."""
    from tdm_mbrl.envs.tasks import KNOWN_ENV_IDS, get_task

    env_id = identity.get("env_id")
    return env_id in KNOWN_ENV_IDS and get_task(env_id, identity.get("env_kwargs")).known_reward


def train_configs(
    args: argparse.Namespace,
    *,
    obs_dim: int,
    action_dim: int,
    episode_steps: int,
    known_reward: bool,
) -> tuple[WorldModelConfig, TrainConfig]:
    """The ``(WorldModelConfig, TrainConfig)`` that ``train`` builds from its parsed ``args``
    and the facts of the data.

    The preset (``--preset``, ``default`` when not given) is the base. An env without a known
    reward turns the reward and termination heads on over it. Then every flag the user gave
    (a parsed value that is not ``None``: the parser's defaults are all ``None``) wins.

    Example:
        >>> args = build_parser().parse_args(["train", "--data", "d", "--out", "o",
        ...                                   "--preset", "paper", "--n-layer", "2"])
        >>> model, train = train_configs(args, obs_dim=3, action_dim=1, episode_steps=200,
        ...                              known_reward=True)
        >>> model.layout, model.pos, model.context_length, model.n_layer, train.lr
        ('interleaved', 'learned', 200, 2, 0.1)
    """
    model, train = _preset(args.preset or "default", obs_dim, action_dim, episode_steps)

    def given(config: Any) -> dict:
        return {
            f.name: getattr(args, f.name)
            for f in dataclasses.fields(config)
            if getattr(args, f.name, None) is not None
        }

    heads = {} if known_reward else {"reward": True, "termination": True}
    model = dataclasses.replace(model, **(heads | given(model)))
    out = {"checkpoint_dir": str(args.out), "log_dir": str(args.out)}
    train = dataclasses.replace(train, **(given(train) | out))
    return model, train


def _train_model(args: argparse.Namespace) -> dict:
    import torch

    from tdm_mbrl import distributed
    from tdm_mbrl.cache import cached_path, train_or_load
    from tdm_mbrl.world_model import TransformerWorldModel

    store = _read_store(args.data)
    train, val, _ = store.split(seed=args.split_seed)
    identity = store.meta["identity"]
    model_cfg, cfg = train_configs(
        args,
        obs_dim=store.obs_dim,
        action_dim=store.action_dim,
        episode_steps=int(store.lengths.max()),
        known_reward=_known_reward(identity),
    )
    torch.manual_seed(cfg.seed)
    model = TransformerWorldModel(model_cfg)
    last = Path(args.out) / "last.pt"
    if cfg.resume and last.exists():
        _check_resumable(last, model)
    entry = {"val_data": val, "split_seed": args.split_seed, "env_id": identity.get("env_id")}
    # Only a run that trains (not one the cache holds) writes last.pt: over a run it would
    # restart from step 0 without --resume, and with --resume it may have nothing to resume.
    if cached_path(model, train, cfg, args.out, **entry) is None:
        if last.exists() and not cfg.resume:
            _refuse_restart(last)
        if cfg.resume and not last.exists() and distributed.is_main():
            _say(f"no checkpoint at {last}: starting from step 0")
    model, info = train_or_load(model, train, cfg, args.out, **entry)
    history = info["history"] or {}
    checkpoint = info["path"]
    if distributed.is_main():
        checkpoint = str(_publish(Path(info["path"]), Path(args.out)))
    return {
        "checkpoint": checkpoint,
        "cache": info["path"],
        "reused": info["reused"],
        "best_val": history.get("best_val"),
        "seconds": history.get("seconds"),
    }


def _evaluate(args: argparse.Namespace) -> None:
    # Before the slow imports, so that a mistyped path fails at once.
    if not args.checkpoint.exists():
        raise FileNotFoundError(f"no checkpoint at {args.checkpoint}")
    _check_store_folder(args.data)
    _check_device(args.device)
    if args.out is not None and args.out.is_dir():
        raise ValueError(f"--out {args.out} is a folder; give the JSON file to write")

    import torch

    from tdm_mbrl.baselines import ConstantModel, ZeroDeltaModel
    from tdm_mbrl.evaluate import evaluate_models, format_legend, format_results, head_errors
    from tdm_mbrl.records import write_json
    from tdm_mbrl.world_model import TransformerWorldModel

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
        from tdm_mbrl.provenance import provenance

        # A result file carries what produced it (a quick machine fingerprint: ~1 s, not 15).
        config = {"evaluate": {k: str(v) for k, v in vars(args).items() if k not in _NOT_CONFIG}}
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


#: Parsed attributes that are the parser's plumbing, not settings.
_NOT_CONFIG = ("func", "subparser", "argv")


class _Defaults(argparse.HelpFormatter):
    """Every option's help ends with its default (a flag without one says so itself)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if (
            "default" in text
            or not action.option_strings
            or action.required
            or action.default in (None, argparse.SUPPRESS)
            or isinstance(action, argparse._HelpAction)
        ):
            return text
        default = action.default
        if isinstance(default, bool):
            default = "on" if default else "off"
        return f"{text} (default: {default})".lstrip()


class _PresetDefaults(_Defaults):
    """``train --help``: a flag that sets a field of ``WorldModelConfig`` or ``TrainConfig``
    shows that field's default, read from the dataclass (the one place it is written) only when
    the help is printed, so parsing stays free of the slow imports; the other flags show their
    own."""

    def _get_help_string(self, action: argparse.Action) -> str:
        from tdm_mbrl.train import TrainConfig
        from tdm_mbrl.world_model import WorldModelConfig

        text = action.help or ""
        for cls in (WorldModelConfig, TrainConfig):
            field = {f.name: f for f in dataclasses.fields(cls)}.get(action.dest)
            if field is None:
                continue
            default = field.default
            if default is dataclasses.MISSING or default is None:
                return text
            if isinstance(default, bool):
                default = "on" if default else "off"
            return f"{text} (default: {default}, or the preset's)".lstrip()
        return super()._get_help_string(action)


_SIZES = (
    "With the env's own horizon the default is large: 400k steps (~24 MB) on Pendulum-v1, "
    "2M steps (~102 MB) on MountainCarContinuous-v0; collect says the size before it starts. "
    "For a first try: --num-trajectories 200."
)


def _add_threads(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch threads of this process (default: torch's own, one per core); give 1 "
        "to each process when several share the machine",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m tdm_mbrl", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser(
        "collect",
        help="collect trajectories from a Gymnasium env to a folder",
        description="Collect trajectories into an episode store. Re-running with the same "
        "arguments resumes an interrupted collection; with more --num-trajectories (the rest "
        "the same) it extends the store, trajectory i keeping its reset seed. " + _SIZES,
        formatter_class=_Defaults,
    )
    p.add_argument(
        "--env",
        default="Pendulum-v1",
        help="any Gymnasium id with a Box action space (built-in tasks: Pendulum-v1, "
        "Acrobot-v1, HalfCheetah-v5; others get learned reward and termination)",
    )
    p.add_argument(
        "--env-kwargs",
        default=None,
        help="gym.make keyword arguments as JSON, e.g. '{\"g\": 9.81}' (default: none)",
    )
    p.add_argument(
        "--num-trajectories",
        type=int,
        default=2000,
        help="trajectories in the store; more than it holds extends it",
    )
    p.add_argument(
        "--horizon",
        type=int,
        default=None,
        help="steps per trajectory at most (default: the env's time limit, e.g. 200 for "
        "Pendulum-v1, 999 for MountainCarContinuous-v0, 1000 for HalfCheetah-v5)",
    )
    p.add_argument("--policy", default="random", help="random (uniform) or ou (correlated noise)")
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="data seed: trajectory i resets with seed 10^9 + 10^6 seed + i",
    )
    p.add_argument("--workers", type=int, default=2, help="processes, this one included")
    p.add_argument("--out", type=Path, required=True, help="dataset folder (resumable, extendable)")
    p.add_argument(
        "--chunk-size",
        type=int,
        default=1000,
        help="trajectories per commit to disk: an interruption loses at most this many",
    )
    _add_threads(p)
    p.set_defaults(func=_collect, subparser=p)

    p = sub.add_parser(
        "train",
        help="train a TransformerWorldModel on a collected dataset",
        description="Train a TransformerWorldModel on the training split of a store. The "
        "preset is the base; only the flags given override it. The default run is large: a "
        "3-layer, 128-wide model with a context of 48 steps for 3000 steps of 64 windows "
        "(~11 min on a 2-core CPU); for a first try: --steps 300 --n-layer 1 --n-embd 64 "
        "--context-length 16.",
        formatter_class=_PresetDefaults,
    )
    p.add_argument("--data", type=Path, required=True, help="dataset folder from `collect`")
    p.add_argument(
        "--out",
        type=Path,
        required=True,
        help=f"checkpoint folder. {MODEL_FILE} is the trained model to use (evaluate "
        f"--checkpoint OUT/{MODEL_FILE}, TransformerWorldModel.load); "
        "TransformerWorldModel-<hash>.pt is the same model's train-or-load cache entry (a "
        "rerun of the same settings loads it); last.pt and best.pt are training checkpoints, "
        "for --resume",
    )
    p.add_argument(
        "--preset",
        choices=PRESETS,
        default=None,
        help="the model and training settings the flags below change (default: default, the "
        "library's defaults); paper: TransDynaMo's model (interleaved tokens, env-timestep "
        "embedding, whole trajectories) and training (AdamW lr 0.1 under a linear warmup, "
        "600 steps of 64)",
    )
    # Every default is None ("not given"): the preset's value stands unless a flag is typed.
    # The help shows the library's default, read from the dataclasses when it is printed.
    p.add_argument("--steps", type=int, default=None, help="optimizer steps")
    p.add_argument("--batch-size", type=int, default=None, help="windows per step")
    p.add_argument("--lr", type=float, default=None, help="peak learning rate")
    p.add_argument(
        "--kstep", type=int, default=None, help="k-step open-loop loss length, 0 for none"
    )
    p.add_argument(
        "--val-every", type=int, default=None, help="validate and write last.pt every N steps"
    )
    p.add_argument(
        "--context-length", type=int, default=None, help="steps of history a prediction sees"
    )
    p.add_argument("--n-layer", type=int, default=None, help="transformer blocks")
    p.add_argument("--n-head", type=int, default=None, help="attention heads")
    p.add_argument("--n-embd", type=int, default=None, help="embedding width")
    p.add_argument(
        "--layout",
        choices=["step", "interleaved"],
        default=None,
        help="step: one token per (x_t, u_t); interleaved: x_t and u_t tokens",
    )
    p.add_argument(
        "--pos",
        choices=["rope", "learned"],
        default=None,
        help="rope: rotary (relative); learned: learned position in the window",
    )
    p.add_argument(
        "--reward",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="learn the reward too; on, with --termination, for an env without a known reward",
    )
    p.add_argument(
        "--termination",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="learn the termination too",
    )
    p.add_argument("--split-seed", type=int, default=0, help="seed of the train/val/test split")
    p.add_argument("--seed", type=int, default=None, help="seed of the weights and sampling")
    p.add_argument("--device", default=None, help="torch device (default: the model's)")
    p.add_argument("--bf16", action="store_true", default=None, help="bfloat16 autocast")
    p.add_argument(
        "--resume", action="store_true", default=None, help="continue from --out/last.pt"
    )
    _add_threads(p)
    p.set_defaults(func=_train, subparser=p)

    p = sub.add_parser(
        "evaluate",
        help="open-loop metrics of a checkpoint and the controls",
        description="Open-loop metrics of a checkpoint on the test split of a store (the "
        "split its training used), next to a constant and a zero-change model: a table on "
        "stderr, the JSON on stdout and in --out.",
        formatter_class=_Defaults,
    )
    p.add_argument(
        "--checkpoint", type=Path, required=True, help=f"the OUT/{MODEL_FILE} of `train`"
    )
    p.add_argument("--data", type=Path, required=True, help="dataset folder from `collect`")
    p.add_argument("--split-seed", type=int, default=0, help="used if the checkpoint has none")
    p.add_argument("--device", default="cpu", help="torch device")
    p.add_argument(
        "--out", type=Path, default=None, help="also write the JSON to this file (default: none)"
    )
    _add_threads(p)
    p.set_defaults(func=_evaluate, subparser=p)
    return parser


def _show_warning(message: Warning | str, *args: Any, **kwargs: Any) -> None:
    text = " ".join(str(message).split())
    print(f"warning: {text.removeprefix('train_world_model: ')}", file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    args, unknown = build_parser().parse_known_args(argv)
    if unknown:  # with the usage of the command they were given to, not the top level's
        args.subparser.error(f"unrecognized arguments: {' '.join(unknown)}")
    args.argv = list(sys.argv[1:] if argv is None else argv)  # to say how to continue a run
    try:
        _at_least(args, 1, "threads")
        if args.threads is not None:
            import torch

            torch.set_num_threads(args.threads)
        with warnings.catch_warnings():
            # The library's warnings (a clipped window, an unfitted normalizer) as one line
            # each, like the errors, without the source line Python adds.
            warnings.showwarning = _show_warning
            args.func(args)
    except _Interrupted as err:
        if str(err):
            print(str(err), file=sys.stderr)
        return 130
    except (ValueError, OSError, FloatingPointError) as err:
        # User errors (bad values, missing or corrupt files, unwritable paths, a diverged
        # run): one line, no traceback. Some messages quote a library's multi-line text.
        message = " ".join(line.strip() for line in str(err).splitlines() if line.strip())
        print(f"error: {message or type(err).__name__}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
