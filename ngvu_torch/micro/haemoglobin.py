"""Blood O2 content with Hill haemoglobin binding, its exact inverse, and the intravascular resistance.

Content of blood (volume of O2 per volume of blood, cm^3 O2/cm^3, Secomb et al. 2004, Ann Biomed Eng
32:1519; GreensV4 ``blood.cpp``):

    C(P) = alpha_b P + C0 H_D S(P),      S(P) = P^n / (P^n + P50^n),
    dC/dP = alpha_b + C0 H_D n P^(n-1) P50^n / (P^n + P50^n)^2.

Unlike GreensV4 (which linearises S below 0.1 P50 and above 5 P50) the Hill curve is used as is on
every pO2 >= 0, so C is strictly increasing and has the exact inverse :func:`po2_from_content`
(safeguarded Newton on the bracket [0, C / alpha_b], converged to round-off).

Intravascular resistance to radial O2 transport K(D) (mmHg um s / um^3 O2; Hellums et al. 1996, as
tabulated in GreensV4 ``Brain/IntravascRes.dat``): the wall flux per unit vessel length is
q = (P_blood - P_wall) / K(D). It is interpolated linearly in D and held constant outside the table.
"""

from __future__ import annotations

import numpy as np
import torch

from ..units import MMHG_TO_PA

# GreensV4 Brain/IntravascRes.dat (shared/reference/parameters/secomb_greensv4_oxygen.toml)
RESISTANCE_DIAMETER_UM = (4, 5, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 28, 32, 40, 50)
RESISTANCE_MMHG_UM_S_PER_UM3 = (2.45, 2.00, 1.74, 1.44, 1.27, 1.16, 1.08, 1.02, 0.974, 0.935, 0.895, 0.853,
                                0.815, 0.779, 0.750, 0.730)
K_TABLE_TO_SI = MMHG_TO_PA * 1e12  # mmHg um s / um^3 -> Pa s / m^2 (per-length flux q in m^3/(m s) = dP / K)


def saturation(p: torch.Tensor, p50: float, n: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Hill saturation S(P) and dS/dP for P >= 0 (same units as ``p50``); both exact at P = 0 (n >= 1)."""
    p = p.clamp_min(0)
    x = (p / p50) ** n
    s = x / (1 + x)
    ds = (n / p50) * (p / p50) ** (n - 1) / (1 + x) ** 2
    return s, ds


def content(p: torch.Tensor, alpha: float, capacity, p50: float, n: float) -> tuple[torch.Tensor, torch.Tensor]:
    """C(P) = alpha P + capacity S(P) and dC/dP; ``capacity`` = C0 H_D (a float or a tensor
    broadcasting with ``p``, e.g. per-segment haematocrit)."""
    s, ds = saturation(p, p50, n)
    return alpha * p + capacity * s, alpha + capacity * ds


def po2_from_content(c: torch.Tensor, alpha: float, capacity, p50: float, n: float,
                     iterations: int = 200) -> torch.Tensor:
    """The pO2 with C(P) = ``c`` (inverse of :func:`content`, c >= 0), to round-off.

    Safeguarded Newton (``rtsafe``) in the bracket [0, hi], hi = min(c / alpha, S^-1(c / capacity))
    (C >= alpha P and C >= capacity S): a Newton step is taken where it stays inside the bracket and
    at least halves the previous step, a bisection step otherwise; the bracket shrinks every step."""
    c = torch.as_tensor(c).clamp_min(0)
    cap = torch.as_tensor(capacity, dtype=c.dtype, device=c.device)
    s = (c / cap.clamp_min(1e-300)).clamp(max=1.0)
    hill_bound = torch.where(s < 1, p50 * (s / (1 - s).clamp_min(1e-300)) ** (1 / n), torch.full_like(c, torch.inf))
    lo, hi = torch.zeros_like(c), torch.minimum(c / alpha, hill_bound)
    p = 0.5 * (lo + hi)
    dx_old = hi - lo
    for _ in range(iterations):
        f, df = content(p, alpha, capacity, p50, n)
        f = f - c
        lo, hi = torch.where(f < 0, p, lo), torch.where(f > 0, p, hi)
        newton = p - f / df
        ok = (newton >= lo) & (newton <= hi) & ((newton - p).abs() <= 0.5 * dx_old.abs())
        p_new = torch.where(ok, newton, 0.5 * (lo + hi))
        dx_old = p_new - p
        if bool(((p_new - p).abs() <= 4e-16 * p_new.abs()).all() | (f == 0).all()):
            return p_new
        p = p_new
    return p


def intravascular_resistance(diameter_um) -> np.ndarray | torch.Tensor:
    """K(D) in SI (Pa s / m^2), linear in D between the table points, constant beyond them."""
    d = np.asarray(RESISTANCE_DIAMETER_UM, dtype=np.float64)
    k = np.asarray(RESISTANCE_MMHG_UM_S_PER_UM3, dtype=np.float64) * K_TABLE_TO_SI
    if isinstance(diameter_um, torch.Tensor):
        dt = torch.as_tensor(d, dtype=diameter_um.dtype, device=diameter_um.device)
        kt = torch.as_tensor(k, dtype=diameter_um.dtype, device=diameter_um.device)
        x = diameter_um.clamp(d[0], d[-1])
        i = (torch.searchsorted(dt, x.contiguous(), right=True) - 1).clamp(0, len(d) - 2)
        f = (x - dt[i]) / (dt[i + 1] - dt[i])
        return kt[i] + f * (kt[i + 1] - kt[i])
    return np.interp(np.asarray(diameter_um, dtype=np.float64), d, k)
