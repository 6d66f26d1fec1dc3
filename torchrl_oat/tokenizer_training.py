"""Train any tokenizer kind on demo windows, with training defaults sized for a 2-core CPU.

``train_tokenizer("oat", windows)`` fits the normaliser on the train episodes' actions, fits the
non-gradient parts (FAST's BPE), trains learned tokenizers with :func:`torchrl_oat.training.fit` and
returns the EMA weights as a ready tokenizer.
"""

from __future__ import annotations

import copy
import os
from typing import Any

import torch

from torchrl_oat import distributed, keys
from torchrl_oat.device import resolve_device
from torchrl_oat.normalize import ActionNormalizer
from torchrl_oat.tokenizers.base import ChunkTokenizer
from torchrl_oat.tokenizers.factory import build_tokenizer
from torchrl_oat.tokenizers.faster import DIM_GROUPS
from torchrl_oat.training import TrainConfig, ema_model, fit
from torchrl_oat.windows import DemoWindows

# Sized for at most 5 minutes on a 2-core CPU: many small steps at a high peak lr train further per CPU
# minute than the reference's batch 256 at lr 5e-5 (which needs ~250k GPU steps).
TRAIN_DEFAULTS: dict[str, dict[str, Any]] = {
    "oat": {"steps": 3600, "lr": 3e-3, "warmup": 50},  # a 2-layer decoder: 1.6x the steps of 4 layers per minute
    "oatx": {"steps": 3600, "lr": 3e-3, "warmup": 50},
    "quest": {"steps": 2400, "lr": 1e-3, "warmup": 50, "weight_decay": 1e-4},  # 3e-3: 2.8x the MSE (stalls)
    "faster": {"steps": 3200, "lr": 3e-3, "warmup": 50},  # at batch 256: OAT's wall time
}
BATCH_SIZE = 64
BATCH_SIZES: dict[str, int] = {"faster": 256}
"""Chunks per step where a kind's default differs from :data:`BATCH_SIZE`: FASTER's encoder sees 4 patches, not
32 steps and 8 registers, so its step at batch 64 is bound by per-op overhead (4x the batch costs 2.1x the time),
where OAT's is bound by arithmetic (4x the batch, 3.6x the time)."""


def default_batch(kind: str) -> int:
    """The default chunks per training step of ``kind``."""
    return BATCH_SIZES.get(kind, BATCH_SIZE)


def train_config(kind: str, **overrides) -> TrainConfig:
    """The default :class:`TrainConfig` of a learned ``kind``, updated by ``overrides``."""
    return TrainConfig(**{**TRAIN_DEFAULTS.get(kind, {}), **overrides})


def quick_fields(kind: str) -> dict[str, Any]:
    """The tiny model sizes of the recipes' ``--quick`` smoke runs (width 32; OAT and OAT× one layer each way);
    nothing for the kinds without a network."""
    if kind in ("oat", "oatx"):
        return {"width": 32, "encoder_depth": 1, "decoder_depth": 1}
    return {"width": 32} if kind in ("quest", "faster") else {}


def suite_fields(kind: str, suite: str | None) -> dict[str, Any]:
    """The config fields a ``kind`` takes from the demos' suite: FASTER's ``dim_groups`` (patches by physical
    meaning, :data:`~torchrl_oat.tokenizers.faster.DIM_GROUPS`); nothing for the other kinds."""
    return {"dim_groups": DIM_GROUPS[suite]} if kind == "faster" and suite in DIM_GROUPS else {}


def train_tokenizer(
    kind: str,
    windows: DemoWindows,
    *,
    cfg: TrainConfig | None = None,
    batch_size: int | None = None,
    checkpoint: str | os.PathLike | None = None,
    resume: bool = False,
    logger=None,
    evaluate=None,
    eval_every: int = 0,
    device: str | torch.device = "cpu",
    **model_overrides,
) -> ChunkTokenizer:
    """Fit and (for learned kinds) train a tokenizer on ``windows``' train split; returns it in eval mode.

    Args:
        kind: one of ``KINDS``.
        windows: the demo windows (``windows.horizon`` is the chunk length ``H``).
        cfg: training hyper-parameters (default :func:`train_config`).
        batch_size: chunks per training step (over all ranks of a ``torchrun`` run; default: the kind's,
            :func:`default_batch`).
        checkpoint, resume, logger, evaluate, eval_every: see :func:`torchrl_oat.training.fit`.
        device: where a learned tokenizer trains (and is returned); Bin and FAST stay on the CPU.
        **model_overrides: tokenizer constructor arguments (``width``, ``num_tokens``...); FASTER's
            ``dim_groups`` defaults to the demos' suite's (:data:`~torchrl_oat.tokenizers.faster.DIM_GROUPS`).
    """
    model_overrides = suite_fields(kind, windows.suite) | model_overrides
    normalizer = ActionNormalizer.fit(windows.train_actions)  # stays on the CPU with the demo buffers
    tok = build_tokenizer(kind, copy.deepcopy(normalizer), windows.horizon, **model_overrides)
    tok.fit(normalizer.normalize(windows.train[keys.ACTION_CHUNK_KEY]))
    if not tok.learned:  # Bin and FAST are CPU codecs (scipy, HF tokenizers)
        return tok.eval()
    tok.to(resolve_device(device))
    if batch_size is None:
        batch_size = default_batch(kind)
    buffer = windows.buffer("train", batch_size=distributed.local_batch(batch_size))  # this rank's share

    def batches():
        return normalizer.normalize(buffer.sample()[keys.ACTION_CHUNK_KEY])

    ema = fit(tok, batches, cfg or train_config(kind), checkpoint=checkpoint, resume=resume, logger=logger,
              log_prefix=f"tokenizer_{kind}", evaluate=evaluate, eval_every=eval_every)
    return ema_model(ema)
