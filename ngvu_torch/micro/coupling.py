"""3D-1D coupling: the cylinder-surface averaging operator of Koppl / Vidotto (sparse, built once).

Every segment e = (i, j) of radius R0 and length L is split into the half i -> midpoint (belongs to
the control volume of vertex i) and the half j -> midpoint. On the lateral surface of each half
the quadrature uses ``n_axial`` stations at the midpoints of equal sub-intervals and ``n_angular``
points equally spaced on the exact circle of radius R0 around the axis; each point carries the
area weight w = 2 pi R0 (L/2) / (n_axial n_angular) and is assigned to the tissue cell holding it.

``W_half[h, c]`` (m^2) sums the weights of half h in cell c, so sum_c W_half[h, c] = pi R0 L
(the half's lateral surface). The node operator ``W = S W_half`` (S: half -> its vertex) gives the
exchange of vertex i with the tissue

    J_i = L_p sum_c W[i, c] (p1_i - p3_c - sigma (pi_p - pi_int))      (m^3/s),

the discrete form of 2 pi R L_p (p1 - avg p3 - sigma dpi) on the vessel and its line-source image
in the tissue (Hermann et al. 2025 Sec. 3.1; notes microcirculation_3d1d.md sec. 3.2). The averaged
tissue value of vertex i is (W p3)_i / (W 1)_i.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..errors import ConfigError
from .grid import Grid3D
from .network import Network


@dataclass(frozen=True)
class SurfaceCoupling:
    """``half`` [2E, n_cells] and ``node`` [n_nodes, n_cells] surface weights (m^2), CSR."""

    half: sp.csr_matrix
    node: sp.csr_matrix

    @property
    def node_area(self) -> np.ndarray:
        """Lateral vessel surface of each vertex's control volume (m^2)."""
        return np.asarray(self.node.sum(axis=1)).ravel()

    @property
    def cell_area(self) -> np.ndarray:
        """Vessel surface inside each tissue cell (m^2)."""
        return np.asarray(self.node.sum(axis=0)).ravel()


def _perpendicular_basis(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit vectors u, v with (t, u, v) orthonormal, for unit axes t [n, 3]."""
    helper = np.where(np.abs(t[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    u = np.cross(t, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u, np.cross(t, u)


def surface_coupling(net: Network, grid: Grid3D, n_axial: int = 20, n_angular: int = 20) -> SurfaceCoupling:
    """Assemble the averaging operator for the network's radii (R0) on ``grid``."""
    if n_axial < 1 or n_angular < 3:
        raise ConfigError(f"coupling quadrature {n_axial} x {n_angular}: need >= 1 axial and >= 3 angular points")
    x0, x1 = net.nodes[net.edges[:, 0]], net.nodes[net.edges[:, 1]]
    mid = 0.5 * (x0 + x1)
    # halves h = 2e (vertex edges[e,0]) and 2e+1 (vertex edges[e,1]), each from its vertex to the midpoint
    start = np.stack([x0, x1], axis=1).reshape(-1, 3)
    axis = np.repeat(mid, 2, axis=0) - start
    half_len = np.linalg.norm(axis, axis=1)
    t = axis / half_len[:, None]
    r = np.repeat(net.radii, 2)
    u, v = _perpendicular_basis(t)
    s = (np.arange(n_axial) + 0.5) / n_axial  # fraction of the half
    th = 2 * np.pi * (np.arange(n_angular) + 0.5) / n_angular
    ring = np.cos(th)[:, None, None] * u[None] + np.sin(th)[:, None, None] * v[None]  # [ang, H, 3]
    pts = (start[None, None] + s[:, None, None, None] * axis[None, None]
           + r[None, None, :, None] * ring[None])  # [ax, ang, H, 3]
    n_half = len(start)
    cells = grid.locate(pts.reshape(-1, 3))
    halves = np.broadcast_to(np.arange(n_half), (n_axial, n_angular, n_half)).ravel()
    w = np.broadcast_to(2 * np.pi * r * half_len / (n_axial * n_angular), (n_axial, n_angular, n_half)).ravel()
    half = sp.csr_matrix((w, (halves, cells)), shape=(n_half, grid.n_cells))
    half.sum_duplicates()
    to_node = sp.csr_matrix((np.ones(n_half), (net.edges.reshape(-1), np.arange(n_half))),
                            shape=(net.n_nodes, n_half))
    node = (to_node @ half).tocsr()
    node.sum_duplicates()
    return SurfaceCoupling(half, node)
