"""Behaviour cloning: policies built for a tokenizer, BC data, trained weights returned."""

import torch

from torchrl_oat import keys
from torchrl_oat.bc import bc_data, build_policy, train_policy
from torchrl_oat.chunk_policy import NORMALIZED_CHUNK_KEY, ChunkPolicy
from torchrl_oat.policy import PAD, TokenPolicy
from torchrl_oat.tokenizer_training import train_tokenizer
from torchrl_oat.training import TrainConfig
from torchrl_oat.windows import DemoWindows

CFG = TrainConfig(steps=40, lr=3e-3, warmup=2, progress=False, bf16=False)


def test_bc_data_holds_the_targets(mw_demos):
    windows = DemoWindows(mw_demos)
    fast = train_tokenizer("fast", windows)
    data = bc_data(windows, fast)
    assert data[keys.ACTION_TOKENS_KEY].shape == (windows.train.shape[0], fast.num_tokens)
    assert (data[keys.ACTION_TOKENS_KEY] == PAD).any()  # variable length: a PAD suffix
    policy = build_policy(windows, fast, width=32, depth=1)
    assert isinstance(policy, TokenPolicy) and policy.eos == fast.vocab_size
    chunk = bc_data(windows, None, "val")
    assert chunk[NORMALIZED_CHUNK_KEY].abs().max() <= 1.0 + 1e-6


def test_train_token_policy_learns_the_demos(mw_demos):
    windows = DemoWindows(mw_demos)
    tok = train_tokenizer("bin", windows)
    data = bc_data(windows, tok)[:256]
    untrained = build_policy(windows, tok, width=32, depth=1)
    policy = train_policy(windows, tok, cfg=CFG, batch_size=64, width=32, depth=1)
    from torchrl_oat.objectives import TokenBCLoss

    before = TokenBCLoss(untrained)(data)["loss_token_ce"].item()
    after = TokenBCLoss(policy)(data)["loss_token_ce"].item()
    assert after < 0.8 * before
    assert not policy.training


def test_train_chunk_policy_returns_the_trained_weights(mw_demos):
    """TorchRL's BCLoss keeps its parameters apart from the module: the returned policy must carry them."""
    windows = DemoWindows(mw_demos)
    torch.manual_seed(0)
    untrained = build_policy(windows, None, width=32)
    torch.manual_seed(0)
    policy = train_policy(windows, None, cfg=CFG, batch_size=64, width=32)
    assert isinstance(policy, ChunkPolicy)
    data = bc_data(windows, None)[:256]
    target = data[NORMALIZED_CHUNK_KEY]

    def mse(p):
        return (p(data.clone())[NORMALIZED_CHUNK_KEY] - target).pow(2).mean().item()

    assert mse(policy) < 0.8 * mse(untrained)
