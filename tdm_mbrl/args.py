"""Command-line arguments of the example and benchmark scripts: one parser, tyro, over
dataclasses that compose the library's own configurations.

A script's ``Args`` dataclass (cleanrl style) holds the few knobs that are its own (paths,
seeds, threads, device) and nests the library's dataclasses for everything else
(``model: WorldModelConfig``, ``train: TrainConfig``, ``planner: MPPISettings``), with the
script's values as their default instances. Every field is a flag (``--out-dir``,
``--model.n-layer``, ``--planner.num-samples``) whose help is the field's docstring or comment,
with its default shown. ``--preset NAME`` starts from one of the script's named instances
instead (a smoke run, a paper-scale run); every other flag overrides the preset's value.

The data's dimensions (``WorldModelConfig.obs_dim``/``action_dim``) are facts of the data, not
settings, so they are never flags: a script's default instance carries its env's dimensions,
and :func:`check_dims` or the data puts them right (see :data:`DATA_FIELDS`).

Example:
    >>> from dataclasses import dataclass, field
    >>> @dataclass
    ... class Args:
    ...     out_dir: str = "outputs/demo"
    ...     '''where results go'''
    ...     model: WorldModelConfig = field(default_factory=lambda: WorldModelConfig(3, 1))
    >>> presets = {"small": lambda: Args(model=WorldModelConfig(3, 1, n_layer=1, n_embd=32))}
    >>> args = parse_args(Args, ["--preset", "small", "--model.n-embd", "64"], presets=presets)
    >>> args.model.n_layer, args.model.n_embd, args.model.obs_dim
    (1, 64, 3)
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import inspect
import io
import re
import sys
from collections.abc import Callable, Mapping, Sequence
from typing import Annotated, Any, TypeVar

import tyro
from tyro.constructors import ConstructorRegistry, StructConstructorSpec, StructTypeInfo

from tdm_mbrl.world_model import WorldModelConfig

__all__ = ["DATA_FIELDS", "REGISTRY", "check_dims", "cli", "parse_args", "registry"]

T = TypeVar("T")

#: Fields of library dataclasses that come from the data, not from the user: they are no
#: command-line flags, and keep the value of the script's default instance.
DATA_FIELDS: dict[type, tuple[str, ...]] = {WorldModelConfig: ("obs_dim", "action_dim")}

_in_rule: list[bool] = []  # set while a rule asks tyro's own rules for the plain spec


def _plain_spec(info: StructTypeInfo) -> Any:
    """tyro's own spec of ``info``, without the project's rules (which it would ask again)."""
    _in_rule.append(True)
    try:
        return ConstructorRegistry.get_struct_spec(info)
    finally:
        _in_rule.pop()


def registry(
    hidden: Mapping[type, tuple[str, ...]],
    build: Mapping[type, Callable[..., Any]] | None = None,
) -> ConstructorRegistry:
    """tyro rules for dataclasses: the fields ``hidden[cls]`` of ``cls`` are no flags (they
    keep the default instance's values), and ``build[cls]``, where given, makes the instance
    from the parsed fields (as keyword arguments) in place of ``cls`` itself.

    Example:
        >>> from dataclasses import dataclass
        >>> @dataclass
        ... class Args:
        ...     model: WorldModelConfig
        >>> rules = registry(DATA_FIELDS, build={WorldModelConfig: lambda **fields: fields})
        >>> default = Args(WorldModelConfig(3, 1))
        >>> fields = tyro.cli(Args, args=["--model.n-layer", "2"], default=default, registry=rules)
        >>> fields.model["obs_dim"], fields.model["n_layer"]  # the default's, the flag's
        (3, 2)
    """
    rules = ConstructorRegistry()
    build = dict(build or {})

    @rules.struct_rule
    def _rule(info: StructTypeInfo) -> StructConstructorSpec | None:
        cls = info.type if isinstance(info.type, type) else None
        if cls is None or (cls not in hidden and cls not in build) or _in_rule:
            return None
        spec = _plain_spec(info)
        if not isinstance(spec, StructConstructorSpec):
            return spec
        fields = tuple(
            dataclasses.replace(f, type=Annotated[f.type, tyro.conf.Suppress])
            if f.name in hidden.get(cls, ())
            else f
            for f in spec.fields
        )
        return StructConstructorSpec(instantiate=build.get(cls, spec.instantiate), fields=fields)

    return rules


#: The project's tyro rules for the scripts (:data:`DATA_FIELDS`); :func:`parse_args` applies
#: them.
REGISTRY = registry(DATA_FIELDS)


def parse_args(
    cls: type[T],
    argv: Sequence[str] | None = None,
    description: str | None = None,
    presets: Mapping[str, Callable[[], T]] | None = None,
) -> T:
    """Parse ``argv`` (default ``sys.argv[1:]``) into an instance of the dataclass ``cls``.

    Args:
        cls: the script's ``Args`` dataclass; nested dataclasses become groups of flags
            (``--model.n-layer``); a union of dataclasses takes the type of its default.
        argv: the command-line arguments.
        description: the ``--help`` text above the flags (default: ``cls``'s docstring).
        presets: named starting points, each a function that returns an instance of ``cls``.
            ``--preset NAME`` makes that instance the defaults; every other flag overrides
            it. ``--preset NAME --help`` shows the preset's values as the defaults.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    default: Any = tyro.MISSING_NONPROP
    if presets:
        pre = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
        pre.add_argument("--preset", choices=list(presets))
        known, argv = pre.parse_known_args(argv)
        if known.preset is not None:
            default = presets[known.preset]()
        note = (
            f"--preset {{{','.join(presets)}}}: start from that preset's settings (shown as "
            "the defaults with --preset NAME --help); every other flag overrides them."
        )
        chosen = f" Defaults below: preset {known.preset}." if known.preset else ""
        description = f"{_description(cls) if description is None else description}\n\n"
        description += note + chosen
    return cli(
        cls,
        args=argv,
        default=default,
        description=description,
        config=(tyro.conf.AvoidSubcommands,),
        registry=REGISTRY,
    )


def cli(f: Any, **kwargs: Any) -> Any:
    """``tyro.cli(f, **kwargs)``, with a parse error as one line on stderr and exit code 2:
    tyro draws the error in a box of many lines, which buries it among a job's logs.
    ``--help`` and anything else tyro writes are left as they are.

    Example:
        >>> from dataclasses import dataclass
        >>> @dataclass
        ... class Args:
        ...     num_steps: int = 1
        >>> cli(Args, args=["--num-step", "2"])  # doctest: +SKIP
        error: Unrecognized options: --num-step Perhaps you meant: --num-steps INT (default: 1)
    """
    text, failed = io.StringIO(), False
    try:
        with contextlib.redirect_stderr(text):
            return tyro.cli(f, **kwargs)
    except SystemExit as e:
        if e.code in (0, None):  # --help
            raise
        failed = True
        line = _one_line(text.getvalue())
        if re.match(r"Unrecognized options: [^-\s]", line):  # a bare value: an env id, say
            line += " (every argument is a flag with its value, --name VALUE: see --help)"
        print(f"error: {line}", file=sys.stderr, flush=True)
        raise SystemExit(2) from None
    finally:
        if not failed:
            sys.stderr.write(text.getvalue())  # what tyro said besides an error


def _one_line(box: str) -> str:
    """tyro's error box as one line: its borders, rules, colours and help pointer dropped."""
    lines = []
    for line in re.sub(r"\x1b\[[0-9;]*m", "", box).splitlines():
        line = line.strip().strip("\u2502|").strip()
        if line.startswith("For full helptext"):
            break  # the rest points at --help
        if line and not line.startswith(("\u256d", "\u2570", "+-")) and line.strip("\u2500-=+"):
            lines.append(line)
    if len(lines) > 1 and lines[1].startswith(lines[0]):
        lines = lines[1:]  # a title line (plain output) that the first line repeats
    text = " ".join(" ".join(lines).split())
    return text if len(text) <= 400 else text[:397] + "..."


def _description(cls: type) -> str:
    """``cls``'s docstring, dedented ('' for the signature a dataclass gets without one)."""
    doc = inspect.cleandoc(cls.__doc__ or "")
    return "" if doc.startswith(f"{cls.__name__}(") else doc


def check_dims(config: WorldModelConfig, obs_dim: int, action_dim: int) -> WorldModelConfig:
    """``config`` itself when its dimensions are the data's, else a ValueError naming both.

    For scripts whose env is fixed: their default ``WorldModelConfig`` carries that env's
    dimensions (never a flag), so only a config built in code can disagree with the data.

    Example:
        >>> check_dims(WorldModelConfig(3, 1), 3, 1).obs_dim
        3
        >>> check_dims(WorldModelConfig(4, 1), 3, 1)
        Traceback (most recent call last):
        ...
        ValueError: the model config has obs_dim=4, action_dim=1; the data has obs_dim=3, action_dim=1
    """
    if (config.obs_dim, config.action_dim) != (obs_dim, action_dim):
        raise ValueError(
            f"the model config has obs_dim={config.obs_dim}, action_dim={config.action_dim}; "
            f"the data has obs_dim={obs_dim}, action_dim={action_dim}"
        )
    return config
