"""Tube law of the 1D vessels (cm, g, s; pressure in dyn/cm^2).

Hermann et al. 2025 Sec. 3.1, as in the Koppl/Wagner code (``vessel_formulas.hpp``):

    p(A)  = G0 (sqrt(A/A0) - 1),       G0 = sqrt(pi) h0 E / ((1 - nu^2) sqrt(A0))
    c(A)  = sqrt(A/rho dp/dA) = c0 (A/A0)^(1/4),   c0 = sqrt(G0 / (2 rho))
    P(A)  = int_0^A (a/rho) dp/da da = kappa A^(3/2),   kappa = G0 / (3 rho sqrt(A0))

so that c^2 = 1.5 kappa sqrt(A). With the flat convective profile (momentum flux Q^2/A, as in the
reference code) the Riemann invariants are W = u +- 4 c.
"""

import math


def stiffness(h0, young, a0, poisson=0.5):
    """G0 (dyn/cm^2) from wall thickness h0 (cm), Young's modulus (dyn/cm^2) and A0 (cm^2)."""
    return math.sqrt(math.pi) * h0 * young / ((1.0 - poisson**2) * a0.sqrt())


def pressure(a, a0, g0):
    """Transmural pressure (dyn/cm^2) of area ``a`` (cm^2)."""
    return g0 * ((a / a0).sqrt() - 1.0)


def area(p, a0, g0):
    """Area (cm^2) at pressure ``p`` (dyn/cm^2), the inverse of :func:`pressure`."""
    return a0 * (p / g0 + 1.0) ** 2


def wave_speed(a, a0, c0):
    """Pulse wave speed c (cm/s) at area ``a``."""
    return c0 * (a / a0).sqrt().sqrt()
