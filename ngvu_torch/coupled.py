"""The coupled 3D-1D-0D model (model ``coupled``, axis ``segment``): arterial inflow -> Murray tree ->
capillary flow and tissue -> one NGVU unit per segment -> radii -> flow, two-way per heartbeat.

Per coupling interval T (default the heart period, 1 s; option ``coupling_dt_s``):

  1. the arterial network gives the PICA-like inflow Q0, the mean of its periodic beat at the outlet
     of vessel 37 (:mod:`ngvu_torch.arterial.pica`: once per distinct arterial parameter set, cached);
  2. the Murray tree turns Q0 into the capillary inflows Q_in = Q0 (R_in / R_37)^gamma;
  3. the 3D-1D flow is solved at the radii of that moment (:class:`~ngvu_torch.micro.flow.CoupledFlow`);
  4. each unit gets its segment's transmural pressure (segment mean vessel pressure minus the tissue
     pressure averaged over its wall, Pa) and wall shear stress tau = 4 mu(R) |Q| / (pi R^3) (Pries
     viscosity at the current radius, Pa) (``coupling = "two-way"``). Between the flow solves they follow the
     units' radii every 50-ms window through the network's Jacobian, x = x_k + J (R - R_k)
     (``coupling_inputs = "linearized"``, the default; :class:`NetworkInputs`) or are held over T (``"held"``,
     first order in T); ``"one-way"`` is the authors' pipeline: the units keep their default inputs and their
     radii drive the flow only;
  5. oxygen advances over T by implicit steps with that interval's flows and radii;
  6. the units advance over T (:class:`~ngvu_torch.cell.unit.UnitModel`, multirate);
  7. their radii go into the flow solve of the next interval (the recorded flow belongs to the
     recorded radii).

``pulsatile = true`` resolves the beat: each interval (then one beat) is split into ``substeps`` K
parts, each with its own flow solve at the part's mean of the arterial waveform at the PICA outlet
(the K values average to Q0 exactly), so the units see a time-varying pressure and shear stress.
At fixed radii the flow solution is affine in Q0, so the mean of the pulsatile flows equals the
flow of the mean inflow.

**Baseline calibration** (``paper``, ``units = "full"``; :func:`calibrate`). The unit's synapse drives
the vascular block one way (astrocytic Ca, cleft Glu) and nothing flows back, so each unit's synapse
path is fixed by its parameters and random streams. Calibration (a) runs the synapse of every unit
alone over the calibration window W (``calibration_s``, default min(duration, 60 s)) without stimulus
and keeps its 50-ms outputs to the vascular block; (b) finds the vascular rest of each unit at its own
baseline inputs (the flow at the network radii in two-way, the defaults in one-way) with R0_pas so that
the resting radius is the segment radius; (c) replays the vascular block over W with the stored synapse
outputs (the astrocyte's own Ca trajectory, not only its mean: a rest at a mean Ca above about 0.2 uM
can be unstable, vasomotion) and scales R0_pas and the initial radius by R_seg / mean(R). With h = h_over_R R (``wall.constant_area = 0``) and no radius-dependent
shear term (``nitric_oxide.wss_radius_factor = 0``, set by this model in two-way) the wall equations
are homogeneous of degree one in (R, R0_pas), so the scaled replay has exactly the segment radius
as its time mean over W at the baseline inputs; (d) in two-way coupling repeats (c) ``calibration_feedback``
times (default 2) with the inputs of the flow at the replay's own radii every coupling interval (linearized in
between), as the run feeds them (:class:`FlowFeedback`; each such update at most a factor FEEDBACK_STEP), since
the run's mean inputs differ from the baseline ones where the radii swing. The spontaneous astrocytic oscillations and the radius
fluctuations they cause are kept. The synapse is stepped only once: a run without stimulus replays the calibration's
synapse over W (:class:`SynapseTape`: its outputs, the representative unit's records and traces, the
recorded synapse variables; bitwise what stepping it again gives) and goes on from its state at W, so
the calibration costs 1 + ``calibration_feedback`` vascular replays over W (with a stimulus, the synapse over W
once more).
``seed`` starts from the authors' initial state (no calibration), as their pipeline does;
``units = "vascular"`` (the vascular block alone at its default astrocytic Ca, no synapse) is
calibrated by its rest at the baseline inputs; ``"frozen"`` holds the network radii.

**Functional hyperemia.** ``stimulus`` (:func:`parse_stimulus`) targets the units of a region (a list
of segments or a sphere) with a Glu (or GABA) pulse train or bursts; ``control = true`` runs the
paired control (same member ids, hence the same random streams, no stimulus) in the same batch and
adds a ``case`` dimension (``stimulus``, ``control``) to every recorded variable. Both cases share
the calibration (made without stimulus).

Units: segment variables in um, cm^3/s, Pa, mmHg; slices on the central horizontal plane of the
tissue box (the mean of the two middle cell layers when nz is even) in mmHg and um/s (Darcy speed).
"""

from __future__ import annotations

import math
import time
from contextlib import contextmanager
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from .arterial import pica
from .cell import synapse as syn_mod, vascular as vas_mod
from .cell.unit import (RESPONSES as UNIT_RESPONSES, SLOW_DT_MS, SLOW_DT_S, SUBMODELS as UNIT_SUBMODELS,
                        VARIABLES as UNIT_VARIABLES, UnitModel)
from .compile_cache import StepCost, pays
from .errors import ConfigError
from .integrate import splitting, status as st
from .micro import driver as micro_driver
from .micro.boundary import flow_boundary
from .models import CASES, DriverBase, Observable, add_responses, by_case, case_status
from .units import PA_TO_MMHG, UM_TO_M

NETWORK_VARIABLES = {
    "radius": Observable("um", "segment radius"),
    "radius_mean": Observable("um", "segment radius, time mean over the record interval ending at t (the units' "
                              "50-ms windows)"),
    "flow": Observable("cm^3/s", "segment flow (from node0 to node1)"),
    "wss": Observable("Pa", "wall shear stress 4 mu |Q| / (pi R^3)"),
    "p_transmural": Observable("Pa", "segment mean vessel pressure minus wall-averaged tissue pressure"),
    "po2_vessel": Observable("mmHg", "vessel pO2, mean of the segment's two nodes"),
    "pressure_vessel": Observable("mmHg", "vessel pressure at the network nodes"),
    "po2_tissue_slice": Observable("mmHg", "tissue pO2 on the central horizontal plane"),
    "pressure_tissue_slice": Observable("mmHg", "tissue (interstitial) pressure on the central horizontal plane"),
    "velocity_tissue_slice": Observable("um/s", "Darcy speed |K3 grad p3| on the central horizontal plane"),
    "q0": Observable("cm^3/s", "inflow of the Murray tree (vessel 37), mean over the interval"),
    "po2_tissue_mean": Observable("mmHg", "tissue pO2, mean over the grid cells"),
    "po2_tissue_wall": Observable("mmHg", "tissue pO2 next to the segment (averaged over its wall surface)"),
}
# the stimulus run against its paired control (``control = true``), per segment and member: (observable, variable
# read, how; on torch tensors and xarray alike, so the hyperemia figure uses the same): the unit's dilation, flow, pO2
RESPONSES = UNIT_RESPONSES | {
    "flow_increase_vs_control": (Observable("%", "segment flow increase against the paired control, "
                                            "100 (|Q| / |Q_control| - 1)"),
                                 "flow", lambda s, c: 100.0 * (abs(s) / abs(c) - 1.0)),
    "po2_change_vs_control": (Observable("mmHg", "tissue pO2 next to the segment minus the paired control's"),
                              "po2_tissue_wall", lambda s, c: s - c),
}
RESPONSE_VARIABLES = {n: r[0] for n, r in RESPONSES.items()}
UNIT_ONLY = {k: v for k, v in UNIT_VARIABLES.items() if k not in NETWORK_VARIABLES}  # radius is the segment's
VARIABLES = NETWORK_VARIABLES | RESPONSE_VARIABLES | UNIT_ONLY
DIMS = {"pressure_vessel": ("node",), "po2_tissue_slice": ("y", "x"), "pressure_tissue_slice": ("y", "x"),
        "velocity_tissue_slice": ("y", "x"), "q0": (), "po2_tissue_mean": ()}
DEFAULT_RECORD = tuple(NETWORK_VARIABLES)
TRACE_VARIABLES = ("v_pre_glu", "v_pre_gaba", "epsc", "ipsc", "psp", "glu_cleft", "gaba_cleft", "glu_free",
                   "gaba_free")
