"""Steady linear network solve: Poiseuille resistances in the vessels, R_T at the outlets (cgs).

With constant inflow the 1D equations have dp/dx = -rho K_R Q / A^2; linearised at A = A0 a vessel
is a resistance R_v = rho K_R L / A0^2 = 2 (gamma + 2) mu L / (pi R0^4), and a Windkessel in steady
state is R_T to the venous pressure. Kirchhoff's current law at every node gives one dense system
per member (34 nodes here), solved batched with ``torch.linalg.solve``. Used as the initial state of
the simulation (mean pressures and flows, which shortens the transient).
"""

from __future__ import annotations

import torch

from .network import MemberVessels, Network


def linear_steady_state(net: Network, mv: MemberVessels, q_in: torch.Tensor, p_venous: float):
    """Node pressures ``[B, n_nodes]`` (dyn/cm^2) and vessel flows ``[B, V]`` (cm^3/s) for inflow ``q_in`` [B]."""
    b, n = mv.a0.shape[0], net.n_nodes
    dev, dt = mv.a0.device, mv.a0.dtype
    g = mv.a0**2 / (mv.rho * mv.friction * net.length.to(mv.a0))  # [B, V] conductances
    i, o = net.inlet_node.to(dev), net.outlet_node.to(dev)
    rows = torch.cat([i, o, i, o])
    cols = torch.cat([i, o, o, i])
    vals = torch.cat([g, g, -g, -g], dim=1)
    lap = torch.zeros(b, n * n, dtype=dt, device=dev).index_add_(1, rows * n + cols, vals).view(b, n, n)
    tnode = net.outlet_node[net.terminals].to(dev)
    lap.view(b, n * n).index_add_(1, tnode * (n + 1), 1.0 / mv.rt)
    rhs = torch.zeros(b, n, dtype=dt, device=dev).index_add_(1, tnode, p_venous / mv.rt)
    rhs[:, net.inflow_node] += q_in
    p = torch.linalg.solve(lap, rhs)
    return p, g * (p[:, i] - p[:, o])
