"""Per-member integer status codes (torchode-style).

A member whose state turns non-finite or leaves its physical range is frozen with one of the fatal
codes; the rest of the batch goes on. Two codes are not fatal (the outputs are kept): ``NO_POLE``,
the member goes on with its neuronal Ca and nNOS held (:meth:`ngvu_torch.cell.vascular.Vascular.advance`),
and ``NOT_PERIODIC``, the arterial run finished its beats without the beat-to-beat change falling
below the tolerance (its last beat is stored, but is no periodic state). Codes are stored with the
outputs (``status``, dims ``(member,)``); :data:`MEANINGS` explains each in words.
"""

from enum import IntEnum

import numpy as np
import torch

OK = 0
NONFINITE = 1  # a state became NaN or +-Inf
OUT_OF_RANGE = 2  # a state left its physical range (e.g. negative concentration, radius <= 0)
SOLVER_FAILURE = 3  # an implicit/Newton solve did not converge
NO_POLE = 4  # neuronal Ca reached the nNOS activation pole (seed's NMDA sign); Ca_n and nNOS held since
NOT_PERIODIC = 5  # arterial: the beat did not become periodic within the allowed beats (outputs kept)

NAMES = {OK: "ok", NONFINITE: "nonfinite", OUT_OF_RANGE: "out_of_range", SOLVER_FAILURE: "solver_failure",
         NO_POLE: "no_pole", NOT_PERIODIC: "not_periodic"}
MEANINGS = {OK: "finished", NONFINITE: "a state became NaN or Inf", OUT_OF_RANGE: "a state left its physical range",
            SOLVER_FAILURE: "an implicit solve did not converge",
            NO_POLE: "neuronal Ca reached the nNOS pole; Ca_n and nNOS held, outputs kept",
            NOT_PERIODIC: "beat not periodic to the tolerance within the beats; outputs kept"}
NON_FATAL = (OK, NO_POLE, NOT_PERIODIC)
Status = IntEnum("Status", {name.upper(): code for code, name in NAMES.items()})  # the codes by name (root API)


def fatal(code: torch.Tensor) -> torch.Tensor:
    """Columns that are frozen (outputs invalid): any code but those of :data:`NON_FATAL`."""
    return (code != OK) & (code != NO_POLE) & (code != NOT_PERIODIC)


def merge(code: torch.Tensor, new: torch.Tensor) -> torch.Tensor:
    """Running status: the first code stays, except that a non-fatal code yields to a later fatal one."""
    take = (code == OK) | (~fatal(code) & fatal(new))
    return torch.where(take, new, code)


def check_state(y: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """Status per batch column of ``y`` ``[n_state, batch]`` against row bounds ``lo``/``hi`` ``[n_state, 1]``."""
    nonfinite = ~torch.isfinite(y).all(dim=0)
    out = ((y < lo) | (y > hi)).any(dim=0)
    code = torch.where(out, OUT_OF_RANGE, OK)
    return torch.where(nonfinite, NONFINITE, code).to(torch.int8)


def per_member(status_batch: torch.Tensor, n_units: int) -> torch.Tensor:
    """Member status ``[members]`` from unit statuses ``[members * n_units]``: the largest fatal code of its
    units, else the largest non-fatal code of its units (NO_POLE, NOT_PERIODIC), else OK."""
    s = status_batch.reshape(-1, n_units)
    worst_fatal = torch.where(fatal(s), s, torch.zeros_like(s)).max(dim=1).values
    return torch.where(worst_fatal != OK, worst_fatal, s.max(dim=1).values)


def summary(codes) -> str:
    """``", 2 member(s) no_pole (meaning)"`` for every non-zero code among ``codes`` (empty if all OK);
    the closing line of every command ends with it. The ensemble store's -1 reads "not_run"."""
    values, counts = np.unique(np.asarray(codes).astype(int).ravel(), return_counts=True)
    out = ""
    for c, n in zip(values.tolist(), counts.tolist()):
        if c != OK:
            name, meaning = (NAMES[c], MEANINGS[c]) if c in NAMES else (
                ("not_run", "not run") if c == -1 else (f"code {c}", "unknown"))
            out += f", {n} member(s) {name} ({meaning})"
    return out
