"""Batched linearly-implicit (Rosenbrock) step for stiff blocks of ``[n_state, batch]`` states.

ROS2 of Verwer et al. (1999, SIAM J Sci Comput 20:1456), L-stable, order 2 for any Jacobian
approximation W (it is a W-method), gamma = 1 + 1/sqrt(2)::

    W = I - gamma h J,   W k1 = f(y),   W k2 = f(y + h k1) - 2 k1,   y1 = y + h (3/2 k1 + 1/2 k2)

with the embedded first-order solution y + h k1 as local error estimate. :func:`ros2_adaptive`
advances a whole slow step h and bisects it, per column, where the estimate (or the physical-range
check) rejects the step, so a fixed exchange step of tens of ms stays accurate through fast events
(Ca spikes) without slowing the quiet columns.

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


def ros2_step(f: Callable[[torch.Tensor], torch.Tensor], y: torch.Tensor, h: float):
    """One ROS2 step of length ``h`` for dy/dt = f(y): ``(y1, err)`` with the embedded first-order
    error estimate err = y1 - (y + h k1) = h (k1 + k2)/2."""
    f0, jac = jacobian(f, y)
    n = y.shape[0]
    w = torch.eye(n, dtype=y.dtype, device=y.device) - (GAMMA * h) * jac
    lu, piv, _ = torch.linalg.lu_factor_ex(w)

    def solve(rhs):
        return torch.linalg.lu_solve(lu, piv, rhs.T.unsqueeze(-1)).squeeze(-1).T

    k1 = solve(f0)
    k2 = solve(f(y + h * k1) - 2.0 * k1)
    return y + h * (1.5 * k1 + 0.5 * k2), 0.5 * h * (k1 + k2)


def ros2_adaptive(make_f, y: torch.Tensor, h: float, accept, depth: int = 8, idx=None) -> torch.Tensor:
    """Advance by ``h`` with ROS2; every column whose step is not accepted is redone as two half steps,
    recursively (at most 2**depth substeps, only for those columns).

    ``make_f(idx)`` returns f for the columns ``idx`` of the full batch (``None``: all);
    ``accept(y0, y1, err)`` gives a boolean per column (error below tolerance, state physical). Columns
    still rejected at full depth keep their last try (the caller's status check flags them)."""
    y1, err = ros2_step(make_f(idx), y, h)
    bad = ~accept(y, y1, err)
    if depth == 0 or not bool(bad.any()):
        return y1
    sub = bad.nonzero().squeeze(1)
    where = sub if idx is None else idx[sub]
    ys = ros2_adaptive(make_f, y[:, sub], 0.5 * h, accept, depth - 1, where)
    y1[:, sub] = ros2_adaptive(make_f, ys, 0.5 * h, accept, depth - 1, where)
    return y1
