"""A TensorDict module that wraps another and answers for it: its keys, and any attribute it lacks itself.

Examples:
    >>> import torch
    >>> from tensordict.nn import TensorDictModule
    >>> inner = TensorDictModule(torch.nn.Linear(2, 2), in_keys=["x"], out_keys=["y"])
    >>> class Doubled(Wrapper):  # runs the module on twice its input
    ...     def forward(self, td):
    ...         return self.module(td.set("x", 2 * td["x"]))
    >>> w = Doubled(inner)
    >>> w.in_keys, w.out_keys, w.out_features  # out_features: the wrapped Linear's own attribute
    (['x'], ['y'], 2)
"""

from __future__ import annotations

from tensordict.nn import TensorDictModuleBase


class Wrapper(TensorDictModuleBase):
    """Holds ``module`` (a TensorDict module): same ``in_keys`` / ``out_keys``; attribute lookups it cannot
    answer fall through to ``module`` (``num_tokens``, ``config``...). Subclasses define ``forward``."""

    def __init__(self, module: TensorDictModuleBase):
        super().__init__()
        self.module = module
        self.in_keys, self.out_keys = list(module.in_keys), list(module.out_keys)

    def __getattr__(self, name: str):
        try:
            return super().__getattr__(name)
        except AttributeError:
            return getattr(self._modules["module"], name)


__all__ = ["Wrapper"]
