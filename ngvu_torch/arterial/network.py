"""The arterial network table: geometry, wall, topology and terminal Windkessel totals.

The packaged table ``ngvu_torch/data/arterial_alastruey2007_37.csv`` is the 37-vessel network of
Hermann et al. 2025 (Alastruey et al. 2007, vessels 1-33, with the vertebrals 14 and 17 split into
14/34 and 17/36 and the PICA-like branches 35 and 37). User networks use the same columns:

    vessel (1..V), name, length_cm, radius_cm, wall_thickness_cm, young_modulus_MPa, gamma,
    inlet_node, outlet_node, RT_<set>_Pa_s_m3, CT_<set>_m3_Pa

Vessels run from ``inlet_node`` to ``outlet_node`` (positive Q). The inflow node is the only node
that starts a vessel and ends none; a terminal (Windkessel) node ends exactly one vessel and starts
none; every other node is a junction. Terminal vessels carry the total peripheral resistance R_T and
compliance C_T of the chosen set (``calibrated``: Koppl et al. 2023 calibration of the 37-vessel
network, the default; ``alastruey``: Alastruey et al. 2007 Table 1, the PICA-like outlets with the
PCA-P2 values as in the authors' mesh file). Arrays here are float64 cgs: cm, dyn/cm^2, dyn s/cm^5,
cm^5/dyn.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import torch

from ..errors import ConfigError
from ..units import M3_PA_TO_CM5_DYN, MPA_TO_DYNCM2, PA_S_M3_TO_DYN_S_CM5

PACKAGED = "arterial_alastruey2007_37.csv"
_COLUMNS = ("vessel", "name", "length_cm", "radius_cm", "wall_thickness_cm", "young_modulus_MPa", "gamma",
            "inlet_node", "outlet_node")
_POSITIVE = ("length_cm", "radius_cm", "wall_thickness_cm", "young_modulus_MPa")


@dataclass(frozen=True)
class Network:
    """A validated vessel network (float64 tensors ``[V]``; vessel k of the table is index k-1)."""

    names: tuple[str, ...]
    length: torch.Tensor  # cm
    radius: torch.Tensor  # cm, at zero transmural pressure
    thickness: torch.Tensor  # cm
    young: torch.Tensor  # dyn/cm^2
    gamma: torch.Tensor  # velocity-profile exponent
    inlet_node: torch.Tensor  # int64, node numbers renumbered 0..n_nodes-1
    outlet_node: torch.Tensor
    inflow_node: int
    terminals: torch.Tensor  # int64 vessel indices of the Windkessel outlets, ascending
    rt: torch.Tensor  # [n_terminals] total peripheral resistance, dyn s/cm^5
    ct: torch.Tensor  # [n_terminals] peripheral compliance, cm^5/dyn
    windkessel: str
    source: str

    @property
    def n_vessels(self) -> int:
        return len(self.names)

    @property
    def n_nodes(self) -> int:
        return int(torch.cat([self.inlet_node, self.outlet_node]).max()) + 1

    def terminal_index(self, vessel_number: int) -> int:
        """Position of vessel ``vessel_number`` (1-based) among the terminals."""
        hits = (self.terminals == vessel_number - 1).nonzero()
        if hits.numel() == 0:
            raise ConfigError(f"vessel {vessel_number} is not a terminal of {self.source}")
        return int(hits[0])


def _number(row, col, where, kind=float):
    text = (row.get(col) or "").strip()
    try:
        v = kind(text)
    except ValueError:
        raise ConfigError(f"{where}: column {col} = {text!r} is not a{'n integer' if kind is int else ' number'}")
    return v


def load_network(path: str | Path | None = None, windkessel: str = "calibrated") -> Network:
    """Read and validate a network table (default: the packaged 37-vessel network).

    Checks, each a :class:`ConfigError` naming the file, row and column: required columns, vessel
    numbers 1..V in order, positive geometry and wall, gamma >= 0, no self loops, exactly one inflow
    node, every node connected to the inflow, positive R_T and C_T on every terminal.
    """
    if path is None:
        src = resources.files("ngvu_torch") / "data" / PACKAGED
        name = f"packaged {PACKAGED}"
    else:
        src, name = Path(path), str(path)
        if not src.is_file():
            raise ConfigError(f"network file {name}: file not found")
    rt_col, ct_col = f"RT_{windkessel}_Pa_s_m3", f"CT_{windkessel}_m3_Pa"
    with src.open(newline="") as f:
        reader = csv.DictReader(f)
        header = reader.fieldnames or []
        missing = [c for c in (*_COLUMNS, rt_col, ct_col) if c not in header]
        if missing:
            sets = sorted(c[3:-8] for c in header if c.startswith("RT_") and c.endswith("_Pa_s_m3"))
            raise ConfigError(f"network file {name}: missing column(s) {', '.join(missing)} "
                              f"(Windkessel sets in the file: {', '.join(sets) or 'none'})")
        rows = list(reader)
    if not rows:
        raise ConfigError(f"network file {name}: no vessels")
    vals = {c: [] for c in _COLUMNS[2:]}
    for i, row in enumerate(rows):
        where = f"network file {name}, row {i + 2}"
        if _number(row, "vessel", where, int) != i + 1:
            raise ConfigError(f"{where}: vessel = {row['vessel']!r}; vessels must be numbered 1..V in order")
        for c in _COLUMNS[2:]:
            v = _number(row, c, where, int if c.endswith("node") else float)
            if c in _POSITIVE and not v > 0:
                raise ConfigError(f"{where}: {c} = {v!r}; must be > 0")
            if (c == "gamma" or c.endswith("node")) and v < 0:
                raise ConfigError(f"{where}: {c} = {v!r}; must be >= 0")
            vals[c].append(v)
        if vals["inlet_node"][-1] == vals["outlet_node"][-1]:
            raise ConfigError(f"{where}: inlet_node = outlet_node = {vals['inlet_node'][-1]} (a self loop)")
    inl, outl = vals["inlet_node"], vals["outlet_node"]
    nodes = sorted(set(inl) | set(outl))
    starts = {n: inl.count(n) for n in nodes}
    ends = {n: outl.count(n) for n in nodes}
    inflow = [n for n in nodes if ends[n] == 0 and starts[n] == 1]
    sources = [n for n in nodes if ends[n] == 0]
    if len(inflow) != 1 or len(sources) != 1:
        raise ConfigError(f"network file {name}: found inflow node(s) {sources} (nodes where vessels start and "
                          "none ends); exactly one, starting one vessel, is allowed")
    terminal_nodes = {n for n in nodes if starts[n] == 0}
    for n in terminal_nodes:
        if ends[n] != 1:
            raise ConfigError(f"network file {name}: node {n} ends {ends[n]} vessels and starts none; "
                              "a terminal node must end exactly one vessel")
    _check_connected(name, nodes, inl, outl, inflow[0])
    terminals = [i for i in range(len(rows)) if outl[i] in terminal_nodes]
    rt, ct = [], []
    for i in terminals:
        where = f"network file {name}, row {i + 2} (terminal vessel {i + 1})"
        r, c = _number(rows[i], rt_col, where), _number(rows[i], ct_col, where)
        if not (r > 0 and c > 0):
            raise ConfigError(f"{where}: {rt_col} = {r!r}, {ct_col} = {c!r}; both must be > 0")
        rt.append(r * PA_S_M3_TO_DYN_S_CM5)
        ct.append(c * M3_PA_TO_CM5_DYN)
    renum = {n: k for k, n in enumerate(nodes)}
    f64 = dict(dtype=torch.float64)
    return Network(
        names=tuple(r["name"] for r in rows),
        length=torch.tensor(vals["length_cm"], **f64),
        radius=torch.tensor(vals["radius_cm"], **f64),
        thickness=torch.tensor(vals["wall_thickness_cm"], **f64),
        young=torch.tensor(vals["young_modulus_MPa"], **f64) * MPA_TO_DYNCM2,
        gamma=torch.tensor(vals["gamma"], **f64),
        inlet_node=torch.tensor([renum[n] for n in inl]),
        outlet_node=torch.tensor([renum[n] for n in outl]),
        inflow_node=renum[inflow[0]],
        terminals=torch.tensor(terminals),
        rt=torch.tensor(rt, **f64),
        ct=torch.tensor(ct, **f64),
        windkessel=windkessel,
        source=name,
    )


def _check_connected(name, nodes, inl, outl, root):
    adj = {n: set() for n in nodes}
    for a, b in zip(inl, outl):
        adj[a].add(b)
        adj[b].add(a)
    seen, todo = {root}, [root]
    while todo:
        for m in adj[todo.pop()] - seen:
            seen.add(m)
            todo.append(m)
    lost = sorted(set(nodes) - seen)
    if lost:
        vessels = [i + 1 for i, (a, b) in enumerate(zip(inl, outl)) if a in lost or b in lost]
        raise ConfigError(f"network file {name}: disconnected; node(s) {lost} (vessels {vessels}) are not "
                          f"connected to the inflow node {root}")


FACTORS = ("young_modulus", "radius", "wall_thickness", "rt", "ct", "inflow")


@dataclass
class MemberVessels:
    """Per-member vessel properties ``[B, V]`` (cgs) derived from a :class:`Network`.

    A0 = pi R0^2, G0 (tube_law.stiffness), c0 = sqrt(G0 / (2 rho)), kappa = G0 / (3 rho sqrt(A0)),
    mu = Pries in-vivo viscosity at d = 2 R0 (blood.py), friction K_R = 2 pi (gamma + 2) mu / rho,
    Z0 = rho c0 / A0.
    """

    a0: torch.Tensor
    g0: torch.Tensor
    c0: torch.Tensor
    kappa: torch.Tensor
    friction: torch.Tensor
    mu: torch.Tensor  # poise
    rt: torch.Tensor  # [B, n_terminals]
    ct: torch.Tensor
    inflow_scale: torch.Tensor  # [B]
    rho: float

    @property
    def z0(self) -> torch.Tensor:
        return self.rho * self.c0 / self.a0


def check_factors(factors, members: int, n_vessels: int, n_terminals: int) -> dict[str, torch.Tensor]:
    """Validate per-member multiplicative factors (``[B]``, or ``[B, V]`` / ``[B, n_terminals]``)."""
    out = {}
    for name, v in (factors or {}).items():
        if name not in FACTORS:
            raise ConfigError(f"factor {name!r} is unknown; allowed: {', '.join(FACTORS)}")
        t = torch.as_tensor(v, dtype=torch.float64)
        width = n_terminals if name in ("rt", "ct") else n_vessels
        if t.shape not in ((members,), (members, width)) or (name == "inflow" and t.dim() != 1):
            raise ConfigError(f"factor {name}: shape {tuple(t.shape)}; expected ({members},)"
                              + ("" if name == "inflow" else f" or ({members}, {width})"))
        if not bool((torch.isfinite(t) & (t > 0)).all()):
            raise ConfigError(f"factor {name}: values must be finite and > 0, got min {float(t.min())!r}")
        out[name] = t if t.dim() == 2 or name == "inflow" else t[:, None]
    return out


def member_vessels(net: Network, arterial: dict, members: int = 1, factors=None, dtype=torch.float64,
                   device="cpu") -> MemberVessels:
    """Properties of ``members`` realisations; ``arterial`` holds the arterial.toml values."""
    from ..blood import pries_viscosity
    from ..units import MPAS_TO_POISE
    from .tube_law import stiffness

    f = check_factors(factors, members, net.n_vessels, net.terminals.numel())
    one = torch.ones(members, 1, dtype=torch.float64)
    rho = arterial["rho"]
    r0 = net.radius * f.get("radius", one)
    a0 = torch.pi * r0**2
    g0 = stiffness(net.thickness * f.get("wall_thickness", one), net.young * f.get("young_modulus", one), a0,
                   arterial["poisson_ratio"])
    mu_pas = pries_viscosity(2e4 * r0, hd=arterial["haematocrit"], mu_plasma=arterial["mu_plasma"] * 1e-3)
    mu = mu_pas * 1e3 * MPAS_TO_POISE
    kw = dict(dtype=dtype, device=device)
    return MemberVessels(
        a0=a0.to(**kw), g0=g0.to(**kw), c0=(g0 / (2 * rho)).sqrt().to(**kw),
        kappa=(g0 / (3 * rho * a0.sqrt())).to(**kw),
        friction=(2 * torch.pi * (net.gamma + 2) * mu / rho).to(**kw), mu=mu.to(**kw),
        rt=(net.rt * f.get("rt", one)).to(**kw), ct=(net.ct * f.get("ct", one)).to(**kw),
        inflow_scale=f.get("inflow", torch.ones(members, dtype=torch.float64)).to(**kw), rho=rho)


def path_to(net: Network, vessel_number: int) -> list[int]:
    """1-based vessel numbers from the inflow vessel down to ``vessel_number`` (shortest directed path)."""
    if not 1 <= vessel_number <= net.n_vessels:
        raise ConfigError(f"vessel {vessel_number} is not in 1..{net.n_vessels}")
    inl, outl = net.inlet_node.tolist(), net.outlet_node.tolist()
    prev = {net.inflow_node: None}
    todo = [net.inflow_node]
    while todo:
        n = todo.pop(0)
        for v in range(net.n_vessels):
            if inl[v] == n and outl[v] not in prev:
                prev[outl[v]] = v
                todo.append(outl[v])
    if outl[vessel_number - 1] not in prev:
        raise ConfigError(f"vessel {vessel_number} cannot be reached from the inflow along the vessel directions")
    path, node = [], outl[vessel_number - 1]
    while prev[node] is not None:
        path.append(prev[node] + 1)
        node = inl[prev[node]]
    return path[::-1]
