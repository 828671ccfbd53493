"""Fixed-step driver for splitting steps: optional ``torch.compile``, recording, event counts,
status codes and a progress bar.

The step function has the signature ``step(y, p, t, k, keys, code, lo, hi) -> (y, code, *counts)``
with ``t`` the time (ms, float64 0-d tensor) and ``k`` the step counter (int64 0-d tensor) that
feeds the counter-based random numbers. Nothing syncs with the host inside a record interval.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import torch
from torch._higher_order_ops import while_loop
from tqdm.auto import tqdm

from ..compile_cache import SCALAR_CPP, CompileOrEager

# batch padding: every column runs through the same vectorised kernel path. ATen's and inductor's CPU loops take
# whole vectors (AVX-512: 16 float32 or 8 float64 lanes, ATen two vectors per iteration) and leave the rest to a
# scalar tail loop (other libm bits); a width that is a multiple of 32 never has a tail, on AVX2 or AVX-512, so a
# column's bits do not depend on the width (tests/test_speed_workers.py: 20 units at 32 columns equal the same
# units in a 40-unit batch at 64, eager; compiled: docs/unit.md, "Split by unit"). 32 rather than 64 so that
# one member of 50 units splits into two 32-wide parts.
PAD = 32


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


def padded_width(columns: int) -> int:
    """The batch width of ``columns`` padded to a multiple of :data:`PAD` (what :func:`pad_columns` makes)."""
    return -(-columns // PAD) * PAD


def pad_columns(x: torch.Tensor, batch: int) -> torch.Tensor:
    """Pad a last dimension of size ``batch`` to a multiple of :data:`PAD` (repeating the last column).

    Broadcast tables (last dimension 1 while ``batch > 1``) are returned unchanged.
    """
    if x.shape[-1] != batch or batch % PAD == 0:
        return x
    extra = PAD - batch % PAD
    return torch.cat([x, x[..., -1:].expand(*x.shape[:-1], extra)], dim=-1)


def narrow_width(n: int) -> int:
    """The narrowest batch width ``PAD * 4^j`` that holds ``n`` columns: the widths a stepper gathers its still
    moving columns into (few widths, so few shapes compile)."""
    w = PAD
    while w < n:
        w *= 4
    return w


def take_columns(x: torch.Tensor, cols: torch.Tensor | None, width: int) -> torch.Tensor:
    """The batch columns ``cols`` of ``x`` (None: all) where its last dimension is the batch ``width``; broadcast
    rows (last dimension 1) and 0-d tensors as they are."""
    return x[..., cols] if cols is not None and x.dim() and x.shape[-1] == width else x


def plain(*tensors: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Normal copies of the tensors an eager interval made under ``torch.inference_mode`` (which skips the
    autograd and version-counter dispatch of every op: the eager step is ~25 % faster, with the same bits), so
    the caller may update them in place."""
    return tuple(x.clone() for x in tensors)


@dataclass
class Windows:
    """A stepper's record of ``n`` consecutive windows (:meth:`Stepper.windows`,
    :meth:`~ngvu_torch.integrate.paced.PacedStepper.windows`): per window the state ``y`` ``[n_state, n, width]`` and
    the codes ``code`` ``[n, width]`` at its end, and the step outputs ``names`` summed over it, ``sums``
    ``[len(names), n, width]``."""

    y: torch.Tensor
    code: torch.Tensor
    sums: torch.Tensor
    names: tuple[str, ...]

    @classmethod
    def empty(cls, y: torch.Tensor, code: torch.Tensor, n: int, names: tuple[str, ...]) -> "Windows":
        """Room for ``n`` windows of a batch like ``y`` and ``code``."""
        width = y.shape[1]
        return cls(y.new_empty(y.shape[0], n, width), code.new_empty(n, width), y.new_empty(len(names), n, width),
                   tuple(names))

    def __len__(self) -> int:
        return self.code.shape[0]

    def at(self, j: int) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """Window ``j``: ``(y, code, sums)`` at its end, ``sums`` by name, each ``[width]``."""
        return self.y[:, j], self.code[j], dict(zip(self.names, self.sums[:, j].unbind(0)))


