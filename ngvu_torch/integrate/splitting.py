"""Fixed-step driver for splitting steps: optional ``torch.compile``, recording, event counts,
status codes and a progress bar.

The step function has the signature ``step(y, p, t, k, keys, code, lo, hi) -> (y, code, *counts)``
with ``t`` the time (ms, float64 0-d tensor) and ``k`` the step counter (int64 0-d tensor) that
feeds the counter-based random numbers. Nothing syncs with the host inside the loop except the
recording copies every ``record_every`` steps.
"""

from __future__ import annotations

import torch
from tqdm.auto import tqdm

PAD = 64  # batch padding: every column runs through the same vectorised kernel path


def pad_columns(x: torch.Tensor, batch: int) -> torch.Tensor:
    """Pad the last dimension to a multiple of :data:`PAD` by repeating the last column."""
    if x.shape[-1] == 1 or x.shape[-1] % PAD == 0:
        return x
    extra = PAD - batch % PAD
    return torch.cat([x, x[..., -1:].expand(*x.shape[:-1], extra)], dim=-1)


def compiled(step):
    """``torch.compile`` of a step (static shapes; recompiles once per batch size)."""
    return torch.compile(step, dynamic=False, fullgraph=False)


def run(step, y, p, keys, *, dt: float, n_steps: int, record_every: int, observe, lo, hi,
        n_counts: int, t0: float = 0.0, k0: int = 0, progress: bool = False, desc: str = "steps"):
    """Integrate ``n_steps`` of ``dt`` (ms). Returns ``(y, code, records, counts)``.

    ``records[name]`` is ``[batch, n_records]`` from ``observe(y, p)`` after every ``record_every``
    steps; ``counts`` is ``[n_counts, batch, n_records]``, the step outputs summed per interval.
    """
    device = y.device
    batch = y.shape[1]
    code = torch.zeros(batch, dtype=torch.int8, device=device)
    n_rec = n_steps // record_every
    counts = torch.zeros(n_counts, batch, n_rec, dtype=y.dtype, device=device)
    acc = torch.zeros(n_counts, batch, dtype=y.dtype, device=device)
    records: dict[str, torch.Tensor] = {}
    bar = tqdm(total=n_steps, desc=desc, unit="step", disable=not progress, mininterval=0.5, leave=False)
    t = torch.tensor(t0, dtype=torch.float64, device=device)
    for i in range(n_steps):
        k = torch.tensor(k0 + i, dtype=torch.int64, device=device)
        y, code, *c = step(y, p, t0 + i * dt + 0 * t, k, keys, code, lo, hi)
        acc += torch.stack(c)
        if (i + 1) % record_every == 0:
            r = (i + 1) // record_every - 1
            for name, v in observe(y, p).items():
                if name not in records:
                    records[name] = torch.empty(batch, n_rec, dtype=v.dtype, device=device)
                records[name][:, r] = v
            counts[:, :, r] = acc
            acc.zero_()
        if progress and (i + 1) % 1000 == 0:
            bar.update(1000)
    bar.close()
    return y, code, records, counts
