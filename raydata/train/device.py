"""The torch device a ``--device`` (or ``run.device``) names, checked before any model is built."""

from __future__ import annotations

import torch

from raydata.train.errors import ConfigError


def resolve_device(name: str | torch.device | None) -> torch.device:
    """``name`` (``cpu``, ``cuda``, ``cuda:1``, ``mps``...) as a device this machine has; ``None``:
    cuda when available, else cpu.

    Raises :class:`ConfigError` naming the device for a misspelt name, a CUDA device on a machine
    without CUDA or an index past the GPUs there (torch would fail later, deep in model set-up).

    >>> resolve_device("cpu")
    device(type='cpu')
    >>> resolve_device("gpu")
    Traceback (most recent call last):
    ...
    raydata.train.errors.ConfigError: --device 'gpu': not a torch device; expected cpu, cuda, cuda:N or mps
    """
    if name is None or name == "":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError, ValueError):
        raise ConfigError(f"--device {name!r}: not a torch device; expected cpu, cuda, cuda:N or mps") from None
    if device.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            raise ConfigError(f"--device {name!r}: this machine has no CUDA device (torch "
                              f"{torch.__version__}, CUDA {torch.version.cuda or 'not built in'}); use --device cpu")
        if device.index is not None and device.index >= count:
            raise ConfigError(f"--device {name!r}: this machine has {count} CUDA device(s), cuda:0..cuda:{count - 1}")
    elif device.type == "mps" and not torch.backends.mps.is_available():
        raise ConfigError(f"--device {name!r}: MPS is not available on this machine; use --device cpu")
    elif device.type not in ("cpu", "cuda", "mps"):
        raise ConfigError(f"--device {name!r}: raydata trains and evaluates on cpu, cuda or mps only")
    return device
