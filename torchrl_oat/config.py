"""Model configs are frozen dataclasses whose field defaults are the CPU defaults the recipes use; a model
is built from one (``OATTokenizer(norm, 32, OATConfig(width=64))``) or from field overrides
(``OATTokenizer(norm, 32, width=64)``), and saves it with its weights.

Examples:
    >>> from dataclasses import dataclass
    >>> @dataclass(frozen=True)
    ... class Toy:
    ...     width: int = 128
    >>> make_config(Toy, None, {"width": 64}, "toy")
    Toy(width=64)
    >>> make_config(Toy, None, {"depth": 2}, "toy")
    Traceback (most recent call last):
    ...
    ValueError: toy has no config field 'depth'; its fields: width
    >>> parse_fields("patch_steps=8,levels=3,nested_loss=full+one")
    {'patch_steps': 8, 'levels': 3, 'nested_loss': 'full+one'}
"""

from __future__ import annotations

import ast
from dataclasses import fields, replace
from typing import Any, TypeVar

C = TypeVar("C")


def make_config(cls: type[C], config: C | None, overrides: dict[str, Any], what: str) -> C:
    """``config`` (default ``cls()``) with ``overrides`` applied; unknown fields and a config of another class
    raise ``ValueError`` naming ``what`` (the dataclass's own ``__post_init__`` checks the values)."""
    if config is not None and not isinstance(config, cls):
        raise ValueError(f"{what} takes a {cls.__name__}, got {type(config).__name__}")
    names = [f.name for f in fields(cls)]
    unknown = [k for k in overrides if k not in names]
    if unknown:
        raise ValueError(f"{what} has no config field {unknown[0]!r}; its fields: {', '.join(names)}")
    return replace(config if config is not None else cls(), **overrides)


def parse_fields(spec: str) -> dict[str, Any]:
    """Command-line config overrides ``"field=value,..."`` → a dict; values are Python literals (``8``,
    ``True``, ``((0, 1), (2,))``) or else bare strings (``full+one``). A tuple value holds commas inside
    brackets, which do not split items."""
    items, depth, current = [], 0, ""
    for ch in spec:
        if ch in "([{":
            depth += 1
        elif ch in ")]}":
            depth -= 1
        if ch == "," and depth == 0:
            items.append(current)
            current = ""
        else:
            current += ch
    items.append(current)
    out: dict[str, Any] = {}
    for item in filter(None, (i.strip() for i in items)):
        key, eq, raw = item.partition("=")
        if not eq or not key:
            raise ValueError(f"{item!r} is not field=value (in {spec!r})")
        try:
            out[key] = ast.literal_eval(raw)
        except (ValueError, SyntaxError):
            out[key] = raw
    return out


__all__ = ["make_config", "parse_fields"]
