"""Batched linearly-implicit (Rosenbrock) step for stiff blocks of ``[n_state, batch]`` states.

ROS2 of Verwer et al. (1999, SIAM J Sci Comput 20:1456), L-stable, order 2 for any Jacobian
approximation W (it is a W-method), gamma = 1 + 1/sqrt(2)::

    W = I - gamma h J,   W k1 = f(y),   W k2 = f(y + h k1) - 2 k1,   y1 = y + h (3/2 k1 + 1/2 k2)

with the embedded first-order solution y + h k1 as local error estimate. :func:`ros2_adaptive`
advances a whole slow step h with per-column substeps where the estimate (or the physical-range
check) asks for them, so a fixed exchange step of tens of ms stays accurate through fast events
(Ca spikes); the columns still moving are gathered into narrower batches of a few fixed widths.

J = df/dy per batch column by one-sided finite differences, evaluated in a single call of ``f`` on a
widened state ``[n, n + 1, batch]`` (slot 0 unperturbed, slot c + 1 with y_c perturbed by
sqrt(eps) max(|y_c|, floor)); ``f`` must therefore act column-wise on any trailing shape (parameter and
input rows broadcast). Since ROS2 keeps its order for inexact W, the O(sqrt(eps)) Jacobian error
only touches stability, not accuracy. (Forward-mode AD gives the same J but is ~50x slower here.)
One LU per member (``torch.linalg.lu_factor_ex``): a singular or non-finite member gives non-finite
values in its own column only, which the caller's status check flags.
"""

from __future__ import annotations

import math
from typing import Callable

import torch

from .splitting import narrow_width

GAMMA = 1.0 + 1.0 / math.sqrt(2.0)


def jacobian(f: Callable[[torch.Tensor], torch.Tensor], y: torch.Tensor, floor: float = 1e-6):
    """``(f(y), J)`` with J ``[batch, n, n]``, J[b, r, c] = d f_r / d y_c at column b of ``y`` ``[n, batch]``."""
    n, batch = y.shape
    eps = math.sqrt(torch.finfo(y.dtype).eps)
    h = eps * y.abs().clamp_min(floor)
    wide = y[:, None, :].repeat(1, n + 1, 1)
    diag = torch.arange(n, device=y.device)
    wide[diag, diag + 1] += h
    h = wide[diag, diag + 1] - y  # the perturbation actually represented
    fw = f(wide)
    f0 = fw[:, 0]
    jac = (fw[:, 1:] - f0[:, None]) / h[None]  # [r, c, b]
    return f0, jac.permute(2, 0, 1)


def ros2_step(f: Callable[[torch.Tensor], torch.Tensor], y: torch.Tensor, h):
    """One ROS2 step of length ``h`` (float, or a ``[batch]`` tensor of per-column lengths) for
    dy/dt = f(y): ``(y1, err)`` with the embedded first-order error estimate
    err = y1 - (y + h k1) = h (k1 + k2)/2."""
    f0, jac = jacobian(f, y)
    n = y.shape[0]
    h = torch.as_tensor(h, dtype=y.dtype, device=y.device)
    w = torch.eye(n, dtype=y.dtype, device=y.device) - (GAMMA * h.reshape(-1, 1, 1)) * jac
    lu, piv, _ = torch.linalg.lu_factor_ex(w)

    def solve(rhs):
        return torch.linalg.lu_solve(lu, piv, rhs.T.unsqueeze(-1)).squeeze(-1).T

    k1 = solve(f0)
    k2 = solve(f(y + h * k1) - 2.0 * k1)
    return y + h * (1.5 * k1 + 0.5 * k2), 0.5 * h * (k1 + k2)


