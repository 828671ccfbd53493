"""Integrate the deterministic part of a model with torchdiffeq (fixed-grid rk4 or adaptive dopri5).

Used as an independent cross-check of the splitting step and for users who want adaptive-accuracy
runs. torchdiffeq works on ``[batch, n_state]``; the engine's rows are ``[n_state, batch]``, so the
adapter transposes at the boundary. Discrete states (sensors, clocks) have zero derivative here.
"""

from __future__ import annotations

import torch
from torchdiffeq import odeint


def odeint_rows(rhs, y0: torch.Tensor, t: torch.Tensor, method: str = "dopri5", step_size: float | None = None,
                rtol: float = 1e-8, atol: float = 1e-10, jump_t=None) -> torch.Tensor:
    """Solve ``dy/dt = rhs(t, y)`` for ``y0`` ``[n_state, batch]`` at times ``t``; returns ``[n_t, n_state, batch]``.

    ``method``: ``rk4`` (fixed grid, needs ``step_size``) or ``dopri5`` (adaptive, ``rtol``/``atol``,
    ``jump_t``: times of discontinuities, e.g. stimulus pulse edges, that the adaptive solver must
    not step across).
    """
    def f(tt, yb):
        return rhs(tt, yb.T).T

    options = {}
    if method == "rk4":
        if step_size is None:
            raise ValueError("rk4 needs step_size")
        options["step_size"] = step_size
    elif jump_t is not None:
        options["jump_t"] = torch.as_tensor(jump_t, dtype=y0.dtype)
    sol = odeint(f, y0.T.contiguous(), t, method=method, rtol=rtol, atol=atol, options=options)
    return sol.transpose(1, 2)
