"""Checkpoints read without executing code: tensors and plain JSON metadata, ``torch.load(weights_only=True)``.

:func:`save_checkpoint` writes ``{"tensors": {name: Tensor}, "meta": JSON text}`` with ``torch.save``;
:func:`load_checkpoint` reads it with ``torch.load(..., weights_only=True)``, whose unpickler accepts
only tensors and plain containers, so a file carrying any other pickled object (a class instance, a
function, a ``__reduce__`` payload) is refused with a ConfigError before anything of it runs. The
metadata travels as JSON text, never as pickled Python objects.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from .errors import ConfigError


def save_checkpoint(path, tensors: dict[str, torch.Tensor], meta: dict) -> Path:
    """Write ``tensors`` (name -> tensor, moved to the CPU) and ``meta`` (JSON-able data) to ``path``."""
    bad = [k for k, v in tensors.items() if not (isinstance(k, str) and torch.is_tensor(v))]
    if bad:
        raise ConfigError(f"checkpoint {path}: tensors {bad!r} must be name -> torch.Tensor")
    try:
        text = json.dumps(meta, sort_keys=True, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"checkpoint {path}: meta must be plain JSON data ({e})") from None
    p = Path(path)
    torch.save({"tensors": {k: v.detach().cpu() for k, v in tensors.items()}, "meta": text}, p)
    return p


def load_checkpoint(path) -> tuple[dict[str, torch.Tensor], dict]:
    """``(tensors, meta)`` of a checkpoint written by :func:`save_checkpoint`; ConfigError for a missing
    file, one that carries pickled objects other than tensors and containers, or another layout."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"checkpoint {path}: file not found")
    try:
        doc = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # the restricted unpickler raises UnpicklingError; torch wraps some as RuntimeError
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ConfigError(f"checkpoint {path}: refused, it is no plain tensor checkpoint (weights_only load "
                          f"failed: {first})") from None
    if not (isinstance(doc, dict) and set(doc) == {"tensors", "meta"} and isinstance(doc["tensors"], dict)
            and isinstance(doc["meta"], str) and all(torch.is_tensor(v) for v in doc["tensors"].values())):
        raise ConfigError(f"checkpoint {path}: not written by save_checkpoint (expected tensors and JSON meta)")
    try:
        meta = json.loads(doc["meta"])
    except ValueError as e:
        raise ConfigError(f"checkpoint {path}: meta is not JSON ({e})") from None
    return doc["tensors"], meta
