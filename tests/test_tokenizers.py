import math

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from torchrl_oat.normalize import ActionNormalizer
from torchrl_oat.tokenizers import (
    REGISTRY,
    BinTokenizer,
    ChunkTokenizer,
    FASTERTokenizer,
    FASTTokenizer,
    OATTokenizer,
    OATxTokenizer,
    QueSTTokenizer,
    load_tokenizer,
)
from torchrl_oat.tokenizers.fsq import FSQ, saturation
from torchrl_oat.tokenizers.oat import register_mask
from torchrl_oat.tokenizers.oat_config import prefix_lengths, prefix_probabilities, step_weights

KINDS = ["oat", "oatx", "quest", "faster", "bin", "fast"]


def smooth_chunks(n, horizon, dim, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.cumsum(torch.randn(n, horizon, dim, generator=g) * 0.1, dim=1).clamp(-1, 1)


def make(kind, horizon=32, dim=4, num_tokens=8, **config):
    norm = ActionNormalizer(-torch.ones(dim), torch.ones(dim))
    torch.manual_seed(0)
    if kind in ("oat", "oatx", "quest"):
        small = dict(width=32, heads=2, encoder_depth=1, decoder_depth=1)
        if kind == "quest":
            tok = QueSTTokenizer(norm, horizon, **(small | config))
        else:
            tok = REGISTRY[kind](norm, horizon, num_tokens=num_tokens, **(small | config))
        with torch.no_grad():  # leave the zero-initialised heads: an untrained model would decode zeros
            for p in tok.parameters():
                p.add_(torch.randn_like(p) * 0.05)
        return tok
    if kind == "faster":
        tok = FASTERTokenizer(norm, horizon, **({"width": 32, "heads": 2, "encoder_depth": 1, "decoder_depth": 1,
                                                 "patch_steps": 16, "codebook_size": 64} | config))
        with torch.no_grad():
            tok.head.weight.normal_(0, 0.05)
        return tok
    if kind == "bin":
        return BinTokenizer(norm, horizon)
    return FASTTokenizer(norm, horizon).fit(smooth_chunks(300, horizon, dim))


@pytest.fixture(scope="module", params=KINDS)
def tok(request):
    return make(request.param).eval()


# -- FSQ ---------------------------------------------------------------------------------------------
def test_fsq_ids_codes_round_trip_and_range():
    fsq = FSQ([8, 5, 5, 5])
    ids = torch.arange(fsq.vocab_size)
    codes = fsq.ids_to_codes(ids)
    assert torch.equal(fsq.codes_to_ids(codes), ids)
    assert codes.abs().max() <= 1.0
    _, sampled = fsq(torch.randn(1000, 4) * 5)
    assert sampled.dtype == torch.int64 and sampled.min() >= 0 and sampled.max() < 1000
    assert len(codes.unique(dim=0)) == 1000


def test_fsq_straight_through_gradient():
    z = torch.randn(16, 4, requires_grad=True)
    codes, _ = FSQ([8, 5, 5, 5])(z)
    codes.sum().backward()
    assert z.grad is not None and z.grad.abs().sum() > 0


# -- the interface, for every tokenizer -------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["oat", "oatx", "quest", "bin"])
@pytest.mark.parametrize("horizon,dim,num_tokens", [(32, 4, 8), (16, 7, 4), (8, 1, 2)])
def test_shapes_over_a_grid(kind, horizon, dim, num_tokens):
    tok = make(kind, horizon, dim, num_tokens).eval()
    ids = tok.encode(smooth_chunks(5, horizon, dim).reshape(5, 1, horizon, dim))
    assert ids.dtype == torch.int64 and ids.shape == (5, 1, tok.num_tokens)
    if kind in ("oat", "oatx"):
        assert tok.num_tokens == num_tokens
    if kind == "bin":
        assert tok.num_tokens == horizon * dim
    assert tok.decode(ids).shape == (5, 1, horizon, dim)
    assert (tok.horizon, tok.action_dim) == (horizon, dim)


def test_decode_takes_the_compiled_flag_as_the_agent_passes_it(tok):
    """``TokenAgent.chunk`` calls ``decode(ids, compiled)`` positionally, for every kind."""
    ids = tok.encode(smooth_chunks(3, 32, 4, seed=2))
    assert torch.equal(tok.decode(ids, False), tok.decode(ids))


def test_fast_shapes(tok):
    chunks = smooth_chunks(6, 32, 4, seed=1)
    ids = tok.encode(chunks)
    assert ids.dtype == torch.int64 and ids.shape == (6, tok.num_tokens)
    assert tok.decode(ids).shape == (6, 32, 4)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_total_decodability(tok, data):
    lengths = range(1, tok.num_tokens + 1) if tok.variable_length else tok.prefix_lengths
    k = data.draw(st.sampled_from(list(lengths)))
    ids = torch.tensor(data.draw(st.lists(st.integers(0, tok.vocab_size - 1), min_size=k, max_size=k)))
    chunk = tok.decode(ids[None])
    assert chunk.shape == (1, 32, 4) and torch.isfinite(chunk).all()
    assert chunk.min() >= -1 - 1e-6 and chunk.max() <= 1 + 1e-6, "inside the normalised range"


def test_bad_inputs_raise(tok):
    good = smooth_chunks(2, 32, 4)
    ids = tok.encode(good)
    with pytest.raises(ValueError, match="lie in"):
        tok.decode(torch.full_like(ids, tok.vocab_size))
    with pytest.raises(ValueError, match="lie in"):
        tok.decode(torch.full_like(ids, -5))
    with pytest.raises(ValueError, match="integer tensor"):
        tok.decode(ids.float())
    with pytest.raises(ValueError, match="NaN/inf"):
        tok.encode(torch.full((1, 32, 4), float("nan")))
    with pytest.raises(ValueError, match="NaN/inf"):
        tok.encode(torch.full((1, 32, 4), float("inf")))
    with pytest.raises(ValueError, match=r"shape \[\*B, 32, 4\]"):
        tok.encode(torch.zeros(1, 31, 4))
    with pytest.raises(ValueError, match="float tensor"):
        tok.encode(torch.zeros(1, 32, 4, dtype=torch.long))
    with pytest.raises(ValueError, match="ids"):
        tok.decode(torch.zeros(1, tok.num_tokens + 1, dtype=torch.long))


def test_fixed_length_tokenizers_refuse_prefixes():
    for kind in ("quest", "bin"):
        tok = make(kind)
        with pytest.raises(ValueError, match="not prefix-decodable"):
            tok.decode(torch.zeros(1, 2, dtype=torch.long))


@pytest.mark.parametrize("kind", KINDS)
def test_save_load_bit_exact(kind, tmp_path):
    tok = make(kind).eval()
    tok.normalizer = ActionNormalizer(torch.tensor([-2.0, -1, 0, 0]), torch.tensor([2.0, 1, 3, 1e-6]))
    path = tmp_path / f"{kind}.pt"
    tok.save(path)
    again = load_tokenizer(path)
    assert type(again) is type(tok) and again.config == tok.config
    chunks = smooth_chunks(4, 32, 4) * torch.tensor([2.0, 1, 1.5, 0]) + torch.tensor([0, 0, 1.5, 0])
    assert torch.equal(again.encode(chunks), tok.encode(chunks))
    assert torch.equal(again.decode(tok.encode(chunks)), tok.decode(tok.encode(chunks)))
    for (name, a), (_, b) in zip(tok.state_dict().items(), again.state_dict().items(), strict=True):
        if isinstance(a, torch.Tensor):
            assert torch.equal(a, b), name


def test_load_refuses_corrupt_and_foreign_files(tmp_path):
    tok = make("oat")
    path = tmp_path / "oat.pt"
    tok.save(path)
    with pytest.raises(ValueError, match="not a 'bin' one"):
        BinTokenizer.load(path)
    assert isinstance(OATTokenizer.load(path), OATTokenizer)
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])
    with pytest.raises(ValueError, match="corrupted"):
        load_tokenizer(corrupt)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": 1}, foreign)
    with pytest.raises(ValueError, match="not a torchrl_oat tokenizer"):
        ChunkTokenizer.load(foreign)


