"""FASTER (residual-VQ action tokenizer): a chunk is a small single-channel image of patches, coded coarse to fine.

Patchifier: the horizon is cut into ``H / h`` groups of ``h`` steps and the action dimensions into groups by
physical meaning (``dim_groups``, e.g. MetaWorld's position ``[0, 1, 2]`` and gripper ``[3]``); each group is
zero-padded to the widest (``w`` dims), so the chunk becomes an image ``[H, G·w]`` of ``P = (H / h)·G`` patches
of ``h × w``. Encoder: a convolutional patch stem (one ``Conv2d`` with kernel = stride = the patch) and
transformer layers over the patches. Residual VQ (vector-quantize-pytorch's ``ResidualVQ``, EMA codebooks,
dead-code replacement, quantizer dropout) writes each patch latent as ``N_c`` ids, coarse to fine. Decoder:
transformer layers over the quantised patch latents and a linear head back to the patch pixels.

Ids are ordered **codebook-first**: all patches' level-1 ids, then all level-2 ids, ... — ``K = N_c · P``. A
prefix of whole levels (``P``, ``2P``, ..., ``K`` ids) decodes, coarse to fine (:attr:`prefix_lengths`); other
prefix lengths do not. Loss: the reconstruction error in time + ``dct_weight`` · the error of the chunk's
orthonormal DCT-II over time (a fixed matrix: differentiable and one matmul) + the codebook commitment loss; the
errors are squared by default (``recon_loss="mse"``) and L1 as in the paper with :data:`FASTER_PAPER`.

Examples:
    >>> import torch
    >>> from torchrl_oat.normalize import ActionNormalizer
    >>> tok = FASTERTokenizer(ActionNormalizer(-torch.ones(4), torch.ones(4)), horizon=32, width=32,
    ...                       patch_steps=16, dim_groups=((0, 1, 2), (3,)), levels=2, codebook_size=64)
    >>> tok.num_tokens, tok.prefix_lengths  # 2 time patches x 2 groups, 2 levels
    (8, (4, 8))
    >>> ids = tok.encode(torch.rand(3, 32, 4) * 2 - 1)
    >>> ids.shape, tok.decode(ids[:, :4]).shape  # level 1 alone decodes
    (torch.Size([3, 8]), torch.Size([3, 32, 4]))
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn
from vector_quantize_pytorch import ResidualVQ

from torchrl_oat.config import make_config
from torchrl_oat.normalize import ActionNormalizer
from torchrl_oat.tokenizers.base import ChunkTokenizer
from torchrl_oat.transformer import Block, ff_width

DIM_GROUPS: dict[str, tuple[tuple[int, ...], ...]] = {
    "metaworld": ((0, 1, 2), (3,)),  # end-effector position, gripper
    "robosuite": ((0, 1, 2), (3, 4, 5), (6,)),  # OSC_POSE: position, rotation, gripper
}
"""Action-dimension groups by physical meaning, per simulator suite (``dim_groups`` defaults per suite)."""
RECON_LOSSES = ("mse", "l1")
"""The reconstruction error norms :class:`FASTERConfig` takes (``recon_loss``)."""
FASTER_PAPER = {"recon_loss": "l1"}
"""The fields that give the FASTER paper's loss (L1 in time and of the DCT) instead of this package's default
squared error (16-19% lower validation MSE at the same budget on MetaWorld MT4, docs/faster.md)."""


def dct_matrix(length: int) -> torch.Tensor:
    """The orthonormal DCT-II basis ``[length, length]``: ``dct_matrix(n) @ x`` is ``scipy.fft.dct(x, norm="ortho")``
    along the first axis (and ``.T`` inverts it).

    Examples:
        >>> m = dct_matrix(8)
        >>> torch.allclose(m @ m.T, torch.eye(8), atol=1e-6)
        True
    """
    n = torch.arange(length, dtype=torch.float64)
    basis = torch.cos(math.pi / length * (n[None, :] + 0.5) * n[:, None])  # [frequency, time]
    basis[0] *= 1 / math.sqrt(2)
    return (basis * math.sqrt(2 / length)).float()


@dataclass(frozen=True)
class FASTERConfig:
    """FASTER's hyper-parameters; the defaults give 8 tokens for a 32-step chunk (2 time patches x 2 dimension
    groups x 2 levels with MetaWorld's groups); ``patch_steps=8, levels=3`` gives 24."""

    patch_steps: int = 16
    """``h``: steps per patch (divides ``H``)."""
    dim_groups: tuple[tuple[int, ...], ...] | None = None
    """Action-dimension groups (each dimension in exactly one); ``None``: one group of all dims
    (:data:`DIM_GROUPS` has the suites')."""
    levels: int = 2
    """``N_c``: residual quantization levels."""
    codebook_size: int = 1024
    """Codes per level (``V``)."""
    code_dim: int = 8
    """Codebook vector size (the latent is projected to it)."""
    width: int = 128
    """Model width ``d``."""
    encoder_depth: int = 2
    """Transformer layers after the patch stem."""
    decoder_depth: int = 2
    """Decoder transformer layers."""
    heads: int = 4
    """Attention heads."""
    recon_loss: str = "mse"
    """Reconstruction error norm: ``"mse"`` (squared error; the DCT is orthonormal, so its squared error equals the
    time one's and the loss is ``(1 + dct_weight)`` · MSE) or ``"l1"`` (the paper's: L1 in time + ``dct_weight`` ·
    L1 of the DCT; :data:`FASTER_PAPER`)."""
    dct_weight: float = 1.0
    """Weight of the loss on the DCT coefficients."""
    commitment: float = 0.25
    """Commitment loss weight."""
    ema_decay: float = 0.95
    """EMA decay of the codebooks."""
    dead_code_ratio: float = 0.1
    """A code whose EMA usage falls below this share of the mean usage is replaced by a batch vector."""
    quantize_dropout: bool = True
    """Train with quantizer dropout (one random number of kept levels per step), so that level prefixes
    decode well."""

    def __post_init__(self):
        if self.dim_groups is not None:
            object.__setattr__(self, "dim_groups", tuple(tuple(int(i) for i in g) for g in self.dim_groups))
        if self.recon_loss not in RECON_LOSSES:
            raise ValueError(f"recon_loss must be one of {RECON_LOSSES}, got {self.recon_loss!r}")
        if self.patch_steps < 1 or self.levels < 1 or self.codebook_size < 2:
            raise ValueError(f"patch_steps and levels must be >= 1 and codebook_size >= 2, got {self.patch_steps}, "
                             f"{self.levels}, {self.codebook_size}")


