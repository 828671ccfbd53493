"""Prescribed blood flows: the segment flows, directions and haematocrit of a Secomb ``network.dat``.

``--flows network`` replaces the 3D-1D flow solve by the flows stored in GreensV4's network file
(column "rel. flow", nl/min, positive from the segment's "from" to its "to" node; column "hem.",
discharge haematocrit). The flows are checked for mass balance at every interior node
(|sum of signed flows| <= 1e-6 of the node's throughput, the file's flows carry 3 significant
digits) and the file is refused otherwise. Boundary fluxes b_i (m^3/s, + into the network) follow
from the boundary segments; no plasma leaks (the file's flows are the whole story).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..errors import ConfigError
from .network import Network

NL_PER_MIN_TO_M3_PER_S = 1e-12 / 60.0
BALANCE_RTOL = 1e-6


@dataclass
class PrescribedFlow:
    """Flows of one network for a batch: ``flow`` [B, n_seg] (m^3/s, positive from edges[e,0] to
    edges[e,1]), ``boundary_flux`` [B, n_nodes] (m^3/s, + into the network), ``haematocrit`` [n_seg]."""

    flow: torch.Tensor
    boundary_flux: torch.Tensor
    haematocrit: np.ndarray

    @property
    def inflow_nodes(self) -> np.ndarray:
        return np.flatnonzero(self.boundary_flux[0].cpu().numpy() > 0)

    @property
    def outflow_nodes(self) -> np.ndarray:
        return np.flatnonzero(self.boundary_flux[0].cpu().numpy() < 0)


def read_prescribed_flow(path, net: Network, members: int = 1, dtype=torch.float64,
                         device="cpu") -> PrescribedFlow:
    """Flows and haematocrit of the Secomb file ``path`` for ``net`` (read from the same file)."""
    p = Path(path)
    lines = p.read_text().splitlines() if p.is_file() else []
    if len(lines) < 9 or p.read_text().lstrip().upper().startswith("DGF"):
        raise ConfigError(f"--flows network: {path} is not a Secomb network.dat (the DGF format has no flows); "
                          "allowed: a GreensV4 network.dat with segment flows, or --flows solve")
    nseg = net.n_segments
    rows = []
    for e in range(nseg):
        words = lines[8 + e].split()
        try:
            rows.append((int(words[2]), int(words[3]), float(words[5]),
                         float(words[6]) if len(words) > 6 else np.nan))
        except (IndexError, ValueError):
            raise ConfigError(f"--flows network: {path} line {9 + e} (segment {e + 1}): expected "
                              f"'name type from to diam flow [hd]', got {lines[8 + e].strip()!r}") from None
    names = {}
    k = 8 + nseg + 2
    for i in range(net.n_nodes):
        names[int(lines[k + i].split()[0])] = i
    q = np.empty(nseg)
    hd = np.array([r[3] for r in rows])
    for e, (a, b, flow, _) in enumerate(rows):
        ia, ib = names[a], names[b]
        if (ia, ib) == tuple(net.edges[e]):
            q[e] = flow
        elif (ib, ia) == tuple(net.edges[e]):
            q[e] = -flow
        else:
            raise ConfigError(f"--flows network: segment {e + 1} of {path} joins nodes {a}-{b}, not the network's")
    if np.isnan(hd).all():
        hd = None
    elif not (np.isfinite(hd) & (hd >= 0) & (hd < 1)).all():
        bad = int(np.flatnonzero(~(np.isfinite(hd) & (hd >= 0) & (hd < 1)))[0])
        raise ConfigError(f"--flows network: segment {bad + 1} haematocrit {hd[bad]!r}; allowed: 0 <= H_D < 1")
    net_in = np.zeros(net.n_nodes)  # flow into each node from its segments
    through = np.zeros(net.n_nodes)
    np.add.at(net_in, net.edges[:, 1], q)
    np.add.at(net_in, net.edges[:, 0], -q)
    np.add.at(through, net.edges.ravel(), np.repeat(np.abs(q), 2))
    interior = np.flatnonzero(net.degree > 1)
    bad = interior[np.abs(net_in[interior]) > BALANCE_RTOL * through[interior] / 2]
    if bad.size:
        i = int(bad[0])
        inv = {v: kk for kk, v in names.items()}
        raise ConfigError(f"--flows network: the flows of {path} do not balance at interior node {inv[i]} "
                          f"(net inflow {net_in[i]:.6g} nl/min of a throughput {through[i] / 2:.6g} nl/min, "
                          f"{bad.size} node(s) in all); allowed: |net| <= {BALANCE_RTOL:g} of the throughput")
    b = np.where(net.degree == 1, -net_in, 0.0) * NL_PER_MIN_TO_M3_PER_S  # + into the network
    def batch(a):
        return torch.as_tensor(a, dtype=dtype, device=device)[None].repeat(members, 1)

    return PrescribedFlow(batch(q * NL_PER_MIN_TO_M3_PER_S), batch(b), hd)
