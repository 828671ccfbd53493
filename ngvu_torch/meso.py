"""Mesoscale symmetric Murray tree between arterial vessel 37 and the capillary inlets.

A symmetric bifurcating tree with root radius R0 (vessel 37, 0.8 mm) and root flow Q0 halves the
flow at every generation while the radii follow Murray's law with exponent gamma:

    r_l = 2^(1/gamma) r_(l+1)   =>   r_l = R0 2^(-l/gamma),   Q_l = Q0 2^(-l)

so a capillary inlet of radius r_c sits at (generally fractional) generation
l(r_c) = gamma log2(R0 / r_c) and receives

    Q(r_c) = Q0 2^(-l(r_c)) = Q0 (r_c / R0)^gamma        (Hermann et al. 2025, Sec. 3.1).

With Q0 = 0.46 cm^3/s, gamma = 3 and r_c = 4.5 / 4.0 um this is 8.19e-8 / 5.75e-8 cm^3/s.
Works on floats, numpy arrays and torch tensors (any units, as long as r and R0 agree and Q
carries Q0's unit).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .errors import ConfigError


@dataclass(frozen=True)
class MurrayTree:
    """Root radius ``r0`` (m), root flow ``q0`` (any flow unit), Murray exponent ``gamma``."""

    r0: float
    q0: float
    gamma: float = 3.0

    def __post_init__(self):
        if not 2.0 <= self.gamma <= 3.5:
            raise ConfigError(f"--gamma {self.gamma}: the Murray exponent must be in [2, 3.5]")
        if not self.r0 > 0:
            raise ConfigError(f"Murray tree root radius {self.r0!r} m must be > 0")
        if not (self.q0 >= 0 and math.isfinite(self.q0)):
            raise ConfigError(f"--q0 {self.q0!r}: the root flow must be finite and >= 0")

    def radius(self, level):
        """Radius of generation ``level`` (0 = root): R0 2^(-level/gamma)."""
        return self.r0 * 2.0 ** (-level / self.gamma)

    def flow(self, level):
        """Flow through one vessel of generation ``level``: Q0 2^(-level)."""
        return self.q0 * 2.0 ** (-level)

    def generation(self, r):
        """Generation at which the tree reaches radius ``r``: gamma log2(R0 / r)."""
        return self.gamma * _log2(self.r0 / r)

    def inflow(self, r):
        """Flow into a capillary inlet of radius ``r``: Q0 (r/R0)^gamma."""
        return self.q0 * (r / self.r0) ** self.gamma


def _log2(x):
    try:
        return x.log2()
    except AttributeError:
        import numpy as np

        return np.log2(x)
