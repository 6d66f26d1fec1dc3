"""FAST (Pertsch et al. 2025): DCT-II over time, scale and round, low-frequency-first flattening, byte-level BPE.

Encode: orthonormal DCT-II of the normalised chunk along time (``scipy.fft.dct``), ×``scale`` (10), round;
flatten the ``[H, D]`` coefficients row-major (all dims of frequency 0, then frequency 1, ...); shift by the
fitted minimum so every value is ≥ 0; one character per value; byte-level BPE (HF ``tokenizers``,
vocab 1024, min frequency 2) trained on the demos. The output length varies: ``encode`` pads to
``num_tokens`` with ``PAD`` (-1), which only ever forms a suffix.

Decode: BPE decode → characters → integers → ``[H, D]`` → inverse DCT. A sequence whose characters are not
exactly ``H * D`` values cannot be decoded: with ``strict=True`` it raises, otherwise it returns the chunk of
zero raw actions (the robot holds still, as the paper's robot does) and ``failures`` counts it.

Examples:
    >>> import torch
    >>> from torchrl_oat.normalize import ActionNormalizer
    >>> g = torch.Generator().manual_seed(0)
    >>> chunks = torch.cumsum(torch.randn(200, 8, 2, generator=g) * 0.05, dim=1).clamp(-1, 1)
    >>> tok = FASTTokenizer(ActionNormalizer(-torch.ones(2), torch.ones(2)), horizon=8).fit(chunks)
    >>> ids = tok.encode(chunks[:3])
    >>> bool((tok.decode(ids) - chunks[:3]).abs().max() < 0.1)
    True
    >>> tok.decode(torch.tensor([[0]])).abs().max().item(), tok.failures  # one id: too short, zeros
    (0.0, 1)
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import torch
from scipy.fft import dct, idct
from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers

from torchrl_oat.config import make_config
from torchrl_oat.keys import PAD
from torchrl_oat.normalize import ActionNormalizer
from torchrl_oat.tokenizers.base import ChunkTokenizer, check_pad_suffix


@dataclass(frozen=True)
class FASTConfig:
    """FAST's hyper-parameters."""

    scale: float = 10.0
    """DCT coefficient scale before rounding."""
    bpe_vocab: int = 1024
    """BPE vocabulary size."""
    min_frequency: int = 2
    """BPE merge minimum frequency."""
    strict: bool = False
    """Raise on an undecodable sequence instead of returning zeros (also settable on the tokenizer)."""

    def __post_init__(self):
        if self.scale <= 0 or self.bpe_vocab < 2:
            raise ValueError(f"scale must be > 0 and bpe_vocab >= 2, got {self.scale}, {self.bpe_vocab}")


ALPHABET = 256
"""Characters ``0..255`` carry coefficient values; a decoded character beyond is a failure."""


