"""Characteristic coupling of vessel ends at the nodes: junctions, the inflow and the outlets.

Every vessel end e (sign s_e = +1 at x = L, -1 at x = 0) keeps its outgoing Riemann invariant
W_e = u + s_e 4 c taken from the interior, so its boundary state is a function of the area alone:

    u_e(A) = W_e - s_e 4 c(A),   Q_e(A) = A u_e(A)

The ends meeting at node j share one pressure P_j and the node conserves mass:

    H_e(A_e) = p(A_e) + k_e rho u_e^2 / 2 = P_j       (k_e = 1 at junctions: total pressure;
                                                       k_e = 0 at single-end nodes: static pressure)
    G_j = sum_e s_e Q_e + q0_j + q1_j P_j = 0          (q0, q1: external flow into the node; 0 at a
                                                       junction, Q_in at the inflow, -(P - a)/R_eff at
                                                       an RCR outlet, see windkessel.py)

All nodes of all members are solved at once by Newton on (A_e, P_j); eliminating dA_e leaves one
scalar equation per node, so an iteration is a few element-wise operations and one scatter-add:

    dP_j = (-G_j + sum_e s_e Q'_e F_e / H'_e) / (sum_e s_e Q'_e / H'_e + q1_j),  dA_e = (dP_j - F_e) / H'_e

with F_e = H_e - P_j, Q'_e = u_e - s_e c_e (so s_e Q'_e = s_e u_e - c_e),
H'_e = dp/dA - k_e rho u_e s_e c_e / A_e, dp/dA = G0 sqrt(A/A0) / (2 A). Started from
the previous step's solution, two iterations converge to round-off (tested).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .tube_law import wave_speed


@dataclass
class NodeCoupling:
    """Static end/node tables plus per-member end parameters ``[B, E]``."""

    node: torch.Tensor  # int64 [E]
    sign: torch.Tensor  # [E]
    kinetic: torch.Tensor  # [E]
    n_nodes: int
    a0: torch.Tensor
    g0: torch.Tensor
    c0: torch.Tensor
    rho: float

    def __post_init__(self):
        self._sign4 = 4.0 * self.sign
        self._half_rho_k = 0.5 * self.rho * self.kinetic
        self._rho_k_s = self.rho * self.kinetic * self.sign
        self._half_g0 = 0.5 * self.g0

    def residual(self, q, p, q0, q1):
        """Mass residual G_j of the node balance ``[B, n_nodes]`` for end flows ``q``."""
        g = torch.zeros_like(p).index_add_(1, self.node, self.sign * q)
        return g + q0 + q1 * p

    def solve(self, w, a, p, q0, q1, iters: int = 2):
        """Boundary areas, flows ``[B, E]`` and node pressures ``[B, n_nodes]`` from invariants ``w``."""
        s = self.sign
        for _ in range(iters):
            r = (a / self.a0).sqrt()  # sqrt(A/A0): p = G0 (r - 1), c = c0 sqrt(r), dp/dA = G0 r / (2A)
            c = self.c0 * r.sqrt()
            u = w - self._sign4 * c
            f = self.g0 * (r - 1.0) + self._half_rho_k * u * u - p[:, self.node]
            dh = (self._half_g0 * r - self._rho_k_s * u * c) / a
            smh = (s * u - c) / dh
            sums = torch.zeros(p.shape[0], 3, self.n_nodes, dtype=p.dtype, device=p.device)
            sums.index_add_(2, self.node, torch.stack([s * a * u, smh * f, smh], dim=1))
            g = sums[:, 0] + q0 + q1 * p
            dp = (sums[:, 1] - g) / (sums[:, 2] + q1)
            a = a + (dp[:, self.node] - f) / dh
            p = p + dp
        c = wave_speed(a, self.a0, self.c0)
        return a, a * (w - 4.0 * s * c), p