TRACE_DT_MS = 0.1  # fine synapse traces of the representative unit
# One trace piece beyond the synapse's own steps (at the padded batch width): the piece ends every column's step
# and observes the fast variables. Measured (stop 26, this 2-core CPU, nothing else running, 50 units of the
# default network, the first second): eager 47.5 s untraced, 149.8 s traced; compiled 2.1 s, 17.8 s.
# one trace piece of the representative columns (one per member, :func:`traced_window`) beyond the untraced
# window, measured on synthetic:0 (2026-12-22): eager 12.1 / 11.7 ms at 1 / 4 members, compiled 0.57 / 0.79 ms at
# 1 / 16 members
TRACE_PIECE_EAGER = StepCost(fixed=11.2e-3, per_column=1.2e-5)  # 12.0 ms at 64 columns
TRACE_PIECE_COMPILED = StepCost(fixed=0.6e-3, per_column=1.5e-6)  # 0.7 ms at 64 columns
FEEDBACK_STEP = 1.25  # the largest change of a unit's R0_pas by one calibration replay with the flow fed back
COUPLINGS = ("two-way", "one-way")
UNIT_KINDS = ("full", "vascular", "frozen")
INFLOWS = ("arterial", "fixed")
COUPLING_INPUTS = ("linearized", "held")
OPTIONS = {"network": "synthetic:0", "coupling": "two-way", "coupling_dt_s": None, "coupling_inputs": None,
           "pulsatile": False, "substeps": 10,
           "units": "full", "inflow": "arterial", "calibrate": True, "calibration_s": 60.0, "calibration_feedback": 2,
           "stimulus": None,
           "control": False, "trace_s": 1.0, "representative": True, "vtk_dir": None, "vtk_every_s": 1.0,
           "vtk_overwrite": False}
MICRO_OPTIONS = tuple(micro_driver.OPTIONS)  # passed on to the capillary driver (grid, oxygen step, ...)


# ---------------------------------------------------------------------------- stimulus regions
@dataclass(frozen=True)
class Stimulus:
    """A pulse train (``burst_n = 1``) or bursts on ``neuron`` (glu | gaba) of the units of a region:
    ``segments`` (0-based indices) or ``sphere`` (x, y, z, r in um; a segment is inside when its
    mid-point is). ``rate_hz`` trains (bursts) per second from ``start_s`` for ``duration_s``."""

    segments: tuple[int, ...] | None = None
    sphere: tuple[float, float, float, float] | None = None
    neuron: str = "glu"
    rate_hz: float = 20.0
    start_s: float = 1.0
    duration_s: float = 2.0
    amplitude: float = 10.0  # uA/cm^2
    width_ms: float = 4.0
    burst_n: int = 1
    burst_isi_ms: float = 10.0

    def activated(self, net) -> np.ndarray:
        """Boolean ``[n_seg]``: the segments of the region."""
        if self.segments is not None:
            bad = [s for s in self.segments if not 0 <= s < net.n_segments]
            if bad:
                raise ConfigError(f"stimulus: segments {bad} not in 0 .. {net.n_segments - 1} (0-based segment indices "
                                  f"of the network {net.source})")
            mask = np.zeros(net.n_segments, dtype=bool)
            mask[list(self.segments)] = True
            return mask
        mid = 0.5 * (net.nodes[net.edges[:, 0]] + net.nodes[net.edges[:, 1]]) * 1e6
        x, y, z, r = self.sphere
        mask = np.linalg.norm(mid - np.array([x, y, z]), axis=1) <= r
        if not mask.any():
            raise ConfigError(f"stimulus: the sphere centre ({x:g}, {y:g}, {z:g}) um, radius {r:g} um contains no "
                              "segment mid-point; allowed: a sphere that contains at least one")
        return mask

    def parameters(self) -> dict[str, float]:
        """The ``stimulus.*`` values of the activated units (ms and uA/cm^2)."""
        n = self.neuron
        return {f"stimulus.{n}_amplitude": self.amplitude, f"stimulus.{n}_width": self.width_ms,
                f"stimulus.{n}_period": 1e3 / self.rate_hz, f"stimulus.{n}_start": self.start_s * 1e3,
                f"stimulus.{n}_stop": (self.start_s + self.duration_s) * 1e3, f"stimulus.{n}_burst_n": float(self.burst_n),
                f"stimulus.{n}_burst_isi": self.burst_isi_ms}

    def as_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items() if v is not None}


_STIMULUS_KEYS = {"segments", "sphere", "neuron", "rate_hz", "start_s", "duration_s", "amplitude", "width_ms",
                  "burst_n", "burst_isi_ms"}


def parse_stimulus(spec) -> Stimulus | None:
    """A :class:`Stimulus` from a dict (spec files) or the command-line string
    ``"segments=0,3,7;rate_hz=20;start_s=1;duration_s=2"`` / ``"sphere=75,80,70,30;neuron=glu;burst_n=3"``."""
    if spec is None or isinstance(spec, Stimulus):
        return spec
    if isinstance(spec, str):
        table = {}
        for part in filter(None, (p.strip() for p in spec.split(";"))):
            key, eq, value = part.partition("=")
            if not eq:
                raise ConfigError(f"--stimulus {spec!r}: part {part!r} is not KEY=VALUE; allowed keys: "
                                  f"{', '.join(sorted(_STIMULUS_KEYS))}")
            key = key.strip()
            if key in ("segments", "sphere"):
                try:
                    table[key] = [float(x) for x in value.split(",") if x.strip()]
                except ValueError:
                    raise ConfigError(f"--stimulus: {key}={value!r} is not a comma-separated list of numbers") from None
            else:
                table[key] = value.strip() if key == "neuron" else _number(value, key)
        spec = table
    if not isinstance(spec, dict):
        raise ConfigError(f"stimulus = {spec!r}; allowed: a table or the string segments=...;rate_hz=...")
    unknown = sorted(set(spec) - _STIMULUS_KEYS)
    if unknown:
        raise ConfigError(f"stimulus: unknown key(s) {', '.join(unknown)}; allowed: {', '.join(sorted(_STIMULUS_KEYS))}")
    if ("segments" in spec) == ("sphere" in spec):
        raise ConfigError("stimulus: give exactly one region, segments=I,J,... or sphere=X,Y,Z,R (um)")
    kw = dict(spec)
    if "segments" in kw:
        segs = kw["segments"]
        if not segs or any(float(s) != int(s) for s in segs):
            raise ConfigError(f"stimulus: segments = {segs!r}; allowed: a non-empty list of integer segment indices")
        kw["segments"] = tuple(sorted({int(s) for s in segs}))
    else:
        sph = kw["sphere"]
        if len(sph) != 4 or not all(math.isfinite(float(v)) for v in sph) or not float(sph[3]) > 0:
            raise ConfigError(f"stimulus: sphere = {sph!r}; allowed: X,Y,Z,R in um with R > 0")
        kw["sphere"] = tuple(float(v) for v in sph)
    if kw.get("neuron", "glu") not in ("glu", "gaba"):
        raise ConfigError(f"stimulus: neuron = {kw['neuron']!r}; allowed: glu, gaba")
    for key, lo, strict in (("rate_hz", 0.0, True), ("start_s", 0.0, False), ("duration_s", 0.0, True),
                            ("width_ms", 0.0, True), ("burst_isi_ms", 0.0, True)):
        if key in kw and not (math.isfinite(kw[key]) and (kw[key] > lo if strict else kw[key] >= lo)):
            raise ConfigError(f"stimulus: {key} = {kw[key]!r}; allowed: a number {'>' if strict else '>='} {lo:g}")
    if "amplitude" in kw and not (math.isfinite(kw["amplitude"]) and abs(kw["amplitude"]) <= 1000):
        raise ConfigError(f"stimulus: amplitude = {kw['amplitude']!r}; allowed: |value| <= 1000 uA/cm^2")
    if "burst_n" in kw:
        if not (kw["burst_n"] == int(kw["burst_n"]) and 1 <= kw["burst_n"] <= 1000):
            raise ConfigError(f"stimulus: burst_n = {kw['burst_n']!r}; allowed: an integer in 1 .. 1000")
        kw["burst_n"] = int(kw["burst_n"])
    stim = Stimulus(**kw)
    if stim.burst_n > 1 and (stim.burst_n - 1) * stim.burst_isi_ms + stim.width_ms >= 1e3 / stim.rate_hz:
        raise ConfigError(f"stimulus: a burst of {stim.burst_n} pulses {stim.burst_isi_ms:g} ms apart does not fit "
                          f"in the period 1/rate_hz = {1e3 / stim.rate_hz:g} ms")
    return stim


