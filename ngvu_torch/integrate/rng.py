"""Counter-based random numbers: every draw is a pure function of (seed, member, unit, step, stream).

No generator state is carried, so a member's random path is the same whatever batch, chunk, device
position or dask worker computes it. The mixer is a 32-bit integer hash in the style of
Wellons' "lowbias32" (xor-shift-multiply rounds), computed in int64 with products kept below 2^63 so
that torch's integer arithmetic is exact on every backend. Keys are mixed once per batch
(:func:`stream_keys`); each step needs one hash round per draw (:func:`uniform`).
"""

from __future__ import annotations

import math

import torch

_M32 = 0xFFFFFFFF
_C1 = 0x7FEB352D  # odd multipliers < 2^31: x (< 2^32) * C < 2^63
_C2 = 0x5BD1E995
_GOLDEN = 0x9E3779B9


def mix32(x: torch.Tensor) -> torch.Tensor:
    """Bijective 32-bit mixer on int64 tensors holding values in [0, 2^32)."""
    x = x ^ (x >> 16)
    x = (x * _C1) & _M32
    x = x ^ (x >> 15)
    x = (x * _C2) & _M32
    x = x ^ (x >> 16)
    x = (x * _C1) & _M32
    return x ^ (x >> 15)


def _fold(h: torch.Tensor, v) -> torch.Tensor:
    v = torch.as_tensor(v, dtype=torch.int64, device=h.device)
    h = mix32(h ^ (v & _M32))
    return mix32(h ^ ((v >> 32) & _M32) ^ _GOLDEN)


def stream_keys(seed: int, member_ids: torch.Tensor, n_units: int, n_streams: int,
                unit_offset: int = 0) -> torch.Tensor:
    """Keys ``[n_streams, members * n_units]`` (int64), one per (seed, member, unit, stream); the units are the
    global units ``unit_offset .. unit_offset + n_units - 1`` (a part of a run split by unit)."""
    dev = member_ids.device
    member = member_ids.to(torch.int64).repeat_interleave(n_units)
    unit = torch.arange(unit_offset, unit_offset + n_units, dtype=torch.int64, device=dev).repeat(member_ids.numel())
    h = _fold(torch.full_like(member, 0x243F6A88), int(seed))
    h = _fold(h, member)
    h = _fold(h, unit)
    streams = torch.arange(n_streams, dtype=torch.int64, device=dev)[:, None]
    return _fold(h[None, :].expand(n_streams, -1), streams)


def uniform(keys: torch.Tensor, step: torch.Tensor, dtype) -> torch.Tensor:
    """Uniforms in (0, 1) for ``keys`` (any shape) at integer ``step`` (0-d int64 tensor).

    53-bit-free construction: two independent 32-bit words give 2^-32 resolution in float32 terms
    and ~2^-53 in float64 (the second word refines the first).
    """
    lo = step & _M32
    hi = (step >> 32) & _M32
    h1 = mix32(keys ^ mix32(lo ^ _GOLDEN) ^ hi)
    h2 = mix32(h1 ^ _C2)
    u = (h1.to(dtype) + (h2.to(dtype) + 0.5) * (2.0**-32)) * (2.0**-32)
    return u.clamp(min=torch.finfo(dtype).tiny, max=1.0 - torch.finfo(dtype).eps)


def uniform_pair(keys: torch.Tensor, step: torch.Tensor, dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """Two independent uniforms in (0, 1) at 2^-32 resolution for ``keys`` at ``step``, one from each 32-bit word
    of the hash that :func:`uniform` combines into one (the same cost as one :func:`uniform`)."""
    lo = step & _M32
    hi = (step >> 32) & _M32
    h1 = mix32(keys ^ mix32(lo ^ _GOLDEN) ^ hi)
    h2 = mix32(h1 ^ _C2)
    return tuple((h.to(dtype) + 0.5) * (2.0**-32) for h in (h1, h2))


def box_muller(u1: torch.Tensor, u2: torch.Tensor) -> torch.Tensor:
    """Standard normals from two independent uniforms."""
    return torch.sqrt(-2.0 * torch.log(u1)) * torch.cos((2.0 * math.pi) * u2)


def poisson_small(mean: torch.Tensor, u: torch.Tensor, kmax: int = 3) -> torch.Tensor:
    """Poisson counts clipped at ``kmax`` by inversion with one uniform (exact for k < kmax)."""
    p = torch.exp(-mean)
    cdf = p
    k = (u >= cdf).to(mean.dtype)
    for j in range(1, kmax):
        p = p * mean / j
        cdf = cdf + p
        k = k + (u >= cdf).to(mean.dtype)
    return k
