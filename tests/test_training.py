import pytest
import torch
from torch import nn

from torchrl_oat.training import TrainConfig, checkpoint_seconds, ema_model, fit


class Quadratic(nn.Module):
    def __init__(self):
        super().__init__()
        self.w = nn.Parameter(torch.tensor([3.0, -2.0]))

    def loss(self, batch):
        loss = ((self.w - batch) ** 2).sum()
        return loss, {"loss": loss.item()}


def test_fit_converges_and_ema_tracks(tmp_path):
    torch.manual_seed(0)
    model = Quadratic()
    ema = fit(model, lambda: torch.zeros(2), TrainConfig(steps=300, lr=0.05, warmup=10, progress=False, bf16=False))
    assert model.w.abs().max() < 0.05
    assert ema.module.w.abs().max() < 0.3 and not torch.equal(ema.module.w, model.w)


def test_resume_continues_a_killed_run_exactly(tmp_path):
    cfg = TrainConfig(steps=40, lr=0.05, warmup=5, progress=False, bf16=False, checkpoint_every=10)

    def noisy():
        return torch.randn(2) * 0.1

    torch.manual_seed(0)
    straight = Quadratic()
    fit(straight, noisy, cfg)

    torch.manual_seed(0)
    killed = Quadratic()
    ckpt = tmp_path / "ckpt.pt"

    class Killed(Exception):
        pass

    calls = {"n": 0}

    def dies_at_25():
        calls["n"] += 1
        if calls["n"] == 26:
            raise Killed
        return noisy()

    with pytest.raises(Killed):
        fit(killed, dies_at_25, cfg, checkpoint=ckpt)
    assert torch.load(ckpt, weights_only=False)["step"] == 20
    resumed = Quadratic()
    # the RNG state is restored with the checkpoint, so the batches after step 20 are the same ones
    before = checkpoint_seconds(ckpt)  # the killed run's first 20 steps
    assert before == torch.load(ckpt, weights_only=False)["elapsed"] > 0
    fit(resumed, noisy, cfg, checkpoint=ckpt, resume=True)
    assert torch.allclose(resumed.w, straight.w)
    assert checkpoint_seconds(ckpt) > before and checkpoint_seconds(tmp_path / "none.pt") == 0.0


def test_resume_refuses_another_config(tmp_path):
    ckpt = tmp_path / "ckpt.pt"
    fit(Quadratic(), lambda: torch.zeros(2), TrainConfig(steps=5, progress=False, bf16=False), checkpoint=ckpt)
    with pytest.raises(ValueError, match="another training config"):
        fit(Quadratic(), lambda: torch.zeros(2), TrainConfig(steps=6, progress=False, bf16=False),
            checkpoint=ckpt, resume=True)


def test_nan_loss_stops_with_a_clear_error():
    with pytest.raises(FloatingPointError, match="loss became nan"):
        fit(Quadratic(), lambda: torch.full((2,), float("nan")), TrainConfig(steps=3, progress=False, bf16=False))


def test_logger_and_evaluation_hooks(tmp_path):
    from torchrl.record.loggers import CSVLogger

    logger = CSVLogger(exp_name="q", log_dir=str(tmp_path))
    evaluated = []
    fit(Quadratic(), lambda: torch.zeros(2), TrainConfig(steps=20, log_every=5, progress=False, bf16=False),
        logger=logger, eval_every=10,
        evaluate=lambda m, step, seconds: evaluated.append((step, seconds)) or {"w0": m.w[0].item()})
    assert [step for step, _ in evaluated] == [10, 20] and 0 < evaluated[0][1] < evaluated[1][1]
    scalars = next(tmp_path.rglob("scalars"))
    logged = {p.relative_to(scalars).with_suffix("").as_posix() for p in scalars.rglob("*.csv")}
    assert {"train/loss", "train/lr", "train/steps_per_s", "train/eval_w0", "train/eval_train_seconds"} <= logged
    assert len((scalars / "train" / "loss.csv").read_text().splitlines()) == 4  # every 5 of 20 steps


def test_the_ema_copy_keeps_the_models_learned_buffers():
    """State learned outside the gradient (an EMA codebook kept in a buffer, as FASTER's) reaches the EMA copy."""

    class Counting(nn.Module):
        def __init__(self):
            super().__init__()
            self.w = nn.Parameter(torch.zeros(1))
            self.register_buffer("seen", torch.zeros(1))

        def loss(self, x):
            self.seen += 1
            loss = (self.w - x).square().mean()
            return loss, {"loss": loss.item()}

    model = Counting()
    ema = fit(model, lambda: torch.ones(4), TrainConfig(steps=7, warmup=1, progress=False))
    assert model.seen.item() == 7 and ema.module.seen.item() == 7


def test_the_ema_copy_stays_copyable_when_a_buffer_requires_grad():
    """A buffer used as a loss seed and marked ``requires_grad`` (vector-quantize-pytorch's ``zero``) copies into
    the EMA model as a plain value: the saved copy is a deep copy, which a graph node would break."""

    class Seeded(Quadratic):
        def __init__(self):
            super().__init__()
            self.register_buffer("zero", torch.tensor(0.0), persistent=False)

        def loss(self, batch):
            seed = self.zero.requires_grad_()
            loss = seed + ((self.w - batch) ** 2).sum()
            return loss, {"loss": loss.item()}

    ema = fit(Seeded(), lambda: torch.ones(2), TrainConfig(steps=3, warmup=1, progress=False))
    assert ema.module.zero.is_leaf and ema_model(ema).zero.item() == 0.0


class RecordsPrecision(Quadratic):
    """Records the dtype a matmul gets inside ``loss``: bf16 under autocast, fp32 without."""

    def loss(self, batch):
        self.dtype = (self.w[None] @ self.w[:, None]).dtype
        return super().loss(batch)


@pytest.mark.parametrize("native", [True, False])
def test_bf16_by_default_only_where_the_hardware_computes_it(monkeypatch, native):
    import torchrl_oat.device as device

    monkeypatch.setattr(device.torch.cpu, "_is_amx_tile_supported", lambda: native)
    monkeypatch.setattr(device.torch.cpu, "_is_avx512_bf16_supported", lambda: False)
    assert device.native_bf16(torch.device("cpu")) is native
    for flag, expected in ((None, torch.bfloat16 if native else torch.float32), (True, torch.bfloat16),
                           (False, torch.float32)):
        model = RecordsPrecision()
        fit(model, lambda: torch.zeros(2), TrainConfig(steps=2, warmup=1, progress=False, bf16=flag))
        assert model.dtype == expected, (flag, native)