class Stepper:
    """Advances a splitting step ``step(y, p, t, k, keys, code, lo, hi) -> (y, code, *sums)`` over whole
    intervals of ``n`` steps of ``dt`` (ms), at time ``t = k * dt``; ``sums`` names the step outputs
    that :meth:`interval` sums over the interval (release events, window means).

    Eager: a Python loop. Compiled: the interval is one ``torch.compile``-d ``while_loop`` with the C++
    wrapper, so a step costs no Python dispatch, guard check or per-step tensor creation (static
    shapes; one compile per batch size, about a minute cold, less from the persistent cache of
    :mod:`ngvu_torch.compile_cache`). Where compiling fails the interval runs eagerly, with one warning.
    """

    def __init__(self, step, dt: float, compile: bool = False, sums: tuple[str, ...] = ()):
        self.step, self.dt, self.sums = step, dt, tuple(sums)
        self.advance = (CompileOrEager(self._interval, self._loop, dynamic=False, fullgraph=True,
                                       options={"cpp_wrapper": True} | SCALAR_CPP) if compile else self._loop)

    def _body(self, p, keys, lo, hi):
        def body(y, code, acc, k):
            t = k.to(torch.float64) * self.dt
            y, code, *c = self.step(y, p, t, k, keys, code, lo, hi)
            return y, code, acc + torch.stack(c), k + 1
        return body

    def _interval(self, y, code, acc, k, k_end, p, keys, lo, hi):
        return while_loop(lambda y, code, acc, k: k < k_end, self._body(p, keys, lo, hi), (y, code, acc, k))

    def _loop(self, y, code, acc, k, k_end, p, keys, lo, hi):
        body = self._body(p, keys, lo, hi)
        with torch.inference_mode():
            for _ in range(int(k_end - k)):
                y, code, acc, k = body(y, code, acc, k)
        return plain(y, code, acc, k)

    @staticmethod
    def start(width: int, device) -> torch.Tensor:
        """The clock of a fresh batch: the step counter (int64 0-d)."""
        return torch.tensor(0, dtype=torch.int64, device=device)

    def interval(self, y, code, k, duration_ms: float, p, keys, lo, hi):
        """The steps of ``duration_ms`` (a whole number of ``dt``) from step counter ``k`` (int64 0-d):
        ``(y, code, k, sums)`` with ``sums`` the named step outputs summed over the interval, each ``[batch]``."""
        n_steps = round(duration_ms / self.dt)
        acc = torch.zeros(len(self.sums), y.shape[1], dtype=y.dtype, device=y.device)
        y, code, acc, k = self.advance(y, code, acc, k, k + n_steps, p, keys, lo, hi)
        return y, code, k, dict(zip(self.sums, acc.unbind(0)))

    def windows(self, y, code, k, n: int, window_ms: float, p, keys, lo, hi):
        """``n`` consecutive intervals of ``window_ms``: ``(y, code, k, windows)`` at the end of the last one, and
        per interval the state, codes and sums at its end (:class:`Windows`; the batch steps together, so this is
        :meth:`interval` ``n`` times)."""
        out = Windows.empty(y, code, n, self.sums)
        for j in range(n):
            y, code, k, sums = self.interval(y, code, k, window_ms, p, keys, lo, hi)
            out.y[:, j], out.code[j] = y, code
            for i, name in enumerate(self.sums):
                out.sums[i, j] = sums[name]
        return y, code, k, out

    def mean(self, total: torch.Tensor, duration_ms: float) -> torch.Tensor:
        """The mean over an interval of ``duration_ms`` from the sum of a value over its steps."""
        return total / round(duration_ms / self.dt)


def run(stepper: Stepper, y, p, keys, *, n_steps: int, record_every: int, observe, lo, hi, n_counts: int,
        k0: int = 0, code=None, progress: bool = False, desc: str = "steps"):
    """Integrate ``n_steps`` from step ``k0``. Returns ``(y, code, records, counts)``.

    ``records[name]`` is ``[batch, n_records]`` from ``observe(y, p)`` after every ``record_every``
    steps; ``counts`` is ``[n_counts, batch, n_records]``, the step outputs summed per interval.
    ``code`` (int8 ``[batch]``): the incoming status codes (frozen columns stay frozen).
    """
    device = y.device
    batch = y.shape[1]
    if code is None:
        code = torch.zeros(batch, dtype=torch.int8, device=device)
    n_rec = n_steps // record_every
    counts = torch.zeros(n_counts, batch, n_rec, dtype=y.dtype, device=device)
    records: dict[str, torch.Tensor] = {}
    k = torch.tensor(k0, dtype=torch.int64, device=device)
    with single_thread(device), tqdm(total=n_steps, desc=desc, unit="step", disable=not progress,
                                     mininterval=0.5, leave=False) as bar:
        for r in range(n_rec):
            acc = torch.zeros(n_counts, batch, dtype=y.dtype, device=device)
            y, code, acc, k = stepper.advance(y, code, acc, k, k + record_every, p, keys, lo, hi)
            for name, v in observe(y, p).items():
                if name not in records:
                    records[name] = torch.empty(batch, n_rec, dtype=v.dtype, device=device)
                records[name][:, r] = v
            counts[:, :, r] = acc
            bar.update(record_every)
    return y, code, records, counts
