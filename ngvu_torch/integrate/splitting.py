"""Fixed-step driver for splitting steps: optional ``torch.compile``, recording, event counts,
status codes and a progress bar.

The step function has the signature ``step(y, p, t, k, keys, code, lo, hi) -> (y, code, *counts)``
with ``t`` the time (ms, float64 0-d tensor) and ``k`` the step counter (int64 0-d tensor) that
feeds the counter-based random numbers. Nothing syncs with the host inside the loop except the
recording copies every ``record_every`` steps.
"""

from __future__ import annotations

import contextlib

import torch
from tqdm.auto import tqdm

PAD = 64  # batch padding: every column runs through the same vectorised kernel path


@contextlib.contextmanager
def single_thread(device):
    """One intra-op CPU thread while stepping.

    With several threads torch splits an elementwise op at arbitrary element offsets, so the
    elements at a split run through the scalar tail loop (e.g. std::expm1) instead of the vector
    kernel, and a member's last bits would depend on its batch position. Parallelism across members
    comes from running chunks in separate processes (``ngvu ensemble --workers``).
    """
    if torch.device(device).type != "cpu":
        yield
        return
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


def pad_columns(x: torch.Tensor, batch: int) -> torch.Tensor:
    """Pad a last dimension of size ``batch`` to a multiple of :data:`PAD` (repeating the last column).

    Broadcast tables (last dimension 1 while ``batch > 1``) are returned unchanged.
    """
    if x.shape[-1] != batch or batch % PAD == 0:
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
    with single_thread(device), tqdm(total=n_steps, desc=desc, unit="step", disable=not progress,
                                     mininterval=0.5, leave=False) as bar:
        for i in range(n_steps):
            k = torch.tensor(k0 + i, dtype=torch.int64, device=device)
            t = torch.tensor(t0 + i * dt, dtype=torch.float64, device=device)  # a tensor: no recompiles
            y, code, *c = step(y, p, t, k, keys, code, lo, hi)
            acc += torch.stack(c)
            if (i + 1) % record_every == 0:
                r = (i + 1) // record_every - 1
                for name, v in observe(y, p).items():
                    if name not in records:
                        records[name] = torch.empty(batch, n_rec, dtype=v.dtype, device=device)
                    records[name][:, r] = v
                counts[:, :, r] = acc
                acc.zero_()
            if (i + 1) % 1000 == 0:
                bar.update(1000)
    return y, code, records, counts