# -- OAT specifics -----------------------------------------------------------------------------------
def test_register_mask_is_causal_among_registers_and_hides_them_from_actions():
    m = register_mask(4, 3)
    assert m[:4, :4].all() and not m[:4, 4:].any()
    assert m[4:, :4].all()
    assert torch.equal(m[4:, 4:], torch.ones(3, 3, dtype=torch.bool).tril())


def test_encoder_is_causal_over_registers():
    """Changing the chunk cannot change register i's latent through registers j > i: test with ids."""
    tok = make("oat").eval()
    x = smooth_chunks(1, 32, 4)
    h = tok.action_embed(x) + tok.time_embed
    regs = tok.registers.expand(1, -1, -1).clone()
    regs_perturbed = regs.clone()
    regs_perturbed[:, 5:] += 1.0  # later registers changed
    outs = []
    for r in (regs, regs_perturbed):
        y = torch.cat([h, r], 1)
        for block in tok.encoder:
            y = block(y, mask=tok.enc_mask)
        outs.append(y[:, 32:])
    assert torch.allclose(outs[0][:, :5], outs[1][:, :5]) and not torch.allclose(outs[0][:, 5:], outs[1][:, 5:])


def test_prefix_lengths():
    assert prefix_lengths(8, "pow2").tolist() == [1, 2, 4, 8]
    assert prefix_lengths(6, "pow2").tolist() == [1, 2, 4, 6]
    assert prefix_lengths(3, "uniform").tolist() == [1, 2, 3]
    with pytest.raises(ValueError, match="nested_mode"):
        prefix_lengths(8, "random")


