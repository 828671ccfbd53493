"""The full 0D NGVU unit: the quadripartite synapse composed with the vascular block (Hermann et al.
Sec. 3.4, "Integration of Synapse and Vascular Components"), multirate, batched over members x units;
and the vascular block alone under the Dormanns protocols. Both are drivers (:mod:`ngvu_torch.models`).

The synapse steps at its own dt (0.02 ms paper, 0.01 ms seed) through exchange windows of
:data:`SLOW_DT_MS` (50 ms); at each window end the vascular block takes one stiff ROS2 step of that
length with the synapse's outputs over the window:

  * astrocytic Ca (uM) -> the SMC SR uptake (paper) or the cross-bridge rates K1 = K6 (seed),
  * cleft glutamate (mM) -> NMDA / nNOS / NO,

``paper`` passes the means over the window (integrated from every synapse step, so a 1-ms release
transient counts with its real weight); ``seed`` passes the values at the window end, as the authors'
code does (its aliasing of 1-ms glutamate transients sampled every 50 ms). The vascular inputs of the
network (transmural pressure ``p_transmural``, wall shear stress ``wss``, both Pa) are per-unit
inputs of :meth:`UnitModel.advance`, held over the interval; without them they keep their initial
values (the request's, else the block's defaults). ``vascular`` (:class:`VascularModel`) runs the
block alone under the K+ (and glutamate) protocols of Dormanns et al. 2015 and 2016.

Option ``control = true`` runs every member twice in one batch with the same member id, hence the same
random streams (IP3R noise, release, sensors): as requested (case ``stimulus``) and with every ``stimulus.*``
parameter at its preset value (case ``control``; paper and seed: one Glu pulse every 10 s and one GABA pulse
every 8 s from t = 0, the authors' protocol). Every variable then has a ``case`` dimension first, except the
responses against the control (:data:`RESPONSES`), e.g. ``dilation_vs_control`` = 100 (R / R_control - 1):
the noise both cases share cancels in them, which is what makes a stimulus response measurable per member
(docs/uq.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import torch

from ..compile_cache import StepCost, pays
from ..errors import ConfigError
from ..integrate import status as st
from ..integrate.splitting import Windows
from ..models import CASES, DriverBase, Observable, add_responses, by_case, case_status
from ..params import load_params
from . import synapse as syn_mod
from . import vascular as vas_mod

SUBMODELS = syn_mod.SUBMODELS + vas_mod.SUBMODELS
VARIABLES = syn_mod.VARIABLES | vas_mod.OBSERVABLES
SLOW_DT_MS = 50.0  # exchange window (authors' code: 0.05 s)
SLOW_DT_S = SLOW_DT_MS * 1e-3
DEFAULT_RADIUS_UM = 4.5  # vessel 1 of brain99, the paper's 0D figures
NETWORK_INPUTS = {"p_transmural": Observable("Pa", "transmural pressure"),
                  "wss": Observable("Pa", "wall shear stress")}
INPUTS = {"radius_um": Observable("um", "initial (segment) radius")} | NETWORK_INPUTS
# the run with a stimulus against its paired control (option ``control``): name -> (observable, variable read,
# formula on the two cases), on torch tensors and xarray alike (the coupled model adds its flow and pO2)
RESPONSES = {
    "dilation_vs_control": (Observable("%", "dilation against the paired control, 100 (R / R_control - 1)"),
                            "radius", lambda s, c: 100.0 * (s / c - 1.0)),
}
UNIT_OPTIONS = ("compile_vascular", "control")  # the unit's own options; the rest are the synapse's
PROTOCOLS = {"dormanns2015": 2015, "dormanns2016": 2016}  # vascular-only preset -> Dormanns protocol year
# compile="auto" costs of one vascular window (ROS2 with its adaptive substeps) at a padded batch width, and the
# cold compile of its right-hand side (two graphs), measured like the synapse's (synapse.EAGER_STEP) with
# benchmarks/compile_cost.py, machine idle: eager 7.0 ms at 64 and 60.7 ms at 1024 columns (inference mode),
# compiled 3.6 ms at 64 and 10.3 ms at 256 (2026-12-24, with spine Ca exact over each substep: 174 ms, 1.36 s and
# 8.1 ms before); first window +56.5 s (cold cache, stop 24)
VASCULAR_EAGER = StepCost(fixed=3.4e-3, per_column=5.6e-5)
VASCULAR_COMPILED = StepCost(fixed=1.4e-3, per_column=3.5e-5)
VASCULAR_COMPILE_S = 57.0
# the synapse's look-ahead (UnitModel.advance): windows stepped ahead of the vascular block, and the most memory
# their recorded states take (a batch of 16384 paper units, 47 float64 rows: 10 windows). The batch takes the steps
# of its slowest column over a look-ahead, which comes closer to the columns' mean the longer it is: 25 paper units
# over 20 s took 153 batch steps per window at 20 windows, 132 at 100 (5 s), against a mean column of 100 (docs/unit.md)
LOOKAHEAD_WINDOWS = 100
LOOKAHEAD_BYTES = 2**26


@dataclass
class VascularState:
    """The vascular block in flight: state ``[n_state, batch]``, parameters, held network inputs, codes."""

    vas: vas_mod.Vascular
    y: torch.Tensor
    p: torch.Tensor
    net_inputs: dict
    code: torch.Tensor  # int8 [batch]
    members: int
    n_units: int
    windows: int = 0  # exchange windows taken
    protocol: vas_mod.DormannsProtocol | None = None  # the vascular-only stimulus
    substeps: vas_mod.FirstSubsteps = field(default_factory=vas_mod.FirstSubsteps)  # carried window to window

    @property
    def time_s(self) -> float:
        return self.windows * SLOW_DT_S


def _vascular_state(params, request, preset: str, compile_rhs: bool) -> VascularState:
    members, n_units = request.members, request.n_units
    batch = members * n_units
    dev, dtype = request.device, request.dtype
    vas = vas_mod.Vascular(params, preset)
    inputs = {k: v.to(dtype=dtype, device=dev).reshape(-1) for k, v in request.inputs.items()}
    radius = inputs.pop("radius_um", torch.full((batch,), DEFAULT_RADIUS_UM, dtype=dtype, device=dev))
    cols = syn_mod.batch_columns(request, batch)
    pv = vas.param_table(batch, {k: v for k, v in cols.items() if k in vas.param_names} or None,
                         dtype=dtype, device=dev)
    yv = vas.init_state(pv, radius, inputs or None)
    if compile_rhs:
        vas.compile()
    return VascularState(vas, yv, pv, inputs, torch.zeros(batch, dtype=torch.int8, device=dev), members, n_units)


def _windows(duration_s: float) -> int:
    return syn_mod.steps_in(duration_s, SLOW_DT_MS, "vascular exchange step")


class _CellDriver(DriverBase):
    axis = "unit"
    independent_units = True  # no unit reads another's state: a run may be split by unit (ngvu_torch.workers)
    inputs = INPUTS
    record_dt_ms = SLOW_DT_MS
    grain_name = "the vascular exchange step"

    def grain_ms(self, params, request) -> float:
        return SLOW_DT_MS

    def layout(self, n_units, network, inputs):
        """``network`` (a Secomb/DGF file or :class:`~ngvu_torch.micro.network.Network`): one unit per segment,
        its radius the initial radius."""
        if network is None:
            return super().layout(n_units, None, inputs)
        from ..micro.network import Network, read_network

        net = network if isinstance(network, Network) else read_network(network)
        if n_units is not None and n_units != net.n_segments:
            raise ConfigError(f"n_units = {n_units!r} but the network has {net.n_segments} segments; give one")
        if "radius_um" in inputs:
            raise ConfigError("inputs['radius_um'] and network both give the radii; give one")
        return net.n_segments, inputs | {"radius_um": torch.as_tensor(net.radii_um, dtype=torch.float64)}, net

    @staticmethod
    def _observe_vascular(s: VascularState, names) -> dict[str, torch.Tensor]:
        obs = s.vas.observables(s.y)
        return {n: obs[n].reshape(s.members, s.n_units) for n in names if n in obs}

    def _hold(self, s: VascularState, inputs) -> None:
        """New network inputs for the next interval, ``[members, n_units]``."""
        for k, v in self.check_inputs(inputs, s.members, s.n_units).items():
            if k not in NETWORK_INPUTS:
                raise ConfigError(f"inputs: {k!r} is set at the start only; advance takes "
                                  f"{', '.join(NETWORK_INPUTS)}")
            s.net_inputs[k] = v.to(dtype=s.y.dtype, device=s.y.device).reshape(-1)


@dataclass
class UnitState:
    synapse: syn_mod.SynapseState
    vascular: VascularState
    cases: int = 1  # 2 with the paired control: the members as requested, then their control
    horizon: int = 0  # exchange windows of the run (the look-ahead never steps the synapse past them)
    ahead: Windows | None = None  # the synapse's windows stepped ahead of the vascular block (UnitModel.advance)
    ahead_at: int = 0  # of which the vascular block has taken this many
    events: dict = field(default_factory=dict)  # release events of the last UnitModel.advance, [batch] each

    @property
    def synapse_now(self) -> syn_mod.SynapseState:
        """The synapse as at the vascular block's time (the last window taken of those stepped ahead)."""
        if self.ahead is None or self.ahead_at == 0:
            return self.synapse
        return syn_mod.SynapseModel.at_window(self.synapse, self.ahead, self.ahead_at - 1)


