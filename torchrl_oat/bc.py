"""Behaviour cloning from demo windows: build a policy for a tokenizer, make its data, train it.

``train_policy(windows, tokenizer)`` builds a :class:`~torchrl_oat.policy.TokenPolicy` sized for the
tokenizer (or, with ``tokenizer=None``, the continuous :class:`~torchrl_oat.chunk_policy.ChunkPolicy`),
tokenizes the train windows once with :class:`~torchrl_oat.transforms.OATTokenize`, and trains it with
:class:`~torchrl_oat.objectives.TokenBCLoss` (TorchRL's ``BCLoss`` with MSE for the continuous baseline)
in the package's one fit loop; it returns the EMA weights.

Examples:
    >>> import tempfile, pathlib
    >>> from torchrl_oat.demos import generate_demos
    >>> from torchrl_oat.tokenizer_training import train_tokenizer
    >>> from torchrl_oat.training import TrainConfig
    >>> from torchrl_oat.windows import DemoWindows
    >>> demos = generate_demos("metaworld", "coffee-pull", episodes=2, progress=False,
    ...                        out=pathlib.Path(tempfile.mkdtemp()) / "d")
    >>> windows = DemoWindows(demos)
    >>> tok = train_tokenizer("bin", windows)
    >>> policy = train_policy(windows, tok, cfg=TrainConfig(steps=3, warmup=1, progress=False), width=32, depth=1)
    >>> type(policy).__name__, policy.num_tokens
    ('TokenPolicy', 128)
"""

from __future__ import annotations

import os
from typing import Any

import torch
from tensordict import TensorDict
from torchrl.objectives import BCLoss

from torchrl_oat import distributed, keys
from torchrl_oat.chunk_policy import ChunkPolicy
from torchrl_oat.device import module_device, resolve_device
from torchrl_oat.normalize import ActionNormalizer
from torchrl_oat.objectives import TokenBCLoss, code_kernel
from torchrl_oat.policy import TokenPolicy
from torchrl_oat.policy_config import TokenPolicyConfig
from torchrl_oat.tokenizers.base import ChunkTokenizer
from torchrl_oat.training import TrainConfig, ema_model, fit
from torchrl_oat.transforms import OATTokenize
from torchrl_oat.windows import DemoWindows, sample_buffer

# 3,000 steps: closed-loop success keeps rising after the held-out ids' cross-entropy turns up (~1,500 steps)
TRAIN_DEFAULTS: dict[str, Any] = {"steps": 3000, "lr": 1e-3, "warmup": 100, "weight_decay": 1e-4}
BATCH_SIZE = 256
ENCODE_BATCH = 4096


def build_policy(windows: DemoWindows, tokenizer: ChunkTokenizer | None, **overrides) -> TokenPolicy | ChunkPolicy:
    """A fresh policy for ``tokenizer``'s ids (``None``: a continuous chunk policy), with the train windows'
    observation statistics inside."""
    obs = windows.train[keys.OBS_HISTORY]  # [N, To, O]
    obs_normalizer = ActionNormalizer.fit(obs.reshape(-1, obs.shape[-1]))
    sizes = {"obs_dim": obs.shape[-1], "num_tasks": windows.train[keys.TASK].shape[-1], "obs_horizon": obs.shape[1],
             "obs_normalizer": obs_normalizer}
    if tokenizer is None:
        width = overrides.get("width", TokenPolicyConfig().width)  # the same backbone width as a token policy
        return ChunkPolicy(**sizes, action_normalizer=ActionNormalizer.fit(windows.train_actions),
                           horizon=windows.horizon, width=width)
    return TokenPolicy(**sizes, vocab_size=tokenizer.vocab_size, num_tokens=tokenizer.num_tokens,
                       variable_length=tokenizer.variable_length, **overrides)


def bc_data(windows: DemoWindows, tokenizer: ChunkTokenizer | None, split: str = "train", *,
            normalizer: ActionNormalizer | None = None) -> TensorDict:
    """The windows of ``split`` with their BC targets: ids at ``("vla_action", "tokens")`` (tokenized once,
    in batches), or for ``tokenizer=None`` the chunk normalised by ``normalizer`` (default: fitted on the train
    actions, as ``build_policy`` does) at ``("vla_action", "chunk_normalized")``."""
    data = {"train": windows.train, "val": windows.val}[split].select(keys.OBS_HISTORY, keys.TASK,
                                                                      keys.ACTION_CHUNK_KEY)
    if tokenizer is None:
        normalizer = normalizer or ActionNormalizer.fit(windows.train_actions)
        data.set(keys.NORMALIZED_CHUNK_KEY, normalizer.normalize(data.get(keys.ACTION_CHUNK_KEY)))
        return data
    tokenize, device = OATTokenize(tokenizer), module_device(tokenizer)
    return torch.cat([tokenize(part.to(device)).cpu() for part in data.split(ENCODE_BATCH)])