def test_nested_dropout_only_masks_a_suffix():
    tok = make("oat").eval()
    codes, _ = tok.latents(smooth_chunks(4, 32, 4))  # [4, K, C]
    keep = torch.tensor([1, 2, 4, 8])
    suffix_changed, prefix_changed = codes.clone(), codes.clone()
    for row, k in enumerate(keep.tolist()):
        suffix_changed[row, k:] = -codes[row, k:] + 0.3
        prefix_changed[row, k - 1] = -codes[row, k - 1] + 0.3
    out = tok.reconstruct(codes, keep)
    assert torch.allclose(tok.reconstruct(suffix_changed, keep), out), "slots >= k are masked"
    assert not torch.allclose(tok.reconstruct(prefix_changed, keep), out), "slots < k are used"
    torch.manual_seed(0)
    assert set(tok.sample_prefix(1000).tolist()) == {1, 2, 4, 8}


def test_oatx_trains_without_nested_dropout(monkeypatch):
    oatx = make("oatx").train()
    assert isinstance(oatx, OATxTokenizer) and not oatx.nested_dropout
    seen = []
    real = oatx.reconstruct
    monkeypatch.setattr(oatx, "reconstruct", lambda codes, keep=None: seen.append(keep) or real(codes, keep))
    oatx.loss(smooth_chunks(8, 32, 4))
    assert seen == [None]


def test_prefix_decoding_ignores_the_suffix():
    tok = make("oat").eval()
    ids = tok.encode(smooth_chunks(3, 32, 4))
    other = ids.clone()
    other[:, 2:] = (other[:, 2:] + 7) % tok.vocab_size
    assert torch.equal(tok.decode(ids[:, :2]), tok.decode(other[:, :2]))
    assert not torch.equal(tok.decode(ids), tok.decode(other))


def test_seeded_tiny_oat_overfits_a_small_batch():
    torch.manual_seed(0)
    tok = make("oat")
    x = smooth_chunks(16, 32, 4)
    opt = torch.optim.AdamW(tok.parameters(), lr=3e-3)
    tok.train()
    first = None
    for _ in range(150):
        loss, _ = tok.loss(x)
        first = first if first is not None else loss.item()
        opt.zero_grad()
        loss.backward()
        opt.step()
    tok.eval()
    mse = ((tok.decode_normalized(tok.encode_normalized(x)) - x) ** 2).mean().item()
    assert mse < 0.2 * first, (first, mse)


