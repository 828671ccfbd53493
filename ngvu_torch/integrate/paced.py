"""Event-paced stepping: every column (member x unit) takes steps as long as its own state allows, in one
batched layout.

A step rule (:class:`ngvu_torch.cell.synapse.Pace`) gives each column its step from its state at the step
start: the fine step through spikes, releases and their transients, up to ``dt_max`` through the quiet
stretches. The paced step ``step(y, p, t, k, keys, t_end, code, lo, hi) -> (y, code, t, k, *sums)`` moves
each column from its own time ``t`` (ms) by its own step, never past its own ``t_end``, and counts its own steps
in ``k`` (the counter of its random numbers), so a column's path depends on nothing but its own state and
keys: not on its batch position, its neighbours' events or the batch size.

:meth:`PacedStepper.windows` runs the step through consecutive windows, in chunks of :data:`CHUNK` steps (one
``torch.compile``-d ``while_loop`` per chunk where compiled). Between chunks each column that reached the end of
its window is recorded and goes on into its next one, and the columns still moving are gathered into a narrower
batch once they fill no more than a quarter of it (widths ``32 * 4^j``, so few shapes compile), so the columns
that need fine steps do not make the whole batch take them. An interval is one window.
"""

from __future__ import annotations

import torch
from torch._higher_order_ops import while_loop

from ..compile_cache import SCALAR_CPP, CompileOrEager
from .splitting import Windows, narrow_width, plain, take_columns

CHUNK = 64  # steps between the host checks of an interval


class PacedStepper:
    """Advances a paced step (module docstring) over intervals; ``dt`` is the finest step (ms), ``sums``
    names the step outputs summed over an interval (event counts, time integrals)."""

    def __init__(self, step, dt: float, compile: bool = False, sums: tuple[str, ...] = ()):
        self.step, self.dt, self.sums = step, dt, tuple(sums)
        self.advance = (CompileOrEager(self._chunk, self._loop, dynamic=False, fullgraph=True,
                                       options={"cpp_wrapper": True} | SCALAR_CPP) if compile else self._loop)

    def _body(self, t_end, p, keys, lo, hi):
        def body(y, code, acc, t, k, i):
            y, code, t, k, *c = self.step(y, p, t, k, keys, t_end, code, lo, hi)
            return y, code, acc + torch.stack(c), t, k, i + 1
        return body

    def _chunk(self, y, code, acc, t, k, t_end, p, keys, lo, hi):
        def cond(y, code, acc, t, k, i):
            return (i < CHUNK) & ((t < t_end) & (code == 0)).any()
        i = torch.zeros((), dtype=torch.int64, device=y.device)
        return while_loop(cond, self._body(t_end, p, keys, lo, hi), (y, code, acc, t, k, i))[:5]

    def _loop(self, y, code, acc, t, k, t_end, p, keys, lo, hi):
        body = self._body(t_end, p, keys, lo, hi)
        i = torch.zeros((), dtype=torch.int64, device=y.device)
        with torch.inference_mode():
            for _ in range(CHUNK):
                if not bool(((t < t_end) & (code == 0)).any()):
                    break
                y, code, acc, t, k, i = body(y, code, acc, t, k, i)
        return plain(y, code, acc, t, k)

    @staticmethod
    def start(width: int, device) -> tuple[torch.Tensor, torch.Tensor]:
        """The clock of a fresh batch: time (ms, float64) and step counter (int64), both ``[width]``."""
        return (torch.zeros(width, dtype=torch.float64, device=device),
                torch.zeros(width, dtype=torch.int64, device=device))

    def interval(self, y, code, clock, duration_ms: float, p, keys, lo, hi):
        """Every column from its time to ``t0 + duration_ms`` with ``t0`` the clock's time (the same in every
        column at an interval start): ``(y, code, clock, sums)``, ``sums`` the named step outputs summed over
        the interval, each ``[batch]`` (one window of :meth:`windows`)."""
        y, code, clock, w = self.windows(y, code, clock, 1, duration_ms, p, keys, lo, hi)
        return y, code, clock, w.at(0)[2]

    def windows(self, y, code, clock, n: int, window_ms: float, p, keys, lo, hi):
        """``n`` consecutive windows of ``window_ms`` from the clock's time ``t0`` (the same in every column):
        ``(y, code, clock, windows)`` at the end of the last one, and per window the state, codes and sums at its end
        (:class:`~ngvu_torch.integrate.splitting.Windows`).

        Each column goes through its windows at its own pace: one that reaches the end of its window goes on into
        the next at the following chunk, without waiting for the columns still in an event. Its path is the one it
        takes window by window (a column at its window end does not move, and the window ends are the same
        floats, ``t0 + window_ms`` added up), so the batch takes about the columns' mean number of steps over the
        ``n`` windows rather than the sum of each window's slowest column (docs/unit.md, "Look-ahead")."""
        t, k = clock
        width, dev = y.shape[1], y.device
        edges, e = [], t.max().to(torch.float64)
        for _ in range(n):
            e = e + window_ms
            edges.append(e)
        edges = torch.stack(edges)  # [n] ms
        at = torch.zeros(width, dtype=torch.int64, device=dev)  # each column's window; n: through them all
        acc = torch.zeros(len(self.sums), width, dtype=y.dtype, device=dev)
        out = Windows.empty(y, code, n, self.sums)
        cols = None  # the gathered columns, or None for all
        while True:
            t_end = edges[at.clamp(max=n - 1)]
            while True:  # record the window ends reached (a frozen column passes all its windows at once)
                done = (at < n) & ((t >= t_end) | (code != 0))
                c = torch.nonzero(done).flatten()  # one host sync
                if c.numel() == 0:
                    break
                t = torch.where(done, t_end, t)  # frozen columns stop with their window
                w = at[c]
                out.y[:, w, c], out.code[w, c], out.sums[:, w, c] = y[:, c], code[c], acc[:, c]
                acc[:, c] = 0.0
                at = at + done.to(at.dtype)
                t_end = edges[at.clamp(max=n - 1)]
            left = torch.nonzero(at < n).flatten()
            m = left.numel()
            if m == 0:
                break
            if narrow_width(m) < (width if cols is None else cols.numel()):  # gather the moving columns
                cols = torch.cat([left, left[-1:].expand(narrow_width(m) - m)])  # (padded with copies of the last)
            sub = [take_columns(x, cols, width) for x in (y, code, acc, t, k, t_end, p, keys)]
            res = self.advance(*sub[:6], *sub[6:], lo, hi)
            if cols is None:
                y, code, acc, t, k = res
            else:
                for full, part in zip((y, code, acc, t, k), res):
                    full[..., cols] = part
        return y, code, (t, k), out

    def mean(self, total: torch.Tensor, duration_ms: float) -> torch.Tensor:
        """The mean over an interval of ``duration_ms`` from the sum of a time integral (value x ms)."""
        return total / duration_ms
