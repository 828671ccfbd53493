"""Boundary conditions of the capillary network, one set per connected component.

Reading of Hermann et al. 2025, Sec. 3.1 (see docs/micro.md and notes microcirculation_3d1d.md
sec. 3.2) implemented here:

* inflow at the boundary vessel with the largest initial radius R0 of each component (ties: the
  lowest node index), Q_in,c = Q0 (R / R0_37)^gamma from the Murray tree with the current radius R;
* the component's other boundary vessels are outflows sharing Q_in,c - lambda_c in proportion
  to their current section area pi R^2, where lambda_c is the component's net wall leakage;
* lambda_c is not prescribed: it is the unknown that lets each component's pressure level satisfy
  the level condition, the length-weighted mean vessel pressure
  sum_i m_c,i p1_i = p_mean (30 mmHg), m_c,i = (sum of L_e/2 at node i) / (component length).

The tissue block is closed, so sum_c lambda_c = 0; every component then conserves mass exactly:
inflow = outflow + wall leakage.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError
from .network import Network


@dataclass(frozen=True)
class FlowBoundary:
    components: np.ndarray  # int [n_nodes]
    inlet: np.ndarray  # int [C] node of each component's inflow
    inlet_segment: np.ndarray  # int [C]
    outlets: np.ndarray  # int [n_out] outflow nodes
    outlet_segment: np.ndarray  # int [n_out]
    outlet_component: np.ndarray  # int [n_out]
    mean_weights: np.ndarray  # float [C, n_nodes], rows sum to 1

    @property
    def n_components(self) -> int:
        return len(self.inlet)


def flow_boundary(net: Network) -> FlowBoundary:
    """Classify the boundary vessels of ``net`` per connected component."""
    comp = net.components()
    n_comp = int(comp.max()) + 1
    bnodes = net.boundary_nodes
    bseg = np.array([net.boundary_segment(k) for k in bnodes])
    inlet, inlet_seg, outlets, out_seg, out_comp = [], [], [], [], []
    half_len = np.zeros(net.n_nodes)
    np.add.at(half_len, net.edges.ravel(), np.repeat(net.lengths / 2, 2))
    weights = np.zeros((n_comp, net.n_nodes))
    for c in range(n_comp):
        sel = comp[bnodes] == c
        nodes, segs = bnodes[sel], bseg[sel]
        if len(nodes) < 2:
            raise ConfigError(f"{net.source or 'network'}: connected component {c} (node "
                              f"{int(np.flatnonzero(comp == c)[0])}) has {len(nodes)} boundary vessel(s); "
                              f"each component needs an inflow and at least one outflow")
        r = net.radii[segs]
        k = int(np.flatnonzero(r >= r.max() * (1 - 1e-12))[0])  # largest, lowest node index on ties
        inlet.append(nodes[k])
        inlet_seg.append(segs[k])
        rest = np.delete(np.arange(len(nodes)), k)
        outlets += nodes[rest].tolist()
        out_seg += segs[rest].tolist()
        out_comp += [c] * len(rest)
        in_c = comp == c
        weights[c, in_c] = half_len[in_c] / half_len[in_c].sum()
    return FlowBoundary(comp, np.array(inlet), np.array(inlet_seg), np.array(outlets), np.array(out_seg),
                        np.array(out_comp), weights)
