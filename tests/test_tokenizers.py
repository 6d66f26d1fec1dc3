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
    FASTTokenizer,
    OATTokenizer,
    OATxTokenizer,
    QueSTTokenizer,
    load_tokenizer,
)
from torchrl_oat.tokenizers.fsq import FSQ
from torchrl_oat.tokenizers.oat import prefix_lengths, register_mask

KINDS = ["oat", "oatx", "quest", "bin", "fast"]


def smooth_chunks(n, horizon, dim, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.cumsum(torch.randn(n, horizon, dim, generator=g) * 0.1, dim=1).clamp(-1, 1)


def make(kind, horizon=32, dim=4, num_tokens=8):
    norm = ActionNormalizer(-torch.ones(dim), torch.ones(dim))
    torch.manual_seed(0)
    if kind in ("oat", "oatx", "quest"):
        small = dict(width=32, heads=2, encoder_depth=1, decoder_depth=1)
        if kind == "quest":
            tok = QueSTTokenizer(norm, horizon, **small)
        else:
            tok = REGISTRY[kind](norm, horizon, num_tokens=num_tokens, **small)
        with torch.no_grad():  # leave the zero-initialised heads: an untrained model would decode zeros
            for p in tok.parameters():
                p.add_(torch.randn_like(p) * 0.05)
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


def test_fast_shapes(tok):
    chunks = smooth_chunks(6, 32, 4, seed=1)
    ids = tok.encode(chunks)
    assert ids.dtype == torch.int64 and ids.shape == (6, tok.num_tokens)
    assert tok.decode(ids).shape == (6, 32, 4)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_total_decodability(tok, data):
    lengths = range(1, tok.num_tokens + 1) if tok.prefix_decodable or tok.kind == "fast" else [tok.num_tokens]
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
