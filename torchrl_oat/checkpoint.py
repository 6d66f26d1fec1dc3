"""One-file checkpoints: written atomically (a temp file, then a rename), read back with a format check.

Examples:
    >>> import tempfile, pathlib
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "x.pt"
    >>> write_atomic({"format": "demo/1", "value": 3}, path)
    >>> read_payload(path, "demo/1", "demo file")["value"]
    3
    >>> _ = path.write_bytes(b"garbage")
    >>> read_payload(path, "demo/1", "demo file")
    Traceback (most recent call last):
    ...
    ValueError: ... is not a readable demo file (corrupted?): ...
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch


def write_atomic(payload: Any, path: str | os.PathLike) -> None:
    """``torch.save(payload)`` to ``path`` so that a reader never sees a half-written file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def read_payload(path: str | os.PathLike, file_format: str, what: str) -> dict:
    """Load a dict written by :func:`write_atomic` whose ``"format"`` is ``file_format``; anything else raises
    ``ValueError`` naming the file as not a (readable) ``what``."""
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)  # tensors, numbers, strings only
    except FileNotFoundError:
        raise
    except Exception as err:  # noqa: BLE001 - any unpickling failure means a corrupted file
        raise ValueError(f"{path} is not a readable {what} (corrupted?): {err}") from err
    found = payload.get("format") if isinstance(payload, dict) else None
    if isinstance(found, str) and found != file_format and found.split("/")[0] == file_format.split("/")[0]:
        raise ValueError(f"{path} is a {what} in the old format {found!r}; this version reads {file_format!r} "
                         "only: retrain it (or load it with the release that wrote it)")
    if found != file_format:
        raise ValueError(f"{path} is not a {what}")
    return payload


def cpu_state(module: torch.nn.Module) -> dict:
    """``module.state_dict()`` with every tensor on the CPU (extra state, e.g. FAST's BPE, as it is)."""
    return {k: v.cpu() if isinstance(v, torch.Tensor) else v for k, v in module.state_dict().items()}


def module_payload(module: torch.nn.Module, file_format: str) -> dict:
    """``module.config`` and its state dict (buffers included, on the CPU), tagged with ``file_format``."""
    return {"format": file_format, "config": module.config,
            "state_dict": cpu_state(module)}


def module_from_payload(cls: type, payload: dict, file_format: str, where: str = "payload") -> Any:
    """Rebuild ``cls(**config)`` from :func:`module_payload`'s dict, in eval mode."""
    if not isinstance(payload, dict) or payload.get("format") != file_format:
        raise ValueError(f"{where} is not a {file_format} module")
    module = cls(**payload["config"])
    module.load_state_dict(payload["state_dict"])
    return module.eval()


def save_module(module: torch.nn.Module, path: str | os.PathLike, file_format: str) -> None:
    """Write :func:`module_payload` to one file, atomically."""
    write_atomic(module_payload(module, file_format), path)


def load_module(cls: type, path: str | os.PathLike, file_format: str) -> Any:
    """Rebuild ``cls(**config)`` from a file written by :func:`save_module`, in eval mode."""
    return module_from_payload(cls, read_payload(path, file_format, f"{file_format} checkpoint"), file_format,
                               str(path))
