"""Static state schemas: named rows of one contiguous ``[n_state, batch]`` tensor.

Each mechanism declares its states as ``(name, units, lo, hi)``; ``lo``/``hi`` is the physical range
used by the status check (a state outside it freezes the member with ``OUT_OF_RANGE``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class Var:
    name: str
    units: str
    lo: float = -float("inf")
    hi: float = float("inf")
    long_name: str = ""


class StateSchema:
    """Ordered state rows with units and physical ranges; ``schema.idx['ca']`` is a row index."""

    def __init__(self, variables):
        self.vars = tuple(variables)
        self.names = tuple(v.name for v in self.vars)
        if len(set(self.names)) != len(self.names):
            raise ValueError(f"duplicate state names in {self.names}")
        self.idx = {n: i for i, n in enumerate(self.names)}

    def __len__(self):
        return len(self.vars)

    def __add__(self, other: "StateSchema") -> "StateSchema":
        return StateSchema(self.vars + other.vars)

    def bounds(self, dtype=torch.float64, device="cpu"):
        """``(lo, hi)`` as ``[n_state, 1]`` tensors for :func:`ngvu_torch.integrate.status.check_state`."""
        lo = torch.tensor([v.lo for v in self.vars], dtype=dtype, device=device)[:, None]
        hi = torch.tensor([v.hi for v in self.vars], dtype=dtype, device=device)[:, None]
        return lo, hi

    def as_dict(self, y: torch.Tensor) -> dict[str, torch.Tensor]:
        """Named views (rows) of ``y`` — for tests and outputs, not the hot loop."""
        return {n: y[i] for i, n in enumerate(self.names)}

    def stack(self, values: dict[str, torch.Tensor | float], batch: int, dtype=torch.float64, device="cpu"):
        """Build ``[n_state, batch]`` from per-name values (scalars or ``[batch]``); all names required."""
        missing = set(self.names) - values.keys()
        if missing:
            raise KeyError(f"initial values missing for {sorted(missing)}")
        y = torch.empty(len(self), batch, dtype=dtype, device=device)
        for i, n in enumerate(self.names):
            y[i] = torch.as_tensor(values[n], dtype=dtype, device=device)
        return y


class Rows:
    """Attribute access to named rows of a ``[n, batch]`` tensor or row list (``rows.ca`` is row ``idx['ca']``).

    ``prefix`` selects a block: ``Rows(y, idx, 'glu_').c`` is row ``glu_c``. Under ``torch.compile``
    the lookups are resolved at trace time.
    """

    def __init__(self, t, idx: dict[str, int], prefix: str = ""):
        self.t = t.unbind(0) if isinstance(t, torch.Tensor) else t  # one op for all row views
        self.idx, self.prefix = idx, prefix

    def __getattr__(self, name: str) -> torch.Tensor:
        if name in ("t", "idx", "prefix"):
            raise AttributeError(name)
        key = self.prefix + name
        if key not in self.idx:
            raise AttributeError(f"no row {key!r}")
        return self.t[self.idx[key]]


def prefixed(prefix: str, variables) -> tuple[Var, ...]:
    """Copies of ``variables`` with names ``prefix + name``."""
    return tuple(Var(prefix + v.name, v.units, v.lo, v.hi, v.long_name) for v in variables)
