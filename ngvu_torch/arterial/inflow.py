"""Aortic inflow Q_in(t) (cm^3/s), periodic with period T (s), evaluated on a tensor of times.

* :class:`HalfSineInflow`: Hermann et al. 2025 / Alastruey et al. 2007,
  Q_in(t) = Qmax sin(pi tau / (f T)) for tau = t mod T <= f T, else 0 (Qmax = 485, T = 1, f = 0.3);
  mean Qmax 2 f / pi.
* :class:`TabulatedInflow`: a user waveform from a CSV with columns ``t_s`` and ``Q_cm3_per_s`` (or
  ``Q_m3_per_s``) over one period (last time = first time + T, last value = first value), through
  a periodic cubic spline (scipy) evaluated in torch.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import torch
from scipy.interpolate import CubicSpline

from ..errors import ConfigError
from ..units import m3s_to_cm3s


class HalfSineInflow:
    def __init__(self, qmax: float = 485.0, period: float = 1.0, systole_fraction: float = 0.3):
        self.qmax, self.period, self.ts = qmax, period, systole_fraction * period

    @property
    def mean(self) -> float:
        return self.qmax * 2.0 * self.ts / (math.pi * self.period)

    def __call__(self, t: torch.Tensor) -> torch.Tensor:
        tau = t - self.period * torch.floor(t / self.period)
        return torch.where(tau <= self.ts, self.qmax * torch.sin(math.pi * tau / self.ts), torch.zeros_like(t))


class TabulatedInflow:
    def __init__(self, t_s, q_cm3_s, source: str = "table"):
        t, q = np.asarray(t_s, float), np.asarray(q_cm3_s, float)
        if len(t) < 4 or not np.all(np.diff(t) > 0):
            raise ConfigError(f"inflow {source}: need >= 4 rows with strictly increasing t_s")
        if not np.isclose(q[0], q[-1], rtol=1e-3, atol=1e-9 * max(1.0, abs(q).max())):
            raise ConfigError(f"inflow {source}: first Q = {q[0]!r} and last Q = {q[-1]!r} differ; the table must "
                              "cover exactly one period (last row = first row one period later)")
        q[-1] = q[0]
        self.period, self.t0 = float(t[-1] - t[0]), float(t[0])
        spline = CubicSpline(t, q, bc_type="periodic")
        self._knots = torch.tensor(t[:-1] - t[0])
        self._coef = torch.tensor(spline.c)  # [4, n-1], highest power first
        self.mean = float(spline.integrate(t[0], t[-1]) / self.period)

    @classmethod
    def from_csv(cls, path: str | Path) -> "TabulatedInflow":
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"inflow file {path}: file not found")
        with p.open(newline="") as f:
            rows = list(csv.DictReader(f))
        cols = rows[0].keys() if rows else ()
        qcol = "Q_cm3_per_s" if "Q_cm3_per_s" in cols else "Q_m3_per_s" if "Q_m3_per_s" in cols else None
        if "t_s" not in cols or qcol is None:
            raise ConfigError(f"inflow file {path}: needs columns t_s and Q_cm3_per_s (or Q_m3_per_s); found {list(cols)}")
        try:
            t = [float(r["t_s"]) for r in rows]
            q = [float(r[qcol]) for r in rows]
        except ValueError as e:
            raise ConfigError(f"inflow file {path}: {e}") from None
        if qcol == "Q_m3_per_s":
            q = [m3s_to_cm3s(v) for v in q]
        return cls(t, q, source=str(path))

    def __call__(self, t: torch.Tensor) -> torch.Tensor:
        tau = t - self.t0
        tau = tau - self.period * torch.floor(tau / self.period)
        knots, coef = self._knots.to(t), self._coef.to(t)
        i = (torch.searchsorted(knots, tau.contiguous(), right=True) - 1).clamp(0, knots.numel() - 1)
        s = tau - knots[i]
        return ((coef[0, i] * s + coef[1, i]) * s + coef[2, i]) * s + coef[3, i]
