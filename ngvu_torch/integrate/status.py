"""Per-member integer status codes (torchode-style).

A member whose state turns non-finite or leaves its physical range is frozen with one of these
codes; the rest of the batch goes on. Codes are stored with the outputs (``status``, dims
``(member,)``).
"""

import torch

OK = 0
NONFINITE = 1  # a state became NaN or +-Inf
OUT_OF_RANGE = 2  # a state left its physical range (e.g. negative concentration, radius <= 0)
SOLVER_FAILURE = 3  # an implicit/Newton solve did not converge

NAMES = {OK: "ok", NONFINITE: "nonfinite", OUT_OF_RANGE: "out_of_range", SOLVER_FAILURE: "solver_failure"}


def check_state(y: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """Status per batch column of ``y`` ``[n_state, batch]`` against row bounds ``lo``/``hi`` ``[n_state, 1]``."""
    nonfinite = ~torch.isfinite(y).all(dim=0)
    out = ((y < lo) | (y > hi)).any(dim=0)
    code = torch.where(out, OUT_OF_RANGE, OK)
    return torch.where(nonfinite, NONFINITE, code).to(torch.int8)


def per_member(status_batch: torch.Tensor, n_units: int) -> torch.Tensor:
    """Member status ``[members]`` from unit statuses ``[members * n_units]``: the first failing code."""
    s = status_batch.reshape(-1, n_units)
    return s.max(dim=1).values
