"""Where models run: device names checked once, bf16 autocast by device type (on by default only where the
hardware computes bf16), and a bridge that lets a policy on an accelerator drive envs that step on the CPU.

Examples:
    >>> resolve_device("cpu")
    device(type='cpu')
    >>> from torch import nn
    >>> module_device(nn.Linear(2, 2))
    device(type='cpu')
    >>> with autocast(torch.device("cpu"), enabled=True):
    ...     (torch.ones(2, 2) @ torch.ones(2, 2)).dtype
    torch.bfloat16
    >>> use_bf16(False, torch.device("cpu")), use_bf16(None, torch.device("cpu")) == native_bf16(torch.device("cpu"))
    (False, True)
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import nn

from torchrl_oat.wrapper import Wrapper


def resolve_device(name: str | torch.device) -> torch.device:
    """``"cpu"``, ``"cuda"`` or ``"cuda:N"`` as a ``torch.device``; a CUDA device this machine lacks raises."""
    try:
        device = torch.device(name)
    except RuntimeError as err:
        raise ValueError(f"device {name!r} is not a torch device name (cpu, cuda, cuda:N)") from err
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"device {name!r}: only cpu and cuda are supported")
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device {name!r}: CUDA is not available on this machine (torch {torch.__version__})")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ValueError(f"device {name!r}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    return device


def module_device(module: nn.Module) -> torch.device:
    """The device of ``module``'s first parameter (or buffer); CPU for a module with neither."""
    for tensor in module.parameters():
        return tensor.device
    for tensor in module.buffers():
        return tensor.device
    return torch.device("cpu")


def native_bf16(device: torch.device) -> bool:
    """Whether ``device`` computes bf16 in hardware: a CUDA device with bf16 support, or a CPU with AMX or
    AVX512-BF16. Elsewhere bf16 is emulated and far slower than fp32 (an AVX2-only CPU: a 512 × 512 matmul
    64–68× slower, an OAT training step 12–15×)."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    if device.type != "cpu":
        return False
    checks = (getattr(torch.cpu, name, None) for name in ("_is_amx_tile_supported", "_is_avx512_bf16_supported"))
    return any(check() for check in checks if check is not None)


def use_bf16(flag: bool | None, device: torch.device) -> bool:
    """A training config's ``bf16`` setting resolved on ``device``: ``None`` means "where it is native"."""
    return native_bf16(device) if flag is None else bool(flag)


def autocast(device: torch.device, enabled: bool = True):
    """bf16 autocast on ``device``'s type (CPU or CUDA); a no-op context when not ``enabled``."""
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=enabled)


def synchronize(device: torch.device) -> None:
    """Wait for ``device``'s queued work (for timing); nothing to wait for on the CPU."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class OnDevice(Wrapper):
    """Runs ``module`` on its own device for tensordicts that live on the CPU (an env's).

    Reads ``module.in_keys`` (moved to the module's device), writes ``module.out_keys`` back on the CPU.
    """

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        device = module_device(self.module)
        out = self.module(tensordict.select(*self.in_keys).to(device))
        return tensordict.update(out.select(*self.out_keys).to(tensordict.device or "cpu"))


__all__ = ["OnDevice", "autocast", "module_device", "native_bf16", "resolve_device", "synchronize", "use_bf16"]
