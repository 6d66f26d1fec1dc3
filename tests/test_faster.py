import numpy as np
import pytest
import scipy.fft
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchrl_oat.normalize import ActionNormalizer
from torchrl_oat.tokenizers import FASTERTokenizer, load_tokenizer
from torchrl_oat.tokenizers.factory import PAPER_OBJECTIVES
from torchrl_oat.tokenizers.faster import DIM_GROUPS, dct_matrix


def make(horizon=32, dim=4, **config):
    torch.manual_seed(0)
    small = {"width": 32, "heads": 2, "encoder_depth": 1, "decoder_depth": 1, "codebook_size": 64}
    tok = FASTERTokenizer(ActionNormalizer(-torch.ones(dim), torch.ones(dim)), horizon, **(small | config))
    with torch.no_grad():  # the zero-initialised head would decode zeros
        tok.head.weight.normal_(0, 0.05)
    return tok.eval()


def chunks(n, horizon=32, dim=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.cumsum(torch.randn(n, horizon, dim, generator=g) * 0.1, dim=1).clamp(-1, 1)


@pytest.mark.parametrize("length", [1, 4, 8, 32])
def test_dct_basis_is_orthonormal_and_matches_scipy(length):
    m = dct_matrix(length)
    assert torch.allclose(m @ m.T, torch.eye(length), atol=1e-5)
    x = np.random.default_rng(0).normal(size=(length, 3))
    np.testing.assert_allclose(m.double().numpy() @ x, scipy.fft.dct(x, norm="ortho", axis=0), atol=1e-5)


@pytest.mark.parametrize(("horizon", "dim", "patch_steps", "groups", "levels"), [
    (32, 4, 16, DIM_GROUPS["metaworld"], 2),
    (32, 4, 8, DIM_GROUPS["metaworld"], 3),
    (16, 7, 4, DIM_GROUPS["robosuite"], 2),
    (8, 1, 8, None, 4),
    (12, 3, 3, ((2,), (0, 1)), 1),
])
def test_shapes_and_codebook_first_layout(horizon, dim, patch_steps, groups, levels):
    tok = make(horizon, dim, patch_steps=patch_steps, dim_groups=groups, levels=levels)
    patches = (horizon // patch_steps) * (len(groups) if groups else 1)
    assert tok.num_tokens == levels * patches
    assert tok.prefix_lengths == tuple(patches * q for q in range(1, levels + 1))
    x = chunks(5, horizon, dim)
    ids = tok.encode(x.reshape(5, 1, horizon, dim))
    assert ids.shape == (5, 1, tok.num_tokens) and ids.dtype == torch.int64
    for k in tok.prefix_lengths:
        assert tok.decode(ids[..., :k]).shape == (5, 1, horizon, dim)
    # codebook-first: the first P ids are the level-1 ids of every patch
    _, levels_ids, _ = tok.quantize(tok.latents(tok.normalizer.normalize(x)))  # [B, P, N_c]
    assert torch.equal(ids[:, 0, :patches], levels_ids[..., 0])


def test_patchify_round_trip_and_padding():
    tok = make(dim=4, patch_steps=8, dim_groups=((3,), (0, 1, 2)))
    x = chunks(3)
    image = tok.patchify(x)  # [B, 1, H, G * w]
    assert image.shape == (3, 1, 32, 6)
    assert torch.equal(image[0, 0, :, 0], x[0, :, 3]) and (image[..., 1:3] == 0).all()  # gripper, then padding
    B, T, G, h, w = 3, 4, 2, 8, 3
    patches = image[:, 0].view(B, T, h, G, w).permute(0, 1, 3, 2, 4).reshape(B, T * G, h * w)
    assert torch.equal(tok.unpatchify(patches), x)


def test_level_prefix_equals_the_level_one_reconstruction():
    tok = make(levels=3)
    x = tok.normalizer.normalize(chunks(4))
    with torch.no_grad():
        _, levels_ids, _ = tok.quantize(tok.latents(x))
        level1 = tok.rvq.layers[0].codebook[levels_ids[..., 0]]  # the level-1 code of each patch
        expected = tok.reconstruct(level1)
    ids = tok.encode_normalized(x)
    assert torch.allclose(tok.decode_normalized(ids[:, : tok.P]), expected.clamp(-1, 1), atol=1e-5)


@settings(max_examples=25, deadline=None)
@given(data=st.data())
def test_every_declared_prefix_decodes_any_ids(data):
    tok = _SHARED
    k = data.draw(st.sampled_from(tok.prefix_lengths))
    ids = torch.tensor(data.draw(st.lists(st.integers(0, tok.vocab_size - 1), min_size=k, max_size=k)))
    chunk = tok.decode(ids[None])
    assert chunk.shape == (1, 32, 4) and torch.isfinite(chunk).all() and chunk.abs().max() <= 1 + 1e-6


_SHARED = make(patch_steps=8, dim_groups=DIM_GROUPS["metaworld"], levels=3)


def test_undeclared_prefixes_and_bad_config_raise():
    tok = make(dim_groups=DIM_GROUPS["metaworld"])
    with pytest.raises(ValueError, match=r"decodes \[4, 8\] ids \(whole levels\)"):
        tok.decode(torch.zeros(1, 3, dtype=torch.long))
    with pytest.raises(ValueError, match="multiple of patch_steps"):
        make(horizon=30, patch_steps=16)
    with pytest.raises(ValueError, match="dim_groups"):
        make(dim_groups=((0, 1), (1, 2, 3)))
    with pytest.raises(ValueError, match="dim_groups"):
        make(dim_groups=((0, 1),))


def test_loss_trains_and_save_load_is_bit_exact(tmp_path):
    tok = make(dim_groups=DIM_GROUPS["metaworld"]).train()
    x = chunks(16)
    loss, info = tok.loss(x)
    loss.backward()
    assert set(info) == {"mse", "dct_mse", "commit"} and torch.isfinite(loss)
    assert tok.stem.weight.grad.abs().sum() > 0, "the straight-through gradient reaches the encoder"
    tok.eval()
    tok.save(tmp_path / "faster.pt")
    again = load_tokenizer(tmp_path / "faster.pt")
    ids = tok.encode(x)
    assert torch.equal(again.encode(x), ids) and torch.equal(again.decode(ids), tok.decode(ids))


def test_squared_error_loss_is_the_time_and_dct_mse():
    """``recon_loss="mse"``: the DCT is orthonormal, so its squared error equals the time one's; an unknown norm
    is refused by name."""
    x = chunks(16)
    losses = {}
    for norm in ("l1", "mse"):
        tok = make(dim_groups=DIM_GROUPS["metaworld"], recon_loss=norm, dct_weight=0.5, quantize_dropout=False)
        loss, info = tok.loss(x)
        with torch.no_grad():
            quantized, _, commit = tok.quantize(tok.latents(x))
            err = tok.reconstruct(quantized) - x
        losses[norm] = (loss, info, err, commit)
    loss, info, err, commit = losses["mse"]
    assert set(info) == {"mse", "dct_mse", "commit"}
    assert info["mse"] == pytest.approx(err.pow(2).mean().item(), rel=1e-5)
    assert info["dct_mse"] == pytest.approx(info["mse"], rel=1e-4)  # Parseval
    assert loss.item() == pytest.approx(1.5 * err.pow(2).mean().item() + commit.item(), rel=1e-4)
    loss, info, err, _ = losses["l1"]
    assert info["l1"] == pytest.approx(err.abs().mean().item(), rel=1e-5)
    assert info["dct_l1"] != pytest.approx(info["l1"], rel=1e-3)  # L1 is not preserved by the DCT
    with pytest.raises(ValueError, match="recon_loss must be one of"):
        make(recon_loss="l2")
    # the package trains squared errors; the paper's L1 is the named objective bc_oat's --objective reference takes
    assert make().config["recon_loss"] == "mse"
    assert make(**PAPER_OBJECTIVES["faster"]).config["recon_loss"] == "l1"


def test_a_file_saved_before_recon_loss_existed_reads_as_the_l1_it_trained():
    tok = make()
    payload = tok.payload()
    del payload["config"]["recon_loss"]
    old = FASTERTokenizer.from_payload(payload)
    assert old.config["recon_loss"] == "l1" and make().config["recon_loss"] == "mse"
    x = chunks(4)
    assert torch.equal(old.encode(x), tok.encode(x))


def test_seeded_tiny_faster_learns_a_small_batch():
    from torchrl_oat.training import TrainConfig, fit

    tok = make(dim_groups=DIM_GROUPS["metaworld"], quantize_dropout=False)
    x = chunks(32)
    tok.eval()
    before = (tok.decode_normalized(tok.encode_normalized(x)) - x).abs().mean()
    fit(tok.train(), lambda: x, TrainConfig(steps=150, lr=3e-3, warmup=10, progress=False, ema_max=0.0))
    tok.eval()
    after = (tok.decode_normalized(tok.encode_normalized(x)) - x).abs().mean()
    assert after < 0.5 * before


def test_encoding_in_training_mode_drops_no_level_and_leaves_the_codebooks():
    tok = make(levels=3).train()
    before = [layer.codebook.clone() for layer in tok.rvq.layers]
    for _ in range(5):  # quantizer dropout would drop levels in some of these calls
        ids = tok.encode(chunks(8))
        assert ids.min() >= 0
    assert all(torch.equal(a, layer.codebook) for a, layer in zip(before, tok.rvq.layers, strict=True))
    assert tok.training and tok.rvq.training


def test_faster_trains_at_its_own_batch_size_unless_told(mw_demos, monkeypatch):
    """FASTER's step is bound by per-op overhead at batch 64: its default batch is 256, the others keep 64, and an
    explicit batch size wins."""
    from torchrl_oat.tokenizer_training import BATCH_SIZE, default_batch, train_tokenizer
    from torchrl_oat.training import TrainConfig
    from torchrl_oat.windows import DemoWindows

    windows, asked = DemoWindows(mw_demos), []
    buffer = DemoWindows.buffer

    def spy(self, split="train", *, batch_size=256, **kwargs):
        asked.append(batch_size)
        return buffer(self, split, batch_size=batch_size, **kwargs)

    monkeypatch.setattr(DemoWindows, "buffer", spy)
    cfg = TrainConfig(steps=1, warmup=1, progress=False, bf16=False)
    small = {"width": 32, "heads": 2, "encoder_depth": 1, "decoder_depth": 1, "codebook_size": 64}
    train_tokenizer("faster", windows, cfg=cfg, **small)
    train_tokenizer("faster", windows, cfg=cfg, batch_size=32, **small)
    train_tokenizer("oat", windows, cfg=cfg, width=32, encoder_depth=1, decoder_depth=1)
    assert asked == [256, 32, BATCH_SIZE] and default_batch("faster") == 256 and default_batch("quest") == BATCH_SIZE