class UnitModel(_CellDriver):
    """The full unit (model name ``unit``): inputs ``radius_um`` (initial / segment radius, default
    4.5 um), ``p_transmural`` and ``wss`` (Pa); options: the synapse options (:class:`SynapseOptions`),
    ``compile_vascular`` (bool, default: as ``compile``) and ``control`` (bool, default false: the paired
    control, module docstring)."""

    name = "unit"
    submodels = SUBMODELS
    presets = ("paper", "seed")
    variables = VARIABLES | {n: r[0] for n, r in RESPONSES.items()}

    def __init__(self):
        self.synapse = syn_mod.SynapseModel()

    def parse_options(self, options: dict) -> dict:
        for key in UNIT_OPTIONS:
            v = options.get(key)
            if v is not None and not isinstance(v, bool):
                raise ConfigError(f"options: {key} = {v!r}; allowed: true, false")
        rest = {k: v for k, v in options.items() if k not in UNIT_OPTIONS}
        return self.synapse.parse_options(rest) | {k: options[k] for k in UNIT_OPTIONS if options.get(k) is not None}

    def variable_dims(self, name: str, options: dict | None = None) -> tuple[str, ...]:
        """With ``control`` (of the parsed ``options``) every variable but the responses has a ``case`` dimension
        first."""
        control = bool((options or {}).get("control"))
        return ("case", self.axis) if control and name not in RESPONSES else (self.axis,)

    def default_record(self, params) -> tuple[str, ...]:
        """Every variable but the responses against the control (they need ``control``)."""
        return tuple(n for n in self.variables if n not in RESPONSES)

    def coords(self, request) -> dict:
        if not request.options.get("control"):
            return {}
        return {"case": ("case", list(CASES), {"long_name": "stimulus run or paired control (stimulus.* at the "
                                                             "preset's values, the same random streams)"})}

    def check(self, params, request) -> None:
        """Responses need the control; the control needs a stimulus: a ``stimulus.*`` parameter set away from
        the preset's value or given per member or unit."""
        resp = [n for n in request.record if n in RESPONSES]
        if resp and not request.options.get("control"):
            raise ConfigError(f"record: {', '.join(resp)} compare the run with its paired control; they need the "
                              "option control = true")
        if request.options.get("control") and not self._stimulus(params, request):
            raise ConfigError("options: control = true needs a stimulus: set or sample a stimulus.* parameter away "
                              "from the preset's value (the control runs with the preset's)")

    @staticmethod
    def _stimulus(params, request) -> dict[str, float]:
        """The ``stimulus.*`` parameters of ``request`` that may differ from the preset's values -> those values."""
        preset = load_params(("stimulus",), params.preset)
        return {n: preset.value(n) for n in preset if n in request.per_member or n in request.per_unit
                or params.value(n) != preset.value(n)}

    def _cases(self, params, request):
        """The request of the batch: ``request`` itself, or with ``control`` its members twice (same ids: the same
        random streams), the second time with every ``stimulus.*`` parameter at the preset's value."""
        if not request.options.get("control"):
            return request
        m, n = request.members, request.n_units
        per_unit = {}
        for name, control in self._stimulus(params, request).items():  # [2M, n]: the requested values, the preset's
            v = request.per_unit.get(name)
            if v is None:
                col = request.per_member.get(name)
                v = (col[:, None] if col is not None else torch.tensor(params.value(name))).to(torch.float64).expand(m, n)
            per_unit[name] = torch.cat([v, torch.full((m, n), control, dtype=torch.float64)])
        for name, v in request.per_unit.items():
            per_unit.setdefault(name, v.repeat(2, 1))
        per_member = {k: v.repeat(2) for k, v in request.per_member.items() if k not in per_unit}
        return replace(request, member_ids=request.member_ids.repeat(2), per_member=per_member, per_unit=per_unit,
                       inputs={k: v.repeat(2, 1) for k, v in request.inputs.items()})

    @staticmethod
    def _synapse_request(request):
        """The request of the synapse inside: the options without the unit's own."""
        return replace(request, options={k: v for k, v in request.options.items() if k not in UNIT_OPTIONS})

    def dt_ms(self, params, request) -> float:
        return self.synapse.dt_ms(params, self._synapse_request(request))

    def run_costs(self, params, request) -> tuple[float, float, float]:
        """Expected seconds ``(eager, compiled, compile)``: the synapse's (:meth:`SynapseModel.run_costs`) plus one
        vascular window per :data:`SLOW_DT_MS` (:data:`VASCULAR_EAGER`, :data:`VASCULAR_COMPILED`) and the
        compile of the vascular right-hand side (:data:`VASCULAR_COMPILE_S`); the control doubles the batch."""
        request = self._cases(params, request)
        eager, compiled, compile_s = self.synapse.run_costs(params, self._synapse_request(request))
        v_eager, v_compiled = self.vascular_costs(request)
        return eager + v_eager, compiled + v_compiled, compile_s + VASCULAR_COMPILE_S

    @staticmethod
    def vascular_costs(request) -> tuple[float, float]:
        """Expected seconds ``(eager, compiled)`` of the vascular windows of ``request`` (compile excluded)."""
        windows, batch = request.duration_s / SLOW_DT_S, request.members * request.n_units
        return windows * VASCULAR_EAGER(batch), windows * VASCULAR_COMPILED(batch)

    def auto_compile(self, params, request) -> bool:
        """Compile when it pays (:func:`ngvu_torch.compile_cache.pays` of :meth:`run_costs`): a 1-s fixed-step
        run compiles; the default 1-s ``ngvu cell`` (paced) and a 0.05-s run step eagerly."""
        return pays(*self.run_costs(params, request))

    def resolved_options(self, params, request) -> dict:
        cv = request.options.get("compile_vascular")
        return self.synapse.resolved_options(params, self._synapse_request(request)) | {
            "compile_vascular": request.compile if cv is None else cv}

    def init(self, params, request) -> UnitState:
        self.check(params, request)
        cases = 2 if request.options.get("control") else 1
        request = self._cases(params, request)
        dt = self.dt_ms(params, request)
        n_fast = round(SLOW_DT_MS / dt)
        if abs(n_fast * dt - SLOW_DT_MS) > 1e-9 * SLOW_DT_MS:
            raise ConfigError(f"--dt {dt} ms must divide the exchange step {SLOW_DT_MS} ms")
        compile_vascular = self.resolved_options(params, request)["compile_vascular"]
        vascular = _vascular_state(params, request, params.preset, compile_vascular)
        return UnitState(self.synapse.init(params, self._synapse_request(request)), vascular, cases,
                         horizon=_windows(request.duration_s))

    def advance(self, state: UnitState, duration_s: float, inputs=None) -> UnitState:
        """``duration_s`` (whole exchange windows) with the network ``inputs`` (``[members, n_units]``, both cases
        alike) held; release events of the interval in ``state.events``.

        The synapse does not read the vascular block, so it is stepped up to :data:`LOOKAHEAD_WINDOWS` windows
        ahead of it (:meth:`SynapseModel.windows`, never past the run's end): each column goes through them at its
        own pace, the same path bitwise as window by window (:meth:`synapse_window`), in about half the batch
        steps (docs/unit.md, "Look-ahead"). The progress of the run moves in steps of that many windows."""
        v = state.vascular
        if inputs and state.cases == 2:
            inputs = {k: x.repeat(2, 1) for k, x in self.check_inputs(inputs, v.members // 2, v.n_units).items()}
        self._hold(v, inputs)
        batch = state.synapse.batch
        events = {n: torch.zeros(batch, dtype=state.synapse.y.dtype, device=state.synapse.y.device)
                  for n in syn_mod.EVENT_VARIABLES}
        for _ in range(_windows(duration_s)):
            if state.ahead is None or state.ahead_at == len(state.ahead):
                state.ahead, state.ahead_at = self.synapse.windows(state.synapse, self._lookahead(state), SLOW_DT_S), 0
            state.ahead_at += 1
            now = state.synapse_now
            v.code = st.merge(v.code, now.code[:batch])
            for n in events:
                events[n] += now.sums[n][:batch]
            self.vascular_window(v, self.window_inputs(now))
        state.events = events
        return state

    @staticmethod
    def _lookahead(state: UnitState) -> int:
        """Windows to step the synapse ahead: :data:`LOOKAHEAD_WINDOWS`, at most what the run has left (at least 1)
        and what :data:`LOOKAHEAD_BYTES` of recorded states hold."""
        per_window = state.synapse.y.numel() * state.synapse.y.element_size()
        return max(1, min(LOOKAHEAD_WINDOWS, state.horizon - state.vascular.windows, LOOKAHEAD_BYTES // per_window))

    def synapse_window(self, state: UnitState) -> dict[str, torch.Tensor]:
        """Advance the synapse by one exchange window (no look-ahead: the coupled model's replays); its outputs to
        the vascular block (:meth:`window_inputs`)."""
        s = self.synapse.advance(state.synapse, SLOW_DT_S)
        state.synapse, state.ahead = s, None
        state.vascular.code = st.merge(state.vascular.code, s.code[: s.batch])
        return self.window_inputs(s)

    @staticmethod
    def window_inputs(s: syn_mod.SynapseState) -> dict[str, torch.Tensor]:
        """The synapse's outputs over the window just taken ``[batch]``: astrocytic Ca (uM) and cleft Glu (mM),
        window means (paper, from the window sums) or end values (seed)."""
        batch = s.batch
        if s.syn.options.authors_code:  # authors: values at the window end
            idx = syn_mod.SCHEMA.idx
            ca, glu = s.y[idx["astro_ca"], :batch], s.y[idx["glu_cleft"], :batch]
        else:  # paper: means over the window
            ca, glu = (s.stepper.mean(s.sums[n][:batch], SLOW_DT_MS) for n in ("ca_astro_sum", "glu_cleft_sum"))
        return {"ca_astro": ca * 1e-3, "glu_cleft": glu}

    @staticmethod
    def vascular_window(v: VascularState, u: dict[str, torch.Tensor]) -> None:
        """One exchange window of the vascular block with the synapse outputs ``u`` and the held network inputs."""
        v.y, v.code = v.vas.advance(v.y, v.p, u | v.net_inputs, SLOW_DT_S, v.code, v.substeps)
        v.windows += 1

    def observe(self, state: UnitState, names) -> dict[str, torch.Tensor]:
        """Observables ``[members, n_units]``; with the control ``[members, case, n_units]``, and the responses
        (:data:`RESPONSES`) of the stimulus case (0) against the control (1) ``[members, n_units]``."""
        wanted = list(dict.fromkeys(RESPONSES[n][1] if n in RESPONSES else n for n in names))
        out = self._observe_vascular(state.vascular, wanted)
        now = state.synapse_now
        now = replace(now, sums=now.sums | state.events)  # the events of the whole interval
        out |= self.synapse.observe(now, [n for n in wanted if n in syn_mod.VARIABLES])
        out = add_responses({n: by_case(x, state.cases) for n, x in out.items()}, names, RESPONSES)
        return {n: out[n] for n in names}

    def status(self, state: UnitState) -> torch.Tensor:
        """Per member; with the control, the merge of its two cases."""
        return case_status(st.per_member(state.vascular.code, state.vascular.n_units), state.cases)


class VascularModel(_CellDriver):
    """The vascular block alone (model name ``vascular``) under the K+ (and, 2016, glutamate) protocol
    of Dormanns et al. 2015/2016 (:class:`~ngvu_torch.cell.vascular.DormannsProtocol`); the preset
    names the protocol (:data:`PROTOCOLS`). Option ``compile`` compiles the right-hand side."""

    name = "vascular"
    submodels = vas_mod.SUBMODELS
    presets = tuple(PROTOCOLS)
    variables = vas_mod.OBSERVABLES

    def init(self, params, request) -> VascularState:
        state = _vascular_state(params, request, params.preset, request.compile)
        state.protocol = vas_mod.DormannsProtocol(PROTOCOLS[params.preset])
        return state

    def advance(self, state: VascularState, duration_s: float, inputs=None) -> VascularState:
        self._hold(state, inputs)
        for _ in range(_windows(duration_s)):
            u = state.protocol.window(state.time_s, SLOW_DT_S, state.y[0])
            state.y, state.code = state.vas.advance(state.y, state.p, u | state.net_inputs, SLOW_DT_S, state.code,
                                                    state.substeps)
            state.windows += 1
        return state

    def observe(self, state: VascularState, names) -> dict[str, torch.Tensor]:
        return self._observe_vascular(state, names)

    def status(self, state: VascularState) -> torch.Tensor:
        return st.per_member(state.code, state.n_units)


__all__ = ["UnitModel", "VascularModel", "SUBMODELS", "VARIABLES", "SLOW_DT_MS"]
