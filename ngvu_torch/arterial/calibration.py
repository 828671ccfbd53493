"""Windkessel calibration of Koppl et al. 2023 (Sec. 3.6.2), as implemented in their code.

1. Totals R_tot, C_tot (arterial.r_total, arterial.c_total); the compliance left for the outlets is
   C_avail = C_tot - C_1D, with C_1D = sum_v L_v A0_v / (rho c0_v^2) the vessels' own compliance.
2. Outlet groups with fixed flow shares (body 0.75, each arm 0.05, head 0.15):
   R_k = R_tot / share_k, C_k = share_k C_avail.
3. Within a group, by the volume V_i through each outlet in one heart period from rest with
   non-reflecting outlets (here: matched resistances R = Z0 = rho c0/A0 to p = 0):
   ratio_i = V_i / sum_group V, R_i = R_k / ratio_i, C_i = ratio_i C_k.
The results are total R_T = R1 + R2 and C_T per terminal (SI: Pa s/m^3, m^3/Pa), used with
R1 = Z0, R2 = R_T - Z0 (windkessel.py).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch

from ..errors import ConfigError
from ..params import load_params
from ..units import M3_PA_TO_CM5_DYN, PA_S_M3_TO_DYN_S_CM5
from .network import Network, load_network, member_vessels

# group -> (share parameter, 1-based terminal vessel numbers) of the packaged 37-vessel network
DEFAULT_GROUPS = {
    "body": ("share_body", (8,)),
    "right_arm": ("share_arm", (15,)),
    "left_arm": ("share_arm", (16,)),
    "head": ("share_head", (10, 13, 23, 24, 29, 30, 32, 33, 35, 37)),
}


@dataclass
class Calibration:
    """Calibrated totals per terminal (order of ``Network.terminals``), SI units."""

    rt: torch.Tensor  # Pa s/m^3
    ct: torch.Tensor  # m^3/Pa
    flow_fraction: torch.Tensor  # z_i = R_tot / R_i (sums to 1)
    c_1d: float  # m^3/Pa
    c_available: float  # m^3/Pa

    def apply(self, net: Network) -> Network:
        """``net`` with these Windkessel totals."""
        return replace(net, rt=self.rt * PA_S_M3_TO_DYN_S_CM5, ct=self.ct * M3_PA_TO_CM5_DYN,
                       windkessel="calibrated (computed)")


def one_d_compliance(net: Network, arterial: dict) -> float:
    """C_1D = sum_v L_v A0_v / (rho c0_v^2) in m^3/Pa."""
    mv = member_vessels(net, arterial)
    return float((net.length * mv.a0[0] / (mv.rho * mv.c0[0] ** 2)).sum()) / M3_PA_TO_CM5_DYN


def calibrate_windkessels(network: Network | str | None = None, overrides=None, groups=None,
                          cells_per_cm: float = 1.0) -> Calibration:
    """Run the calibration on ``network`` (default: the packaged 37-vessel table)."""
    from .solver import ArterialModel, run

    net = network if isinstance(network, Network) else load_network(network)
    arterial = load_params(["arterial"], overrides=overrides).values("arterial")
    groups = DEFAULT_GROUPS if groups is None else groups
    terminals = [int(v) + 1 for v in net.terminals]
    listed = [v for _, vs in groups.values() for v in vs]
    if sorted(listed) != sorted(terminals):
        raise ConfigError(f"calibration groups list terminals {sorted(listed)}; the network's terminals are "
                          f"{terminals} (each exactly once)")
    shares = {g: arterial[s] if isinstance(s, str) else float(s) for g, (s, _) in groups.items()}
    if abs(sum(shares.values()) - 1.0) > 1e-9:
        raise ConfigError(f"calibration group shares {shares} sum to {sum(shares.values())!r}; must sum to 1")
    c_1d = one_d_compliance(net, arterial)
    c_avail = arterial["c_total"] - c_1d
    if c_avail <= 0:
        raise ConfigError(f"arterial.c_total = {arterial['c_total']!r} m^3/Pa is below the 1D compliance {c_1d:.4g}")
    model = ArterialModel(net, arterial, 1, cells_per_cm=cells_per_cm, outlets="matched")
    volume = run(model, beats=1, tol=float("inf"), init="rest", min_beats=1).mean_outlet_flow[0].double()
    rt = torch.empty(len(terminals), dtype=torch.float64)
    ct = torch.empty_like(rt)
    for g, (_, vessels) in groups.items():
        idx = torch.tensor([net.terminal_index(v) for v in vessels])
        ratio = volume[idx] / volume[idx].sum()
        rt[idx] = arterial["r_total"] / shares[g] / ratio
        ct[idx] = ratio * shares[g] * c_avail
    return Calibration(rt, ct, arterial["r_total"] / rt, c_1d, c_avail)
