"""Per-member integer status codes (torchode-style).

A member whose state turns non-finite or leaves its physical range is frozen with one of the fatal
codes; the rest of the batch goes on. ``NO_POLE`` is not fatal: the member goes on with its
neuronal Ca and nNOS held (:meth:`ngvu_torch.cell.vascular.Vascular.advance`). Codes are stored with
the outputs (``status``, dims ``(member,)``).
"""

from enum import IntEnum

import torch

OK = 0
NONFINITE = 1  # a state became NaN or +-Inf
OUT_OF_RANGE = 2  # a state left its physical range (e.g. negative concentration, radius <= 0)
SOLVER_FAILURE = 3  # an implicit/Newton solve did not converge
NO_POLE = 4  # neuronal Ca reached the nNOS activation pole (seed's NMDA sign); Ca_n and nNOS held since

NAMES = {OK: "ok", NONFINITE: "nonfinite", OUT_OF_RANGE: "out_of_range", SOLVER_FAILURE: "solver_failure",
         NO_POLE: "no_pole"}
Status = IntEnum("Status", {name.upper(): code for code, name in NAMES.items()})  # the codes by name (root API)


def fatal(code: torch.Tensor) -> torch.Tensor:
    """Columns that are frozen: any code but OK and the non-fatal NO_POLE."""
    return (code != OK) & (code != NO_POLE)


def merge(code: torch.Tensor, new: torch.Tensor) -> torch.Tensor:
    """Running status: the first code stays, except that NO_POLE yields to a later fatal code."""
    take = (code == OK) | ((code == NO_POLE) & fatal(new))
    return torch.where(take, new, code)


def check_state(y: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """Status per batch column of ``y`` ``[n_state, batch]`` against row bounds ``lo``/``hi`` ``[n_state, 1]``."""
    nonfinite = ~torch.isfinite(y).all(dim=0)
    out = ((y < lo) | (y > hi)).any(dim=0)
    code = torch.where(out, OUT_OF_RANGE, OK)
    return torch.where(nonfinite, NONFINITE, code).to(torch.int8)


def per_member(status_batch: torch.Tensor, n_units: int) -> torch.Tensor:
    """Member status ``[members]`` from unit statuses ``[members * n_units]``: the largest fatal code of its
    units, else NO_POLE if any unit has it, else OK."""
    s = status_batch.reshape(-1, n_units)
    worst_fatal = torch.where(fatal(s), s, torch.zeros_like(s)).max(dim=1).values
    return torch.where(worst_fatal != OK, worst_fatal, s.max(dim=1).values)