class FASTERTokenizer(ChunkTokenizer):
    """FASTER (``kind="faster"``).

    Args:
        normalizer: the action normaliser (``D = normalizer.action_dim``).
        horizon: ``H`` (a multiple of ``patch_steps``).
        config: a :class:`FASTERConfig` (default: the 8-token CPU defaults).
        **fields: :class:`FASTERConfig` fields to override.

    Shape:
        - ``encode``: ``[*B, H, D]`` → ``[*B, K]``, ``K = levels · (H / h) · G``, codebook-first;
          ``decode``: ``[*B, k]`` → ``[*B, H, D]`` for ``k`` in :attr:`prefix_lengths`.
    """

    kind = "faster"
    learned = True
    saved_before = {"recon_loss": "l1"}  # files saved before the field existed trained L1 losses

    def __init__(self, normalizer: ActionNormalizer, horizon: int = 32, config: FASTERConfig | None = None,
                 **fields):
        cfg = make_config(FASTERConfig, config, fields, "FASTERTokenizer")
        super().__init__(normalizer, horizon, asdict(cfg))
        D = self.action_dim
        groups = cfg.dim_groups or (tuple(range(D)),)
        flat = sorted(i for g in groups for i in g)
        if flat != list(range(D)) or any(len(g) == 0 for g in groups):
            raise ValueError(f"dim_groups must split the {D} action dimensions into non-empty groups, each "
                             f"dimension once; got {[list(g) for g in groups]}")
        if horizon % cfg.patch_steps:
            raise ValueError(f"horizon {horizon} is not a multiple of patch_steps {cfg.patch_steps}")
        self.h, self.w, self.G = cfg.patch_steps, max(len(g) for g in groups), len(groups)
        self.T = horizon // self.h  # time patches
        self.P, self.levels, self.codebook_size = self.T * self.G, cfg.levels, cfg.codebook_size
        self.dct_weight, self.commitment, self.recon_loss = cfg.dct_weight, cfg.commitment, cfg.recon_loss
        # image column of each (group, slot); padding slots point at a zero column D
        columns = [list(g) + [D] * (self.w - len(g)) for g in groups]
        self.register_buffer("columns", torch.tensor(columns).reshape(-1), persistent=False)  # [G * w]
        inverse = [next(gi * self.w + j for gi, g in enumerate(groups) for j, i in enumerate(g) if i == dim)
                   for dim in range(D)]
        self.register_buffer("inverse", torch.tensor(inverse), persistent=False)  # [D]: image column per dim
        self.register_buffer("dct", dct_matrix(horizon), persistent=False)  # [H, H]
        d = cfg.width
        self.stem = nn.Conv2d(1, d, kernel_size=(self.h, self.w), stride=(self.h, self.w))
        self.pos = nn.Parameter(torch.randn(self.P, d) * 0.02)  # [P, d], patches in (time, group) order
        self.encoder = nn.ModuleList(Block(d, cfg.heads, ff_width(d)) for _ in range(cfg.encoder_depth))
        self.enc_norm = nn.LayerNorm(d)
        self.to_code = nn.Linear(d, cfg.code_dim)
        self.rvq = ResidualVQ(dim=cfg.code_dim, num_quantizers=cfg.levels, codebook_size=cfg.codebook_size,
                              decay=cfg.ema_decay, commitment_weight=cfg.commitment,
                              dead_code_threshold_ratio=cfg.dead_code_ratio,
                              quantize_dropout=cfg.quantize_dropout)
        self.from_code = nn.Linear(cfg.code_dim, d)
        self.dec_pos = nn.Parameter(torch.randn(self.P, d) * 0.02)
        self.decoder = nn.ModuleList(Block(d, cfg.heads, ff_width(d)) for _ in range(cfg.decoder_depth))
        self.dec_norm = nn.LayerNorm(d)
        self.head = nn.Linear(d, self.h * self.w)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    @property
    def num_tokens(self) -> int:
        return self.levels * self.P

    @property
    def vocab_size(self) -> int:
        return self.codebook_size

    @property
    def prefix_lengths(self) -> tuple[int, ...]:
        """Whole levels: ``P, 2P, ..., K`` ids decode (coarse to fine)."""
        return tuple(self.P * q for q in range(1, self.levels + 1))

    # -- patches -------------------------------------------------------------------------------------
    def patchify(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised chunk ``[B, H, D]`` → image ``[B, 1, H, G·w]`` (padding columns are 0)."""
        padded = F.pad(x, (0, 1))  # column D is zeros
        return padded[..., self.columns][:, None]

    def unpatchify(self, patches: torch.Tensor) -> torch.Tensor:
        """Patch pixels ``[B, P, h·w]`` (patches in (time, group) order) → chunk ``[B, H, D]``."""
        B = patches.shape[0]
        image = patches.view(B, self.T, self.G, self.h, self.w).permute(0, 1, 3, 2, 4).reshape(B, -1, self.G * self.w)
        return image[..., self.inverse]

    # -- model ---------------------------------------------------------------------------------------
    def latents(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised chunk ``[B, H, D]`` → patch latents ``[B, P, code_dim]`` (before quantization)."""
        h = self.stem(self.patchify(x)).flatten(2).transpose(1, 2) + self.pos  # [B, P, d]: (time, group) order
        for block in self.encoder:
            h = block(h)
        return self.to_code(self.enc_norm(h))

    def quantize(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Latents ``[B, P, c]`` → (quantised ``[B, P, c]``, level ids ``[B, P, N_c]`` (-1 where dropped in
        training), commitment loss) — in fp32, outside autocast (codebook distances and EMA updates)."""
        with torch.autocast(z.device.type, enabled=False):
            quantized, ids, commit = self.rvq(z.float())
        return quantized, ids, commit.sum()

    def reconstruct(self, quantized: torch.Tensor) -> torch.Tensor:
        """Quantised latents ``[B, P, c]`` → normalised chunk ``[B, H, D]``."""
        h = self.from_code(quantized) + self.dec_pos
        for block in self.decoder:
            h = block(h)
        return self.unpatchify(self.head(self.dec_norm(h)).float())

    def loss(self, x: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        """The error in time + ``dct_weight`` · the error of the DCT (both L1, or both squared: ``recon_loss``)
        + commitment, on a normalised batch ``[B, H, D]``."""
        quantized, _, commit = self.quantize(self.latents(x))
        err = self.reconstruct(quantized) - x  # [B, H, D]
        dct_err = self.dct @ err  # the DCT is linear: DCT(x̂) - DCT(x) = DCT(x̂ - x)
        if self.recon_loss == "l1":
            time_loss, dct_loss = err.abs().mean(), dct_err.abs().mean()
        else:
            time_loss, dct_loss = err.pow(2).mean(), dct_err.pow(2).mean()
        loss = time_loss + self.dct_weight * dct_loss + commit
        name = self.recon_loss
        return loss, {name: time_loss.item(), f"dct_{name}": dct_loss.item(), "commit": commit.item()}

    # -- ChunkTokenizer ------------------------------------------------------------------------------
    def _encode(self, x: torch.Tensor) -> torch.Tensor:
        training = self.rvq.training
        self.rvq.eval()  # encoding only reads the codebooks: no quantizer dropout, no EMA update, in any mode
        try:
            _, ids, _ = self.quantize(self.latents(x))  # [B, P, N_c]
        finally:
            self.rvq.train(training)
        return ids.transpose(1, 2).reshape(x.shape[0], -1)  # codebook-first: level 1 of every patch first

    def _decode(self, ids: torch.Tensor) -> torch.Tensor:
        B, k = ids.shape
        levels = ids.view(B, k // self.P, self.P).transpose(1, 2)  # [B, P, q]
        if k < self.num_tokens:  # the finer levels are absent: the library reads -1 as "dropped"
            levels = F.pad(levels, (0, self.levels - k // self.P), value=-1)
        quantized = self.rvq.get_output_from_indices(levels)  # [B, P, c]
        return self.reconstruct(quantized)
