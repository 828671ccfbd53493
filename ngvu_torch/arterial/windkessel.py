"""Three-element (RCR) Windkessel outlets (cgs: dyn/cm^2, cm^3/s, dyn s/cm^5, cm^5/dyn).

Each terminal vessel ends in R1 (characteristic impedance), then the compliance C at pressure p_c,
then R2 to the venous pressure p_v (Hermann et al. 2025 Sec. 3.1, Koppl/Wagner code):

    Q*       = (p(A*) - p_c) / R1,      R1 = rho c0 / A0 (of the terminal vessel),  R2 = R_T - R1
    C dp_c/dt = Q* - (p_c - p_v) / R2

Over a step dt the compliance ODE is integrated by the midpoint rule with Q* held at its
half-step value: p_mid = p_c^n + dt/(2C) (Q* - (p_mid - p_v)/R2), p_c^{n+1} = 2 p_mid - p_c^n. Solving
for p_mid gives p_mid = a + b Q*, so the outlet seen by the boundary solve is linear:
Q* = (P - a)/(R1 + b). The volume balance C (p_c^{n+1} - p_c^n) = dt (Q* - q_venous) holds exactly.
R2 = 0 with p_v = 0 is a pure (matched) resistance R1, used by the calibration as a non-reflecting
outlet.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..errors import ConfigError


@dataclass
class Windkessels:
    """RCR values per member and terminal ``[B, n_terminals]``; ``p_venous`` ``[B, 1]``."""

    r1: torch.Tensor
    r2: torch.Tensor
    c: torch.Tensor
    p_venous: torch.Tensor

    @classmethod
    def from_totals(cls, rt, ct, z0, p_venous, terminal_numbers) -> "Windkessels":
        """R1 = Z0, R2 = R_T - Z0, C = C_T; R_T must exceed Z0 on every terminal."""
        r2 = rt - z0
        bad = (r2 <= 0).any(dim=0)
        if bool(bad.any()):
            k = int(bad.nonzero()[0])
            raise ConfigError(f"Windkessel of terminal vessel {int(terminal_numbers[k])}: R_T = {float(rt[0, k]):.4g} "
                              f"dyn s/cm^5 must exceed R1 = rho c0/A0 = {float(z0[0, k]):.4g}")
        return cls(z0, r2, ct, p_venous)

    def boundary_terms(self, pc, dt):
        """(q0, q1, a, b): outlet flow out of the node Q* = -(q0 + q1 P) and p_mid = a + b Q*."""
        theta = dt / (2.0 * self.c)
        a = (pc * self.r2 + theta * self.p_venous) / (self.r2 + theta)
        b = theta * self.r2 / (self.r2 + theta)
        reff = self.r1 + b
        return a / reff, -1.0 / reff, a, b

    def advance(self, pc, qstar, a, b, dt):
        """(p_c^{n+1}, venous outflow over the step) from the half-step outlet flow ``qstar``."""
        pmid = a + b * qstar
        return 2.0 * pmid - pc, qstar - 2.0 * self.c * (pmid - pc) / dt
