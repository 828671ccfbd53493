"""Exponential (Rush-Larsen) updates and the shared safe helpers for removable singularities.

Every continuous state is written as ``dx/dt = a - b x`` with ``a``, ``b`` evaluated at the step
start (``b = 0`` for states without a linear self term). One step of length ``dt`` is then the exact
solution with frozen ``a``, ``b``:

    x(t + dt) = x + (a - b x) * dt * phi1(b dt),   phi1(z) = (1 - exp(-z)) / z

which is the Rush-Larsen update for gates (a = alpha, b = alpha + beta), exponential Euler for
conductance-based membranes and forward Euler where ``b = 0`` (Rush & Larsen 1978; Sundnes et al.
2009). The same ``(a, b)`` pair gives the right-hand side ``a - b x`` for RK4/dopri5 cross-checks.
"""

import torch


def phi1(z: torch.Tensor) -> torch.Tensor:
    """``(1 - exp(-z)) / z`` with the limit 1 at z = 0 (series for |z| < 1e-4)."""
    small = z.abs() < 1e-4
    zs = torch.where(small, torch.ones_like(z), z)
    return torch.where(small, 1.0 - 0.5 * z + z * z / 6.0, -torch.expm1(-zs) / zs)


def exp_step(x: torch.Tensor, a: torch.Tensor, b: torch.Tensor, dt: float) -> torch.Tensor:
    """Exact step of ``dx/dt = a - b x`` over ``dt`` with frozen ``a``, ``b``."""
    return x + (a - b * x) * (dt * phi1(b * dt))


def stack_terms(terms: dict, names, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The drift terms ``{row name: (a, b)}`` of the rows ``names`` as two ``[len(names), batch]`` tensors in the
    dtype and batch shape of the rows of ``like`` (``[n_state, batch]``)."""
    shape = like.shape[1:]

    def row(v):
        if isinstance(v, torch.Tensor) and v.shape == shape and v.dtype == like.dtype:
            return v  # the usual case: no op
        return torch.as_tensor(v, dtype=like.dtype, device=like.device).expand(shape)
    return tuple(torch.stack([row(terms[n][j]) for n in names]) for j in (0, 1))


def exp_step_rows(y: torch.Tensor, terms: dict, names, dt) -> list[torch.Tensor]:
    """The rows of ``y`` (``[n_state, batch]``, row names ``names``) after :func:`exp_step` of every row named in
    ``terms`` (``{row name: (a, b)}``) over ``dt``; the other rows as they are. The same elementwise arithmetic in
    either layout: compiled, row by row (inductor fuses the rows into one kernel; a stack would add
    intermediates); eager, one step of the stacked rows, a dozen tensor ops instead of a dozen per row (the eager
    step is bound by the per-op dispatch, about 5 us an op)."""
    if torch.compiler.is_compiling():
        return [exp_step(y[i], *terms[n], dt) if n in terms else y[i] for i, n in enumerate(names)]
    rows = list(y.unbind(0))
    idx = [i for i, n in enumerate(names) if n in terms]
    a, b = stack_terms(terms, [names[i] for i in idx], y)
    for i, r in zip(idx, exp_step(y[idx], a, b, dt).unbind(0)):
        rows[i] = r
    return rows


def vtrap(x: torch.Tensor, y: float) -> torch.Tensor:
    """``x / (exp(x / y) - 1)`` with its limit ``y`` at x = 0 (HH alpha_n, alpha_m singularities)."""
    small = (x / y).abs() < 1e-6
    xs = torch.where(small, torch.ones_like(x), x)
    return torch.where(small, y * (1.0 - 0.5 * x / y), xs / torch.expm1(xs / y))


def hill(x: torch.Tensor, k, n, vmax=None) -> torch.Tensor:
    """Hill function ``x^n / (x^n + k^n)``, times ``vmax`` where given (``vmax x^n / (x^n + k^n)``),
    for x >= 0 (negative x counts as 0); ``k`` in the units of ``x``, ``n`` dimensionless.

    The one Hill curve of the cell mechanisms (synapse and vascular block alike).
    """
    xn = x.clamp(min=0.0) ** n
    return xn / (xn + k**n) if vmax is None else vmax * xn / (xn + k**n)
