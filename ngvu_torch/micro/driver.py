"""The 3D-1D capillary network as a driver (model ``capillary``, axis ``segment``; :mod:`ngvu_torch.models`).

:meth:`CapillaryDriver.init` assembles the coupled flow (:class:`~.flow.CoupledFlow`) on the
network and a tissue grid around it, solves it at the initial radii and starts the oxygen from its
steady state at those radii (:meth:`~.transport.OxygenTransport.steady`).
:meth:`CapillaryDriver.advance` takes the radii of the interval (input ``radius_um``, held), solves
the stationary flow again where they changed, and advances the oxygen by implicit-Euler steps of
``oxygen_dt_s`` (:meth:`~.transport.OxygenTransport.transient`):

    V_i (C(P_i)^(n+1) - C(P_i)^n) / dt + [advection, diffusion, wall exchange]^(n+1) = [inflow]^(n+1)
    V (P3_c^(n+1) - P3_c^n) / dt + [diffusion, exchange, uptake]^(n+1) = 0

(equations in :mod:`.transport`). Observables per segment e = (i, j) of the current flow and oxygen:
Q_e (cm^3/s), u_e = Q_e / (pi R_e^2) (mm/s), tau_e = 4 mu |Q_e| / (pi R_e^3) (Pa), the transmural
pressure (mmHg), R_e (um) and pO2_e = (P_i + P_j) / 2 (mmHg); per member the mean tissue pO2 over the
grid cells (mmHg) and the O2 budget (cm^3 O2/s, :meth:`~.transport.OxygenTransport.budget`): delivery
sum_in b_i C(P_in), consumption sum_c V M(P3_c) and outflow sum_out |b_i| C(P_i) of the current state.

Option ``oxygen_preset`` (``paper`` default, ``seed``, ``secomb``; :mod:`.transport`) chooses the O2
physics; ``hill`` stays the haemoglobin switch of the ``seed`` preset (``hill=True`` alone means
``seed`` with binding, as before the presets existed). The resolved preset is stored with the run's
options. A member whose flow or oxygen turns non-finite gets NONFINITE; a member whose
``radius_um`` input of an interval is non-finite or outside the Pries law (R <= 0.55 um) gets
OUT_OF_RANGE and keeps its last valid radii.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from ..batch import distinct
from ..errors import ConfigError
from ..integrate import status as st
from ..models import DriverBase, Observable
from ..units import CM3_TO_M3, M_TO_UM, PA_TO_MMHG, UM_TO_M, m3s_to_cm3s
from .flow import CoupledFlow, FlowParams, FlowSolution
from .grid import Grid3D
from .network import Network, read_network
from .synthetic import synthetic_network
from .transport import PRESET_SUBMODELS, OxygenParams, OxygenState, OxygenTransport, resolve_preset

VARIABLES = {
    "flow": Observable("cm^3/s", "segment flow (from node0 to node1)"),
    "velocity": Observable("mm/s", "mean blood velocity Q / (pi R^2)"),
    "wall_shear_stress": Observable("Pa", "wall shear stress 4 mu |Q| / (pi R^3)"),
    "transmural_pressure": Observable("mmHg", "segment mean p1 minus surface-averaged tissue pressure"),
    "radius": Observable("um", "segment radius"),
    "po2_segment": Observable("mmHg", "vessel pO2, mean of the segment's two nodes"),
    "po2_tissue_mean": Observable("mmHg", "tissue pO2, mean over the grid cells"),
    "o2_delivery": Observable("cm^3/s", "O2 delivered by the inflow (cm^3 O2/s)"),
    "o2_consumption": Observable("cm^3/s", "O2 consumed by the tissue (cm^3 O2/s)"),
    "o2_outflow": Observable("cm^3/s", "O2 leaving through the outflow vessels (cm^3 O2/s)"),
}
DIMS = {"po2_tissue_mean": (), "o2_delivery": (), "o2_consumption": (), "o2_outflow": ()}
INPUTS = {"radius_um": Observable("um", "segment radius (default: the network's)"),
          "q0": Observable("cm^3/s", "root flow of the Murray tree per member (default: micro.q0)")}
INPUT_DIMS = {"q0": ()}
OPTIONS = {"grid": 32, "oxygen_dt_s": 0.1, "hill": False, "oxygen_preset": None}
MIN_RADIUS_UM = 0.55  # Pries law: diameters > 1.1 um


@dataclass
class CapillaryState:
    """Flow and oxygen of a batch: radii ``[B, n_seg]`` (m), the flow solution at those radii, the
    oxygen unknowns ``c = [P_vessel (n_nodes) | P_tissue (n_cells)]`` ``[B, n]`` (Pa), status codes."""

    flow: CoupledFlow
    oxygen: OxygenTransport
    radii: torch.Tensor
    q0: torch.Tensor | None  # [B] m^3/s, the Murray root flow (None: micro.q0)
    sol: FlowSolution
    c: torch.Tensor
    code: torch.Tensor  # int8 [B]
    dt_s: float  # oxygen step
    steps: int = 0  # oxygen steps taken


class CapillaryDriver(DriverBase):
    """The capillary network and tissue (model name ``capillary``): one entry per segment of ``network``
    (a Secomb/DGF file or :class:`~ngvu_torch.micro.network.Network`; default ``synthetic_network(0)``).

    Input ``radius_um`` (``[members, n_seg]``, default the network radii). Options: ``grid`` (tissue
    cells per side, integer >= 2, default 32), ``oxygen_dt_s`` (implicit-Euler oxygen step, s, > 0,
    default 0.1; the grain of every advance and record interval), ``oxygen_preset`` (``paper``,
    ``seed`` or ``secomb``; default ``paper``, or ``seed`` when ``hill`` is given), ``hill``
    (haemoglobin binding of the seed preset, default False). The ``micro`` and oxygen parameters are
    shared by the batch (no per-member values)."""

    name = "capillary"
    axis = "segment"
    submodels = ("micro",) + PRESET_SUBMODELS
    presets = ("paper",)
    variables = VARIABLES
    dims = DIMS
    inputs = INPUTS
    input_dims = INPUT_DIMS
    record_dt_ms = 1000.0
    grain_name = "the oxygen step"

    def parse_options(self, options: dict) -> dict:
        self.check_option_names(options, OPTIONS)
        o = OPTIONS | dict(options)
        grid, dt, hill = o["grid"], o["oxygen_dt_s"], o["hill"]
        if not (isinstance(grid, (int, np.integer)) and not isinstance(grid, bool) and grid >= 2):
            raise ConfigError(f"options: grid = {grid!r}; allowed: an integer >= 2 (tissue cells per side)")
        if not (isinstance(dt, (int, float)) and not isinstance(dt, bool) and math.isfinite(dt) and dt > 0):
            raise ConfigError(f"options: oxygen_dt_s = {dt!r}; allowed: a finite number > 0 s")
        if not isinstance(hill, bool):
            raise ConfigError(f"options: hill = {hill!r}; allowed: true, false")
        preset = o["oxygen_preset"]
        if not (preset is None or isinstance(preset, str)):
            raise ConfigError(f"options: oxygen_preset = {preset!r}; allowed: paper, seed, secomb")
        try:
            preset = resolve_preset(preset, hill)
        except ConfigError as e:
            raise ConfigError(f"options: {e}") from None
        return {"grid": int(grid), "oxygen_dt_s": float(dt), "hill": hill, "oxygen_preset": preset}

    def resolved_options(self, params, request) -> dict:
        """The run's options with the oxygen preset resolved (stored with the outputs)."""
        return self.parse_options(request.options)

    def layout(self, n_units, network, inputs):
        """One entry per segment of ``network`` (default ``synthetic_network(0)``)."""
        if network is None:
            net = synthetic_network(0)
        else:
            net = network if isinstance(network, Network) else read_network(network)
        if n_units is not None and n_units != net.n_segments:
            raise ConfigError(f"n_units = {n_units!r} but the network {net.source} has {net.n_segments} segments; "
                              "allowed: None or that number")
        return net.n_segments, inputs, net

    def grain_ms(self, params, request) -> float:
        return self.parse_options(request.options)["oxygen_dt_s"] * 1e3

    def init(self, params, request) -> CapillaryState:
        o = self.parse_options(request.options)
        for what in ("per_member", "per_unit"):
            if getattr(request, what):
                raise ConfigError(f"{what}: model capillary shares its micro parameters over the batch (got "
                                  f"{', '.join(getattr(request, what))}); allowed: none (vary inputs['radius_um'])")
        if request.dt_ms is not None:
            raise ConfigError(f"dt_ms = {request.dt_ms!r}: model capillary steps its oxygen by option oxygen_dt_s; "
                              "allowed: None")
        net = request.network if request.network is not None else synthetic_network(0)
        if request.n_units != net.n_segments:
            raise ConfigError(f"n_units = {request.n_units!r} but the network {net.source} has {net.n_segments} "
                              "segments")
        if "radius_um" in request.inputs:
            r_um = request.inputs["radius_um"]
            bad = ~(r_um > MIN_RADIUS_UM)
            if bool(bad.any()):
                m, e = (int(k) for k in torch.nonzero(bad)[0])
                raise ConfigError(f"inputs['radius_um']: member {m} segment {e + 1} (numbered from 1) = "
                                  f"{float(r_um[m, e])!r} um; allowed: > {MIN_RADIUS_UM} um (Pries viscosity law: "
                                  "diameters > 1.1 um)")
            radii = r_um * UM_TO_M
        else:
            radii = torch.as_tensor(net.radii)[None].repeat(request.members, 1)
        flow = CoupledFlow(net, Grid3D.around(net.nodes, o["grid"]), FlowParams.from_params(params),
                           dtype=request.dtype, device=request.device)
        radii = flow.check_radii(radii)
        q0 = self._q0(request.inputs.get("q0"), flow)
        sol = flow.solve(radii, q0=q0)
        oxygen = OxygenTransport(flow, OxygenParams.from_params(params, o["oxygen_preset"], hill=o["hill"]))
        c, converged = self._steady(oxygen, radii, q0, sol)
        code = torch.where(converged, st.OK, st.SOLVER_FAILURE).to(torch.int8)
        state = CapillaryState(flow, oxygen, radii, q0, sol, c, code, o["oxygen_dt_s"])
        self._flag_nonfinite(state)
        return state

    @staticmethod
    def _steady(oxygen: OxygenTransport, radii, q0, sol: FlowSolution) -> tuple[torch.Tensor, torch.Tensor]:
        """The steady oxygen ``c`` ``[B, n]`` of every member and whether its solve converged ``[B]``, solved once
        per distinct pair of radii and root flow
        (the members of an ensemble that varies only random streams start alike). A member's solve does not
        depend on the other members (member-exact algebra, per-member Newton), so this is bitwise the solve of
        the whole batch."""
        first, inverse = distinct(radii if q0 is None else torch.cat([radii, q0[:, None]], dim=1))
        alike = first.numel() < radii.shape[0]
        if alike:  # the first member of each distinct pair solves for all of them
            radii, sol = radii[first], sol.members(first)
        start = oxygen.steady(sol, radii)
        c = torch.cat([start.po2_vessel, start.po2_tissue], dim=1)
        return (c[inverse], start.converged[inverse]) if alike else (c, start.converged)

    def advance(self, state: CapillaryState, duration_s: float, inputs=None) -> CapillaryState:
        """``duration_s`` (whole oxygen steps) with ``inputs['radius_um']`` held: flow at those radii,
        then implicit-Euler oxygen steps from the current pO2. A member whose oxygen solve fails gets
        ``SOLVER_FAILURE`` and keeps its state from then on; members with a fatal status are not solved."""
        k = round(duration_s / state.dt_s)
        if k < 1 or abs(k * state.dt_s - duration_s) > 1e-9 * max(1.0, duration_s):
            raise ConfigError(f"duration_s = {duration_s!r}: allowed: a positive multiple of the oxygen step "
                              f"{state.dt_s:g} s")
        if inputs:
            self.set_inputs(state, inputs)
        n1 = state.flow.n1
        start = OxygenState(state.c[:, :n1], state.c[:, n1:], 0, 0)
        _, c, converged = state.oxygen.transient(state.sol, state.radii, duration_s, state.dt_s, record_every=k,
                                                 start=start, live=~st.fatal(state.code))
        state.c, state.steps = c[-1], state.steps + k
        state.code = st.merge(state.code, torch.where(converged, st.OK, st.SOLVER_FAILURE).to(torch.int8))
        self._flag_nonfinite(state)
        return state

    def set_inputs(self, state: CapillaryState, inputs) -> None:
        """New radii (``radius_um``) and/or root flow (``q0``) from now on: the flow is solved again where they
        changed (the oxygen is not advanced)."""
        unknown = sorted(set(inputs) - set(INPUTS))
        if unknown:
            raise ConfigError(f"inputs: unknown input(s) {', '.join(unknown)} of model capillary; allowed: "
                              f"{', '.join(INPUTS)}")
        radii = self._radii(state, inputs) if "radius_um" in inputs else state.radii
        q0 = self._q0(inputs["q0"], state.flow, len(radii)) if "q0" in inputs else state.q0
        same_q0 = (q0 is None and state.q0 is None) or (
            q0 is not None and state.q0 is not None and torch.equal(q0, state.q0))
        if not (torch.equal(radii, state.radii) and same_q0):
            state.radii, state.q0, state.sol = radii, q0, state.flow.solve(radii, q0=q0)

    @staticmethod
    def _q0(q0_cm3s, flow: CoupledFlow, members: int | None = None) -> torch.Tensor | None:
        """The Murray root flow ``[members]`` (m^3/s) from input ``q0`` (cm^3/s: a scalar or ``[members]``)."""
        if q0_cm3s is None:
            return None
        q = torch.as_tensor(q0_cm3s, dtype=flow.dtype, device=flow.device).reshape(-1) * CM3_TO_M3
        if members is not None and q.numel() == 1:
            q = q.expand(members)
        if (members is not None and q.numel() != members) or not bool((torch.isfinite(q) & (q >= 0)).all()):
            raise ConfigError(f"inputs['q0']: {q0_cm3s!r}; allowed: finite values >= 0 cm^3/s, a scalar or one per "
                              "member")
        return q

    def _radii(self, state: CapillaryState, inputs) -> torch.Tensor:
        """Radii (m) of the next interval from ``inputs['radius_um']`` (a scalar, ``[n_seg]`` or
        ``[members, n_seg]``); invalid members keep theirs and get OUT_OF_RANGE."""
        b, n = state.radii.shape
        r_um = torch.as_tensor(inputs["radius_um"]).to(dtype=state.radii.dtype, device=state.radii.device)
        if r_um.dim() == 0 or tuple(r_um.shape) == (n,):
            r_um = r_um.expand(b, n)
        if tuple(r_um.shape) != (b, n):
            raise ConfigError(f"inputs['radius_um']: shape {tuple(r_um.shape)}; allowed: a scalar, ({n},) or "
                              f"({b}, {n}) for {b} members x {n} segments")
        ok = (torch.isfinite(r_um) & (r_um > MIN_RADIUS_UM)).all(dim=1)
        state.code = st.merge(state.code, torch.where(ok, st.OK, st.OUT_OF_RANGE).to(torch.int8))
        return torch.where((ok & (state.code == st.OK))[:, None], r_um * UM_TO_M, state.radii)

    @staticmethod
    def _flag_nonfinite(state: CapillaryState) -> None:
        sol = state.sol
        finite = (torch.isfinite(sol.p_vessel).all(1) & torch.isfinite(sol.p_tissue).all(1)
                  & torch.isfinite(state.c).all(1))
        state.code = st.merge(state.code, torch.where(finite, st.OK, st.NONFINITE).to(torch.int8))

    def observe(self, state: CapillaryState, names) -> dict[str, torch.Tensor]:
        sol, n1, edges = state.sol, state.flow.n1, state.flow.net.edges
        budget = {}

        def o2(key):
            if not budget:
                budget.update(state.oxygen.budget(state.c, state.oxygen.operators(sol, state.radii)))
            return m3s_to_cm3s(budget[key])

        get = {
            "flow": lambda: m3s_to_cm3s(sol.flow),
            "velocity": lambda: sol.velocity * 1e3,
            "wall_shear_stress": lambda: sol.wall_shear_stress,
            "transmural_pressure": lambda: sol.transmural * PA_TO_MMHG,
            "radius": lambda: state.radii * M_TO_UM,
            "po2_segment": lambda: 0.5 * (state.c[:, edges[:, 0]] + state.c[:, edges[:, 1]]) * PA_TO_MMHG,
            "po2_tissue_mean": lambda: state.c[:, n1:].mean(dim=1) * PA_TO_MMHG,
            "o2_delivery": lambda: o2("delivered"),
            "o2_consumption": lambda: o2("consumed"),
            "o2_outflow": lambda: o2("outflow"),
        }
        return {n: get[n]() for n in names}

    def status(self, state: CapillaryState) -> torch.Tensor:
        return state.code

    def coords(self, request) -> dict:
        """``segment`` (index) and ``segment_nodes`` (its two node indices, flow positive from the first)."""
        net = request.network if request.network is not None else synthetic_network(0)
        return {"segment": ("segment", np.arange(net.n_segments), {"long_name": "segment index"}),
                "segment_nodes": (("segment", "end"), net.edges, {"long_name": "node indices (node0, node1)"})}
