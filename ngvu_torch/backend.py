"""Floating-point types and devices: the one place where their names are parsed and checked."""

from __future__ import annotations

import torch

from .errors import ConfigError

DTYPES = {"float64": torch.float64, "float32": torch.float32}


def _named(field: str, value) -> str:
    """``--dtype 'x'`` for a command-line option, ``dtype = 'x'`` for a spec key or argument."""
    return f"{field} {value!r}" if field.startswith("--") else f"{field} = {value!r}"


def parse_dtype(value, field: str = "dtype") -> torch.dtype:
    """``"float64"``/``"float32"`` (or the torch dtype itself) -> torch dtype."""
    if isinstance(value, torch.dtype) and value in DTYPES.values():
        return value
    if value not in DTYPES:
        raise ConfigError(f"{_named(field, value)}; allowed: {', '.join(DTYPES)}")
    return DTYPES[value]


def parse_device(value, field: str = "device") -> str:
    """``cpu``, ``cuda`` or ``cuda:N``; CUDA only where a device is present."""
    try:
        dev = torch.device(value)
    except (RuntimeError, TypeError):
        raise ConfigError(f"{_named(field, value)} is not a torch device; allowed: cpu, cuda, cuda:N") from None
    if dev.type not in ("cpu", "cuda"):
        raise ConfigError(f"{_named(field, value)}; allowed: cpu, cuda, cuda:N")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"{_named(field, value)}: CUDA is not available on this machine; use cpu")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise ConfigError(f"{_named(field, value)}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    return str(value)