def test_seeded_oat_training_is_reproducible_on_two_threads():
    """Two seeded trainings give bitwise the same weights with two torch threads: no op in the loss accumulates its
    gradient in a thread-dependent order (advanced indexing's backward did, in the decoder's per-prefix queries)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        weights = []
        for _ in range(2):
            torch.manual_seed(0)
            tok = make("oat")
            x = smooth_chunks(64, 32, 4)
            opt = torch.optim.AdamW(tok.parameters(), lr=3e-3)
            tok.train()
            for _ in range(10):
                loss, _ = tok.loss(x)
                opt.zero_grad()
                loss.backward()
                opt.step()
            weights.append(tok.state_dict())
    finally:
        torch.set_num_threads(threads)
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])


# -- Bin and FAST ------------------------------------------------------------------------------------
def test_bin_error_is_half_a_bin():
    tok = make("bin")
    x = smooth_chunks(10, 32, 4)
    err = (tok.decode(tok.encode(x)) - x).abs().max().item()
    assert err <= 1 / 256 + 1e-6


def test_fast_round_trip_failures_and_strict():
    tok = make("fast")
    x = smooth_chunks(20, 32, 4, seed=3)
    ids = tok.encode(x)
    assert (ids[:, 0] != -1).all() and ((ids == -1).sum(-1) > 0).any(), "variable length, PAD suffix"
    assert (tok.decode(ids) - x).abs().max() < 0.1
    tok.failures = 0
    out = tok.decode(torch.tensor([[1, 2, 3]]))
    assert tok.failures == 1 and torch.equal(out, torch.zeros(1, 32, 4))
    tok.strict = True
    with pytest.raises(ValueError, match="not H \\* D = 128"):
        tok.decode(torch.tensor([[1, 2, 3]]))
    tok.strict = False
    with pytest.raises(ValueError, match="suffix"):
        tok.decode(torch.tensor([[1, -1, 3]]))


def test_fast_needs_fit():
    tok = FASTTokenizer(ActionNormalizer(-torch.ones(4), torch.ones(4)), 32)
    with pytest.raises(ValueError, match="not fitted"):
        tok.encode(torch.zeros(1, 32, 4))


def test_fast_dct_orders_frequencies_first():
    """A constant chunk only has frequency-0 coefficients: the first D values, then zeros."""
    tok = make("fast")
    coef = tok._coefficients(torch.full((1, 32, 4), 0.5))
    assert (coef[0, :4] == round(0.5 * math.sqrt(32) * 10)).all() and (coef[0, 4:] == 0).all()


def test_prefix_probabilities_follow_the_power():
    lengths = torch.tensor([1, 2, 4, 8])
    assert torch.allclose(prefix_probabilities(lengths, 0.0), torch.full((4,), 0.25))
    assert torch.allclose(prefix_probabilities(lengths, 2.0), torch.tensor([1, 4, 16, 64]) / 85.0)
    tok = make("oat", nested_power=1.0)
    torch.manual_seed(0)
    draws = tok.sample_prefix(20_000)
    shares = torch.stack([(draws == k).float().mean() for k in (1, 2, 4, 8)])
    assert torch.allclose(shares, prefix_probabilities(lengths, 1.0), atol=0.01)
    assert set(tok.sample_prefix(2000, shorter=True).tolist()) == {1, 2, 4}


@pytest.mark.parametrize(("loss", "rows"), [("one", 1), ("full+one", 2), ("all", 4)])
def test_nested_loss_modes_decode_each_sample_at_their_prefixes(loss, rows, monkeypatch):
    tok = make("oat", nested_loss=loss).train()
    prefixes = tok.training_prefixes(5)
    assert prefixes.shape == (rows, 5)
    if loss == "full+one":
        assert (prefixes[0] == 8).all() and (prefixes[1] < 8).all()
    if loss == "all":
        assert prefixes[:, 0].tolist() == [1, 2, 4, 8]
    seen = []
    real = tok.reconstruct
    monkeypatch.setattr(tok, "reconstruct",
                        lambda codes, keep=None: seen.append((codes.shape, keep)) or real(codes, keep))
    loss_value, _ = tok.loss(smooth_chunks(5, 32, 4))
    (shape, keep), = seen
    assert shape == (rows * 5, 8, 4) and keep.shape == (rows * 5,)
    assert loss_value.ndim == 0 and torch.isfinite(loss_value)


def test_nested_warmup_trains_the_full_length_first():
    tok = make("oat", nested_warmup=0.25).train()
    assert tok.training_prefixes(4) is not None, "outside a fit loop the curriculum is over"
    tok.set_progress(0.0)
    assert tok.training_prefixes(4) is None
    tok.set_progress(0.2499)
    assert tok.training_prefixes(4) is None
    tok.set_progress(0.25)
    assert tok.training_prefixes(4).shape == (1, 4)


def test_fit_drives_the_curriculum(monkeypatch):
    from torchrl_oat.training import TrainConfig, fit

    tok = make("oat", nested_warmup=0.5)
    seen = []
    real = tok.training_prefixes
    monkeypatch.setattr(tok, "training_prefixes", lambda b: seen.append(real(b) is None) or real(b))
    fit(tok, lambda: smooth_chunks(4, 32, 4), TrainConfig(steps=6, warmup=1, progress=False))
    assert seen == [True, True, True, False, False, False]


def test_bad_nested_options_raise():
    with pytest.raises(ValueError, match="nested_loss"):
        make("oat", nested_loss="both")
    for bad in (-0.1, 1.0):
        with pytest.raises(ValueError, match="nested_warmup"):
            make("oat", nested_warmup=bad)


@pytest.mark.parametrize("training", [False, True])
def test_decoder_shares_the_constant_first_self_attention(training):
    """The first decoder block's self-attention over the fixed queries is computed once for the whole batch:
    the result (and its gradient) equals running every block on every sample."""
    tok = make("oat").train(training)  # with prefix queries: one shared first half per query set
    dec = tok.decoder
    slots = torch.randn(5, 8, 32, requires_grad=True)
    sets = torch.tensor([0, 7, 7, 3, 0])
    x = dec.queries + dec.query_offsets[sets]  # [5, H, d]
    for block in dec.blocks:
        x = block(x, mask=dec.mask, context=slots)
    plain = dec.head(dec.norm(x))
    fast = dec(slots, query_set=sets)
    assert torch.allclose(fast, plain, atol=1e-6)
    (g_plain,) = torch.autograd.grad(plain.square().sum(), slots)
    (g_fast,) = torch.autograd.grad(fast.square().sum(), slots)
    assert torch.allclose(g_fast, g_plain, atol=1e-5)


@pytest.mark.parametrize("keys", [8, 40])
def test_training_attention_equals_sdpa_in_either_score_layout(keys):
    """Few keys (cross-attention to the slots) take the keys-first score layout, many keys the plain one; both
    match ``scaled_dot_product_attention`` with the same additive mask, forward and backward."""
    import torch.nn.functional as F

    from torchrl_oat.transformer import SHORT_KEYS, Attention

    assert (keys < SHORT_KEYS) == (keys == 8)  # one case per layout
    torch.manual_seed(0)
    att = Attention(32, 4, cross=True)
    x, ctx = torch.randn(3, 12, 32), torch.randn(3, keys, 32, requires_grad=True)
    mask = torch.zeros(3, 1, 12, keys).masked_fill(torch.rand(3, 1, 12, keys) < 0.3, float("-inf"))
    mask[..., 0] = 0.0  # every query keeps a key
    ours = att(x, context=ctx, mask=mask)
    q = att.q(x).view(3, 12, 4, 8).transpose(1, 2)
    k, v = att.kv(ctx).view(3, keys, 2, 4, 8).permute(2, 0, 3, 1, 4)
    ref = att.out(F.scaled_dot_product_attention(q, k, v, attn_mask=mask).transpose(1, 2).reshape(3, 12, 32))
    assert torch.allclose(ours, ref, atol=1e-5)
    (g_ours,) = torch.autograd.grad(ours.square().sum(), ctx)
    (g_ref,) = torch.autograd.grad(ref.square().sum(), ctx)
    assert torch.allclose(g_ours, g_ref, atol=1e-4)


def test_final_encoder_block_computes_only_the_registers():
    tok = make("oat").train()
    h = torch.randn(3, 40, 32)
    block = tok.encoder[-1]
    assert torch.allclose(block(h, mask=tok.enc_mask, last=8), block(h, mask=tok.enc_mask)[:, -8:], atol=1e-6)
    with torch.no_grad():  # the inference path (SDPA) too
        assert torch.allclose(block(h, mask=tok.enc_mask, last=8), block(h, mask=tok.enc_mask)[:, -8:], atol=1e-6)
    with pytest.raises(ValueError, match="encoder_depth"):
        make("oat", encoder_depth=0)


def test_nested_encoder_grad_scales_what_short_prefixes_teach_the_encoder(monkeypatch):
    x = smooth_chunks(6, 32, 4)
    grads = {}
    for factor in (1.0, 0.5, 0.0):
        tok = make("oat", nested_encoder_grad=factor).train()
        monkeypatch.setattr(tok, "training_prefixes", lambda b: torch.full((1, b), 2))  # every row shorter than K
        tok.loss(x)[0].backward()
        grads[factor] = (tok.action_embed.weight.grad.clone(), tok.decoder.head.weight.grad.clone())
    assert torch.allclose(grads[0.5][0], 0.5 * grads[1.0][0], atol=1e-7)  # the encoder's share is scaled
    assert torch.count_nonzero(grads[0.0][0]) == 0 and torch.count_nonzero(grads[1.0][0]) > 0
    assert torch.allclose(grads[0.0][1], grads[1.0][1])  # the decoder learns the same either way
    tok = make("oat", nested_encoder_grad=0.0).train()
    monkeypatch.setattr(tok, "training_prefixes", lambda b: torch.full((1, b), 8))  # the full length is untouched
    tok.loss(x)[0].backward()
    assert torch.count_nonzero(tok.action_embed.weight.grad) > 0
    with pytest.raises(ValueError, match="nested_encoder_grad"):
        make("oat", nested_encoder_grad=1.5)


@pytest.mark.parametrize("mode", ["pow2", "uniform"])
@pytest.mark.parametrize("loss", ["one", "full+one", "all"])
def test_every_mode_masks_only_a_suffix(mode, loss):
    """Whatever the objective, each decoded row keeps a prefix 1 <= k <= K from the support and masks the rest."""
    tok = make("oat", nested_mode=mode, nested_loss=loss, nested_power=1.0).train()
    torch.manual_seed(0)
    keep = tok.training_prefixes(500)
    assert set(keep.unique().tolist()) <= set(tok.prefix_choices.tolist())
    codes, _ = tok.latents(smooth_chunks(4, 32, 4))
    row_keep = keep[:, :4].reshape(-1)
    rows = codes.repeat(keep.shape[0], 1, 1)
    changed = rows.clone()
    for row, k in enumerate(row_keep.tolist()):
        changed[row, k:] = -rows[row, k:] + 0.3
    assert torch.allclose(tok.reconstruct(changed, row_keep), tok.reconstruct(rows, row_keep))


def test_attention_slot_masking_decodes_a_prefix_from_its_slots_alone():
    tok = make("oat", slot_masking="attention").eval()
    codes, _ = tok.latents(smooth_chunks(3, 32, 4))
    keep = torch.tensor([1, 3, 8])
    changed = codes.clone()
    for row, k in enumerate(keep.tolist()):
        changed[row, k:] = -codes[row, k:] + 0.3
    out = tok.reconstruct(codes, keep)
    assert torch.allclose(tok.reconstruct(changed, keep), out, atol=1e-6) and torch.isfinite(out).all()
    assert torch.allclose(tok.reconstruct(codes, torch.full((3,), 8)), tok.reconstruct(codes), atol=1e-6)
    with torch.enable_grad():  # the written-out training path agrees with the SDPA inference path
        assert torch.allclose(tok.reconstruct(codes, keep), out, atol=1e-5)
    ids = tok.encode(smooth_chunks(2, 32, 4))
    assert torch.isfinite(tok.decode(ids[:, :1])).all()
    with pytest.raises(ValueError, match="slot_masking"):
        make("oat", slot_masking="zeros")


def test_configs_are_dataclasses_whose_defaults_are_the_cpu_defaults(tmp_path):
    from dataclasses import asdict

    from torchrl_oat.policy import TokenPolicy
    from torchrl_oat.policy_config import TokenPolicyConfig
    from torchrl_oat.tokenizers.oat_config import OAT_REFERENCE, OATConfig

    norm = ActionNormalizer(-torch.ones(4), torch.ones(4))
    tok = OATTokenizer(norm, 32, OATConfig(width=64), heads=2)
    assert tok.config == asdict(OATConfig(width=64, heads=2)) and OATConfig().width == 128
    tok.save(tmp_path / "t.pt")
    assert load_tokenizer(tmp_path / "t.pt").config == tok.config  # the config round-trips with the weights
    assert OATxTokenizer(norm, 32, width=32).config["nested_dropout"] is False
    reference = OATConfig(**OAT_REFERENCE)
    assert reference.nested_warmup == 0.0 and reference.saturation_penalty == 0.0
    assert OATConfig().saturation_penalty == 1.0
    with pytest.raises(ValueError, match="has no config field 'depth'"):
        OATTokenizer(norm, 32, depth=3)
    with pytest.raises(ValueError, match="nested_loss must be one of"):
        OATConfig(nested_loss="both")
    with pytest.raises(ValueError, match="takes a OATConfig"):
        OATTokenizer(norm, 32, TokenPolicyConfig())
    policy = TokenPolicy(obs_dim=3, num_tasks=1, vocab_size=10, num_tokens=4, config=TokenPolicyConfig(width=32))
    assert policy.config["width"] == 32 and policy.config["depth"] == TokenPolicyConfig().depth
    policy.save(tmp_path / "p.pt")
    assert TokenPolicy.load(tmp_path / "p.pt").config == policy.config


def test_prefix_queries_start_as_the_plain_decoder_and_tell_prefixes_apart():
    plain, cond = make("oat", prefix_queries=False), make("oat", prefix_queries=True)
    offsets = torch.zeros_like(cond.decoder.query_offsets)  # make() perturbed every weight; a new one starts at 0
    cond.load_state_dict(plain.state_dict() | {"decoder.query_offsets": offsets}, strict=True)
    ids = plain.encode(smooth_chunks(4, 32, 4))
    for k in (1, 3, 8):  # zero offsets at initialisation: the same decoder
        assert torch.allclose(cond.decode(ids[:, :k]), plain.decode(ids[:, :k]), atol=1e-6)
    with torch.no_grad():
        cond.decoder.query_offsets[2].normal_()  # the offset of k = 3 only
    assert not torch.allclose(cond.decode(ids[:, :3]), plain.decode(ids[:, :3]), atol=1e-4)
    assert torch.allclose(cond.decode(ids), plain.decode(ids), atol=1e-6)
    with pytest.raises(ValueError, match="query_set"):
        cond.decoder(torch.randn(2, 8, 32))


def test_nested_balance_weights_each_prefix_by_its_batch_error(monkeypatch):
    """The balanced loss's gradient is that of Σ_i err_i · mean(err) / mean(err | k_i), the weights held
    constant; its value stays the plain MSE."""
    x = smooth_chunks(8, 32, 4)
    keep = torch.tensor([1, 1, 1, 1, 8, 8, 8, 8])
    grads = {}
    for balance in (False, True):
        tok = make("oat", nested_balance=float(balance)).train()
        monkeypatch.setattr(tok, "training_prefixes", lambda b: keep[None])
        loss, info = tok.loss(x)
        loss.backward()
        grads[balance] = tok.decoder.head.weight.grad.clone()
        assert info["mse"] == pytest.approx(loss.item(), rel=1e-5)  # the weights average to one
    tok.zero_grad()
    err = (tok.reconstruct(tok.latents(x)[0], keep) - x).square().mean(dim=(1, 2))
    short, full = err[:4].mean().detach(), err[4:].mean().detach()
    mean = err.mean().detach()
    weights = torch.cat([(mean / short).expand(4), (mean / full).expand(4)])
    (err * weights).mean().backward()
    assert torch.allclose(grads[True], tok.decoder.head.weight.grad, atol=1e-6)
    assert not torch.allclose(grads[True], grads[False], atol=1e-4)


@pytest.mark.parametrize(("kind", "head", "metric"), [("oat", "to_latent", "mse"), ("quest", "project_in", "l1")])
def test_saturation_penalty_adds_its_weighted_term_and_pulls_latents_out_of_the_flat_tail(kind, head, metric,
                                                                                        monkeypatch):
    x = smooth_chunks(8, 32, 4)
    plain, penalised = (make(kind, saturation_penalty=weight).train() for weight in (0.0, 2.0))
    for tok in (plain, penalised):
        if kind == "oat":
            monkeypatch.setattr(tok, "training_prefixes", lambda b: None)  # the full length alone: no draw
        with torch.no_grad():
            getattr(tok, head).bias.fill_(3.0)  # every latent where tanh is flat
    (loss_plain, _), (loss, info) = plain.loss(x), penalised.loss(x)
    z = penalised.pre_latents(x)
    assert saturation(z).item() > 0.5
    assert loss.item() == pytest.approx(loss_plain.item() + 2.0 * saturation(z).item(), rel=1e-5)
    assert info[metric] == pytest.approx(loss_plain.item())  # the reported error leaves the penalty out
    loss.backward()
    assert (getattr(penalised, head).bias.grad > 0).all()  # a descent step lowers the latents into the working range
    with pytest.raises(ValueError, match="saturation_penalty"):
        make(kind, saturation_penalty=-1.0)
    assert make(kind).saturation_penalty == 1.0  # on by default


def test_nested_balance_exponent_sharpens_the_weights():
    err, keep = torch.tensor([4.0, 4.0, 1.0, 1.0]), torch.tensor([1, 1, 8, 8])
    one = make("oat", nested_balance=1.0).balance_weights(err, keep)
    two = make("oat", nested_balance=2.0).balance_weights(err, keep)
    assert torch.allclose(one, torch.tensor([0.625, 0.625, 2.5, 2.5])) and torch.allclose(two, one**2)
    with pytest.raises(ValueError, match="nested_balance"):
        make("oat", nested_balance=-1.0)


@pytest.mark.parametrize("kind", ["oat", "oatx"])
def test_step_weights_weigh_the_executed_part_of_the_loss(kind, monkeypatch):
    x = smooth_chunks(6, 32, 4)
    torch.manual_seed(0)
    plain = make(kind, nested_balance=0.0).train()  # the plain mean over samples
    weighted = make(kind, nested_balance=0.0, loss_steps=16, tail_weight=0.25).train()
    weighted.load_state_dict(plain.state_dict())
    with torch.no_grad():
        weighted.decoder.head.weight.normal_(std=0.1)  # the zero-initialised head would decode a constant
    plain.load_state_dict(weighted.state_dict())
    keep = torch.tensor([1, 2, 4, 8, 8, 8])
    for tok in (plain, weighted):
        monkeypatch.setattr(tok, "training_prefixes", lambda b: keep[None] if kind == "oat" else None)
    err = (weighted.reconstruct(weighted.latents(x)[0], keep if kind == "oat" else None) - x).square()
    w = torch.cat([torch.full((16,), 1.6), torch.full((16,), 0.4)])  # 1 : 0.25, mean 1
    assert torch.allclose(weighted.step_weights, w)
    assert weighted.loss(x)[0].item() == pytest.approx((err * w[:, None]).mean().item(), rel=1e-5)
    assert plain.loss(x)[0].item() == pytest.approx(err.mean().item(), rel=1e-5)
    assert plain.step_weights is None


def test_step_weights_and_their_bad_values():
    assert torch.allclose(step_weights(4, 1, 0.0), torch.tensor([4.0, 0.0, 0.0, 0.0]))
    assert step_weights(4, None, 0.0) is None and step_weights(4, 4, 0.0) is None and step_weights(4, 2, 1.0) is None
    with pytest.raises(ValueError, match="loss_steps .5. is longer than the chunk .4 steps"):
        make("oat", horizon=4, loss_steps=5, tail_weight=0.5)
    with pytest.raises(ValueError, match="loss_steps must be >= 1"):
        make("oat", loss_steps=0)
    with pytest.raises(ValueError, match="tail_weight must be >= 0"):
        make("oat", loss_steps=16, tail_weight=-0.1)


def test_mse_by_prefix_scores_the_executed_part_on_request():
    from torchrl_oat.metrics import mse_by_prefix

    tok, x = make("oat").eval(), smooth_chunks(5, 32, 4)
    with torch.no_grad():
        tok.decoder.head.weight.normal_(std=0.1)
        ids = tok.encode_normalized(x)
        err = [(tok.decode_normalized(ids[:, :k]) - x).square() for k in (1, 2, 4, 8)]
    whole, first = mse_by_prefix(tok, x), mse_by_prefix(tok, x, steps=16)
    assert list(first) == ["1", "2", "4", "8"]
    for k, e in zip(first, err, strict=True):
        assert first[k] == pytest.approx(e[:, :16].mean().item(), rel=1e-5)
        assert whole[k] == pytest.approx(e.mean().item(), rel=1e-5)
    assert mse_by_prefix(tok, x, steps=32) == pytest.approx(whole, rel=1e-6)
    for bad in (0, 33):
        with pytest.raises(ValueError, match=rf"steps must be in \[1, H=32\], got {bad}"):
            mse_by_prefix(tok, x, steps=bad)


def test_decoder_keeps_its_constant_first_half_until_a_weight_changes():
    tok = make("oat").eval()
    ids = tok.encode(smooth_chunks(3, 32, 4))
    first = tok.decode(ids)
    assert tok.decoder._first_cache is not None and torch.equal(tok.decode(ids), first)
    with torch.no_grad():
        tok.decoder.blocks[0].attn.qkv.weight.mul_(1.5)  # in place, as an optimiser step
    changed = tok.decode(ids)
    tok.decoder._first_cache = None  # the plain computation of the changed weights
    assert torch.allclose(changed, tok.decode(ids), atol=1e-6) and not torch.allclose(changed, first, atol=1e-4)
    other = make("oat", width=32).eval()
    with torch.no_grad():
        other.decoder.blocks[0].attn.qkv.weight.zero_()
    other.decode(ids)  # caches the first half of other weights
    other.load_state_dict(tok.state_dict())  # loaded weights (copied in place) are picked up
    assert torch.allclose(other.decode(ids), changed, atol=1e-6)