CODE_SIGMA = 0.25
"""Width of the code kernel of ``code_smoothing`` (FSQ codes lie in [-1, 1] per dimension, neighbours
0.25–0.5 apart at the default levels)."""


def bc_loss(policy: TokenPolicy | ChunkPolicy, tokenizer: ChunkTokenizer | None = None, code_smoothing: float = 0.0):
    """The BC objective of ``policy``: token cross-entropy (``code_smoothing`` ε > 0: its targets smoothed over
    ids with nearby codes of ``tokenizer``, see :class:`TokenBCLoss`), or MSE on the normalised chunk."""
    if isinstance(policy, TokenPolicy):
        if not code_smoothing:
            return TokenBCLoss(policy)
        codes = tokenizer.id_codes() if tokenizer is not None else None
        if codes is None:
            raise ValueError(f"code smoothing needs a tokenizer whose ids index an FSQ code lattice (oat, oatx, "
                             f"quest), got {getattr(tokenizer, 'kind', None)!r}")
        return TokenBCLoss(policy, code_smoothing=(code_smoothing, code_kernel(codes, CODE_SIGMA)))
    if code_smoothing:
        raise ValueError("code smoothing applies to token policies, not the continuous baseline")
    loss = BCLoss(policy, loss_function="mse")
    loss.set_keys(action=keys.NORMALIZED_CHUNK_KEY)
    return loss


def train_policy(
    windows: DemoWindows,
    tokenizer: ChunkTokenizer | None,
    *,
    cfg: TrainConfig | None = None,
    batch_size: int = BATCH_SIZE,
    checkpoint: str | os.PathLike | None = None,
    resume: bool = False,
    logger=None,
    device: str | torch.device = "cpu",
    code_smoothing: float = 0.0,
    **policy_overrides,
) -> TokenPolicy | ChunkPolicy:
    """Build and behaviour-clone a policy on ``windows``' train split; returns its EMA weights, in eval mode.

    Args:
        windows: the demo windows.
        tokenizer: the trained tokenizer whose ids the policy writes (``None``: the continuous baseline).
        cfg: training hyper-parameters (default ``TrainConfig(**TRAIN_DEFAULTS)``).
        batch_size: windows per step (over all ranks of a ``torchrun`` run).
        checkpoint, resume, logger: see :func:`torchrl_oat.training.fit`.
        device: where the policy trains (the demo buffers stay on the CPU; batches move there).
        code_smoothing: ε of the code-aware target smoothing (see :func:`bc_loss`; 0: plain cross-entropy).
        **policy_overrides: :class:`TokenPolicy` arguments (``width``, ``depth``, ``top_k``...).
    """
    policy = build_policy(windows, tokenizer, **policy_overrides).to(resolve_device(device))
    normalizer = getattr(policy, "action_normalizer", None)  # the continuous policy's own statistics
    buffer = sample_buffer(bc_data(windows, tokenizer, normalizer=normalizer),
                           batch_size=distributed.local_batch(batch_size), balance=windows.balance_tasks)
    val = bc_data(windows, tokenizer, "val", normalizer=normalizer)[:2048] if windows.val.shape[0] else None
    loss = bc_loss(policy, tokenizer, code_smoothing)

    def evaluate(ema_loss, step, seconds):
        return {} if val is None else {k: float(v) for k, v in ema_loss(val.clone()).items()}

    ema = fit(loss, buffer.sample, cfg or TrainConfig(**TRAIN_DEFAULTS), checkpoint=checkpoint, resume=resume,
              logger=logger, log_prefix="policy", evaluate=evaluate, eval_every=500)
    trained = ema_model(ema)
    params = getattr(trained, "actor_network_params", None)  # TorchRL's functional losses (BCLoss) hold the
    if params is not None:  # trained weights apart from the module: write them back into it
        params.detach().to_module(trained.actor_network, inplace=True)
    return trained.actor_network.eval()
