"""Batched linearly-implicit (Rosenbrock) step for stiff blocks of ``[n_state, batch]`` states.

ROS2 of Verwer et al. (1999, SIAM J Sci Comput 20:1456), L-stable, order 2 for any Jacobian
approximation W (it is a W-method), gamma = 1 + 1/sqrt(2)::

    W = I - gamma h J,   W k1 = f(y),   W k2 = f(y + h k1) - 2 k1,   y1 = y + h (3/2 k1 + 1/2 k2)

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


def ros2_step(f: Callable[[torch.Tensor], torch.Tensor], y: torch.Tensor, h: float) -> torch.Tensor:
    """One ROS2 step of length ``h`` for the autonomous system dy/dt = f(y)."""
    f0, jac = jacobian(f, y)
    n = y.shape[0]
    w = torch.eye(n, dtype=y.dtype, device=y.device) - (GAMMA * h) * jac
    lu, piv, _ = torch.linalg.lu_factor_ex(w)

    def solve(rhs):
        return torch.linalg.lu_solve(lu, piv, rhs.T.unsqueeze(-1)).squeeze(-1).T

    k1 = solve(f0)
    k2 = solve(f(y + h * k1) - 2.0 * k1)
    return y + h * (1.5 * k1 + 0.5 * k2)


def ros2_step_guarded(make_f, y: torch.Tensor, h: float, ok, max_splits: int = 6) -> torch.Tensor:
    """ROS2 step of ``h``; columns that were ``ok`` before but not after are redone with 2, 4, ...,
    2**max_splits substeps (only those columns). ``make_f(idx)`` returns f for the columns ``idx``
    (``None``: all); ``ok(y)`` gives a boolean per column. Columns still failing keep their last try."""
    y1 = ros2_step(make_f(None), y, h)
    bad = ok(y) & ~ok(y1)
    for k in range(1, max_splits + 1):
        if not bool(bad.any()):
            break
        idx = bad.nonzero().squeeze(1)
        f, ys, m = make_f(idx), y[:, idx], 2**k
        for _ in range(m):
            ys = ros2_step(f, ys, h / m)
        y1[:, idx] = ys
        bad[idx] = ~ok(ys)
    return y1
