"""``ChunkTokenizer``: the one interface every action tokenizer (OAT, OAT×, QueST, FASTER, Bin, FAST) implements.

A tokenizer maps raw action chunks ``[*B, H, D]`` to ids ``[*B, K]`` (long) and back. The action normaliser
lives inside it, so both ends speak raw action units; ``encode_normalized`` / ``decode_normalized`` work in
the normalised space that training losses and MSE figures use. Inputs are checked at the boundary: wrong
shapes or dtypes, NaN/inf chunks and ids outside ``[0, V)`` raise a ``ValueError`` that names the problem.

A tokenizer is one artifact: ``save(path)`` writes kind + config + statistics + weights to a single file,
atomically; ``ChunkTokenizer.load(path)`` (or ``load_tokenizer``) restores it bit-exactly.
"""

from __future__ import annotations

import os
from typing import Any, ClassVar

import torch
from torch import nn

from torchrl_oat.checkpoint import cpu_state, read_payload, write_atomic
from torchrl_oat.compiled import Compiled
from torchrl_oat.keys import PAD
from torchrl_oat.normalize import ActionNormalizer

FILE_FORMAT = "torchrl_oat.tokenizer/1"
REGISTRY: dict[str, type[ChunkTokenizer]] = {}


class ChunkTokenizer(nn.Module):
    """Base class: subclasses implement ``_encode(x) -> ids`` and ``_decode(ids) -> x`` in normalised space.

    Args:
        normalizer: the action normaliser fitted on the demos (its ``action_dim`` is ``D``).
        horizon: ``H``, actions per chunk.
        config: the subclass's hyper-parameters (saved with the weights).
    """

    kind: ClassVar[str]
    prefix_decodable: ClassVar[bool] = False
    """Whether any prefix ``ids[..., :k]`` (1 <= k <= K) decodes (OAT)."""
    variable_length: ClassVar[bool] = False
    """Whether sequences may end before ``K`` ids (the rest is ``keys.PAD``); a policy then needs an end id, and
    ``decode`` may fail on some sequences: it then sets ``last_failed [B]`` for the batch it decoded."""
    learned: ClassVar[bool] = False
    """Whether the tokenizer has weights trained by gradient descent (see :mod:`torchrl_oat.training`)."""
    lattice_ids: ClassVar[bool] = False
    """Whether the ids index an FSQ code lattice (OAT, OAT×, QueST): :meth:`id_codes` then gives each id's code."""
    saved_before: ClassVar[dict[str, Any]] = {}
    """Config fields whose default changed after files of this kind were saved without them, with the value such
    a file was trained with: a file that lacks a field is read with this value, not today's default."""

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if "kind" in cls.__dict__:
            REGISTRY[cls.kind] = cls

    def __init__(self, normalizer: ActionNormalizer, horizon: int, config: dict[str, Any]):
        super().__init__()
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        self.normalizer = normalizer
        self._horizon = horizon
        self.config = dict(config)

    # -- sizes ---------------------------------------------------------------------------------------
    @property
    def horizon(self) -> int:
        """``H``: actions per chunk."""
        return self._horizon

    @property
    def action_dim(self) -> int:
        """``D``: action dimensions."""
        return self.normalizer.action_dim

    @property
    def num_tokens(self) -> int:
        """``K``: the (maximum) number of ids per chunk."""
        raise NotImplementedError

    @property
    def vocab_size(self) -> int:
        """``V``: ids lie in ``[0, V)``."""
        raise NotImplementedError

    @property
    def prefix_lengths(self) -> tuple[int, ...]:
        """The id counts a decode takes: ``1..K`` for a prefix-decodable tokenizer, else ``(K,)`` (FASTER: whole
        quantization levels)."""
        return tuple(range(1, self.num_tokens + 1)) if self.prefix_decodable else (self.num_tokens,)

    def id_codes(self) -> torch.Tensor | None:
        """The code vector ``[V, C]`` of every id where the ids index an FSQ code lattice (OAT, OAT×, QueST),
        else ``None``: what code-aware smoothing of a policy's targets measures distances in."""
        if not self.lattice_ids:
            return None
        return self.fsq.ids_to_codes(torch.arange(self.vocab_size, device=self.normalizer.low.device)).float()

    # -- checks --------------------------------------------------------------------------------------
    def check_chunk(self, chunk: torch.Tensor) -> None:
        """Raise ``ValueError`` unless ``chunk`` is a finite float tensor ``[*B, H, D]``."""
        if not isinstance(chunk, torch.Tensor) or not chunk.is_floating_point():
            raise ValueError(f"chunk must be a float tensor, got {getattr(chunk, 'dtype', type(chunk))}")
        if chunk.ndim < 2 or tuple(chunk.shape[-2:]) != (self.horizon, self.action_dim):
            raise ValueError(
                f"chunk must have shape [*B, {self.horizon}, {self.action_dim}] (H, D), got {tuple(chunk.shape)}"
            )
        if not torch.isfinite(chunk).all():
            raise ValueError("chunk contains NaN/inf")

    def check_prefix(self, prefix: int | None) -> None:
        """Raise ``ValueError`` unless a decision may use ``prefix`` ids (``None``: all ``K``): one of
        :attr:`prefix_lengths`."""
        if prefix is None or prefix in self.prefix_lengths:
            return
        if self.prefix_decodable:
            raise ValueError(f"a prefix must hold 1 to {self.num_tokens} ids, got {prefix}")
        if len(self.prefix_lengths) == 1:
            raise ValueError(f"{self.kind} decodes exactly {self.num_tokens} ids (not prefix-decodable), got {prefix}")
        raise ValueError(f"{self.kind} decodes {list(self.prefix_lengths)} ids (whole levels), got {prefix}")

    def check_ids(self, ids: torch.Tensor) -> None:
        """Raise ``ValueError`` unless ``ids`` is an integer tensor ``[*B, k]`` with a valid ``k`` and values.

        A prefix-decodable tokenizer also reads ragged rows: a ``PAD`` suffix marks where each row's prefix ends
        (at least one id per row), as an adaptive-depth policy writes them.
        """
        if not isinstance(ids, torch.Tensor) or ids.is_floating_point() or ids.is_complex() or ids.dtype == torch.bool:
            raise ValueError(f"ids must be an integer tensor, got {getattr(ids, 'dtype', type(ids))}")
        if ids.ndim < 1:
            raise ValueError("ids must have a token dimension [*B, k]")
        self.check_prefix(ids.shape[-1])
        pad = ids == PAD
        if self.prefix_decodable and pad.any():
            check_pad_suffix(pad)
            if pad[..., 0].any():
                raise ValueError("a ragged row must hold at least one id before its PAD suffix")
            ids = ids[~pad]
        if ids.numel() and (ids.min() < 0 or ids.max() >= self.vocab_size):
            raise ValueError(f"ids must lie in [0, {self.vocab_size}), got range [{ids.min()}, {ids.max()}]")

    # -- the interface -------------------------------------------------------------------------------
    def encode_normalized(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised chunk ``[*B, H, D]`` → ids ``[*B, K]`` (long)."""
        self.check_chunk(x)
        batch = x.shape[:-2]
        with torch.no_grad():
            ids = self._encode(x.reshape(-1, self.horizon, self.action_dim).float())
        return ids.reshape(*batch, ids.shape[-1])

    def decode_normalized(self, ids: torch.Tensor, compiled: bool = False) -> torch.Tensor:
        """Ids ``[*B, k]`` → normalised chunk ``[*B, H, D]``, inside [-1, 1] (the demos' action range).
        ``compiled``: decode with :attr:`compiled_decode` (the ids are checked, and :meth:`decode_constants`
        computed, eagerly first)."""
        self.check_ids(ids)
        batch = ids.shape[:-1]
        flat = ids.reshape(-1, ids.shape[-1]).long()
        with torch.no_grad():
            x = self.compiled_decode(flat, *self.decode_constants()) if compiled else self._decode(flat)
        return x.clamp(-1.0, 1.0).reshape(*batch, self.horizon, self.action_dim)

    def encode(self, chunk: torch.Tensor) -> torch.Tensor:
        """Raw chunk ``[*B, H, D]`` → ids ``[*B, K]`` (long)."""
        self.check_chunk(chunk)
        return self.encode_normalized(self.normalizer.normalize(chunk))

    def decode(self, ids: torch.Tensor, compiled: bool = False) -> torch.Tensor:
        """Ids ``[*B, k]`` → raw chunk ``[*B, H, D]``; total: every valid id sequence decodes. ``compiled``: see
        :meth:`decode_normalized`."""
        return self.normalizer.unnormalize(self.decode_normalized(ids, compiled))

    def fit(self, x: torch.Tensor) -> ChunkTokenizer:
        """Fit the data-dependent, non-gradient parts on normalised chunks ``[N, H, D]`` (FAST's BPE)."""
        return self

    def _encode(self, x: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _decode(self, ids: torch.Tensor, *constants: torch.Tensor) -> torch.Tensor:
        """Checked ids ``[B, k]`` → normalised chunk ``[B, H, D]``; ``constants``: :meth:`decode_constants`
        (if not given, computed where needed)."""
        raise NotImplementedError

    def decode_constants(self) -> tuple[torch.Tensor, ...]:
        """Tensors :meth:`_decode` computes from the weights alone (none here), computed eagerly (and kept, where
        the tokenizer caches them) and handed to the compiled decoding as inputs."""
        return ()

    def _decode_checked(self, ids: torch.Tensor, *constants: torch.Tensor) -> torch.Tensor:
        return self._decode(ids, *constants)  # the subclass's, looked up at the call (the compiled one is shared)

    compiled_decode = Compiled(_decode_checked, "the tokenizer's decoding")
    """``_decode`` of checked ids ``[B, k]`` (and :meth:`decode_constants`) compiled by Inductor at its first call
    for each shape (:class:`~torchrl_oat.compiled.Compiled`; eager where compiling fails)."""

    # -- persistence ---------------------------------------------------------------------------------
    def payload(self) -> dict[str, Any]:
        """Kind, config, normaliser statistics and weights (CPU tensors): what :meth:`save` writes."""
        state = cpu_state(self)
        return {"format": FILE_FORMAT, "kind": self.kind, "horizon": self.horizon, "config": self.config,
                "action_dim": self.action_dim, "state_dict": state}

    @classmethod
    def from_payload(cls, payload: dict[str, Any], where: str = "payload") -> ChunkTokenizer:
        """Rebuild a tokenizer from :meth:`payload` (``where`` names its source in errors)."""
        import torchrl_oat.tokenizers  # noqa: F401  (registers every kind)

        kind = payload["kind"]
        if kind not in REGISTRY:
            raise ValueError(f"{where}: unknown tokenizer kind {kind!r}; known: {', '.join(sorted(REGISTRY))}")
        if cls is not ChunkTokenizer and not issubclass(REGISTRY[kind], cls):
            raise ValueError(f"{where} holds a {kind!r} tokenizer, not a {cls.kind!r} one")
        normalizer = ActionNormalizer(torch.zeros(payload["action_dim"]), torch.zeros(payload["action_dim"]))
        tok = REGISTRY[kind](normalizer, payload["horizon"], **(REGISTRY[kind].saved_before | payload["config"]))
        try:
            tok.load_state_dict(payload["state_dict"])
        except RuntimeError as err:
            raise ValueError(f"{where}: weights do not match the {kind!r} config: {err}") from err
        return tok.eval()

    def save(self, path: str | os.PathLike) -> None:
        """Write :meth:`payload` to one file, atomically."""
        write_atomic(self.payload(), path)

    @classmethod
    def load(cls, path: str | os.PathLike) -> ChunkTokenizer:
        """Restore a tokenizer saved with :meth:`save`; ``cls`` other than the base checks the kind."""
        return cls.from_payload(read_payload(path, FILE_FORMAT, "torchrl_oat tokenizer file"), str(path))

    def extra_repr(self) -> str:
        return f"H={self.horizon}, D={self.action_dim}, K={self.num_tokens}, V={self.vocab_size}"


def check_pad_suffix(pad: torch.Tensor) -> None:
    """Raise ``ValueError`` unless ``PAD`` (mask ``pad [*B, k]``) only ever forms a suffix of each row."""
    if (pad[..., :-1] & ~pad[..., 1:]).any():
        raise ValueError(f"PAD ({PAD}) may only form a suffix of a sequence")


def load_tokenizer(path: str | os.PathLike) -> ChunkTokenizer:
    """Load any saved tokenizer (the kind is read from the file)."""
    import torchrl_oat.tokenizers  # noqa: F401  (registers every kind)

    return ChunkTokenizer.load(path)
