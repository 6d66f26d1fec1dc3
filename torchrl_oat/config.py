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
"""

from __future__ import annotations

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


__all__ = ["make_config"]
