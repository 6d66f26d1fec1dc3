"""``Compiled``: a method compiled by Inductor at its first call, run eagerly where it cannot be compiled.

At batch 1 a decision (sample ``k`` ids with the KV cache, decode the chunk) is hundreds of tiny ops, and on a
CPU their dispatch costs more than their arithmetic. Compiled, the decision is one program: elementwise ops,
layer norms and softmaxes fuse into a few C++ loops, and with Inductor's C++ wrapper the Python between the
kernels goes too. The first call for each set of input shapes (and each value of the Python numbers it takes)
compiles, which takes from seconds (a small model) to a minute or two (the default OAT8 policy on a 2-core CPU);
later calls reuse it, and Inductor's on-disk cache makes a later process compile much faster. Each method
keeps up to :data:`RECOMPILE_LIMIT` programs (dynamo's own default, 8, shared by every instance of a class, is
reached by one agent evaluated at four prefix lengths and two batch sizes; past the limit dynamo logs a warning
and runs the new shapes eagerly).

A compiled method gives the same results as the eager one up to floating-point rounding: it reads the same
inputs, and random draws are made outside it (a token policy's decision draws its uniforms first). Where the
compiler is unavailable or fails (no C++ compiler, an unsupported platform), the first failure is reported once
as a ``RuntimeWarning`` and the method runs eagerly from then on; an error the eager method raises itself (bad
input) is raised as usual.

Used as a descriptor, so a compiled method reads like the method itself::

    class Policy(nn.Module):
        def _decide(self, obs): ...
        compiled_decide = Compiled(_decide, "the policy's decision")

    policy.compiled_decide(obs)  # == policy._decide(obs)

Examples:
    >>> import torch
    >>> class Double(torch.nn.Module):
    ...     def twice(self, x):
    ...         return 2 * x
    ...     fast = Compiled(twice, "doubling", enabled=False)  # enabled=False: eager (doctests stay fast)
    >>> Double().fast(torch.ones(2)).tolist()
    [2.0, 2.0]
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from functools import partial
from typing import Any

import torch

OPTIONS = {"cpp_wrapper": True}
"""Inductor options: the C++ wrapper calls the kernels without Python in between (measured on a 2-core CPU: the
default policy's compiled 8-id decision at batch 1, 2.24 ms with it against 2.60 ms with the default Python
wrapper, median of 20 paired rounds)."""

RECOMPILE_LIMIT = 64
"""Programs one compiled method keeps (``torch.compile(recompile_limit=...)``): one per input shape, Python number
and instance, e.g. a few agents × prefix lengths × batch sizes × decoding rules in one process."""


class Compiled:
    """``fn(owner, *args)`` compiled with ``torch.compile(dynamic=False)`` (one program per input shape), falling
    back to eager ``fn`` with a warning where compiling fails; ``what`` names it in that warning. Accessed on an
    instance, it is bound to it like a method. ``enabled=False``: always eager."""

    def __init__(self, fn: Callable, what: str, *, enabled: bool = True):
        self.fn, self.what, self.enabled = fn, what, enabled
        self.compiled: Callable | None = None
        """The ``torch.compile`` wrapper, made at the first call (importing the compiler takes a second)."""
        self.failure: Exception | None = None
        """Why compiling failed (``None``: it did not, or has not been tried)."""

    def __get__(self, owner: Any, cls: type | None = None) -> Callable:
        return self if owner is None else partial(self, owner)

    def __call__(self, owner: Any, *args: Any) -> Any:
        if self.compiled is None and self.enabled:
            self.compiled = torch.compile(self.fn, dynamic=False, options=OPTIONS, recompile_limit=RECOMPILE_LIMIT)
        if self.compiled is not None and self.failure is None:
            try:
                return self.compiled(owner, *args)
            except Exception as error:  # the eager call below raises again if the input itself is at fault
                self.failure = error
                warnings.warn(f"compiling {self.what} failed ({type(error).__name__}: {error}); running it eagerly "
                              "from now on", RuntimeWarning, stacklevel=2)
        return self.fn(owner, *args)


__all__ = ["OPTIONS", "RECOMPILE_LIMIT", "Compiled"]
