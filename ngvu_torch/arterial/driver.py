"""The 1D-0D arterial network as a driver (model ``arterial``, axis ``vessel``; :mod:`ngvu_torch.models`).

The driver advances whole heart beats: its grain is the period T (``arterial.period``) and
``advance(state, k T)`` takes k beats of :func:`ngvu_torch.arterial.solver.beat`, the same beat
function whose loop is :func:`ngvu_torch.arterial.solver.run` (``ngvu arterial``), so a member
advanced by N beats equals ``solver.simulate(beats=N, min_beats=N)`` bitwise. Within a beat member k
takes its own CFL-controlled steps dt_k = T / (m_k S) (solver.py). Observables are those of the last
beat taken:

    q0_vessel37         = (1/T) int_beat Q*_37(t) dt      (exact step sums; cm^3/s)
    mean_outlet_flow_o  = (1/T) int_beat Q*_o(t) dt       (every terminal o)
    flow_mean, pressure_mean = (1/S) sum_k x(t_beat + k T/S)   (the S samples at inlet, mid, outlet)
    rel_change          = max over outlets and {Q, p} of ||x_b - x_(b-1)||_inf / ||x_b||_inf

with ``flow``/``pressure`` the sampled waveforms themselves (dims vessel, site, sample). Statuses as the
solver's: NONFINITE, OUT_OF_RANGE (an area <= 0), SOLVER_FAILURE (node balance not met); a failed
member is frozen. With option ``tol`` > 0 a member is also frozen once periodic (change < tol after
at least 2 beats), as ``ngvu arterial`` does; the default ``tol = 0`` runs every member every beat.

Per-member parameter values (``request.per_member``): the ``arterial.NAME`` of
:data:`~ngvu_torch.arterial.solver.PER_MEMBER` (rho, Poisson ratio, haematocrit, plasma viscosity,
venous pressure, Qmax, systole fraction, CFL); the period is the shared beat.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from ..errors import ConfigError
from ..models import DriverBase, Observable
from . import solver
from .network import Network, load_network
from .solver import PER_MEMBER, SITES, ArterialModel, BeatLoop

VARIABLES = {
    "q0_vessel37": Observable("cm^3/s", "beat mean of Q at the outlet of vessel 37 (last beat)"),
    "q0_vessel37_from_start": Observable("cm^3/s", "mean of Q at the outlet of vessel 37 from t = 0"),
    "mean_outlet_flow": Observable("cm^3/s", "beat-mean outlet flow (last beat)"),
    "flow_mean": Observable("cm^3/s", "mean of the sampled volume flow over the last beat"),
    "pressure_mean": Observable("mmHg", "mean of the sampled transmural pressure over the last beat"),
    "flow": Observable("cm^3/s", "volume flow over the last beat"),
    "pressure": Observable("mmHg", "transmural pressure over the last beat"),
    "rel_change": Observable("1", "last beat-to-beat relative change at the outlets"),
    "beats": Observable("1", "beats simulated"),
    "converged": Observable("1", "beat-to-beat change below tol (1) or not (0)"),
    "steps_per_beat": Observable("1", "time steps of the last beat"),
    "cfl_max": Observable("1", "largest sampled Courant number"),
}
_SCALARS = ("q0_vessel37", "q0_vessel37_from_start", "rel_change", "beats", "converged", "steps_per_beat", "cfl_max")
DIMS = {name: () for name in _SCALARS} | {
    "mean_outlet_flow": ("outlet",), "flow_mean": ("vessel", "site"), "pressure_mean": ("vessel", "site"),
    "flow": ("vessel", "site", "sample"), "pressure": ("vessel", "site", "sample")}
OPTIONS = {"cells_per_cm": 1.0, "init": "steady", "samples_per_beat": 100, "windkessel": "calibrated",
           "outlets": "rcr", "tol": 0.0}
MIN_BEATS = 2  # beats before a member may count as periodic (option tol)


@dataclass
class ArterialState:
    """The assembled batch and its beat loop; ``tol`` the periodicity tolerance (0: never frozen)."""

    model: ArterialModel
    loop: BeatLoop
    tol: float


def _number(options, name, lo: float, strict: bool) -> float:
    """Option ``name`` as a finite float > ``lo`` (``strict``) or >= ``lo``."""
    v = options[name]
    if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            and (v > lo if strict else v >= lo)):
        raise ConfigError(f"options: {name} = {v!r}; allowed: a finite number {'>' if strict else '>='} {lo:g}")
    return float(v)


def _choice(options, name, allowed) -> str:
    if options[name] not in allowed:
        raise ConfigError(f"options: {name} = {options[name]!r}; allowed: {', '.join(allowed)}")
    return options[name]


class ArterialDriver(DriverBase):
    """The arterial network (model name ``arterial``): one entry per vessel of the network (``network``:
    a table path or :class:`~ngvu_torch.arterial.network.Network`; default the packaged 37 vessels).

    Options: ``cells_per_cm`` (> 0, default 1), ``init`` (``steady`` | ``rest``), ``samples_per_beat``
    (integer >= 4, default 100), ``windkessel`` (the table's Windkessel set for a network read from a
    file, default ``calibrated``; a :class:`Network` carries its own), ``outlets`` (``rcr`` |
    ``matched``), ``tol`` (>= 0, default 0: freeze a member once its beat-to-beat change is below it).
    No inputs; ``compile`` fuses the step (``auto``: off, compilation takes 30-60 s)."""

    name = "arterial"
    axis = "vessel"
    submodels = ("arterial",)
    presets = ("paper",)
    variables = VARIABLES
    dims = DIMS
    record_dt_ms = 1000.0  # one beat of the packaged period; request() takes the parameters' period
    grain_name = "the beat period"

    def __init__(self):
        self._windkessel = OPTIONS["windkessel"]  # the set layout() reads a network file with

    def parse_options(self, options: dict) -> dict:
        self.check_option_names(options, OPTIONS)
        o = OPTIONS | dict(options)
        spb = o["samples_per_beat"]
        if not (isinstance(spb, (int, np.integer)) and not isinstance(spb, bool) and spb >= 4):
            raise ConfigError(f"options: samples_per_beat = {spb!r}; allowed: an integer >= 4")
        if not (isinstance(o["windkessel"], str) and o["windkessel"]):
            raise ConfigError(f"options: windkessel = {o['windkessel']!r}; allowed: the name of a Windkessel set "
                              f"of the network table (packaged: calibrated, alastruey)")
        return {"cells_per_cm": _number(o, "cells_per_cm", 0.0, True), "init": _choice(o, "init", ("steady", "rest")),
                "samples_per_beat": int(spb), "windkessel": o["windkessel"],
                "outlets": _choice(o, "outlets", ("rcr", "matched")), "tol": _number(o, "tol", 0.0, False)}

    def request(self, params, *, options=None, record_dt_ms=None, **kwargs):
        """:meth:`DriverBase.request` with the options parsed first (the Windkessel set of the network
        file), the record interval defaulting to one beat, the parameters and step checked."""
        self._windkessel = self.parse_options(dict(options or {}))["windkessel"]
        if record_dt_ms is None:
            record_dt_ms = self.grain_ms(params, None)
        request = super().request(params, options=options, record_dt_ms=record_dt_ms, **kwargs)
        _check_request(request)
        return request

    def layout(self, n_units, network, inputs):
        """One entry per vessel of ``network`` (default the packaged table); no inputs."""
        net = network if isinstance(network, Network) else load_network(network, self._windkessel)
        if n_units is not None and n_units != net.n_vessels:
            raise ConfigError(f"n_units = {n_units!r} but the network {net.source} has {net.n_vessels} vessels; "
                              "allowed: None or that number")
        return net.n_vessels, inputs, net

    def grain_ms(self, params, request) -> float:
        """The beat period T (ms)."""
        return params.value("arterial.period") * 1e3

    def init(self, params, request) -> ArterialState:
        o = self.parse_options(request.options)
        _check_request(request)
        net = request.network if request.network is not None else load_network(None, o["windkessel"])
        if request.n_units != net.n_vessels:
            raise ConfigError(f"n_units = {request.n_units!r} but the network {net.source} has {net.n_vessels} "
                              "vessels")
        arterial = params.values("arterial") | {k.split(".", 1)[1]: v for k, v in request.per_member.items()}
        model = ArterialModel(net, arterial, request.members, cells_per_cm=o["cells_per_cm"], outlets=o["outlets"],
                              compile=request.compile, dtype=request.dtype, device=request.device)
        return ArterialState(model, solver.start(model, o["init"], o["samples_per_beat"]), o["tol"])

    def advance(self, state: ArterialState, duration_s: float, inputs=None) -> ArterialState:
        """``duration_s`` = k T: k beats of the running members (none once all are frozen)."""
        if inputs:
            raise ConfigError(f"inputs: model arterial takes no inputs (got {', '.join(inputs)})")
        period = state.model.period
        k = round(duration_s / period)
        if k < 1 or abs(k * period - duration_s) > 1e-9 * max(1.0, duration_s):
            raise ConfigError(f"duration_s = {duration_s!r}: model arterial advances whole beats; allowed: a "
                              f"positive multiple of the period {period:g} s")
        for _ in range(k):
            if not bool(state.loop.running.any()):
                break
            solver.beat(state.model, state.loop, state.tol, MIN_BEATS)
        return state

    def observe(self, state: ArterialState, names) -> dict[str, torch.Tensor]:
        loop, dev, period = state.loop, state.model.device, state.model.period
        get = {
            "q0_vessel37": lambda: loop.mean_outlet_flow[:, loop.t37],
            "q0_vessel37_from_start": lambda: loop.vol37.cpu() / (loop.n_beats.to(torch.float64) * period),
            "mean_outlet_flow": lambda: loop.mean_outlet_flow,
            "flow_mean": lambda: loop.flow.mean(dim=-1),
            "pressure_mean": lambda: loop.pressure.mean(dim=-1),
            "flow": lambda: loop.flow,
            "pressure": lambda: loop.pressure,
            "rel_change": lambda: loop.rel_change,
            "beats": lambda: loop.n_beats,
            "converged": lambda: loop.converged.to(torch.int8),
            "steps_per_beat": lambda: loop.steps,
            "cfl_max": lambda: loop.cfl_max,
        }
        return {n: get[n]().to(dev) for n in names}

    def status(self, state: ArterialState) -> torch.Tensor:
        return state.loop.status

    def coords(self, request) -> dict:
        """``vessel`` (1-based numbers) with ``vessel_name``, ``site``, ``outlet`` (terminal vessel numbers),
        ``sample`` with its phase k/S in the beat."""
        o = self.parse_options(request.options)
        net = request.network if request.network is not None else load_network(None, o["windkessel"])
        k = np.arange(o["samples_per_beat"])
        return {"vessel": ("vessel", np.arange(1, net.n_vessels + 1), {"long_name": "vessel number"}),
                "vessel_name": ("vessel", list(net.names)), "site": ("site", list(SITES)),
                "outlet": ("outlet", (net.terminals + 1).numpy(), {"long_name": "terminal vessel number"}),
                "sample": ("sample", k, {"long_name": "sample k of the beat"}),
                "sample_phase": ("sample", k / k.size, {"units": "1", "long_name": "(t - t_beat) / T of sample k"})}


def _check_request(request) -> None:
    """Per-member names of :data:`PER_MEMBER` only, no per-vessel parameters, no fixed step."""
    if request.dt_ms is not None:
        raise ConfigError(f"dt_ms = {request.dt_ms!r}: model arterial takes CFL-controlled steps (arterial.cfl); "
                          "allowed: None")
    if request.per_unit:
        raise ConfigError(f"per_unit: model arterial takes no per-vessel parameters (got "
                          f"{', '.join(request.per_unit)}); allowed: per_member "
                          f"{', '.join(f'arterial.{n}' for n in PER_MEMBER)}")
    bad = [k for k in request.per_member if k.removeprefix("arterial.") not in PER_MEMBER]
    if bad:
        raise ConfigError(f"per_member: {', '.join(bad)} cannot differ per member (the period is the shared beat, "
                          f"the calibration totals are not used by the run); allowed: "
                          f"{', '.join(f'arterial.{n}' for n in PER_MEMBER)}")