def ros2_adaptive(f, y: torch.Tensor, h: float, error_ratio, min_fraction: float = 2.0**-8,
                  h0: torch.Tensor | None = None, exact=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Advance every column by ``h`` with ROS2 substeps of its own length: ``(y(h), first)``, ``first`` each
    column's first accepted substep.

    ``f(z, cols)`` is dz/dt of the batch columns ``cols`` (an index tensor, or None for every column) at a state
    ``z`` of those columns (any trailing shape, :func:`jacobian`). ``error_ratio(y0, y1, err)`` gives per column
    the error norm relative to the tolerance (``<= 1`` accepts; ``inf`` for a state that left its physical
    range; ``0`` for a column to pass through). A rejected substep is retried shorter, an accepted one lets the
    next grow, with the standard controller ``0.9 ratio^(-1/2)`` clipped to [0.2, 2] for an order-1 estimate
    (Hairer & Wanner 1996, IV.8). Substeps never fall below ``min_fraction * h``; a column rejected there keeps
    that substep (the caller's status check flags it). Each column's first trial substep is ``h0`` (``[batch]``,
    clipped to [min_fraction h, h]; None: ``h``): a caller that steps window after window passes the previous
    window's ``first``, since each window of the unit starts the same kind of transient (docs/unit.md: 13 % fewer
    substeps than a first trial of the whole window, rejected down to it). ``exact(y0, y1, err, h, cols)`` (None:
    none) returns ``(y1, err)`` (the substep's own tensors, which it may update in place) with the rows that have a
    closed-form solution over a substep of length ``h`` (``[columns]``) set to it and their error estimate to 0, before the error test: ROS2 keeps order 2 for the
    other rows, and such a row's own transient no longer sets the substeps (the vascular block's neuronal Ca,
    :func:`~ngvu_torch.cell.nitric_oxide.ca_n_exact`).

    Once the columns still moving fit a quarter of the width they are gathered into a narrower batch
    (:func:`~ngvu_torch.integrate.splitting.narrow_width`, padded with copies of the last), so the columns that
    need many substeps do not make the whole batch take them. Each column's arithmetic is its own (the
    widths are whole vector lengths), so its path does not depend on the gathering."""
    batch = y.shape[1]
    done = torch.zeros(batch, dtype=y.dtype, device=y.device)
    h_min = min_fraction * h
    hc = torch.full_like(done, h) if h0 is None else h0.to(done).clamp(h_min, h)
    first = torch.zeros_like(done)  # 0 until a column's first accepted substep
    cols = None  # the gathered columns, or None for all
    while True:
        active = h - done > 1e-9 * h
        n = int(active.sum())
        if n == 0:
            return y, first
        if narrow_width(n) < (batch if cols is None else cols.numel()):
            moving = torch.nonzero(active).flatten()
            cols = torch.cat([moving, moving[-1:].expand(narrow_width(n) - n)])
            y = y.clone()
        take = (lambda x: x) if cols is None else (lambda x: x[..., cols])  # noqa: E731
        ys, ds, hs, act, fs = take(y), take(done), take(hc), take(active), take(first)
        left = h - ds
        hs = torch.where(act, torch.minimum(hs, left), torch.zeros_like(hs))
        y1, err = ros2_step(lambda z: f(z, cols), ys, hs)
        if exact is not None:
            y1, err = exact(ys, y1, err, hs, cols)
        ratio = error_ratio(ys, y1, err)
        last = hs >= left * (1.0 - 1e-12)
        ok = act & ((ratio <= 1.0) | (hs <= h_min * (1.0 + 1e-9)))
        ys = torch.where(ok, y1, ys)
        fs = torch.where(ok & (fs == 0.0), hs, fs)
        ds = torch.where(ok, torch.where(last, torch.full_like(ds, h), ds + hs), ds)
        fac = (0.9 * ratio.clamp_min(1e-12).rsqrt()).nan_to_num(0.2).clamp(0.2, 2.0)
        hs = torch.clamp(hs * fac, min=h_min)
        if cols is None:
            y, done, hc, first = ys, ds, hs, fs
        else:
            y[:, cols], done[cols], hc[cols], first[cols] = ys, ds, hs, fs
