"""Build any tokenizer kind by name, with model defaults sized for a 2-core CPU.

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

from typing import Any

from torchrl_oat.normalize import ActionNormalizer
from torchrl_oat.tokenizers.base import REGISTRY, ChunkTokenizer

KINDS = ("oat", "oatx", "quest", "bin", "fast")

MODEL_DEFAULTS: dict[str, dict[str, Any]] = {
    # the paper's architecture (K=8, FSQ [8,5,5,5], 2 encoder + 4 decoder layers, 4 heads) at width 128 and
    # without dropout: what trains furthest in a few CPU minutes. OAT trains its first third as OAT× (a
    # curriculum), then with the reference's nested dropout: over three seeds at this budget its k = 8 MSE is
    # ~12% lower than with nested dropout from the start, its k = 1 and 2 10-20% higher (docs/tokenizers.md)
    "oat": {"width": 128, "dropout": 0.0, "nested_warmup": 1 / 3},
    "oatx": {"width": 128, "dropout": 0.0},
    "quest": {"width": 128, "dropout": 0.0},
    "bin": {},
    "fast": {},
}
# The OAT reference's nested-dropout objective (one prefix per sample, k uniform over {1, 2, 4, 8}, from the
# first step), kept by name so the paper's setting stays reproducible: ``build_tokenizer("oat", ...,
# **OAT_REFERENCE["model"])``.
OAT_REFERENCE: dict[str, dict[str, Any]] = {
    "model": {"nested_mode": "pow2", "nested_power": 0.0, "nested_loss": "one", "nested_encoder_grad": 1.0,
              "slot_masking": "token", "nested_warmup": 0.0},
    "train": {},
}


def build_tokenizer(kind: str, normalizer: ActionNormalizer, horizon: int, **overrides) -> ChunkTokenizer:
    """A fresh tokenizer of ``kind`` with this module's defaults, updated by ``overrides``."""
    import torchrl_oat.tokenizers  # noqa: F401  (registers every kind)

    if kind not in KINDS:
        raise ValueError(f"unknown tokenizer {kind!r}; valid: {', '.join(KINDS)}")
    return REGISTRY[kind](normalizer, horizon, **{**MODEL_DEFAULTS[kind], **overrides})
