"""The one generic fit loop: AdamW, warm-up + cosine schedule, grad clipping, EMA weights, bf16 autocast,
tqdm progress, a TorchRL logger, periodic atomic checkpoints and resume, and data-parallel training.

A model trains if it has ``loss(batch) -> (loss, info)`` or is a TorchRL ``LossModule`` (the sum of its
``loss_*`` outputs is minimised); a model with ``set_progress(fraction)`` is told ``step / steps`` before each
step (a curriculum); ``batches`` is any callable returning the next
batch (e.g. a replay buffer's ``sample``). The EMA copy (``torch.optim.swa_utils.AveragedModel`` with the
reference's power schedule) is what evaluation should use; :func:`fit` returns it.

Started by ``torchrun`` (after :func:`torchrl_oat.distributed.init`), :func:`fit` trains data-parallel with
``DistributedDataParallel``: each rank samples its own batches from its own seed stream (``batches`` should
return the rank's share of the global batch, :func:`~torchrl_oat.distributed.local_batch`), gradients are
averaged, and rank 0 alone logs and writes the checkpoint, which holds every rank's RNG state so that a resumed
run (of the same world size) continues each rank's stream.

Examples:
    >>> import torch
    >>> from torch import nn
    >>> class Quadratic(nn.Module):
    ...     def __init__(self):
    ...         super().__init__()
    ...         self.w = nn.Parameter(torch.tensor([3.0]))
    ...     def loss(self, batch):
    ...         loss = ((self.w - batch) ** 2).mean()
    ...         return loss, {"loss": loss.item()}
    >>> cfg = TrainConfig(steps=200, lr=0.1, warmup=10, progress=False)
    >>> ema = fit(Quadratic(), lambda: torch.zeros(1), cfg)
    >>> abs(ema.module.w.item()) < 0.1
    True
"""

from __future__ import annotations

import copy
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.optim.swa_utils import AveragedModel
from torchrl.objectives import LossModule
from tqdm.auto import tqdm

from torchrl_oat import distributed
from torchrl_oat.checkpoint import write_atomic
from torchrl_oat.device import autocast, module_device, use_bf16


@dataclass
class TrainConfig:
    """Hyper-parameters of :func:`fit`."""

    steps: int = 1000
    """Optimiser steps."""
    lr: float = 1e-3
    """Peak learning rate."""
    weight_decay: float = 0.0
    """AdamW weight decay."""
    betas: tuple[float, float] = (0.9, 0.95)
    """AdamW betas."""
    warmup: int = 100
    """Linear warm-up steps."""
    min_lr_ratio: float = 0.1
    """The cosine schedule decays to ``lr * min_lr_ratio``."""
    grad_clip: float = 1.0
    """Gradient-norm clipping."""
    ema_power: float = 0.75
    """EMA decay at step n is ``min(ema_max, 1 - (1 + n) ** -ema_power)``."""
    ema_max: float = 0.9999
    """Largest EMA decay."""
    bf16: bool | None = None
    """Autocast the forward pass to bfloat16 on the model's device. ``None`` (default): where the device computes
    bf16 natively (CPUs with AMX or AVX512-BF16, CUDA: a 2× speed-up there), fp32 elsewhere (on an AVX2-only CPU
    bf16 is emulated and a training step 12–15× slower)."""
    max_seconds: float | None = None
    """Stop early once training has run this long (the schedule still spans ``steps``)."""
    log_every: int = 50
    """Log (and update the progress bar) every so many steps."""
    checkpoint_every: int = 500
    """Write the checkpoint every so many steps (and at the end)."""
    progress: bool = True
    """Show a tqdm progress bar."""


def ema_multi_avg_fn(power: float, max_decay: float) -> Callable:
    """``AveragedModel`` multi-tensor averaging with the decay ``1 - (1 + n) ** -power``, capped at ``max_decay``."""

    @torch.no_grad()
    def avg(averaged: list[torch.Tensor], current: list[torch.Tensor], num_averaged) -> None:
        decay = min(max_decay, 1.0 - (1.0 + float(num_averaged)) ** -power)
        torch._foreach_lerp_(averaged, current, 1.0 - decay)

    return avg


