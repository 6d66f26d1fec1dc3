"""Behaviour cloning: policies built for a tokenizer, BC data, trained weights returned."""

import torch

from torchrl_oat import keys
from torchrl_oat.bc import bc_data, build_policy, train_policy
from torchrl_oat.chunk_policy import ChunkPolicy
from torchrl_oat.keys import NORMALIZED_CHUNK_KEY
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


def test_code_smoothing_rewards_mass_on_ids_with_nearby_codes():
    import pytest
    from tensordict import TensorDict

    from torchrl_oat.bc import bc_loss
    from torchrl_oat.normalize import ActionNormalizer
    from torchrl_oat.objectives import TokenBCLoss, code_kernel
    from torchrl_oat.tokenizers.factory import build_tokenizer

    tok = build_tokenizer("oat", ActionNormalizer(-torch.ones(4), torch.ones(4)), 32, width=32)
    codes = tok.id_codes()
    assert codes.shape == (1000, 4) and torch.equal(tok.fsq.codes_to_ids(codes), torch.arange(1000))
    policy = TokenPolicy(obs_dim=5, num_tasks=1, vocab_size=1000, num_tokens=8, width=16, depth=1)
    target = 555
    near = int(torch.cdist(codes[target : target + 1], codes)[0].topk(2, largest=False).indices[1])
    far = int(torch.cdist(codes[target : target + 1], codes)[0].argmax())
    batch = TensorDict({keys.OBS_HISTORY: torch.zeros(2, 2, 5), keys.TASK: torch.ones(2, 1),
                        keys.ACTION_TOKENS_KEY: torch.full((2, 8), target)}, [2])

    def loss_when_predicting(loss, wrong):  # the policy puts 90% of each position's mass on `wrong`
        logits = torch.full((2, 8, 1000), -20.0)
        logits[..., wrong], logits[..., target] = 2.2, 0.0
        policy.teacher_forced = lambda td, ids: logits
        return loss(batch)["loss_token_ce"].item()

    smooth = TokenBCLoss(policy, code_smoothing=(0.5, code_kernel(codes, 0.25)))
    assert loss_when_predicting(smooth, near) < loss_when_predicting(smooth, far)
    plain = TokenBCLoss(policy)
    assert loss_when_predicting(plain, near) == pytest.approx(loss_when_predicting(plain, far))
    one_hot = TokenBCLoss(policy, code_smoothing=(1.0, torch.eye(1000)))  # a kernel of no width: plain CE
    assert loss_when_predicting(one_hot, near) == pytest.approx(loss_when_predicting(plain, near), rel=1e-5)
    with pytest.raises(ValueError, match="FSQ code lattice"):
        bc_loss(policy, build_tokenizer("bin", ActionNormalizer(-torch.ones(4), torch.ones(4)), 32), 0.1)
    with pytest.raises(ValueError, match="epsilon"):
        TokenBCLoss(policy, code_smoothing=(1.5, torch.eye(1000)))
    with pytest.raises(ValueError, match=r"\[V, V\]"):
        TokenBCLoss(policy, code_smoothing=(0.1, torch.eye(10)))
    assert isinstance(bc_loss(policy, tok, 0.1), TokenBCLoss)
