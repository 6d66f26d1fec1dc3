"""Build any tokenizer kind by name (each kind's config dataclass holds its CPU-sized defaults).

Training lives one layer up (:mod:`torchrl_oat.tokenizer_training`), so a user who wants only a tokenizer
imports neither the training loop nor the simulators.

Examples:
    >>> import torch
    >>> from torchrl_oat.normalize import ActionNormalizer
    >>> tok = build_tokenizer("oat", ActionNormalizer(-torch.ones(4), torch.ones(4)), horizon=32)
    >>> tok.num_tokens, tok.config["width"]
    (8, 128)
"""

from __future__ import annotations

from torchrl_oat.normalize import ActionNormalizer
from torchrl_oat.tokenizers.base import REGISTRY, ChunkTokenizer
from torchrl_oat.tokenizers.faster import FASTER_PAPER
from torchrl_oat.tokenizers.oat_config import OAT_REFERENCE

KINDS = ("oat", "oatx", "quest", "faster", "bin", "fast")
PAPER_OBJECTIVES: dict[str, dict] = {"oat": OAT_REFERENCE, "faster": FASTER_PAPER}
"""The config fields that train a kind with its paper's objective where the package's default differs (OAT: the
reference's prefix distribution; FASTER: L1 losses instead of squared errors)."""


def build_tokenizer(kind: str, normalizer: ActionNormalizer, horizon: int, **overrides) -> ChunkTokenizer:
    """A fresh tokenizer of ``kind``: its config's defaults (the CPU defaults), updated by ``overrides``."""
    import torchrl_oat.tokenizers  # noqa: F401  (registers every kind)

    if kind not in KINDS:
        raise ValueError(f"unknown tokenizer {kind!r}; valid: {', '.join(KINDS)}")
    return REGISTRY[kind](normalizer, horizon, **overrides)
