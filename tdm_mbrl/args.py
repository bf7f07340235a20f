"""Command-line arguments from a dataclass, for the flat example and benchmark scripts.

Each field becomes ``--field-name`` typed by its hint, booleans become ``--flag/--no-flag``, and
the string right after a field (its attribute docstring, cleanrl style) becomes its help.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import typing
from collections.abc import Sequence
from typing import Any, TypeVar

T = TypeVar("T")


def _field_docs(cls: type) -> dict[str, str]:
    """Attribute docstrings (a string literal right after a field), as cleanrl writes them."""
    try:
        tree = ast.parse(inspect.getsource(cls))
    except (OSError, TypeError, SyntaxError):
        return {}
    docs: dict[str, str] = {}
    body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
    for node, nxt in zip(body, body[1:], strict=False):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(nxt, ast.Expr)
            and isinstance(nxt.value, ast.Constant)
            and isinstance(nxt.value.value, str)
        ):
            docs[node.target.id] = nxt.value.value.strip()
    return docs


def _parser_type(hint: Any) -> Any:
    origin = typing.get_origin(hint)
    if origin is typing.Union or str(origin) == "<class 'types.UnionType'>":
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        return _parser_type(args[0])
    return hint if hint in (int, float, str) else str


def parse_args(
    cls: type[T], argv: Sequence[str] | None = None, description: str | None = None
) -> T:
    """Parse ``argv`` into an instance of the dataclass ``cls``."""
    hints = typing.get_type_hints(cls)
    docs = _field_docs(cls)
    parser = argparse.ArgumentParser(description=description or (cls.__doc__ or "").strip())
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        flag = "--" + f.name.replace("_", "-")
        help_text = f"{docs.get(f.name, '')} (default: {default})"
        if hint is bool:
            parser.add_argument(
                flag, action=argparse.BooleanOptionalAction, default=default, help=help_text
            )
        else:
            parser.add_argument(flag, type=_parser_type(hint), default=default, help=help_text)
    return cls(**vars(parser.parse_args(argv)))


def parse_seeds(spec: str) -> list[int]:
    """``"0-99"`` or ``"0,3,7"`` or ``"0-4,10"`` -> a list of ints."""
    seeds: list[int] = []
    for part in spec.split(","):
        part = part.strip()
        if not part:
            continue
        if "-" in part:
            lo, hi = part.split("-", 1)
            if int(hi) < int(lo):
                raise ValueError(f"empty seed range {part!r}")
            seeds.extend(range(int(lo), int(hi) + 1))
        else:
            seeds.append(int(part))
    if not seeds:
        raise ValueError(f"no seeds in {spec!r}")
    return seeds


def config_from(cls: type[T], source: Any, **overrides: Any) -> T:
    """An instance of the dataclass ``cls`` from the same-named attributes of ``source`` (an
    argument dataclass or namespace), then ``overrides``; ``None`` attributes keep defaults.

    Example:
        >>> from tdm_mbrl.world_model import WorldModelConfig
        >>> args = argparse.Namespace(n_layer=2, n_embd=64, context_length=None, seed=3)
        >>> cfg = config_from(WorldModelConfig, args, obs_dim=3, action_dim=1)
        >>> cfg.n_layer, cfg.n_embd, cfg.context_length == WorldModelConfig(3, 1).context_length
        (2, 64, True)
    """
    values = {
        f.name: getattr(source, f.name)
        for f in dataclasses.fields(cls)
        if getattr(source, f.name, None) is not None
    }
    return cls(**{**values, **overrides})