def make_optimizer(model: nn.Module, cfg: TrainConfig):
    """AdamW and the warm-up + cosine schedule (TorchRL/torch library parts, nothing hand-rolled)."""
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay,
                                  fused=True)
    warmup = max(1, min(cfg.warmup, cfg.steps - 1))
    schedule = torch.optim.lr_scheduler.SequentialLR(
        optimizer,
        [torch.optim.lr_scheduler.LinearLR(optimizer, start_factor=1.0 / warmup, total_iters=warmup),
         torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=max(1, cfg.steps - warmup),
                                                    eta_min=cfg.lr * cfg.min_lr_ratio)],
        milestones=[warmup],
    )
    return optimizer, schedule


def fit(
    model: nn.Module,
    batches: Callable[[], Any],
    cfg: TrainConfig,
    *,
    checkpoint: str | os.PathLike | None = None,
    resume: bool = False,
    logger=None,
    log_prefix: str = "train",
    evaluate: Callable[[nn.Module, int, float], dict[str, float]] | None = None,
    eval_every: int = 0,
) -> AveragedModel:
    """Train ``model`` in place on ``batches()``; returns its EMA (``AveragedModel``, in eval mode).

    Args:
        model: has ``loss(batch) -> (loss tensor, dict of floats)``, or is a TorchRL ``LossModule``.
        batches: returns the next training batch.
        cfg: the hyper-parameters.
        checkpoint: where to write the training state (model, EMA, optimiser, schedule, step, RNG).
        resume: continue from ``checkpoint`` if it exists (a killed run goes on where it stopped).
        logger: a TorchRL logger (``torchrl.record.loggers``); its ``log_scalar`` receives the losses,
            the learning rate and the throughput.
        log_prefix: prefix of the logged scalar names.
        evaluate: called as ``evaluate(ema_model, step, train_seconds)`` every ``eval_every`` steps and at the
            end (``train_seconds`` excludes evaluation time); its figures are logged as
            ``{log_prefix}/eval_{name}``, with ``train_seconds``.
        eval_every: evaluation period in steps (0: only at the end, if ``evaluate`` is given).
    """
    if cfg.steps < 1:
        raise ValueError(f"steps must be >= 1, got {cfg.steps}")
    model.train()
    device = module_device(model)  # the model trains where it lives; batches are moved there
    objective = Objective(model)
    if distributed.active():  # rank 0's initial weights are broadcast; gradients are averaged over ranks
        distributed.seed_ranks()
        objective = DistributedDataParallel(objective, device_ids=[device] if device.type == "cuda" else None,
                                            find_unused_parameters=True)
    optimizer, schedule = make_optimizer(model, cfg)
    bf16 = use_bf16(cfg.bf16, device)
    # parameters only: the buffers (normaliser statistics, masks) are constants copied with the model
    ema = AveragedModel(model, multi_avg_fn=ema_multi_avg_fn(cfg.ema_power, cfg.ema_max))
    step, elapsed = 0, 0.0
    main = distributed.is_main()
    path = Path(checkpoint) if checkpoint is not None else None
    if resume and path is not None and path.exists():
        state = torch.load(path, map_location="cpu", weights_only=True)
        if state["config"] != asdict(cfg):
            raise ValueError(f"{path} was written with another training config; remove it or match the config")
        if state.get("world_size", 1) != distributed.world_size():
            raise ValueError(f"{path} was written by a run of {state.get('world_size', 1)} rank(s); resume it "
                             f"with as many (this run has {distributed.world_size()})")
        model.load_state_dict(state["model"])
        ema.load_state_dict(state["ema"])
        optimizer.load_state_dict(state["optimizer"])
        schedule.load_state_dict(state["schedule"])
        rng = state["rng"]
        torch.set_rng_state(rng if isinstance(rng, torch.Tensor) else rng[distributed.rank()])
        step, elapsed = state["step"], state["elapsed"]

    def save() -> None:
        if path is None:
            return
        rng = distributed.gather(torch.get_rng_state())  # every rank's stream (a collective: all ranks call it)
        if main:
            path.parent.mkdir(parents=True, exist_ok=True)
            write_atomic({"model": model.state_dict(), "ema": ema.state_dict(), "optimizer": optimizer.state_dict(),
                          "schedule": schedule.state_dict(), "rng": rng, "world_size": distributed.world_size(),
                          "step": step, "elapsed": elapsed, "config": asdict(cfg)}, path)

    def out_of_time() -> bool:  # one decision for all ranks, whose clocks differ
        return cfg.max_seconds is not None and distributed.any_rank(elapsed >= cfg.max_seconds)

    bar = tqdm(total=cfg.steps, initial=step, desc=log_prefix, disable=not (cfg.progress and main))
    window_start, window_steps = time.perf_counter(), 0
    while step < cfg.steps and not out_of_time():
        tick = time.perf_counter()
        batch = batches()
        if device.type != "cpu":
            batch = batch.to(device, non_blocking=True)
        if hasattr(model, "set_progress"):  # a curriculum (OAT's nested-dropout warm-up) follows the run
            model.set_progress(step / cfg.steps)
        with autocast(device, enabled=bf16):
            loss, info = objective(batch)
        if distributed.any_rank(not math.isfinite(loss.item())):  # every rank stops, not only the one that saw it
            raise FloatingPointError(f"{log_prefix}: loss became {loss.item()} at step {step}"
                                     + (f" (rank {distributed.rank()})" if distributed.active() else ""))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        optimizer.step()
        schedule.step()
        ema.update_parameters(model)
        copy_buffers(model, ema.module)
        step += 1
        window_steps += 1
        elapsed += time.perf_counter() - tick
        bar.update(1)
        if step % cfg.log_every == 0 or step == cfg.steps:
            rate = window_steps / (time.perf_counter() - window_start)
            info = distributed.mean_over_ranks(info)
            bar.set_postfix({k: f"{v:.4g}" for k, v in info.items()})
            if logger is not None and main:
                for k, v in {**info, "grad_norm": float(grad_norm), "lr": schedule.get_last_lr()[0],
                             "steps_per_s": rate}.items():
                    logger.log_scalar(f"{log_prefix}/{k}", v, step=step)
            window_start, window_steps = time.perf_counter(), 0
        if evaluate is not None and main and eval_every and step % eval_every == 0 and step < cfg.steps:
            _log_eval(evaluate, ema, logger, log_prefix, step, elapsed)
        if path is not None and step % cfg.checkpoint_every == 0:
            save()
    bar.close()
    if step % cfg.checkpoint_every:  # (a multiple was just written)
        save()
    if evaluate is not None and main:
        _log_eval(evaluate, ema, logger, log_prefix, step, elapsed)
    model.eval()
    return ema.eval()


