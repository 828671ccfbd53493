"""The one clock of the benchmarks: every wall time they print or store passes :func:`checked`, which refuses
a non-positive or non-finite time (a set-up subtracted twice, a clock misuse) instead of printing it.

    from _timing import elapsed, checked   # the benchmarks run as ``python benchmarks/NAME.py``
    t0 = time.perf_counter(); work(); wall = elapsed(t0, "work")
"""

from __future__ import annotations

import math
import time


class TimingError(RuntimeError):
    """A measured time is not a finite positive number of seconds."""


def checked(seconds: float, what: str = "wall time") -> float:
    """``seconds`` as a float if it is finite and > 0, else :class:`TimingError` naming ``what``."""
    s = float(seconds)
    if not (math.isfinite(s) and s > 0):
        raise TimingError(f"{what} = {s!r} s: a time must be finite and > 0 s; refusing to report it")
    return s


def elapsed(t0: float, what: str = "wall time") -> float:
    """Checked seconds since ``t0 = time.perf_counter()``."""
    return checked(time.perf_counter() - t0, what)
