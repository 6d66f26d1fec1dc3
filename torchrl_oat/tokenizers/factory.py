"""Build and train any tokenizer kind on demo windows, with defaults sized for a 2-core CPU.

``train_tokenizer("oat", windows)`` fits the normaliser on the train episodes' actions, fits the
non-gradient parts (FAST's BPE), trains learned tokenizers with :func:`torchrl_oat.training.fit` and
returns the EMA weights as a ready tokenizer.
"""

from __future__ import annotations

import os
from typing import Any

from torchrl_oat import keys
from torchrl_oat.normalize import ActionNormalizer
from torchrl_oat.tokenizers.base import REGISTRY, ChunkTokenizer
from torchrl_oat.training import TrainConfig, ema_model, fit
from torchrl_oat.windows import DemoWindows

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
# Sized for at most 5 minutes on a 2-core CPU: many small steps at a high peak lr train further per CPU
# minute than the reference's batch 256 at lr 5e-5 (which needs ~250k GPU steps).
TRAIN_DEFAULTS: dict[str, dict[str, Any]] = {
    "oat": {"steps": 2400, "lr": 3e-3, "warmup": 50},
    "oatx": {"steps": 2400, "lr": 3e-3, "warmup": 50},
    "quest": {"steps": 2400, "lr": 3e-3, "warmup": 50, "weight_decay": 1e-4},
}
BATCH_SIZE = 64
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


def train_config(kind: str, **overrides) -> TrainConfig:
    """The default :class:`TrainConfig` of a learned ``kind``, updated by ``overrides``."""
    return TrainConfig(**{**TRAIN_DEFAULTS.get(kind, {}), **overrides})


def train_tokenizer(
    kind: str,
    windows: DemoWindows,
    *,
    cfg: TrainConfig | None = None,
    batch_size: int = BATCH_SIZE,
    checkpoint: str | os.PathLike | None = None,
    resume: bool = False,
    logger=None,
    evaluate=None,
    eval_every: int = 0,
    **model_overrides,
) -> ChunkTokenizer:
    """Fit and (for learned kinds) train a tokenizer on ``windows``' train split; returns it in eval mode.

    Args:
        kind: one of ``KINDS``.
        windows: the demo windows (``windows.horizon`` is the chunk length ``H``).
        cfg: training hyper-parameters (default :func:`train_config`).
        batch_size: chunks per training step.
        checkpoint, resume, logger, evaluate, eval_every: see :func:`torchrl_oat.training.fit`.
        **model_overrides: tokenizer constructor arguments (``width``, ``num_tokens``...).
    """
    normalizer = ActionNormalizer.fit(windows.train_actions)
    tok = build_tokenizer(kind, normalizer, windows.horizon, **model_overrides)
    tok.fit(normalizer.normalize(windows.train[keys.ACTION_CHUNK_KEY]))
    if not tok.learned:
        return tok.eval()
    buffer = windows.buffer("train", batch_size=batch_size)

    def batches():
        return normalizer.normalize(buffer.sample()[keys.ACTION_CHUNK_KEY])

    ema = fit(tok, batches, cfg or train_config(kind), checkpoint=checkpoint, resume=resume, logger=logger,
              log_prefix=f"tokenizer_{kind}", evaluate=evaluate, eval_every=eval_every)
    return ema_model(ema)