class Objective(nn.Module):
    """``model``'s training loss as a module call, so that ``DistributedDataParallel`` (which hooks
    ``forward``) can wrap it: ``Objective(model)(batch) -> (loss, figures)``."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, batch: Any) -> tuple[torch.Tensor, dict[str, float]]:
        return _objective(self.model, batch)


def _objective(model: nn.Module, batch: Any) -> tuple[torch.Tensor, dict[str, float]]:
    """``model.loss(batch)``, or for a TorchRL ``LossModule`` the sum of its ``loss_*`` outputs."""
    if isinstance(model, LossModule):
        out = model(batch)
        loss = sum(v for k, v in out.items() if k.startswith("loss_"))
        return loss, {k: float(v.detach()) for k, v in out.items() if v.numel() == 1}
    return model.loss(batch)


def _log_eval(evaluate, ema: AveragedModel, logger, prefix: str, step: int, elapsed: float) -> None:
    ema.eval()
    with torch.no_grad():
        figures = evaluate(ema.module, step, elapsed)
    ema.train()
    if logger is not None:
        for k, v in {**figures, "train_seconds": elapsed}.items():
            logger.log_scalar(f"{prefix}/eval_{k}", v, step=step)


@torch.no_grad()
def checkpoint_seconds(path: str | os.PathLike | None) -> float:
    """The training seconds a :func:`fit` checkpoint at ``path`` holds (0 where there is none): what a resumed
    run adds its own time to, so that a stage killed and resumed reports the time of both parts."""
    if path is None or not Path(path).exists():
        return 0.0
    return float(torch.load(path, map_location="cpu", weights_only=True)["elapsed"])


@torch.no_grad()
def copy_buffers(source: nn.Module, target: nn.Module) -> None:
    """The model's buffers into its EMA copy: ``AveragedModel`` averages parameters only and would keep the
    buffers it was built with — learned state kept in buffers (FASTER's EMA codebooks) would stay at its
    initial values; constant buffers (masks, embeddings, statistics) copy to themselves. Without gradient
    tracking: a buffer the model marks ``requires_grad`` (vector-quantize-pytorch's ``zero`` loss seed) would
    otherwise leave a graph node in the copy, which ``deepcopy`` (:func:`ema_model`) refuses."""
    for mine, theirs in zip(target.buffers(), source.buffers(), strict=True):
        mine.copy_(theirs)


def ema_model(ema: AveragedModel) -> nn.Module:
    """A plain copy of the EMA weights as the model's own class (for saving and evaluation)."""
    return copy.deepcopy(ema.module).eval()