class FASTTokenizer(ChunkTokenizer):
    """FAST with a BPE fitted on the demos (``kind="fast"``); call :meth:`fit` before encoding.

    Args:
        normalizer: the action normaliser.
        horizon: ``H``.
        config: a :class:`FASTConfig` (default: the defaults below).
        **fields: :class:`FASTConfig` fields to override.

    Attributes:
        failures: how many sequences failed to decode since construction (or the last reset to 0).
        last_failed: which rows of the last decoded batch failed ``[B]``.
    """

    kind = "fast"
    variable_length = True

    def __init__(self, normalizer: ActionNormalizer, horizon: int = 32, config: FASTConfig | None = None, **fields):
        cfg = make_config(FASTConfig, config, fields, "FASTTokenizer")
        super().__init__(normalizer, horizon, asdict(cfg))
        self.scale, self.bpe_vocab, self.min_frequency, self.strict = (cfg.scale, cfg.bpe_vocab, cfg.min_frequency,
                                                                       cfg.strict)
        self.failures = 0
        self.last_failed = torch.zeros(0, dtype=torch.bool)
        self._bpe: Tokenizer | None = None
        self._low = 0
        self._max_tokens = 0

    # -- fitting -------------------------------------------------------------------------------------
    def _coefficients(self, x: torch.Tensor) -> np.ndarray:
        """Normalised chunks ``[B, H, D]`` → rounded, scaled DCT coefficients, flattened ``[B, H * D]``."""
        coef = dct(x.double().cpu().numpy(), type=2, norm="ortho", axis=1) * self.scale
        return np.rint(coef).astype(np.int64).reshape(x.shape[0], -1)

    def _strings(self, values: np.ndarray) -> list[str]:
        shifted = np.clip(values - self._low, 0, ALPHABET - 1)  # saturate values beyond the fitted range
        return ["".join(map(chr, row)) for row in shifted.tolist()]

    def fit(self, x: torch.Tensor) -> FASTTokenizer:
        """Fit the shift and the BPE on normalised training chunks ``[N, H, D]``."""
        self.check_chunk(x)
        values = self._coefficients(x.reshape(-1, self.horizon, self.action_dim))
        self._low = int(values.min())
        if values.max() - self._low >= ALPHABET:
            raise ValueError(f"DCT coefficients span {values.max() - self._low + 1} values, more than {ALPHABET}: "
                             "lower the scale")
        bpe = Tokenizer(models.BPE())
        bpe.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False)
        bpe.decoder = decoders.ByteLevel()
        trainer = trainers.BpeTrainer(vocab_size=self.bpe_vocab, min_frequency=self.min_frequency,
                                      initial_alphabet=pre_tokenizers.ByteLevel.alphabet(), show_progress=False)
        bpe.train_from_iterator(self._strings(values), trainer=trainer)
        self._bpe = bpe
        longest = max(len(e.ids) for e in bpe.encode_batch(self._strings(values)))
        self._max_tokens = math.ceil(1.5 * longest)  # room for chunks that compress worse than the demos
        return self

    def _require_fit(self) -> Tokenizer:
        if self._bpe is None:
            raise ValueError("FASTTokenizer is not fitted: call fit(normalised chunks) first")
        return self._bpe

    def get_extra_state(self) -> dict:
        bpe = None if self._bpe is None else self._bpe.to_str()
        return {"bpe": bpe, "low": self._low, "max_tokens": self._max_tokens}

    def set_extra_state(self, state: dict) -> None:
        self._bpe = None if state["bpe"] is None else Tokenizer.from_str(state["bpe"])
        self._low, self._max_tokens = state["low"], state["max_tokens"]

    # -- sizes and checks ----------------------------------------------------------------------------
    @property
    def num_tokens(self) -> int:
        """The longest sequence ``encode`` emits (1.5 × the longest on the fitted demos)."""
        self._require_fit()
        return self._max_tokens

    @property
    def vocab_size(self) -> int:
        return self._require_fit().get_vocab_size()

    def check_ids(self, ids: torch.Tensor) -> None:
        """Like the base check, but sequences may end in a ``PAD`` suffix and have any length 1..K."""
        if not isinstance(ids, torch.Tensor) or ids.is_floating_point() or ids.dtype == torch.bool:
            raise ValueError(f"ids must be an integer tensor, got {getattr(ids, 'dtype', type(ids))}")
        if ids.ndim < 1 or not 1 <= ids.shape[-1] <= self.num_tokens:
            raise ValueError(f"FAST sequences hold 1 to {self.num_tokens} ids, got shape {tuple(ids.shape)}")
        pad = ids == PAD
        valid = ids[~pad]
        if valid.numel() and (valid.min() < 0 or valid.max() >= self.vocab_size):
            raise ValueError(f"ids must lie in [0, {self.vocab_size}) (or be PAD={PAD} at the end)")
        check_pad_suffix(pad)

    # -- ChunkTokenizer ------------------------------------------------------------------------------
    def decode(self, ids: torch.Tensor, compiled: bool = False) -> torch.Tensor:
        """Ids ``[*B, L]`` → raw chunk ``[*B, H, D]``; an undecodable sequence gives raw zeros (hold still).
        ``compiled`` as :meth:`ChunkTokenizer.decode`."""
        chunk = super().decode(ids, compiled)
        failed = self.last_failed.reshape(chunk.shape[:-2])
        return torch.where(failed[..., None, None], torch.zeros_like(chunk), chunk)

    def _encode(self, x: torch.Tensor) -> torch.Tensor:
        bpe = self._require_fit()
        seqs = [e.ids for e in bpe.encode_batch(self._strings(self._coefficients(x)))]
        longest = max(len(s) for s in seqs)
        if longest > self._max_tokens:
            raise ValueError(f"a chunk needs {longest} FAST tokens, more than num_tokens={self._max_tokens}")
        out = torch.full((len(seqs), self._max_tokens), PAD, dtype=torch.long)
        for row, seq in zip(out, seqs, strict=True):
            row[: len(seq)] = torch.tensor(seq, dtype=torch.long)
        return out

    def _decode(self, ids: torch.Tensor) -> torch.Tensor:
        bpe = self._require_fit()
        n = self.horizon * self.action_dim
        zero = self.normalizer.normalize(torch.zeros(self.action_dim)).clamp(-1, 1)
        out = zero.expand(ids.shape[0], self.horizon, self.action_dim).clone()
        self.last_failed = torch.zeros(ids.shape[0], dtype=torch.bool)
        for i, text in enumerate(bpe.decode_batch([[t for t in row if t != PAD] for row in ids.tolist()])):
            values = [ord(c) for c in text]
            if len(values) != n or max(values, default=0) >= ALPHABET:
                self.failures += 1
                self.last_failed[i] = True
                if self.strict:
                    raise ValueError(f"sequence {i} decodes to {len(values)} values, not H * D = {n}")
                continue
            coef = (np.asarray(values, dtype=np.float64) + self._low).reshape(self.horizon, self.action_dim)
            out[i] = torch.from_numpy(idct(coef / self.scale, type=2, norm="ortho", axis=0)).float()
        return out