def _number(text: str, key: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise ConfigError(f"--stimulus: {key}={text!r} is not a number") from None


@contextmanager
def _timed(info: dict, phase: str):
    """Add the wall time of the block to ``info["timing_s"][phase]`` (where a coupled run spends its time)."""
    t0 = time.perf_counter()
    try:
        yield
    finally:
        times = info.setdefault("timing_s", {})
        times[phase] = times.get(phase, 0.0) + time.perf_counter() - t0


# ---------------------------------------------------------------------------- state
@dataclass
class CoupledState:
    """The parts in flight: units (``None`` when frozen), the capillary network, the inflow per member
    of the batch, the radii (um) and the representative unit's records."""

    units: object
    micro: micro_driver.CapillaryState
    q0: torch.Tensor  # [B] cm^3/s, beat mean
    q_sub: torch.Tensor  # [B, K] cm^3/s, sub-step inflows (pulsatile) or q0[:, None]
    radius_um: torch.Tensor  # [B, n_seg]
    cases: int
    dt_s: float
    t_s: float = 0.0
    rep: dict = field(default_factory=dict)  # representative unit: name -> list of [cases*M] tensors
    rep_t: list = field(default_factory=list)
    trace: dict = field(default_factory=dict)
    trace_t: list = field(default_factory=list)
    q0_sum: torch.Tensor | None = None  # interval sum of the sub-step inflows (for the q0 record)
    radius_sum: torch.Tensor | None = None  # sum of the units' radii at the 50-ms window ends of the record interval
    radius_windows: int = 0
    vtk: object = None
    vtk_next_s: float = 0.0
    info: dict = field(default_factory=dict)  # calibration and arterial facts for the dataset attributes
    tape: "SynapseTape | None" = None  # the calibration's synapse over [0, W], replayed by a run without stimulus


class CoupledModel(DriverBase):
    """The coupled model (model name ``coupled``). Options (:data:`OPTIONS`): ``network`` (a spec of
    :func:`ngvu_torch.data.resolve_network`, used when the request has none), ``coupling`` (two-way |
    one-way), ``coupling_dt_s`` (default the heart period), ``coupling_inputs`` (linearized | held; default
    linearized in two-way), ``pulsatile``, ``substeps`` (K),
    ``units`` (full | vascular | frozen), ``inflow`` (arterial | fixed: ``micro.q0``), ``calibrate``,
    ``calibration_s``, ``calibration_feedback`` (replays with the flow fed back, integer >= 0), ``stimulus``,
    ``control``, ``trace_s`` (fine traces of the representative unit over the first seconds, 0: none),
    ``representative`` (keep the representative unit's variables), ``vtk_dir``/``vtk_every_s``/``vtk_overwrite``
    (ParaView output of member 0), the capillary options (``grid``, ``oxygen_dt_s``, ...) and the synapse options
    (``noise``, ``events``, ...)."""

    name = "coupled"
    axis = "segment"
    submodels = UNIT_SUBMODELS + ("micro", "arterial")
    presets = ("paper", "seed")
    variables = VARIABLES
    dims = DIMS
    inputs = {}
    grain_name = "the coupling interval"
    record_unit = "beat"
    record_dt_ms = 1000.0  # replaced by the coupling interval in request()
    replay = True  # a run without stimulus replays the calibration's synapse over W (False: steps it again, bitwise)

    def __init__(self):
        self.unit = UnitModel()
        self.micro = micro_driver.CapillaryDriver()
        self._opts = None

    # ------------------------------------------------------------------ options and layout
    def parse_options(self, options: dict) -> dict:
        own = {k: v for k, v in options.items() if k in OPTIONS}
        micro = {k: v for k, v in options.items() if k in MICRO_OPTIONS}
        rest = {k: v for k, v in options.items() if k not in OPTIONS and k not in MICRO_OPTIONS}
        o = OPTIONS | own
        for key, allowed in (("coupling", COUPLINGS), ("units", UNIT_KINDS), ("inflow", INFLOWS)):
            if o[key] not in allowed:
                raise ConfigError(f"options: {key} = {o[key]!r}; allowed: {', '.join(allowed)}")
        for key in ("pulsatile", "calibrate", "control", "representative", "vtk_overwrite"):
            if not isinstance(o[key], bool):
                raise ConfigError(f"options: {key} = {o[key]!r}; allowed: true, false")
        for key, lo, strict in (("calibration_s", 0.0, False), ("trace_s", 0.0, False), ("vtk_every_s", 0.0, True)):
            v = o[key]
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                    and (v > lo if strict else v >= lo)):
                raise ConfigError(f"options: {key} = {v!r}; allowed: a finite number {'>' if strict else '>='} {lo:g} s")
        dt = o["coupling_dt_s"]
        if dt is not None and not (isinstance(dt, (int, float)) and not isinstance(dt, bool) and math.isfinite(dt)
                                   and dt > 0):
            raise ConfigError(f"options: coupling_dt_s = {dt!r}; allowed: a finite number > 0 s (a multiple of "
                              f"{SLOW_DT_MS:g} ms and of the oxygen step)")
        ci = o["coupling_inputs"]
        if ci is None:
            ci = "linearized" if o["coupling"] == "two-way" else "held"
        elif ci not in COUPLING_INPUTS:
            raise ConfigError(f"options: coupling_inputs = {ci!r}; allowed: {', '.join(COUPLING_INPUTS)}")
        elif ci == "linearized" and o["coupling"] != "two-way":
            raise ConfigError("options: coupling_inputs = 'linearized' needs coupling = 'two-way' (one-way units keep "
                              "their default inputs)")
        k = o["substeps"]
        if not (isinstance(k, (int, np.integer)) and not isinstance(k, bool) and k >= 1):
            raise ConfigError(f"options: substeps = {k!r}; allowed: an integer >= 1")
        fb = o["calibration_feedback"]
        if not (isinstance(fb, (int, np.integer)) and not isinstance(fb, bool) and fb >= 0):
            raise ConfigError(f"options: calibration_feedback = {fb!r}; allowed: an integer >= 0 (replays with the "
                              "flow fed back)")
        if not isinstance(o["network"], str):
            raise ConfigError(f"options: network = {o['network']!r}; allowed: brain99, synthetic:SEED or a path")
        stim = parse_stimulus(o["stimulus"])
        if o["control"] and stim is None:
            raise ConfigError("options: control = true needs a stimulus (the control is the run without it)")
        if stim is not None and o["units"] != "full":
            raise ConfigError(f"options: stimulus with units = {o['units']!r}: the stimulus drives the units' synapses; "
                              "allowed: units = 'full'")
        if o["vtk_dir"] is not None and not isinstance(o["vtk_dir"], str):
            raise ConfigError(f"options: vtk_dir = {o['vtk_dir']!r}; allowed: a directory path")
        out = {**o, "coupling_inputs": ci, "substeps": int(k), "calibration_feedback": int(fb), "stimulus": stim}
        out |= self.micro.parse_options(micro) | {"oxygen_preset": micro.get("oxygen_preset")}  # None: the run's preset
        if o["units"] == "full":
            out |= self.unit.parse_options(rest)
        elif rest:
            raise ConfigError(f"options: {', '.join(sorted(rest))} are options of the NGVU unit; with units = "
                              f"{o['units']!r} allowed: {', '.join(sorted(OPTIONS) + list(MICRO_OPTIONS))}")
        return out

    def request(self, params, *, options=None, **kwargs):
        """:meth:`DriverBase.request` with the options parsed first (the network spec and the cases)."""
        self._opts = self.parse_options(dict(options or {}))
        request = super().request(params, options=options, **kwargs)
        if request.record_dt_ms is None or kwargs.get("record_dt_ms") is None:
            request.record_dt_ms = self.grain_ms(params, request)
        self.check(params, request)
        return request

    def layout(self, n_units, network, inputs):
        """One unit per segment of ``network`` (a :class:`~ngvu_torch.micro.network.Network`, a path or
        a spec ``brain99`` | ``synthetic:SEED``; default the ``network`` option)."""
        from .data import resolve_network
        from .micro.network import Network

        if inputs:
            raise ConfigError(f"inputs: model coupled takes no inputs (got {', '.join(inputs)}); the network sets "
                              "the radii")
        spec = network if network is not None else (self._opts or OPTIONS)["network"]
        net = spec if isinstance(spec, Network) else resolve_network(spec)
        if n_units is not None and n_units != net.n_segments:
            raise ConfigError(f"n_units = {n_units!r} but the network {net.source} has {net.n_segments} segments; "
                              "allowed: None or that number")
        return net.n_segments, {}, net

    def _network(self, request):
        return request.network if request.network is not None else self.layout(None, None, {})[2]

    def grain_ms(self, params, request) -> float:
        """The coupling interval (ms): ``coupling_dt_s``, default the heart period ``arterial.period``."""
        o = self.parse_options(request.options) if request is not None else OPTIONS
        dt = o["coupling_dt_s"] if o["coupling_dt_s"] is not None else params.value("arterial.period")
        return float(dt) * 1e3

    def check(self, params, request) -> None:
        o = self.parse_options(request.options)
        if params.preset == "seed" and o["coupling"] == "two-way" and o["units"] != "frozen":
            raise ConfigError("preset seed with coupling = 'two-way': the authors' initial state is no rest at the "
                              "network's inputs (the transmural pressure is negative in most segments, down to -2.2 kPa "
                              "on brain99), and with those inputs fed back their units turn non-finite within 0.1 s; "
                              "allowed: coupling = 'one-way' (their pipeline, --coupling one-way) or preset paper "
                              "(calibrated at the network's inputs)")
        grain = self.grain_ms(params, request)
        dt_ox = o["oxygen_dt_s"] * 1e3
        if o["pulsatile"]:
            period = params.value("arterial.period") * 1e3
            if abs(grain - period) > 1e-9 * period:
                raise ConfigError(f"options: pulsatile needs coupling_dt_s = the heart period {period * 1e-3:g} s "
                                  f"(got {grain * 1e-3:g} s)")
            from .arterial.pica import SAMPLES
            if SAMPLES % o["substeps"]:
                raise ConfigError(f"options: substeps = {o['substeps']} must divide the {SAMPLES} samples of the beat")
        for what, g in ((f"the vascular exchange step {SLOW_DT_MS:g} ms", SLOW_DT_MS), (f"the oxygen step {dt_ox:g} ms", dt_ox)):
            step = grain / (o["substeps"] if o["pulsatile"] else 1)
            if abs(step / g - round(step / g)) > 1e-9 or round(step / g) < 1:
                raise ConfigError(f"options: coupling interval {grain:g} ms" + (f" / substeps {o['substeps']}"
                                  if o["pulsatile"] else "") + f" must be a multiple of {what}")
        resp = [n for n in request.record if n in RESPONSES]
        if resp and not o["control"]:
            raise ConfigError(f"record: {', '.join(resp)} compare the stimulus run with its paired control; they need "
                              "control = true (--control) and a stimulus")
        bad = [n for n in request.record if n in UNIT_ONLY and n not in _unit_kind_variables(o["units"])]
        if bad:
            raise ConfigError(f"record: {', '.join(bad)} need units = full (the synapse); with units = "
                              f"{o['units']!r} allowed: {', '.join(sorted(set(NETWORK_VARIABLES) | set(_unit_kind_variables(o['units']))))}")
        micro_names = [n for n in list(request.per_member) + list(request.per_unit) if n.startswith("micro.")]
        if micro_names:
            raise ConfigError(f"per_member/per_unit: {', '.join(micro_names)}: the capillary parameters are shared "
                              "by the batch; allowed: unit and arterial parameters")
        art_unit = [n for n in request.per_unit if n.startswith("arterial.")]
        if art_unit:
            raise ConfigError(f"per_unit: {', '.join(art_unit)}: arterial parameters are per member")
        if request.dt_ms is not None and o["units"] != "full":
            raise ConfigError(f"dt_ms = {request.dt_ms!r}: only the synapse (units = full) takes a step")

    def variable_dims(self, name: str, options: dict | None = None) -> tuple[str, ...]:
        """With ``control`` (of the parsed ``options``, default the run's) every variable but the responses
        against the control (:data:`RESPONSES`) has a ``case`` dimension first."""
        o = options if options is not None else self._opts
        dims = self.dims.get(name, (self.axis,))
        return (("case",) + dims) if o is not None and o.get("control") and name not in RESPONSES else dims

    def default_record(self, params) -> tuple[str, ...]:
        return DEFAULT_RECORD

    def auto_compile(self, params, request) -> bool:
        """Compile where it pays for full units (:meth:`run_costs`, the calibration included); never for
        vascular or frozen units."""
        costs = self.run_costs(params, request)
        return costs is not None and pays(*costs)

    def run_costs(self, params, request):
        """Expected seconds ``(eager, compiled, compile)`` with full units: the units of every case
        (:meth:`UnitModel.run_costs`), the representative unit's trace pieces (:data:`TRACE_PIECE_EAGER`,
        :data:`TRACE_PIECE_COMPILED`) and the calibration: the vascular replays of W (one, and in two-way coupling
        ``calibration_feedback`` more with the flow fed back, whose flow solves are not counted) plus, with a
        stimulus, the synapse over W once more (without, the run replays the calibration's synapse); None for vascular or
        frozen units (the flow and oxygen solves have no cost model, so such runs stay in one process by
        default)."""
        o = self.parse_options(request.options)
        if o["units"] != "full":
            return None
        cases = 2 if o["control"] else 1
        unit_req = self._unit_request(params, request, o, cases)
        eager, compiled, compile_s = self.unit.run_costs(params, unit_req)

        def trace(req, duration_s):  # the representative columns' trace pieces over the first duration_s
            pieces = min(o["trace_s"], duration_s) * 1e3 / TRACE_DT_MS if o["representative"] else 0.0
            return pieces * TRACE_PIECE_EAGER(req.members), pieces * TRACE_PIECE_COMPILED(req.members)

        t_eager, t_compiled = trace(unit_req, request.duration_s)
        eager, compiled = eager + t_eager, compiled + t_compiled
        w = self._calibration_window(params, request, o)
        if not w:
            return eager, compiled, compile_s
        calib = replace(self._unit_request(params, request, o, 1, stimulus=False), duration_s=w)
        c_eager, c_compiled = self.unit.vascular_costs(calib)
        replays = 1 + (o["calibration_feedback"] if o["coupling"] == "two-way" else 0)
        c_eager, c_compiled = replays * c_eager, replays * c_compiled
        if not self._replays(o):  # the calibration's synapse and trace, stepped again by the run
            s_eager, s_compiled, _ = self.unit.synapse.run_costs(params, self.unit._synapse_request(calib))
            t_eager, t_compiled = trace(calib, w)
            c_eager, c_compiled = c_eager + s_eager + t_eager, c_compiled + s_compiled + t_compiled
        return eager + c_eager, compiled + c_compiled, compile_s

    def _replays(self, o) -> bool:
        """Whether the run replays the calibration's synapse over W: always without a stimulus (the calibration
        steps the same streams without it)."""
        return self.replay and o["stimulus"] is None

    @staticmethod
    def part_options(options: dict, first: bool) -> dict:
        """A part of a run split by member (:mod:`ngvu_torch.workers`): only the first writes the VTK series."""
        return options if first else {**options, "vtk_dir": None}

    @staticmethod
    def join_run_attrs(parts: list[dict]) -> dict:
        """The run attributes of a run split by member: the calibration ranges over every part, the arterial
        facts of every part in member order, the slowest part's time per phase, and the number of parts."""
        import json

        infos = [json.loads(p["coupled"]) for p in parts]
        info = dict(infos[0])
        for key in ("calibration_factor_range", "calibration_mean_ca_astro_uM"):
            if key in info:
                info[key] = [min(i[key][0] for i in infos), max(i[key][1] for i in infos)]
        for key in ("arterial_beats", "arterial_status"):
            if key in info:
                info[key] = [v for i in infos for v in i[key]]
        info["timing_s"] = {k: max(i["timing_s"].get(k, 0.0) for i in infos) for k in info.get("timing_s", {})}
        info["workers"] = len(parts)
        return {**parts[0], "coupled": json.dumps(info, sort_keys=True, default=str)}

    def resolved_options(self, params, request) -> dict:
        o = self.parse_options(request.options)
        out = {k: v for k, v in o.items() if k != "stimulus"}
        out["stimulus"] = o["stimulus"].as_dict() if o["stimulus"] is not None else None
        out["coupling_dt_s"] = self.grain_ms(params, request) * 1e-3
        out["oxygen_preset"] = self._micro_options(params, o)["oxygen_preset"]
        if o["units"] == "full":
            out |= self.unit.resolved_options(params, self._unit_request(params, request, o, 1))
        return out

    def dt_ms(self, params, request):
        o = self.parse_options(request.options)
        return self.unit.dt_ms(params, self._unit_request(params, request, o, 1)) if o["units"] == "full" else None

    # ------------------------------------------------------------------ requests of the parts
    def _unit_request(self, params, request, o, cases: int, stimulus: bool = True):
        """The request of the units: ``cases`` copies of the members (stimulus first, then control), one
        unit per segment at the network radius, the stimulus as per-unit parameters of the activated units."""
        net = self._network(request)
        m, n = request.members, net.n_segments
        per_member = {k: v for k, v in request.per_member.items() if not k.startswith("arterial.")}
        per_unit = dict(request.per_unit)
        stim = o["stimulus"] if stimulus else None
        if stim is not None:
            mask = torch.as_tensor(stim.activated(net))
            clash = sorted(set(stim.parameters()) & set(per_unit))
            if clash:
                raise ConfigError(f"per_unit: {', '.join(clash)} are set by the stimulus; allowed: one of the two")
            for name, value in stim.parameters().items():
                params[name].check(value, f"stimulus ({name})")
                base = torch.full((m, n), params.value(name), dtype=torch.float64)
                per_unit[name] = torch.where(mask, torch.tensor(value, dtype=torch.float64), base)
        if cases == 2:  # the control: the same members without the stimulus
            per_member = {k: v.repeat(2) for k, v in per_member.items()}
            per_unit = {k: torch.cat([v, request.per_unit.get(k, torch.full_like(v, params.value(k)))])
                        for k, v in per_unit.items()}
        inputs = {"radius_um": torch.as_tensor(net.radii_um, dtype=torch.float64).expand(m * cases, n)}
        options = {k: v for k, v in request.options.items() if k not in OPTIONS and k not in MICRO_OPTIONS}
        return replace(request, member_ids=request.member_ids.repeat(cases), n_units=n, per_member=per_member,
                       per_unit=per_unit, inputs=inputs, options=options, network=None, record=())

    @staticmethod
    def _micro_options(params, o) -> dict:
        """The capillary options; the oxygen preset defaults to the run's preset (``paper``: physiological
        transport with haemoglobin, ``seed``: the released code's), ``seed`` when only ``hill`` is given."""
        mo = {k: o[k] for k in MICRO_OPTIONS}
        if mo["oxygen_preset"] is None:
            mo["oxygen_preset"] = "seed" if (mo["hill"] or params.preset == "seed") else "paper"
        return mo

    def _vascular_params(self, params, o):
        """Two-way: the network supplies the wall shear stress, so its radius-dependent stand-in is off."""
        if o["coupling"] == "two-way":
            return params.with_values({"nitric_oxide.wss_radius_factor": 0.0}, "coupled two-way")
        return params

    # ------------------------------------------------------------------ init
    def init(self, params, request) -> CoupledState:
        o = self.parse_options(request.options)
        self._opts = o
        self.check(params, request)
        net = self._network(request)
        if request.n_units != net.n_segments:
            raise ConfigError(f"n_units = {request.n_units!r} but the network {net.source} has {net.n_segments} "
                              "segments (one unit per segment)")
        cases = 2 if o["control"] else 1
        m = request.members
        dt_s = self.grain_ms(params, request) * 1e-3
        info = {}
        sets = self._arterial_sets(params, request) if o["inflow"] == "arterial" else None
        window = self._calibration_window(params, request, o)
        # the synapse's calibration needs no flow: the arterial beats that are not cached compute meanwhile
        background = pica.prefetch(sets) if sets is not None and window else None
        try:
            tape = None
            if window:
                with _timed(info, "calibration_synapse"):
                    tape = self._synapse_tape(params, request, o, net, window)
            with _timed(info, "arterial"):
                if background is not None:
                    background.join()
                q0, q_sub = self._inflow(params, request, o, info, sets)
        finally:
            if background is not None and background.is_alive():
                background.terminate()
        q0, q_sub = q0.repeat(cases), q_sub.repeat(cases, 1)
        micro_req = replace(request, member_ids=request.member_ids.repeat(cases), n_units=net.n_segments,
                            per_member={}, per_unit={}, network=net, record=(),
                            inputs={"q0": q0}, options=self._micro_options(params, o), dt_ms=None)
        with _timed(info, "flow_oxygen_init"):
            micro = self.micro.init(params, micro_req)
        radius = torch.as_tensor(net.radii_um, dtype=request.dtype, device=request.device).expand(m * cases, -1).clone()
        units = None
        if o["units"] != "frozen":
            with _timed(info, "units_init_calibration"):
                units, tape = self._init_units(params, request, o, cases, micro, info, tape)
        state = CoupledState(units, micro, q0.to(request.device), q_sub.to(request.device), radius, cases, dt_s,
                             info=info, tape=tape)
        self._info = info
        if tape is not None:
            state.trace, state.trace_t = {k: list(v) for k, v in tape.trace.items()}, list(tape.trace_t)
        if units is not None:
            state.radius_um = self._unit_radius(state)
            self._set_flow(state, state.q0)
        info["representative_segment"] = self._rep_index(micro.flow.net, micro.flow.bc)
        if o["vtk_dir"] is not None:
            from .vtk import VtkSeries

            state.vtk = VtkSeries(o["vtk_dir"], overwrite=o["vtk_overwrite"])
            self._write_vtk(state)
        return state

    @staticmethod
    def _arterial_sets(params, request) -> list[dict]:
        """The arterial parameters of every member, ``{name: value}`` without the ``arterial.`` prefix."""
        base = params.values("arterial")
        sets = []
        for i in range(request.members):
            v = dict(base)
            for name, col in request.per_member.items():
                if name.startswith("arterial."):
                    v[name.split(".", 1)[1]] = float(col[i])
            sets.append(v)
        return sets

    def _inflow(self, params, request, o, info, sets):
        """Q0 ``[M]`` and the sub-step inflows ``[M, K]`` (cm^3/s); ``sets``: :meth:`_arterial_sets` (arterial
        inflow)."""
        m, k = request.members, (o["substeps"] if o["pulsatile"] else 1)
        if o["inflow"] == "fixed":
            q0 = torch.full((m,), params.value("micro.q0"), dtype=torch.float64)
            info["inflow"] = f"fixed micro.q0 = {params.value('micro.q0'):g} cm^3/s"
            return q0, q0[:, None].expand(m, k).clone()
        beats = pica.pica_beats(sets, progress=request.progress)
        self._beats = beats
        q0 = torch.tensor([b.q0 for b in beats], dtype=torch.float64)
        q_sub = torch.stack([pica.sub_step_inflows(b, k) if o["pulsatile"] else torch.tensor([b.q0], dtype=torch.float64)
                             for b in beats])
        info["inflow"] = "arterial network, periodic beat at the outlet of vessel 37"
        info["arterial_beats"] = [b.beats for b in beats]
        info["arterial_status"] = [b.status for b in beats]
        return q0, q_sub

    def _calibration_window(self, params, request, o) -> float:
        """The calibration window W (s; module docstring), 0 where the run does not calibrate: full units of the
        ``paper`` preset with ``calibrate``, W = min(duration, ``calibration_s``) of at least one exchange window."""
        if o["units"] != "full" or params.preset != "paper" or not o["calibrate"]:
            return 0.0
        w = min(o["calibration_s"], request.duration_s)
        return w if w >= SLOW_DT_S else 0.0

    def _synapse_tape(self, params, request, o, net, window: float) -> SynapseTape:
        """The synapse of every unit alone over the calibration window, without stimulus (the control's
        streams), as the run steps it (:func:`synapse_drive`): with the representative unit's trace pieces and,
        where the run replays the tape, its synapse records and the recorded synapse variables."""
        replay = self._replays(o)
        rep = self._rep_index(net) if o["representative"] else None
        record = [n for n in request.record if n in syn_mod.VARIABLES] if replay else []
        return synapse_drive(self.unit, self._vascular_params(params, o),
                             self._unit_request(params, request, o, 1, stimulus=False), window, rep=rep,
                             trace_s=o["trace_s"], keep_rep=replay, record=record, progress=request.progress)

    def _init_units(self, params, request, o, cases, micro, info, tape):
        """The units at their rest at the baseline inputs; with the calibration's ``tape`` (:meth:`_synapse_tape`)
        scaled by :func:`calibrate`, and with the tape's synapse state where the run replays it."""
        vparams = self._vascular_params(params, o)
        sol = micro.sol
        baseline = {}
        if o["coupling"] == "two-way":
            baseline = {"p_transmural": sol.transmural.double().cpu(), "wss": sol.wall_shear_stress.double().cpu()}
        req = self._unit_request(params, request, o, cases)
        req.inputs = req.inputs | baseline
        if o["units"] == "vascular":
            from .cell.unit import _vascular_state

            info["calibration"] = "vascular rest at the baseline inputs" if params.preset == "paper" else "none"
            return _vascular_state(vparams, req, params.preset, request.compile), None
        if tape is None:
            info["calibration"] = ("rest at the baseline inputs and smc_ec.ca_astro_rest" if params.preset == "paper"
                                   else "none (the authors' initial state)")
            return self.unit.init(vparams, req), None
        # vascular replays of the astrocyte's own Ca trajectory from the rest at the baseline inputs (in two-way
        # coupling then with the flow fed back); a run without stimulus replays the tape's synapse path (with the
        # representative unit's records) instead of stepping it again
        state = self.unit.init(vparams, req)
        feedback = None
        if o["coupling"] == "two-way" and o["calibration_feedback"]:
            feedback = FlowFeedback(self.micro, micro, round(self.grain_ms(params, request) / SLOW_DT_MS),
                                    o["calibration_feedback"], o["coupling_inputs"] == "linearized")
        calibrate(state.vascular, tape, req.inputs["radius_um"].reshape(-1), cases, info, feedback)
        if not self._replays(o):
            return state, None
        state.synapse = tape.state
        return state, tape

    # ------------------------------------------------------------------ advance
    def advance(self, state: CoupledState, duration_s: float, inputs=None) -> CoupledState:
        if inputs:
            raise ConfigError(f"inputs: model coupled takes no inputs (got {', '.join(inputs)})")
        o = self._opts
        k = round(duration_s / state.dt_s)
        if k < 1 or abs(k * state.dt_s - duration_s) > 1e-9 * max(1.0, duration_s):
            raise ConfigError(f"duration_s = {duration_s!r}: allowed: a multiple of the coupling interval {state.dt_s:g} s")
        state.q0_sum = torch.zeros_like(state.q0)
        state.radius_sum, state.radius_windows = torch.zeros_like(state.radius_um), 0
        for _ in range(k):
            self._interval(state, o)
        state.q0_sum /= k
        return state

    def _interval(self, state: CoupledState, o) -> None:
        n_sub = state.q_sub.shape[1]
        sub_s = state.dt_s / n_sub
        for j in range(n_sub):
            if n_sub > 1:
                self._set_flow(state, state.q_sub[:, j])
            state.q0_sum += state.q_sub[:, j] / n_sub
            net_inputs = None
            if o["coupling"] == "two-way":
                net_inputs = NetworkInputs.of(state.micro, o["coupling_inputs"] == "linearized")
            with _timed(state.info, "oxygen"):
                self.micro.advance(state.micro, sub_s)
            if state.units is not None:
                with _timed(state.info, "units"):
                    self._advance_units(state, sub_s, net_inputs, o)
                    state.radius_um = self._unit_radius(state)
            state.t_s += sub_s
        self._set_flow(state, state.q0)
        if state.vtk is not None and state.t_s >= state.vtk_next_s - 1e-9:
            self._write_vtk(state)

    def _advance_units(self, state, duration_s, net_inputs, o) -> None:
        """The units over ``duration_s`` with the network inputs ``net_inputs`` of the interval's flow solve
        (:class:`NetworkInputs`; None: their defaults, one-way), updated to the units' radii every window where
        linearized."""
        units = state.units
        m_all, n = state.radius_um.shape
        windows = round(duration_s / SLOW_DT_S)
        v = units if o["units"] == "vascular" else units.vascular
        i_r = vas_mod.SCHEMA.idx["radius"]

        def hold(w):  # the inputs of window w of the interval
            if net_inputs is not None and (net_inputs.jac is not None or w == 0):
                x = net_inputs.at(v.y[i_r].reshape(m_all, n))
                self.unit._hold(v, x)

        if o["units"] == "vascular":
            for w in range(windows):
                hold(w)
                UnitModel.vascular_window(units, {})
                self._add_window_radius(state, units)
            return
        rep = self._rep_index(state.micro.flow.net, state.micro.flow.bc) if o["representative"] else None
        for w in range(windows):
            hold(w)
            k = round(state.t_s / SLOW_DT_S)
            if state.tape is not None and k < state.tape.windows:
                u = {n: x[k].to(device=v.y.device, dtype=v.y.dtype) for n, x in state.tape.inputs.items()}
            else:
                u = self._synapse_window(state, rep, rep is not None and state.t_s < o["trace_s"] - 1e-9)
            UnitModel.vascular_window(v, u)
            self._add_window_radius(state, v)
            state.t_s += SLOW_DT_S
            if rep is not None:
                self._record_rep(state, rep)
        state.t_s -= duration_s  # the interval loop counts the time

    @staticmethod
    def _add_window_radius(state, v) -> None:
        """Add the units' radii at a window end to the record interval's sum (``radius_mean``)."""
        state.radius_sum += v.y[vas_mod.SCHEMA.idx["radius"]].reshape(state.radius_sum.shape)
        state.radius_windows += 1

    def _synapse_window(self, state, rep, tracing: bool):
        """One exchange window of the synapse (:func:`traced_window` in the trace period)."""
        if not tracing:
            return self.unit.synapse_window(state.units)
        s = traced_window(self.unit.synapse, state.units.synapse, rep, state.t_s, state.trace, state.trace_t)
        state.units.synapse = s
        state.units.vascular.code = st.merge(state.units.vascular.code, s.code[: s.batch])
        return self.unit.window_inputs(s)

    def _synapse_obs(self, state, names, rep=None) -> dict[str, torch.Tensor]:
        """Synapse variables ``names`` at ``state.t_s``, ``[B, n]`` (or ``[B]`` of the unit ``rep``): from the tape
        while it covers the time, else from the synapse in flight."""
        tape, j = state.tape, round(state.t_s / SLOW_DT_S)
        if tape is not None and j <= tape.windows:
            if j == 0:
                raise RuntimeError("coupled: the synapse is observed at the end of a window only")
            return {n: (tape.rep if rep is not None else tape.record)[n][j - 1] for n in names}
        obs = self.unit.synapse.observe(state.units.synapse, names)
        return obs if rep is None else {n: x[:, rep] for n, x in obs.items()}

    def _unit_obs(self, state, names, rep=None) -> dict[str, torch.Tensor]:
        """Unit variables ``names`` (the vascular block's and the synapse's, :meth:`UnitModel.observe`)."""
        out = self.unit._observe_vascular(state.units.vascular, names)
        if rep is not None:
            out = {n: x[:, rep] for n, x in out.items()}
        out |= self._synapse_obs(state, [n for n in names if n in syn_mod.VARIABLES], rep)
        return {n: out[n] for n in names}

    def _record_rep(self, state, rep) -> None:
        for name, x in self._unit_obs(state, list(UNIT_VARIABLES), rep).items():
            state.rep.setdefault(name, []).append(x.clone())
        state.rep_t.append(state.t_s)

    @staticmethod
    def _rep_index(net, bc=None) -> int:
        """The representative unit: the inflow segment of the component with the largest inlet radius (``bc``:
        the network's :class:`~ngvu_torch.micro.boundary.FlowBoundary`, found where not given)."""
        bc = flow_boundary(net) if bc is None else bc
        r = net.radii[bc.inlet_segment]
        return int(bc.inlet_segment[int(np.argmax(r))])

    def _unit_radius(self, state) -> torch.Tensor:
        units = state.units
        v = units if self._opts["units"] == "vascular" else units.vascular
        obs = v.vas.observables(v.y)
        return obs["radius"].reshape(state.radius_um.shape).to(state.radius_um.dtype)

    def _set_flow(self, state, q0) -> None:
        """Flow at the current radii and inflow ``q0`` [B] (cm^3/s); a member whose radii leave the Pries
        law's range keeps its last valid radii (capillary status OUT_OF_RANGE)."""
        with _timed(state.info, "flow"):
            self.micro.set_inputs(state.micro, {"radius_um": state.radius_um, "q0": q0})

    def _write_vtk(self, state) -> None:
        micro, n1 = state.micro, state.micro.flow.n1
        obs = self.micro.observe(micro, ["radius", "flow", "po2_segment"])
        grid = micro.flow.grid
        vel = micro.flow.darcy_velocity(micro.sol.p_tissue[:1])[0] * 1e6  # [3, z, y, x] um/s
        state.vtk.write(state.t_s, net=micro.flow.net,
                        network_data={"radius": obs["radius"][0], "flow": obs["flow"][0], "po2": obs["po2_segment"][0]},
                        grid=grid, tissue_data={"po2": micro.c[0, n1:] * PA_TO_MMHG,
                                                "pressure": micro.sol.p_tissue[0] * PA_TO_MMHG, "velocity": vel})
        state.vtk_next_s = state.t_s + self._opts["vtk_every_s"]

    # ------------------------------------------------------------------ observe
    def observe(self, state: CoupledState, names) -> dict[str, torch.Tensor]:
        micro, grid = state.micro, state.micro.flow.grid
        n1 = micro.flow.n1
        b = state.radius_um.shape[0]
        nz, ny, nx = grid.zyx

        def plane(f):  # [B, n_cells] -> [B, ny, nx] on the central horizontal plane
            f = f.reshape(b, nz, ny, nx)
            return f[:, nz // 2] if nz % 2 else 0.5 * (f[:, nz // 2 - 1] + f[:, nz // 2])

        def speed():
            v = torch.as_tensor(micro.flow.darcy_velocity(micro.sol.p_tissue), dtype=micro.c.dtype)
            return plane((v.norm(dim=1) * 1e6).reshape(b, -1))

        base = {"flow": "flow", "wss": "wall_shear_stress", "p_transmural": "transmural_pressure",
                "po2_vessel": "po2_segment", "po2_tissue_mean": "po2_tissue_mean"}
        wanted = list(dict.fromkeys([n for n in names if n not in RESPONSES] +
                                    [RESPONSES[n][1] for n in names if n in RESPONSES]))
        got = self.micro.observe(micro, [base[n] for n in wanted if n in base])
        get = {
            "radius": lambda: state.radius_um,  # the units' radii (bitwise; the flow holds the last valid ones)
            "radius_mean": lambda: (state.radius_sum / state.radius_windows if state.radius_windows
                                    else state.radius_um),  # frozen units: the held radii
            "p_transmural": lambda: got["transmural_pressure"] / PA_TO_MMHG,
            "pressure_vessel": lambda: micro.sol.p_vessel * PA_TO_MMHG,
            "po2_tissue_slice": lambda: plane(micro.c[:, n1:] * PA_TO_MMHG),
            "pressure_tissue_slice": lambda: plane(micro.sol.p_tissue * PA_TO_MMHG),
            "velocity_tissue_slice": speed,
            "q0": lambda: state.q0_sum if state.q0_sum is not None else state.q0,
            "po2_tissue_wall": lambda: micro.flow.wall_average(micro.c[:, n1:]) * PA_TO_MMHG,
        }
        unit_names = [n for n in names if n in UNIT_ONLY]
        unit_obs = {}
        if unit_names:
            unit_obs = (self.unit._observe_vascular(state.units, unit_names) if self._opts["units"] == "vascular"
                        else self._unit_obs(state, unit_names))
        out = {}
        for n in wanted:
            if n in unit_obs:
                x = unit_obs[n].reshape(b, -1)
            elif n in get:
                x = get[n]()
            else:
                x = got[base[n]]
            out[n] = by_case(x, state.cases)
        return {n: add_responses(out, names, RESPONSES)[n] for n in names}

    def status(self, state: CoupledState) -> torch.Tensor:
        code = self.micro.status(state.micro)
        if state.units is not None:
            v = state.units if self._opts["units"] == "vascular" else state.units.vascular
            code = st.merge(code, st.per_member(v.code, state.radius_um.shape[1]))
        return case_status(code, state.cases)

    def coords(self, request) -> dict:
        net = self._network(request)
        o = self._opts or self.parse_options(request.options)
        from .micro.grid import Grid3D

        grid = Grid3D.around(net.nodes, o["grid"])
        out = {"segment": ("segment", np.arange(net.n_segments), {"long_name": "segment index"}),
               "segment_nodes": (("segment", "end"), net.edges, {"long_name": "node indices (node0, node1)"}),
               "segment_radius": ("segment", net.radii_um, {"units": "um", "long_name": "network (baseline) radius"}),
               "node": ("node", np.arange(net.n_nodes), {"long_name": "node index"}),
               "y": ("y", grid.axis_centres(1) * 1e6, {"units": "um", "long_name": "y of the cell centres"}),
               "x": ("x", grid.axis_centres(0) * 1e6, {"units": "um", "long_name": "x of the cell centres"})}
        if o["control"]:
            out["case"] = ("case", list(CASES), {"long_name": "stimulus run or paired control"})
        if o["stimulus"] is not None:
            out["activated"] = ("segment", o["stimulus"].activated(net), {"long_name": "segment in the stimulus region"})
        return out

    def extras(self, state: CoupledState):
        """The representative unit's records, the fine traces and the arterial beat along the path."""
        variables, coords = {}, {}
        m = state.radius_um.shape[0] // state.cases
        for prefix, times, series, note in (("unit", state.rep_t, state.rep, "representative unit"),
                                            ("trace", state.trace_t, state.trace,
                                             f"representative unit, every {TRACE_DT_MS:g} ms")):
            if not times:
                continue
            dim = f"{prefix}_time"
            coords[dim] = (dim, np.asarray(times), {"units": "s", "long_name": "time"})
            for name, vals in series.items():
                units, long_name = UNIT_VARIABLES[name]
                variables[f"{prefix}_{name}"] = (("member", dim), torch.stack(vals, dim=-1)[:m], units,
                                                 f"{long_name} ({note})")
        beats = getattr(self, "_beats", None)
        if beats:
            b0 = beats[0]
            s = np.arange(b0.q_outlet.size)
            coords |= {"vessel": ("vessel", np.asarray(b0.path), {"long_name": "arterial vessel on the path to vessel 37"}),
                       "vessel_name": ("vessel", list(b0.names)),
                       "sample": ("sample", s, {"long_name": "sample k of the beat"}),
                       "sample_phase": ("sample", s / s.size, {"units": "1", "long_name": "(t - t_beat) / T"})}
            variables["arterial_pressure"] = (("member", "vessel", "sample"), np.stack([b.pressure for b in beats]),
                                              "mmHg", "transmural pressure over the periodic beat (vessel mid-point)")
            variables["arterial_flow"] = (("member", "vessel", "sample"), np.stack([b.flow for b in beats]),
                                          "cm^3/s", "volume flow over the periodic beat (vessel mid-point)")
        return variables, coords

    def run_attrs(self) -> dict:
        """Facts of the run for the dataset attributes: the calibration and the arterial inflow."""
        import json

        info = getattr(self, "_info", {})
        out = {"coupled": json.dumps(info, sort_keys=True, default=str)}
        if "representative_segment" in info:
            out["representative_segment"] = info["representative_segment"]
        return out


def _unit_kind_variables(kind: str) -> tuple[str, ...]:
    if kind == "full":
        return tuple(UNIT_ONLY)
    if kind == "vascular":
        from .cell.vascular import OBSERVABLES

        return tuple(n for n in OBSERVABLES if n in UNIT_ONLY)
    return ()


# ---------------------------------------------------------------------------- calibration
@dataclass
class SynapseTape:
    """The synapse of every unit over the calibration window [0, W], stepped once (:func:`synapse_drive`):
    its outputs to the vascular block per exchange window, ``inputs`` ``ca_astro`` (uM) and ``glu_cleft``
    (mM) ``[windows, batch]`` (float64, on the CPU); the synapse variables at the window ends t_j = j * 50 ms
    (j = 1 ... windows, row j - 1) of the representative unit, ``rep`` ``{name: [windows, members]}``, and of
    every unit, ``record`` ``{name: [windows, members, n_units]}``; the representative unit's fine traces over the
    first ``trace_s`` (``trace``, ``trace_t``); the synapse ``state`` at W and its status ``code`` ``[batch]``.
    A run without stimulus replays it instead of stepping the same streams again (bitwise the same)."""

    inputs: dict
    rep: dict
    record: dict
    trace: dict
    trace_t: list
    state: object
    code: torch.Tensor

    @property
    def windows(self) -> int:
        return self.inputs["ca_astro"].shape[0]


def traced_window(syn, s, rep: int, t_s: float, trace: dict, trace_t: list):
    """One exchange window of the synapse state ``s`` from ``t_s``: the whole batch in one interval, and the
    representative unit's columns (one per member) from the same start once more, on a batch of their own
    (:meth:`SynapseModel.columns`), in pieces of :data:`TRACE_DT_MS`; their fast variables
    (:data:`TRACE_VARIABLES`) after each piece, observed in one batch at the window end, are appended to
    ``trace`` and their times to ``trace_t``. The pieces' state and window sums then replace these columns'
    (:meth:`SynapseModel.put_columns`), so only they stop at every piece end; the other columns step the window
    as without a trace. Returns the new state."""
    cols = torch.arange(s.members, dtype=torch.int64) * s.n_units + rep
    n, pieces = cols.numel(), round(SLOW_DT_MS / TRACE_DT_MS)
    part = syn.columns(s, cols)
    s = syn.advance(s, SLOW_DT_S)
    total, ends = None, []
    for _ in range(pieces):
        part = syn.advance(part, SLOW_DT_S / pieces)
        total = dict(part.sums) if total is None else {k: total[k] + v for k, v in part.sums.items()}
        ends.append(part.y[:, :n])
    part.sums = total
    syn.put_columns(s, part, cols)
    # every piece end as a column (piece-major), padded to whole vector widths as the steps are
    y = torch.stack(ends, 1).reshape(part.y.shape[0], pieces * n)
    p = part.p if part.p.shape[-1] == 1 else part.p[:, :n].repeat(1, pieces)
    width = y.shape[1]
    obs = syn_mod.observe(part.syn, splitting.pad_columns(y, width), splitting.pad_columns(p, width),
                          TRACE_VARIABLES)
    for name in TRACE_VARIABLES:
        trace.setdefault(name, []).extend(obs[name][:width].reshape(pieces, n).unbind(0))
    trace_t.extend(t_s + (i + 1) * TRACE_DT_MS * 1e-3 for i in range(pieces))
    return s


def synapse_drive(unit: UnitModel, params, request, window_s: float, *, rep: int | None = None,
                  trace_s: float = 0.0, keep_rep: bool = True, record=(), progress: bool = False) -> SynapseTape:
    """The synapse of every unit of ``request`` alone over ``window_s`` as a :class:`SynapseTape`: with ``rep``
    (the representative unit's index) also its fine traces over the first ``trace_s`` (stepped in the trace
    pieces as a run steps them) and, with ``keep_rep``, its synapse variables of :data:`UNIT_VARIABLES` at every
    window end; ``record`` (synapse variables) of every unit."""
    from tqdm.auto import tqdm

    syn = unit.synapse
    n_win = round(window_s / SLOW_DT_S)
    s = syn.init(params, unit._synapse_request(request))
    inputs = {k: torch.empty(n_win, s.batch, dtype=torch.float64) for k in ("ca_astro", "glu_cleft")}
    rep_names = [n for n in UNIT_VARIABLES if n in syn_mod.VARIABLES] if rep is not None and keep_rep else []
    kept = {"rep": {n: [] for n in rep_names}, "record": {n: [] for n in record}}
    names = list(dict.fromkeys(rep_names + list(record)))
    trace, trace_t = {}, []

    def keep(s):
        if not names:
            return
        obs = syn.observe(s, names)
        for n in rep_names:
            kept["rep"][n].append(obs[n][:, rep].clone())
        for n in record:
            kept["record"][n].append(obs[n].clone())

    with tqdm(total=n_win, desc="calibration (synapse)", unit="window", disable=not progress, leave=False) as bar:
        for k in range(n_win):
            t = k * SLOW_DT_S
            if rep is not None and t < trace_s - 1e-9:
                s = traced_window(syn, s, rep, t, trace, trace_t)
            else:
                s = syn.advance(s, SLOW_DT_S)
            for name, v in unit.window_inputs(s).items():
                inputs[name][k] = v.double().cpu()
            keep(s)
            bar.update(1)
    stacked = {key: {n: torch.stack(v) for n, v in d.items()} for key, d in kept.items()}
    return SynapseTape(inputs, stacked["rep"], stacked["record"], trace, trace_t, s, s.code[: s.batch].cpu())


@dataclass
class NetworkInputs:
    """The units' network inputs between two flow solves: the transmural pressure and wall shear stress
    ``x`` (name -> [B, n_seg], Pa) of the solve at the radii ``r_m`` [B, n_seg] (m) and, where linearized, their
    Jacobian by the radii ``jac`` [B, 2, n_seg, n_seg] (Pa/m, :meth:`CoupledFlow.input_sensitivity
    <ngvu_torch.micro.flow.CoupledFlow.input_sensitivity>`), so that a unit's radius R, changing within the
    interval, acts on its own and its neighbours' inputs at once: x(R) = x_k + J (R - R_k), the shear stress
    kept >= 0. Held inputs (``jac`` None) lag the radii by their change over the interval, an error first order
    in T with the constant of the whole feedback; linearized, only the tissue pressure's share (a few per cent of
    the transmural sensitivity) and the second-order remainder lag. Measured in docs/coupled.md."""

    x: dict
    r_m: torch.Tensor
    jac: torch.Tensor | None

    @classmethod
    def of(cls, micro: micro_driver.CapillaryState, linearized: bool) -> "NetworkInputs":
        """The inputs of the capillary state's present flow solution."""
        sol = micro.sol
        x = {"p_transmural": sol.transmural, "wss": sol.wall_shear_stress}
        jac = micro.flow.input_sensitivity(micro.radii, sol, micro.q0) if linearized else None
        return cls(x, micro.radii, jac)

    def at(self, radius_um: torch.Tensor) -> dict:
        """The inputs ``[B, n_seg]`` at the units' radii ``radius_um`` [B, n_seg] (um)."""
        if self.jac is None:
            return self.x
        dr = radius_um.to(self.r_m.dtype) * UM_TO_M - self.r_m
        d = torch.einsum("bkej,bj->bke", self.jac, dr)
        return {"p_transmural": self.x["p_transmural"] + d[:, 0], "wss": (self.x["wss"] + d[:, 1]).clamp_min(0.0)}


@dataclass
class FlowFeedback:
    """The flow fed back in the calibration's replays: every ``windows`` 50-ms windows (the coupling interval) the
    units' inputs come from the flow at the replay's own radii, solved by the capillary ``driver`` on a copy of the
    run's capillary state ``micro`` (:meth:`start`), as the run solves it: its inflow (with ``pulsatile`` the
    beat's mean rather than its sub-step inflows), and a member whose radii leave the Pries law's range keeps its
    last valid ones; ``linearized`` as the run's ``coupling_inputs`` (:class:`NetworkInputs`). ``replays``: how
    many such replays follow the one at the baseline inputs."""

    driver: micro_driver.CapillaryDriver
    micro: micro_driver.CapillaryState
    windows: int
    replays: int
    linearized: bool

    def start(self) -> micro_driver.CapillaryState:
        """A copy of the run's capillary state at the network radii for one replay (the run's is not touched)."""
        return replace(self.micro)

    def inputs(self, state: micro_driver.CapillaryState, radius_um: torch.Tensor) -> NetworkInputs:
        """The network inputs at the radii ``radius_um`` ``[B * n]`` (um) of the replay's ``state``."""
        self.driver.set_inputs(state, {"radius_um": radius_um.reshape(state.radii.shape)})
        return NetworkInputs.of(state, self.linearized)


def calibrate(v, tape: SynapseTape, target_um: torch.Tensor, cases: int, info: dict,
              feedback: FlowFeedback | None = None) -> None:
    """Scale the calibrated rest of the vascular state ``v`` (``cases`` copies of the batch of ``tape``) so that
    the time-mean radius of a replay with the synapse outputs of ``tape`` equals ``target_um`` (module
    docstring): R0_pas and the initial radius times R_seg / mean(R), exact for the degree-one homogeneous wall
    at the inputs held in ``v`` (the baseline). With ``feedback`` the scaling is repeated ``feedback.replays``
    times on replays whose inputs come from the flow at their own radii (:class:`FlowFeedback`), since the run
    feeds its flow back; each of these updates is limited to a factor in [1 / FEEDBACK_STEP, FEEDBACK_STEP]."""
    dev, dtype = v.y.device, v.y.dtype
    drive = tape.inputs
    n_win = drive["ca_astro"].shape[0]
    tile = lambda x: x.repeat(cases).to(device=dev, dtype=dtype)  # noqa: E731  (the control shares the calibration)
    i_r, i_r0 = vas_mod.SCHEMA.idx["radius"], vas_mod.SCHEMA.idx["r0_pas"]
    target = target_um.to(dev).double()
    total = torch.ones_like(target)
    deviation = []  # largest |mean(R) / R_seg - 1| of each replay
    code = st.merge(v.code.clone(), tape.code.repeat(cases).to(dev))
    for j in range(1 + (feedback.replays if feedback is not None else 0)):
        y, net = v.y.clone(), v.net_inputs
        substeps = vas_mod.FirstSubsteps()  # as the run's, from its first window
        micro = feedback.start() if j else None
        r_sum = torch.zeros(y.shape[1], dtype=torch.float64, device=dev)
        for k in range(n_win):
            if j and (k % feedback.windows == 0):
                fed = feedback.inputs(micro, y[i_r])
            if j and (k % feedback.windows == 0 or fed.jac is not None):
                shape = micro.radii.shape
                net = {n: x.reshape(-1).to(device=dev, dtype=dtype) for n, x in fed.at(y[i_r].reshape(shape)).items()}
            u = {"ca_astro": tile(drive["ca_astro"][k]), "glu_cleft": tile(drive["glu_cleft"][k])}
            y, replay_code = v.vas.advance(y, v.p, u | net, SLOW_DT_S, replay_code if k else code, substeps)
            r_sum += y[i_r].double()
        code = st.merge(code, replay_code)
        ratio = target / (r_sum / n_win)
        deviation.append(float((1 / ratio - 1).abs().max()))
        factor = ratio if not j else ratio.clamp(1 / FEEDBACK_STEP, FEEDBACK_STEP)
        total = total * factor
        v.y = v.y.clone()
        v.y[i_r] *= factor.to(dtype)
        v.y[i_r0] *= factor.to(dtype)
    v.code = st.merge(v.code, code)
    mean_ca = drive["ca_astro"].mean(dim=0)
    fed = f", then {feedback.replays} with the flow fed back" if feedback is not None else ""
    info["calibration"] = (f"time-mean radius over the first {n_win * SLOW_DT_S:g} s = segment radius: rest at the "
                           f"baseline inputs and the astrocyte's time-mean Ca, then R0_pas scaled by one vascular "
                           f"replay{fed}")
    info["calibration_window_s"] = n_win * SLOW_DT_S
    info["calibration_factor_range"] = [float(total.min()), float(total.max())]
    info["calibration_replay_deviation"] = deviation
    info["calibration_mean_ca_astro_uM"] = [float(mean_ca.min()), float(mean_ca.max())]
