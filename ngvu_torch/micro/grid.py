"""Uniform hexahedral 3D tissue grid and its cell-centred two-point-flux (TPFA) operator.

Cells are numbered ``flat = (iz * ny + iy) * nx + ix`` so a flat field reshapes to ``[z, y, x]``.
For a coefficient k (e.g. K3 = K_t / mu_int, m^2/(Pa s), or a diffusivity D, m^2/s) the flux
between face neighbours a, b along axis d is  F_ab = k |face_d| / h_d (u_a - u_b), so the operator

    (A u)_a = sum_b k |face_d| / h_d (u_a - u_b) = V k (-Lap_h u)_a,     V = hx hy hz,

is symmetric positive semi-definite; the outer boundary is closed (homogeneous Neumann). The 1D
factors of -Lap_h are returned for the separable solver.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError


@dataclass(frozen=True)
class Grid3D:
    """Box ``lo``..``hi`` (m) split into ``shape = (nx, ny, nz)`` equal cells."""

    lo: np.ndarray
    hi: np.ndarray
    shape: tuple[int, int, int]

    @classmethod
    def around(cls, points: np.ndarray, n: int = 32, enlarge: float = 0.1) -> "Grid3D":
        """Bounding box of ``points`` enlarged by ``enlarge`` of its extent on every side, n^3 cells."""
        if not isinstance(n, (int, np.integer)) or n < 2:
            raise ConfigError(f"--grid {n!r}: the tissue grid needs an integer >= 2 cells per side")
        lo, hi = points.min(axis=0), points.max(axis=0)
        ext = hi - lo
        return cls(lo - enlarge * ext, hi + enlarge * ext, (int(n),) * 3)

    @property
    def h(self) -> np.ndarray:
        return (self.hi - self.lo) / np.array(self.shape)

    @property
    def n_cells(self) -> int:
        return int(np.prod(self.shape))

    @property
    def cell_volume(self) -> float:
        return float(np.prod(self.h))

    @property
    def zyx(self) -> tuple[int, int, int]:
        return self.shape[2], self.shape[1], self.shape[0]

    def axis_centres(self, d: int) -> np.ndarray:
        return self.lo[d] + (np.arange(self.shape[d]) + 0.5) * self.h[d]

    def centres(self) -> np.ndarray:
        """Cell centres [n_cells, 3] (m) in flat order."""
        z, y, x = np.meshgrid(*(self.axis_centres(d) for d in (2, 1, 0)), indexing="ij")
        return np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)

    def locate(self, points: np.ndarray) -> np.ndarray:
        """Flat index of the cell holding each point (points on the outer faces go to the edge cell)."""
        idx = np.floor((points - self.lo) / self.h).astype(np.int64)
        idx = np.clip(idx, 0, np.array(self.shape) - 1)
        return (idx[:, 2] * self.shape[1] + idx[:, 1]) * self.shape[0] + idx[:, 0]

    def _index(self) -> np.ndarray:
        return np.arange(self.n_cells).reshape(self.zyx)

    def face_area(self, d: int) -> float:
        h = self.h
        return float(np.prod(np.delete(h, d)))

    def tpfa(self, k: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """COO entries (rows, cols, values) of the closed-boundary TPFA operator for coefficient ``k``."""
        idx = self._index()
        rows, cols, vals = [], [], []
        for d in range(3):
            ax = 2 - d  # array axis of coordinate d in [z, y, x]
            a = np.take(idx, np.arange(self.shape[d] - 1), axis=ax).ravel()
            b = np.take(idx, np.arange(1, self.shape[d]), axis=ax).ravel()
            t = k * self.face_area(d) / self.h[d]
            rows += [a, b, a, b]
            cols += [a, b, b, a]
            vals += [np.full(a.size, t), np.full(a.size, t), np.full(a.size, -t), np.full(a.size, -t)]
        return np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)

    def axis_operator(self, d: int) -> np.ndarray:
        """Dense 1D factor of V k (-Lap_h) along axis ``d`` (per unit k and V): tridiag/h_d^2, closed ends."""
        n, h = self.shape[d], self.h[d]
        m = 2 * np.eye(n) - np.eye(n, k=1) - np.eye(n, k=-1)
        m[0, 0] = m[-1, -1] = 1.0
        return m / h**2

    def gradient_at_centres(self, field: np.ndarray) -> np.ndarray:
        """Cell-centre gradient [..., 3, z, y, x] of a [..., z, y, x] field: the mean of the two face
        differences per axis, zero flux through the closed outer faces."""
        out = []
        for d in range(3):
            ax = field.ndim - 1 - d
            diff = np.diff(field, axis=ax) / self.h[d]
            pad = [(0, 0)] * field.ndim
            pad[ax] = (1, 1)
            faces = np.pad(diff, pad)
            lo = np.take(faces, np.arange(self.shape[d]), axis=ax)
            hi = np.take(faces, np.arange(1, self.shape[d] + 1), axis=ax)
            out.append(0.5 * (lo + hi))
        return np.stack(out, axis=-4)
