"""TokenPolicy: shapes for every tokenizer, KV cache, exploration modes, log-probs, special ids; TokenBCLoss."""

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_oat import keys
from torchrl_oat.checkpoint import module_from_payload, module_payload
from torchrl_oat.normalize import ActionNormalizer
from torchrl_oat.objectives import IGNORE, TokenBCLoss, token_targets
from torchrl_oat.policy import FILE_FORMAT, LOG_PROB_KEY, PAD, TOKEN_LOG_PROB_KEY, TokenPolicy
from torchrl_oat.tokenizers.factory import build_tokenizer
from torchrl_oat.training import TrainConfig, fit

O, T = 6, 3


def obs(batch=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict({keys.OBS_HISTORY: torch.randn(batch, 2, O, generator=g),
                       keys.TASK: torch.eye(T)[torch.arange(batch) % T]}, [batch])


def small(vocab=50, K=8, **kw):
    torch.manual_seed(0)
    return TokenPolicy(obs_dim=O, num_tasks=T, vocab_size=vocab, num_tokens=K, width=32, depth=2, **kw).eval()


@pytest.mark.parametrize("kind", ["oat", "oatx", "quest", "faster", "bin", "fast"])
def test_shapes_for_every_tokenizer(kind):
    norm = ActionNormalizer(-torch.ones(2), torch.ones(2))
    sizes = {"faster": {"width": 32, "patch_steps": 4, "codebook_size": 64}}
    tok = build_tokenizer(kind, norm, 8, **sizes.get(kind, {"width": 32} if kind in ("oat", "oatx", "quest") else {}))
    tok.fit(torch.cumsum(torch.randn(64, 8, 2) * 0.1, 1).clamp(-1, 1))
    policy = TokenPolicy(obs_dim=O, num_tasks=T, vocab_size=tok.vocab_size, num_tokens=tok.num_tokens,
                         variable_length=tok.variable_length, width=32, depth=1)
    out = policy(obs(5))
    ids = out[keys.ACTION_TOKENS_KEY]
    assert ids.shape == (5, tok.num_tokens) and ids.dtype == torch.long
    assert out[TOKEN_LOG_PROB_KEY].shape == (5, tok.num_tokens) and out[LOG_PROB_KEY].shape == (5,)
    assert tok.decode(ids).shape == (5, 8, 2)  # every emitted sequence is a valid tokenizer input


def test_kv_cache_matches_uncached_sampling():
    policy = small()
    for greedy in (False, True):
        torch.manual_seed(3)
        cached = policy.sample(obs(), greedy=greedy)
        torch.manual_seed(3)
        uncached = policy.sample(obs(), greedy=greedy, use_cache=False)
        assert torch.equal(cached[0], uncached[0])
        torch.testing.assert_close(cached[1], uncached[1], atol=1e-5, rtol=1e-5)


def test_deterministic_mode_is_reproducible_and_greedy():
    policy = small()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        a = policy(obs())[keys.ACTION_TOKENS_KEY]
        torch.manual_seed(123)
        b = policy(obs())[keys.ACTION_TOKENS_KEY]
    assert torch.equal(a, b)
    logits = policy.logits(obs().set(keys.ACTION_TOKENS_KEY, a))
    assert torch.equal(logits.argmax(-1), a)  # each id is the argmax given the ids before it


def test_random_mode_samples_and_is_seeded():
    policy = small(top_k=0, temperature=2.0)
    with set_exploration_type(ExplorationType.RANDOM):
        torch.manual_seed(0)
        a = policy(obs(16))[keys.ACTION_TOKENS_KEY]
        torch.manual_seed(0)
        b = policy(obs(16))[keys.ACTION_TOKENS_KEY]
        c = policy(obs(16))[keys.ACTION_TOKENS_KEY]
    assert torch.equal(a, b) and not torch.equal(a, c)


@pytest.mark.parametrize("block_size", [1, 4])
def test_greedy_after_draws_the_first_ids_and_takes_the_argmax_after_them(block_size):
    policy = small(vocab=50, block_size=block_size)
    draw = {}
    for m in (None, 0, 2, 8):
        torch.manual_seed(5)
        draw[m] = policy.sample(obs(16), greedy=False, greedy_after=m)[0]
    greedy = policy.sample(obs(16), greedy=True)[0]
    assert torch.equal(draw[0], greedy) and torch.equal(draw[8], draw[None])
    ids = draw[2]
    assert torch.equal(ids[:, :2], draw[None][:, :2]), "the first ids are drawn from the same random stream"
    assert not torch.equal(ids, draw[None]) and not torch.equal(ids, greedy)
    logits = policy.logits(obs(16).set(keys.ACTION_TOKENS_KEY, ids))
    assert torch.equal(logits[:, 2:].argmax(-1), ids[:, 2:]), "each later id is the argmax given the ids before it"
    with set_exploration_type(ExplorationType.RANDOM):
        torch.manual_seed(5)
        assert torch.equal(policy.with_prefix(8, greedy_after=2)(obs(16))[keys.ACTION_TOKENS_KEY], ids)
    for bad in (-1, 9):
        with pytest.raises(ValueError, match="greedy_after must be in"):
            policy.with_prefix(8, greedy_after=bad)


@pytest.mark.parametrize("variable_length", [False, True])
def test_sampled_log_prob_equals_get_dist(variable_length):
    policy = small(variable_length=variable_length)
    if variable_length:  # make EOS likely so that sequences end early
        with torch.no_grad():
            policy.embed.weight[policy.eos] *= 40
    torch.manual_seed(1)
    out = policy(obs(32), num_tokens=6)
    dist = policy.get_dist(out)
    lp = dist.log_prob(out[keys.ACTION_TOKENS_KEY])
    torch.testing.assert_close(lp, out[TOKEN_LOG_PROB_KEY], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(lp.sum(-1), out[LOG_PROB_KEY], atol=1e-5, rtol=1e-5)
    if variable_length:
        assert (out[keys.ACTION_TOKENS_KEY] == PAD).any()


def test_special_ids_are_never_emitted():
    policy = small(vocab=20, top_k=0, temperature=5.0, variable_length=True)
    with torch.no_grad():  # a BOS-like input row that would dominate a head that scored it
        policy.embed.weight[policy.bos] = 100.0
    ids = policy(obs(256), num_tokens=8)[keys.ACTION_TOKENS_KEY]
    valid = ids[ids != PAD]
    assert valid.min() >= 0 and valid.max() < 20  # neither BOS (21) nor EOS (20) is written
    pad = ids == PAD
    assert not (pad[:, :-1] & ~pad[:, 1:]).any()  # PAD only as a suffix


def test_prefix_lengths_and_bad_input():
    policy = small()
    assert policy(obs(), num_tokens=3)[keys.ACTION_TOKENS_KEY].shape == (4, 3)
    actor = policy.with_prefix(2)
    assert actor(obs())[keys.ACTION_TOKENS_KEY].shape == (4, 2) and actor.num_tokens == 8
    assert policy(obs())[keys.ACTION_TOKENS_KEY].shape == (4, 8)  # the policy itself is unchanged
    with pytest.raises(ValueError, match="num_tokens"):
        policy.with_prefix(9)
    with pytest.raises(ValueError, match="num_tokens"):
        policy(obs(), num_tokens=9)
    with pytest.raises(ValueError, match="observation_history"):
        policy(TensorDict({keys.OBS_HISTORY: torch.zeros(2, 3, O), keys.TASK: torch.zeros(2, T)}, [2]))
    with pytest.raises(ValueError, match="temperature"):
        small(temperature=0.0)


def test_save_load_roundtrip(tmp_path):
    policy = small()
    policy.encoder.normalizer.low.fill_(-3.0)
    policy.save(tmp_path / "p.pt")
    again = TokenPolicy.load(tmp_path / "p.pt")
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        assert torch.equal(policy(obs())[keys.ACTION_TOKENS_KEY], again(obs())[keys.ACTION_TOKENS_KEY])
    assert again.encoder.normalizer.low[0] == -3.0
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="checkpoint"):
        TokenPolicy.load(tmp_path / "bad.pt")


def test_token_targets_mark_the_end_and_ignore_the_rest():
    ids = torch.tensor([[1, 2, 3], [4, PAD, PAD]])
    assert token_targets(ids, eos=9).tolist() == [[1, 2, 3], [4, 9, IGNORE]]
    with pytest.raises(ValueError, match="EOS"):
        token_targets(ids, eos=None)


def test_token_bc_loss_decreases_on_a_fixed_batch():
    policy = small(vocab=30, K=4).train()
    g = torch.Generator().manual_seed(0)
    batch = obs(16).set(keys.ACTION_TOKENS_KEY, torch.randint(0, 30, (16, 4), generator=g))
    loss = TokenBCLoss(policy)
    assert set(loss.in_keys) >= {keys.ACTION_TOKENS_KEY, keys.OBS_HISTORY, keys.TASK}
    before = loss(batch)["loss_token_ce"].item()
    fit(loss, lambda: batch, TrainConfig(steps=60, lr=3e-3, warmup=5, progress=False, bf16=False))
    after = loss(batch)
    assert after["loss_token_ce"].item() < 0.5 * before
    assert after["token_accuracy"].item() > 0.5


def test_token_bc_loss_ignores_padding():
    policy = small(vocab=30, K=4, variable_length=True)
    batch = obs(2).set(keys.ACTION_TOKENS_KEY, torch.tensor([[1, 2, PAD, PAD], [3, PAD, PAD, PAD]]))
    loss = TokenBCLoss(policy)(batch)["loss_token_ce"]
    logits = policy.teacher_forced(batch)
    targets = torch.tensor([1, 2, 30, 3, 30])  # EOS = 30 once per sequence, nothing after
    rows = logits[[0, 0, 0, 1, 1], [0, 1, 2, 0, 1]]
    torch.testing.assert_close(loss, torch.nn.functional.cross_entropy(rows, targets))


def test_an_old_format_policy_file_is_refused_by_name(tmp_path):
    from torchrl_oat.checkpoint import write_atomic

    write_atomic({"format": "torchrl_oat.policy/1", "config": {}, "state_dict": {}}, tmp_path / "old.pt")
    with pytest.raises(ValueError, match="old format 'torchrl_oat.policy/1'"):
        TokenPolicy.load(tmp_path / "old.pt")


def test_cached_sampling_equals_the_full_forward_of_the_shared_block():
    """The KV-cache step of the package's transformer block gives the same ids as recomputing the prefix."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    policy = small()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        cached, _ = policy.sample(obs(), use_cache=True)
        full, _ = policy.sample(obs(), use_cache=False)
    assert torch.equal(cached, full)
    with torch.no_grad():
        logits = policy.teacher_forced(obs(), cached)  # the sampled (greedy) ids are each position's argmax
    top = logits[..., : policy.num_outputs].argmax(-1)
    assert torch.equal(top, cached)


# -- block-wise autoregressive decoding (BAR) ---------------------------------------------------------
@pytest.mark.parametrize(("b", "position_vocab"), [(2, False), (4, False), (8, False), (1, True), (4, True)])
def test_bar_cached_sampling_equals_uncached_and_get_dist(b, position_vocab):
    """Also with one id table per position (``position_vocab``), id by id and block-wise."""
    policy = small(block_size=b, position_vocab=position_vocab)
    tables = 8 if position_vocab else 1
    assert policy.embed.num_embeddings == tables * 50 + 1 and policy.heads().shape == (tables, 50, 32)
    for k in (8, 6, 3):  # whole blocks and a partial last block
        for greedy in (False, True):
            torch.manual_seed(5)
            cached = policy.sample(obs(), k, greedy=greedy)
            torch.manual_seed(5)
            uncached = policy.sample(obs(), k, greedy=greedy, use_cache=False)
            assert torch.equal(cached[0], uncached[0])
            torch.testing.assert_close(cached[1], uncached[1], atol=1e-5, rtol=1e-5)
    out = policy(obs(6))
    recomputed = policy.get_dist(out).log_prob(out[keys.ACTION_TOKENS_KEY])
    torch.testing.assert_close(recomputed, out[TOKEN_LOG_PROB_KEY], atol=1e-5, rtol=1e-5)


def test_bar_predicts_a_block_from_the_earlier_blocks_only():
    policy = small(block_size=4)
    ids = torch.randint(50, (3, 8))
    base = policy.teacher_forced(obs(3), ids)
    changed = ids.clone()
    changed[:, 5] = (changed[:, 5] + 1) % 50  # an id of the second block
    again = policy.teacher_forced(obs(3), changed)
    torch.testing.assert_close(again, base)  # no position reads an id of its own block or later
    changed[:, 2] = (changed[:, 2] + 1) % 50  # an id of the first block: the second block's predictions move
    moved = policy.teacher_forced(obs(3), changed)
    torch.testing.assert_close(moved[:, :4], base[:, :4])
    assert not torch.allclose(moved[:, 4:], base[:, 4:])


def test_bar_with_block_size_one_is_the_plain_model():
    plain, bar = small(), small(block_size=1)
    ids = torch.randint(50, (3, 8))
    torch.testing.assert_close(bar.teacher_forced(obs(3), ids), plain.teacher_forced(obs(3), ids))


def test_bad_block_sizes_raise():
    with pytest.raises(ValueError, match="does not divide"):
        small(block_size=3)
    with pytest.raises(ValueError, match="fixed-length"):
        small(block_size=2, variable_length=True)
    with pytest.raises(ValueError, match="block_size"):
        small(block_size=0)


# -- one id table per position -------------------------------------------------------------------------------
def test_position_vocab_gives_each_position_its_own_rows():
    """Id j read at position p is row p * V + j, and position p is scored by its own rows only."""
    policy = small(position_vocab=True)
    g = torch.Generator().manual_seed(0)
    ids = torch.randint(50, (3, 8), generator=g)
    # a random shift, not a constant one: the output norm centres the states, so a constant added to a row
    # would move its logit by rounding only
    shift = torch.randn(32, generator=g)
    base = policy.teacher_forced(obs(3), ids)
    with torch.no_grad():
        policy.embed.weight[2 * 50 + ids[0, 2]] += shift  # id at position 2, as position 2 reads and scores it
    moved = policy.teacher_forced(obs(3), ids)
    torch.testing.assert_close(moved[:, :2], base[:, :2])  # positions 0, 1: neither read nor scored there
    assert not torch.allclose(moved[0, 2], base[0, 2])  # scored at position 2
    assert not torch.allclose(moved[0, 3:], base[0, 3:])  # read as the input after it
    with torch.no_grad():  # the same id's row of another position leaves this sequence's position 2 alone
        policy.embed.weight[5 * 50 + ids[0, 2]] += shift
    torch.testing.assert_close(policy.teacher_forced(obs(3), ids)[:, :5], moved[:, :5])
    with pytest.raises(ValueError, match="position_vocab needs fixed-length"):
        small(position_vocab=True, variable_length=True)


# -- learned adaptive depth: the stop head ------------------------------------------------------------------
def stop_policy(init, lengths=(1, 2, 4), reads="next", **kw):
    torch.manual_seed(0)
    plain = TokenPolicy(obs_dim=5, num_tasks=2, vocab_size=50, num_tokens=8, width=32, depth=1, **kw)
    return plain, plain.with_stop_head(lengths, init, reads)


def stop_obs(n=64):
    g = torch.Generator().manual_seed(1)
    return TensorDict({keys.OBS_HISTORY: torch.randn(n, 2, 5, generator=g), keys.TASK: torch.eye(2)[[0, 1] * (n // 2)]},
                      [n])


@pytest.mark.parametrize("reads", ["next", "drawn"])
def test_a_never_stopping_head_writes_the_plain_policys_ids(reads):
    plain, never = stop_policy(0.0, reads=reads)
    torch.manual_seed(3)
    a = plain(stop_obs())
    torch.manual_seed(3)
    b = never(stop_obs())
    assert torch.equal(a[keys.ACTION_TOKENS_KEY], b[keys.ACTION_TOKENS_KEY])
    torch.testing.assert_close(a[TOKEN_LOG_PROB_KEY], b[TOKEN_LOG_PROB_KEY])
    assert b["vla_action", "depth"].eq(8).all()
    # no gradient comes out of the impossible stop, and nothing is NaN
    never.get_dist(b).log_prob(b[keys.ACTION_TOKENS_KEY]).sum().backward()
    assert never.stop_head.bias.grad.item() == 0 and torch.isfinite(never.stop_head.weight.grad).all()


@pytest.mark.parametrize("reads", ["next", "drawn"])
@pytest.mark.parametrize("use_cache", [True, False])
def test_stopping_is_recorded_in_the_log_probs_and_get_dist(use_cache, reads):
    _, policy = stop_policy(0.3, reads=reads)
    ids, logps = policy.sample(stop_obs(2000), use_cache=use_cache)
    depth = (ids != PAD).sum(-1)
    assert set(depth.unique().tolist()) == {1, 2, 4, 8}
    assert (ids[:, :1] != PAD).all() and ((ids == PAD).long().diff(dim=-1) >= 0).all()  # PAD is a suffix
    shares = torch.stack([(depth == d).float().mean() for d in (1, 2, 4, 8)])  # 0.3, 0.21, 0.147, 0.343
    torch.testing.assert_close(shares, torch.tensor([0.3, 0.21, 0.147, 0.343]), atol=0.035, rtol=0)
    td = stop_obs(2000).set(keys.ACTION_TOKENS_KEY, ids)
    torch.testing.assert_close(policy.get_dist(td).log_prob(ids), logps, atol=2e-5, rtol=0)
    stopped = depth == 1  # the first PAD carries log 0.3, the next id of the others log 0.7 + its own
    torch.testing.assert_close(logps[stopped, 1], torch.full((int(stopped.sum()),), 0.3).log())
    assert (logps[stopped, 2:] == 0).all()


@pytest.mark.parametrize("reads", ["next", "drawn"])
def test_greedy_stops_where_the_head_says_more_likely_than_not(reads):
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        assert stop_policy(0.4, reads=reads)[1](stop_obs())["vla_action", "depth"].eq(8).all()
        assert stop_policy(0.6, reads=reads)[1](stop_obs())["vla_action", "depth"].eq(1).all()
        assert stop_policy(0.6, lengths=(4,), reads=reads)[1](stop_obs())["vla_action", "depth"].eq(4).all()


@pytest.mark.parametrize("reads", ["next", "drawn"])
@pytest.mark.parametrize(("use_cache", "block_size"), [(True, 1), (False, 1), (True, 2)])
def test_a_head_that_reads_its_inputs_is_scored_by_get_dist_as_it_sampled(reads, use_cache, block_size):
    """Weights that make the stop depend on the state (and, reading "drawn", on the id just drawn): the sampled
    log-probs are get_dist's, so PPO's ratio starts at 1."""
    _, policy = stop_policy(0.3, lengths=(2, 4), reads=reads, block_size=block_size)
    with torch.no_grad():
        policy.stop_head.weight.normal_(std=0.15)
    ids, logps = policy.sample(stop_obs(500), use_cache=use_cache)
    depth = (ids != PAD).sum(-1)
    assert set(depth.unique().tolist()) == {2, 4, 8}
    td = stop_obs(500).set(keys.ACTION_TOKENS_KEY, ids)
    torch.testing.assert_close(policy.get_dist(td).log_prob(ids), logps, atol=5e-5, rtol=0)


def test_a_head_reading_the_drawn_id_depends_on_it_and_spends_no_pass_past_its_stop():
    _, policy = stop_policy(0.5, lengths=(1,), reads="drawn")
    with torch.no_grad():  # the stop logit reads only the drawn id's (normalised) row
        policy.stop_head.weight.zero_()
        policy.stop_head.bias.zero_()
        policy.stop_head.weight[0, 32:].normal_()
        stops = F.layer_norm(policy.embed.weight[:50], (32,)) @ policy.stop_head.weight[0, 32:] > 0  # [V]
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = policy(stop_obs(64))
    ids, depth = td[keys.ACTION_TOKENS_KEY], td["vla_action", "depth"]
    assert torch.equal(depth, torch.where(stops[ids[:, 0]], 1, 8)) and 0 < (depth == 1).sum() < 64
    calls = []
    step = policy.blocks[0].step
    policy.blocks[0].step = lambda *a, **kw: calls.append(1) or step(*a, **kw)
    for row in range(8):  # a decision that stops after one id ran one pass
        calls.clear()
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            first = policy(stop_obs(8)[row : row + 1])[keys.ACTION_TOKENS_KEY][0, 0]
        assert len(calls) == (1 if stops[first] else 8)


def test_the_stop_head_saves_loads_and_refuses_bad_settings(tmp_path):
    plain, policy = stop_policy(0.2)
    policy.save(tmp_path / "p.pt")
    loaded = TokenPolicy.load(tmp_path / "p.pt")
    assert loaded.stop_lengths == (1, 2, 4) and torch.equal(loaded.stop_head.bias, policy.stop_head.bias)
    with pytest.raises(ValueError, match="stop head already"):
        policy.with_stop_head((1,))
    with pytest.raises(ValueError, match=r"stop_lengths must lie in \[1, 8\)"):
        plain.with_stop_head((0, 8))
    with pytest.raises(ValueError, match="multiples of the block size"):
        stop_policy(0.1, lengths=(2, 3), block_size=2)
    with pytest.raises(ValueError, match="stop_init must lie in"):
        plain.with_stop_head((1,), init=1.0)
    with pytest.raises(ValueError, match="stop_reads must be one of"):
        plain.with_stop_head((1,), reads="last")
    drawn = plain.with_stop_head((2,))
    drawn.save(tmp_path / "d.pt")
    assert TokenPolicy.load(tmp_path / "d.pt").stop_head.reads == "drawn"  # the default of a new head
    old = module_payload(policy, FILE_FORMAT)  # a head saved before stop_reads existed read "next"
    old["config"] = {k: v for k, v in old["config"].items() if k != "stop_reads"}
    assert module_from_payload(TokenPolicy, old, FILE_FORMAT).stop_head.reads == "next"
    with pytest.raises(ValueError, match="fixed-length ids"):
        TokenPolicy(obs_dim=5, num_tasks=2, vocab_size=50, num_tokens=8, variable_length=True, stop_lengths=(2,))
    from torchrl_oat.depth import ConfidenceRule
    with pytest.raises(ValueError, match="learned stop head"):
        policy.sample(stop_obs(), stop=ConfidenceRule(0.5).bind(plain))
