"""The quadripartite synapse (Hermann et al. Sec. 3.2): Glu and GABA boutons, vesicle release,
post-synaptic spine and astrocyte, batched over units as one ``[n_state, batch]`` tensor.

Units inside: ms, mV, nM (Ca, IP3), mM (transmitters); outputs are converted at :func:`observe`.

One step of length dt (first-order splitting, all rates from the step-start state):
  1. discrete events: Ca sensors, spontaneous Poisson counts, release decisions, refractory clocks
     (counter-based uniforms, streams 0-5);
  2. every continuous state ``dx/dt = a - b x`` by the exponential update of
     :func:`ngvu_torch.integrate.gates.exp_step` (Rush-Larsen for gates, exponential Euler for the
     membranes, forward Euler for the rest);
  3. release jumps (``rate`` law) and the Euler-Maruyama increment of the astrocytic IP3R gate h
     (streams 6-7);
  4. status check: a column that turns non-finite or leaves its physical range is frozen with a code.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from enum import StrEnum
from types import SimpleNamespace
from typing import get_type_hints

import torch

from ..compile_cache import StepCost, pays
from ..errors import ConfigError
from ..integrate import rng, splitting, status
from ..integrate.gates import exp_step, exp_step_rows, stack_terms
from ..integrate.splitting import Windows
from ..models import DriverBase
from ..state import Rows, StateSchema, prefixed
from . import astrocyte, gliotransmission, neuron, postsynaptic, release, stimulus

SUBMODELS = ("neuron", "release", "postsynaptic", "astrocyte", "gliotransmission", "stimulus")
N_STREAMS = 8  # glu x1, x2, poisson; gaba x1, x2, poisson; IP3R noise a, b
# paced: streams 2 and 5 the Poisson counts, 6-7 the IP3R noise as above; per sensor SENSOR_JUMPS streams of
# (clock, direction) pairs for its next transitions: _SENSOR_DRAWS[j] holds the streams of transition j + 1 of the
# four sensors (the first: the fixed step's sensor streams 0, 1, 3, 4)
SENSOR_JUMPS = 4  # transitions of a sensor a paced step may hold; a step ends at the last one at the latest
_SENSORS = (("glu", "x1"), ("glu", "x2"), ("gaba", "x1"), ("gaba", "x2"))
_SENSOR_DRAWS = ((0, 1, 3, 4),) + tuple(tuple(8 + 4 * j + i for i in range(4)) for j in range(SENSOR_JUMPS - 1))
N_STREAMS_PACED = 8 + 4 * (SENSOR_JUMPS - 1)
# the sensors' streams, transition by transition, as slices of the key rows: an index list would be a tensor
# constant in the compiled while_loop body, which inductor's C++ wrapper (torch 2.13) leaves undeclared
_SENSOR_SLICES = (slice(0, 2), slice(3, 5), slice(8, N_STREAMS_PACED))

SCHEMA = StateSchema(
    prefixed("glu_", neuron.STATES + release.STATES)
    + prefixed("gaba_", neuron.STATES + release.STATES)
    + prefixed("astro_", astrocyte.STATES + gliotransmission.STATES)
    + prefixed("post_", postsynaptic.STATES)
)


class ReleaseLaw(StrEnum):
    """How a release moves vesicle resources R -> E (:func:`ngvu_torch.cell.release.release_events`)."""

    RATE = "rate"  # paper: each fused vesicle moves u_vesicle R at once, rates independent of dt
    AUTHORS_STEP = "seed_step"  # authors' code: f_r held for one step, Poisson mean per 0.01-ms step


class BoutonIP3Drive(StrEnum):
    """The glutamate that drives bouton IP3 production."""

    EXTRASYNAPTIC = "extrasynaptic"  # paper: astrocytic (extra-synaptic) Glu in both boutons
    CLEFT = "cleft"  # authors' code: own cleft Glu (Glu bouton only), cleft GABA in both


class NoiseForm(StrEnum):
    """Variance of the astrocytic IP3R gate noise (:func:`ngvu_torch.cell.astrocyte.ip3r_noise`)."""

    SUM = "sum"  # Shuai & Jung 2002, paper: (alpha (1 - h) + beta h)/N_IP3, h kept in [0, 1]
    AUTHORS_ABS = "seed"  # authors' code: |alpha (1 - h) - beta h|/N_IP3, |h| in J_chan, no clipping


class PostsynapticForm(StrEnum):
    """Post-synaptic currents (:func:`ngvu_torch.cell.postsynaptic.currents`)."""

    RECEPTOR = "receptor"  # paper: receptor-gated g m (V_post - E), Jahr-Stevens Mg block
    AUTHORS_CODED = "seed_coded"  # authors' code: bouton voltages and the GABA bouton's Na gate m


class Stepping(StrEnum):
    """How the synapse steps (:class:`Pace`, :mod:`ngvu_torch.integrate.paced`)."""

    FIXED = "fixed"  # every step dt (0.02 ms paper, 0.01 ms seed)
    PACED = "paced"  # paper: per column as long as its state allows, between dt and pace_dt_max_ms


@dataclass(frozen=True)
class SynapseOptions:
    """Structural choices that distinguish the presets (docs/synapse.md lists each difference).

    Strings are accepted for the enum options and stored as the enum (its value is the string written
    to output configs); an unknown value, a non-bool switch or a step that is not a positive number is a
    :class:`ngvu_torch.errors.ConfigError`.
    """

    release_law: ReleaseLaw = ReleaseLaw.RATE
    bouton_ip3_drive: BoutonIP3Drive = BoutonIP3Drive.EXTRASYNAPTIC
    noise_form: NoiseForm = NoiseForm.SUM
    postsynaptic: PostsynapticForm = PostsynapticForm.RECEPTOR
    noise: bool = True  # IP3R Langevin noise
    events: bool = True  # stochastic sensors and spontaneous release
    default_dt_ms: float = 0.02  # ms, the step when the run names none (paced: the finest step)
    stepping: Stepping = Stepping.FIXED
    pace_tol: float = 0.02  # paced: the largest change of a state per step, relative to |x| + its floor
    pace_dt_max_ms: float = 1.0  # ms, paced: the longest step

    def __post_init__(self):
        for name, kind in _OPTION_KINDS.items():
            value = getattr(self, name)
            if kind is bool:
                if not isinstance(value, bool):
                    raise ConfigError(f"synapse option {name} = {value!r}; allowed: True, False")
            elif kind is float:
                if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
                        math.isfinite(value) and value > 0):
                    raise ConfigError(f"synapse option {name} = {value!r}; allowed: a finite number > 0")
                object.__setattr__(self, name, float(value))
            else:
                try:
                    object.__setattr__(self, name, kind(value))
                except (ValueError, TypeError):
                    raise ConfigError(f"synapse option {name} = {value!r}; allowed: "
                                      f"{', '.join(m.value for m in kind)}") from None
        if self.stepping is Stepping.PACED and self.release_law is ReleaseLaw.AUTHORS_STEP:
            raise ConfigError("synapse option stepping = 'paced' with release_law = 'seed_step': the authors' "
                              "per-step release law depends on the step by design; allowed: stepping = 'fixed'")
        if self.pace_tol >= 1.0:
            raise ConfigError(f"synapse option pace_tol = {self.pace_tol!r}; allowed: (0, 1)")

    @property
    def authors_code(self) -> bool:
        """True for the authors'-code release law (the ``seed`` preset): the authors' initial state, and
        the unit passes them end-of-window values."""
        return self.release_law is ReleaseLaw.AUTHORS_STEP


_OPTION_KINDS = get_type_hints(SynapseOptions)  # option name -> its enum, bool or float

# The floor of each state's scale in the step rule, by unit: a state may change per step by pace_tol (|x| + floor).
PACE_FLOORS = {"mV": 10.0, "1": 0.1, "nM": 100.0, "mM": 0.01}


@dataclass(frozen=True)
class Pace:
    """The step rule of ``stepping = paced``: per column, the longest step over which no continuous state is
    expected to change by more than ``tol (|x| + floor)`` at its step-start rate,

        dt = clamp(min_i tol (|x_i| + floor_i) / |a_i - b_i x_i|, dt_min, dt_max),

    (:data:`PACE_FLOORS` by unit), then cut at the step budget (window end, stimulus edges, refractory end).
    It is the rate-limited step of Qu & Garfinkel (1999, IEEE Trans Biomed Eng 46:1166) for every state
    rather than V alone: during a spike or a release transient the fine step ``dt_min`` (the fixed step of
    the preset) holds, between events the step grows to ``dt_max``."""

    tol: float
    dt_min_ms: float
    dt_max_ms: float

    def dt(self, y, terms: dict, budget):
        """The step (ms) of every column ``[batch]`` from its state ``y`` and drift ``terms`` (row -> (a, b)),
        at most ``budget``."""
        def longest(a, b, x, floor):
            return self.tol * (x.abs() + floor) / (a - b * x).abs().clamp(min=1e-300)

        limit = torch.full_like(y[0], self.dt_max_ms)
        rows = [(i, var) for i, var in enumerate(SCHEMA.vars) if var.name in terms]
        if torch.compiler.is_compiling():  # row by row, as :func:`~ngvu_torch.integrate.gates.exp_step_rows`
            for i, var in rows:
                limit = torch.minimum(limit, longest(*terms[var.name], y[i], PACE_FLOORS[var.units]))
        else:  # eager: the rows stacked, a few ops in all
            a, b = stack_terms(terms, [var.name for _, var in rows], y)
            floor = torch.tensor([PACE_FLOORS[var.units] for _, var in rows], dtype=y.dtype, device=y.device)
            limit = torch.minimum(limit, longest(a, b, y[[i for i, _ in rows]], floor[:, None]).amin(0))
        return torch.minimum(limit.clamp(min=self.dt_min_ms), budget.to(y.dtype))

PRESET_OPTIONS = {
    "paper": SynapseOptions(stepping=Stepping.PACED),
    "seed": SynapseOptions(ReleaseLaw.AUTHORS_STEP, BoutonIP3Drive.CLEFT, NoiseForm.AUTHORS_ABS,
                           PostsynapticForm.AUTHORS_CODED, default_dt_ms=release.AUTHORS_DT_MS),
}
PRESET_OPTIONS["dormanns2015"] = PRESET_OPTIONS["paper"]
PRESET_OPTIONS["dormanns2016"] = PRESET_OPTIONS["paper"]

# Initial values. Paper: the membranes at rest (neuron.V_REST, every bouton gate at its fixed point for
# the given parameters), the cleft empty and the release clocks long expired; everything else as the
# authors' code. Authors' code (``seed``): their InitCond/driver (seed_ngvu_initial_conditions.toml).
_BOUTON_INIT = {"c": 100.0, "cer": 1.3e6, "ip3": 160.0, "q": 0.22, "R": 1.0, "E": 0.0, "x1": 1.0, "x2": 1.0}
_ASTRO_POST_INIT = {
    "astro_ca": 100.0, "astro_ip3": 160.0, "astro_h": 0.5, "astro_o1": 0.48, "astro_o2": 0.2,
    "astro_o3": 5e-4, "astro_glu_R": 1.0, "astro_glu_E": 0.0, "astro_gaba_R": 1.0, "astro_gaba_E": 0.0,
    "post_m_ampa": 0.0, "post_m_nmda": 0.0, "post_r_gabaa": 0.0, "post_r_gabab": 0.0,
}
V_AUTHORS_INIT = -59.94  # mV, the authors' initial V of both boutons and of the spine (both presets' spine)
AUTHORS_TRANSMITTER_INIT = 1e-3  # mM, the authors' initial cleft and astrocytic Glu and GABA
_AUTHORS_BOUTON_INIT = {"v": V_AUTHORS_INIT, "m": 0.1, "h": 0.6, "n": 0.3, "mc": 0.0,
                        "cleft": AUTHORS_TRANSMITTER_INIT}
_AUTHORS_T_SINCE = {"glu": -1000.0, "gaba": 0.0}  # ms, t - t_last at t = 0: t_last = 1000 ms (Glu), 0 (GABA)


def initial_values(authors_code: bool, neuron_params) -> dict:
    """Initial value of every state row: floats, or tensors (0-d, or ``[batch]`` where ``neuron_params``
    holds per-column values).

    ``neuron_params``: the ``neuron`` parameters by short name (attribute access; floats or float64
    ``[batch]`` tensors, see :meth:`Synapse.init_state`). ``authors_code``: the authors' initial state;
    otherwise the bouton membranes start at :data:`neuron.V_REST` with every gate (HH m, h, n and the
    N-type m_c) at its fixed point there for these parameters (:func:`neuron.gate_fixed_points`).
    """
    if authors_code:
        bouton = _AUTHORS_BOUTON_INIT
    else:
        v_rest = torch.tensor(neuron.V_REST, dtype=torch.float64)
        bouton = {"v": neuron.V_REST, **neuron.gate_fixed_points(v_rest, neuron_params), "cleft": 0.0}
    out = {}
    for tr in ("glu", "gaba"):
        out |= {f"{tr}_{k}": v for k, v in (_BOUTON_INIT | bouton).items()}
        out[f"{tr}_t_since"] = _AUTHORS_T_SINCE[tr] if authors_code else release.T_SINCE_MAX
    transmitter = AUTHORS_TRANSMITTER_INIT if authors_code else 0.0
    return out | _ASTRO_POST_INIT | {"astro_glu": transmitter, "astro_gaba": transmitter, "post_v": V_AUTHORS_INIT}


def _transmitter(P, tr: str) -> dict:
    g = lambda n: getattr(P, f"{n}_{tr}")  # noqa: E731
    return {
        "kon": g("kon"), "koff": g("koff"), "gamma": P.gamma, "delta": P.delta, "a1": g("a1"),
        "a2": g("a2"), "a3": g("a3"), "t_refr": g("t_refr"), "tau_rec": g("tau_rec"),
        "tau_inact": g("tau_inact"), "n_v": P.n_v, "g_v": g("g_v"), "g_c": g("g_c"),
        "u_vesicle": P.u_vesicle, "f_single": P.f_single,
    }


_STEPPERS: dict = {}  # (options, dt, parameter names, compile) -> Stepper

# The costs behind compile="auto" (:meth:`SynapseModel.auto_compile`), per synapse step at a padded batch width,
# one free core of the project's 2-core CPU, float64, paper preset (benchmarks/compile_cost.py; eager: 9.4 ms at
# 64 and 11.8 ms at 1024 columns, machine idle, with the stacked eager rows and inference mode of
# integrate/gates.py and integrate/splitting.py (20.9 ms at 64 before them); compiled: an upper fit of
# docs/unit.md's 60 us at 64, 0.93 ms at 1024 and 29 ms at 16384 columns (159 us at 64 idle, stop 24); compile:
# a cold compile of the interval loop at width 64, +109 s on the first interval, machine idle, stop 24, with
# inductor's vectorized C++; the loops compile to scalar C++ now (compile_cache.SCALAR_CPP), which compiled in
# 0.65x the time of the vectorized one on the faster CPU of stop 27 (39.7 s against 61.3 s), so 110 s x 0.65).
EAGER_STEP = StepCost(fixed=9.3e-3, per_column=2.5e-6)  # Python dispatch-bound
COMPILED_STEP = StepCost(fixed=4e-5, per_column=1.5e-6)  # one C++ while_loop per interval
COMPILE_S = 71.0  # s: trace, lowering and C++ build of the interval loop, cold cache
# stepping = paced (benchmarks/compile_cost.py --paced-batches, this 2-core CPU, nothing else running, paper,
# float64, stop 25). The unit advances its synapse in 50-ms exchange windows and every column ends each window, so
# per window the batch steps until its slowest column is through it: 1.9, 4.2, 5.8 and 7.7 batch steps per ms at
# 1, 8, 50 and 200 columns over 0.5-1 s (3.0-9.6 over the first 0.5 s: about 1000 more for the response to the
# stimulus pulses at t = 0); a column took 1.6-1.9 steps per ms (in one long interval the batch took only 1.9-4.6
# steps per ms at 1-1024 columns). Eager: a batch step costs the whole batch, 7.5-9 ms at 64-256 columns and about
# 24 ms at 1024 (dispatch-bound). Compiled: the batch steps at ``fixed`` and each column's own steps at
# ``per_column`` (1.72 s for 1 s of 50 units, width 64, after a cold compile of 250 s, vectorized C++; scalar
# C++ compiled in 0.51x the time on the CPU of stop 27, 65.3 s against 127.5 s, so 240 s x 0.51 below, and
# stepped 7-10 % slower, within the upper fit of ``per_column``: benchmarks/compile_cost.py --simd).
PACED_EAGER_STEP = StepCost(fixed=8e-3, per_column=1.2e-5)  # one batch step (~1400 small ops) at a padded width
PACED_COMPILED_STEP = StepCost(fixed=1e-4, per_column=1.2e-5)  # per batch step; per column-step
PACED_COMPILE_S = 123.0
PACED_COLUMN_STEPS_PER_MS = 1.7
PACED_START_STEPS = 1000.0  # the batch steps of the response to the stimulus pulses at t = 0


def paced_batch_steps(batch: int, duration_ms: float) -> float:
    """Expected batch steps of a paced run of ``batch`` columns over ``duration_ms`` from rest in 50-ms windows:
    1.9 + ln(batch) per ms (the measurements above) and :data:`PACED_START_STEPS`, at most the fixed step's 50 per
    ms."""
    return min(50.0 * duration_ms, duration_ms * (1.9 + math.log(batch)) + PACED_START_STEPS)


def paced_costs(batch: int, duration_ms: float) -> tuple[float, float]:
    """Expected seconds ``(eager, compiled)`` of a paced run (compile excluded): eager, every batch step at
    :data:`PACED_EAGER_STEP` of the padded width; compiled, the batch steps at ``PACED_COMPILED_STEP.fixed`` and
    the columns' own steps at ``PACED_COMPILED_STEP.per_column``."""
    steps = paced_batch_steps(batch, duration_ms)
    return (steps * PACED_EAGER_STEP(batch), steps * PACED_COMPILED_STEP.fixed
            + PACED_COLUMN_STEPS_PER_MS * batch * duration_ms * PACED_COMPILED_STEP.per_column)


class Synapse:
    """Batched synapse equations and their splitting step for one parameter set and preset."""

    schema = SCHEMA

    def __init__(self, params, options: SynapseOptions):
        for sub in SUBMODELS:
            if not any(k.startswith(sub + ".") for k in params):
                raise ConfigError(f"parameter set lacks sub-model {sub!r}")
        self.params = params
        self.options = options
        self.param_names = tuple(k for k in params if k.split(".", 1)[0] in SUBMODELS)
        self.pidx = {n: i for i, n in enumerate(self.param_names)}
        self.idx = SCHEMA.idx

    @property
    def n_streams(self) -> int:
        """Random streams per unit: :data:`N_STREAMS`, or :data:`N_STREAMS_PACED` (the sensors' directions)."""
        return N_STREAMS_PACED if self.options.stepping is Stepping.PACED else N_STREAMS

    # ---- setup -------------------------------------------------------------------------------
    def param_table(self, batch: int, per_batch=None, dtype=torch.float64, device="cpu") -> torch.Tensor:
        """``[n_param, 1]`` shared or ``[n_param, batch]`` with ``per_batch`` columns (dotted name -> [batch])."""
        return self.params.table(self.param_names, batch, per_batch, dtype=dtype, device=device)

    def init_state(self, batch: int, dtype=torch.float64, device="cpu", per_batch=None) -> torch.Tensor:
        """Initial ``[n_state, batch]`` state (:func:`initial_values`) for the ``neuron`` parameters of
        :attr:`params`; ``per_batch`` as for :meth:`param_table` (dotted name -> ``[batch]`` values): a
        per-column neuron value (e.g. a sampled ``neuron.v_half``) puts that column's gates at their own
        fixed points."""
        values = self.params.values("neuron")
        for name, v in (per_batch or {}).items():
            sub, short = name.split(".", 1)
            if sub == "neuron":
                values[short] = torch.as_tensor(v, dtype=torch.float64)
        return SCHEMA.stack(initial_values(self.options.authors_code, SimpleNamespace(**values)), batch,
                            dtype=dtype, device=device)

    # ---- equations ----------------------------------------------------------------------------
    def _blocks(self, y, p):
        prow, yrow = p.unbind(0), y.unbind(0)
        P = lambda sub: Rows(prow, self.pidx, sub + ".")  # noqa: E731
        s = lambda pre: Rows(yrow, self.idx, pre)  # noqa: E731
        return P, s

    def currents(self, y, p):
        """Post-synaptic receptor currents (nA) at state ``y``."""
        P, s = self._blocks(y, p)
        return postsynaptic.currents(s("post_"), P("postsynaptic"), s("glu_").v, s("gaba_").m,
                                     self.options.postsynaptic is PostsynapticForm.AUTHORS_CODED)

    @staticmethod
    def _membrane_inputs(t, P, s, y) -> dict:
        """Per bouton ``(I_app, extra_g, extra_ge)``: stimulus (uA/cm^2) and the authors' receptor
        back-coupling into the Glu bouton (+g (V - E) as coded; zero in the paper preset)."""
        Pn, post, glu = P("neuron"), s("post_"), s("glu_")
        t64 = torch.as_tensor(t, dtype=torch.float64, device=y.device)
        block = postsynaptic.mg_block(glu.v, P("postsynaptic").mg, True)
        extra_g = -(Pn.g_nmda_bouton * post.m_nmda * block + Pn.g_gabab_bouton * post.r_gabab)
        extra_ge = -Pn.g_gabab_bouton * post.r_gabab * Pn.e_gabab_bouton  # E_NMDA = 0 mV
        return {"glu": (stimulus.current(t64, P("stimulus"), "glu").to(y.dtype), extra_g, extra_ge),
                "gaba": (stimulus.current(t64, P("stimulus"), "gaba").to(y.dtype), None, None)}

    def drift(self, t, y, p):
        """``(A, B)`` ``[n_state, batch]`` with ``dy/dt = A - B y`` (zero rows for discrete states)."""
        terms = self._terms(t, y, p)
        zero = torch.zeros_like(y[0])
        a = torch.stack([terms[n][0] if n in terms else zero for n in SCHEMA.names])
        b = torch.stack([terms[n][1] if n in terms else zero for n in SCHEMA.names])
        return a, b

    def _terms(self, t, y, p, f_r_glu=None, f_r_gaba=None, blocks=None, membrane_in=None) -> dict:
        """``{row name: (a, b)}`` of every continuous state, ``dx/dt = a - b x``.

        ``blocks``/``membrane_in``: the step's named rows and membrane inputs, computed once per step.
        """
        P, s = blocks or self._blocks(y, p)
        o = self.options
        Pn, Pr, Ps, Pa, Pg = P("neuron"), P("release"), P("postsynaptic"), P("astrocyte"), P("gliotransmission")
        glu, gaba, astro, post = s("glu_"), s("gaba_"), s("astro_"), s("post_")
        membrane_in = membrane_in or self._membrane_inputs(t, P, s, y)
        zero = torch.zeros_like(glu.v)
        if o.bouton_ip3_drive is BoutonIP3Drive.CLEFT:  # authors: own cleft Glu (Glu bouton only), cleft GABA in both
            drives = {"glu": (glu.cleft, gaba.cleft), "gaba": (zero, gaba.cleft)}
        else:  # paper: extra-synaptic (astrocytic) Glu in both boutons
            drives = {"glu": (astro.glu, gaba.cleft), "gaba": (astro.glu, gaba.cleft)}
        terms = {}
        for tr, st, f_r in (("glu", glu, f_r_glu), ("gaba", gaba, f_r_gaba)):
            i_app, eg, ege = membrane_in[tr]
            d = neuron.bouton_drift(st, Pn, i_app, drives[tr][0], drives[tr][1], eg, ege)
            d.update(release.recycling_drift(st, _transmitter(Pr, tr), zero if f_r is None else f_r))
            terms.update({f"{tr}_{k}": v for k, v in d.items()})
        d = astrocyte.astrocyte_drift(astro, Pa, glu.cleft, gaba.cleft, abs_h=o.noise_form is NoiseForm.AUTHORS_ABS)
        d.update(gliotransmission.gliotransmission_drift(astro, astro.ca, Pg))
        terms.update({f"astro_{k}": v for k, v in d.items()})
        i_syn = postsynaptic.currents(post, Ps, glu.v, gaba.m, o.postsynaptic is PostsynapticForm.AUTHORS_CODED)
        d = postsynaptic.spine_drift(post, Ps, glu.cleft, gaba.cleft, astro.gaba, i_syn)
        terms.update({f"post_{k}": v for k, v in d.items()})
        return terms

    def rhs(self, t, y, p):
        """Deterministic right-hand side (no release events, no noise; sensors frozen), per ms."""
        a, b = self.drift(t, y, p)
        return a - b * y

    # ---- the splitting step --------------------------------------------------------------------
    def step(self, y, p, t, k, keys, dt: float, code, lo, hi):
        """One step from time ``t`` (ms, float64 0-d) with step counter ``k`` (int64 0-d).

        Returns ``(y, code, events_glu, events_gaba, ca_astro, glu_cleft)``: the release events of this
        step and the astrocytic Ca (nM) and cleft Glu (mM) at its end, which the driver sums per
        interval (event counts; window means for the vascular block). Columns with ``code != 0`` stay
        frozen.
        """
        P, s = self._blocks(y, p)
        u = rng.uniform(keys, k, y.dtype)  # [N_STREAMS, batch]
        new_rows, f_r, jumps, events = self._events(P, s, u, dt)
        membrane_in = self._membrane_inputs(t, P, s, y)
        terms = self._terms(t, y, p, f_r["glu"], f_r["gaba"], (P, s), membrane_in)
        y_out, code = self._update(y, P, s, u, terms, membrane_in, new_rows, jumps, dt, code, lo, hi)
        ok = code == 0
        return (y_out, code, events["glu"] * ok, events["gaba"] * ok, y_out[self.idx["astro_ca"]],
                y_out[self.idx["glu_cleft"]])

    def paced_step(self, y, p, t, k, keys, t_end, code, lo, hi, pace: Pace):
        """One event-paced step of every column to at most its ``t_end`` (ms, ``[batch]``): ``t`` (ms, float64) and
        ``k`` (int64) are per column ``[batch]``; the step ``dt`` of each column is :meth:`Pace.dt` of its state.

        The continuous states take the exponential step of :meth:`step` at that ``dt``; the discrete parts
        keep their laws at any ``dt``. Each Ca sensor draws the path of its next :data:`SENSOR_JUMPS`
        transitions at the step-start Ca (:func:`~ngvu_torch.cell.release.sensor_path`, the Gillespie path), the
        step ends by the last of them (or an arrival in the fusion state 7) at the latest, and each sensor takes
        its state at the step end: exact for the chain with the Ca frozen over the step (the memoryless clocks
        are drawn afresh every step). Spontaneous release is
        Poisson with mean lambda(c) dt; the IP3R gate takes its Euler-Maruyama increment with variance ~ dt.
        Released vesicles move R -> E at the step end. Columns at ``t_end`` or with ``code != 0`` do not move.
        Returns ``(y, code, t, k, events_glu, events_gaba, ca_astro dt, glu_cleft dt)``: the last two are
        this step's contributions to the time integrals (nM ms, mM ms) of the window means.
        """
        P, s = self._blocks(y, p)
        membrane_in = self._membrane_inputs(t, P, s, y)
        terms = self._terms(t, y, p, None, None, (P, s), membrane_in)  # rate law: no held f_r
        moving = (t < t_end) & (code == 0)
        u = rng.uniform(keys[:N_STREAMS], k, y.dtype)  # the fixed step's streams (Poisson, noise)
        Pr = P("release")
        budget = self._step_budget(t, t_end, P, s, pace)
        if self.options.events:  # the four sensors (glu x1, x2, gaba x1, x2) as the rows of one [4, batch] block
            R = [_transmitter(Pr, tr) for tr, _ in _SENSORS]
            rates = {n: torch.stack([torch.as_tensor(r[n], dtype=y.dtype).expand_as(t) for r in R])
                     for n in ("kon", "koff", "gamma", "delta")}
            x = torch.stack([getattr(s(f"{tr}_"), name) for tr, name in _SENSORS])
            c = torch.stack([s(f"{tr}_").c for tr, _ in _SENSORS])
            sensor_keys = torch.cat([keys[sl] for sl in _SENSOR_SLICES])  # the rows of _SENSOR_DRAWS, in order
            clock_u, dir_u = rng.uniform_pair(sensor_keys, k, y.dtype)  # [4 * SENSOR_JUMPS, batch] each
            draws = list(zip(clock_u.split(4), dir_u.split(4)))
            states, times, horizon = release.sensor_path(x, c, draws, rates)
            budget = torch.minimum(budget, horizon.amin(0))
        dt = torch.where(moving, pace.dt(y, terms, budget), 0.0).to(y.dtype)
        sensors = None
        if self.options.events:
            x_end = release.sensor_at(states, times, dt).unbind(0)
            sensors = {"glu": x_end[:2], "gaba": x_end[2:]}
        new_rows, _, jumps, events = self._events(P, s, u, dt, sensors)
        y_new, code_new = self._update(y, P, s, u, terms, membrane_in, new_rows, jumps, dt, code, lo, hi)
        y_out = torch.where(moving, y_new, y)
        code = torch.where(moving, code_new, code)
        ok = moving & (code == 0)
        t = torch.where(moving, torch.where(dt >= t_end - t, t_end, t + dt), t)
        return (y_out, code, t, k + moving.to(k.dtype), events["glu"] * ok, events["gaba"] * ok,
                y_out[self.idx["astro_ca"]] * dt * ok, y_out[self.idx["glu_cleft"]] * dt * ok)

    def _step_budget(self, t, t_end, P, s, pace: Pace):
        """The longest step (ms) a column may take from ``t``: to ``t_end``, to the next edge of either
        stimulus (:func:`~ngvu_torch.cell.stimulus.next_edge`) and, while a bouton is refractory, to the end of
        its refractory period (at least the fine step there)."""
        budget = t_end - t
        for tr in ("glu", "gaba"):
            budget = torch.minimum(budget, stimulus.next_edge(t, P("stimulus"), tr) - t)
            t_since, t_refr = s(f"{tr}_").t_since, getattr(P("release"), f"t_refr_{tr}")
            refractory = t_since.abs() <= t_refr
            budget = torch.where(refractory, torch.minimum(budget, (t_refr - t_since.abs()).clamp(min=pace.dt_min_ms)),
                                 budget)
        return budget

    def _events(self, P, s, u, dt, sensors=None):
        """The discrete release machinery of one step (:func:`~ngvu_torch.cell.release.release_events`) for
        both boutons: ``(new rows x1/x2/t_since, held f_r, R -> E jumps, vesicle-release indicator)``;
        ``sensors``: per bouton the sensor states already moved (the paced step)."""
        o, Pr = self.options, P("release")
        new_rows, f_r, jumps, events = {}, {}, {}, {}
        for j, tr in enumerate(("glu", "gaba")):
            st = s(f"{tr}_")
            if o.events:
                x1, x2, t_since, f, jump, n = release.release_events(
                    st, st.c, st.v, dt, u[3 * j], u[3 * j + 1], u[3 * j + 2], _transmitter(Pr, tr),
                    o.release_law is ReleaseLaw.AUTHORS_STEP, Pr.v_thresh, None if sensors is None else sensors[tr])
            else:
                x1, x2, f, jump, n = st.x1, st.x2, None, None, torch.zeros_like(st.c)
                t_since = torch.clamp(st.t_since + dt, max=release.T_SINCE_MAX)
            new_rows.update({f"{tr}_x1": x1, f"{tr}_x2": x2, f"{tr}_t_since": t_since})
            f_r[tr], jumps[tr], events[tr] = f, jump, (n > 0).to(st.c.dtype)
        return new_rows, f_r, jumps, events

    def _update(self, y, P, s, u, terms, membrane_in, new_rows, jumps, dt, code, lo, hi):
        """The continuous update, the release jumps and the IP3R noise of one step of ``dt``; then the status
        check (a column that leaves its range keeps its step-start state and gets a code)."""
        o = self.options
        rows = exp_step_rows(y, terms, SCHEMA.names, dt)
        # Rush-Larsen ordering: the membranes step with the gates already advanced (gates first).
        for tr in ("glu", "gaba"):
            iv = self.idx[f"{tr}_v"]
            g = [rows[self.idx[f"{tr}_{x}"]] for x in ("m", "h", "n")]
            a_v, b_v = neuron.membrane(y[iv], *g, P("neuron"), *membrane_in[tr])
            rows[iv] = exp_step(y[iv], a_v, b_v, dt)
        for name, v in new_rows.items():
            rows[self.idx[name]] = v
        for tr in ("glu", "gaba"):
            if jumps[tr] is not None:
                iR, iE = self.idx[f"{tr}_R"], self.idx[f"{tr}_E"]
                moved = jumps[tr] * rows[iR]
                rows[iR], rows[iE] = rows[iR] - moved, rows[iE] + moved
        if o.noise:
            ih = self.idx["astro_h"]
            xi = rng.box_muller(u[6], u[7])
            authors_form = o.noise_form is NoiseForm.AUTHORS_ABS
            h = rows[ih] + astrocyte.ip3r_noise(s("astro_"), P("astrocyte"), xi, dt, authors_form)
            rows[ih] = h if authors_form else h.clamp(0.0, 1.0)
        y_new = torch.stack(rows)
        new_code = status.check_state(y_new, lo, hi)
        code = torch.where(code == 0, new_code, code)
        return torch.where(code == 0, y_new, y), code

    def stepper(self, dt: float, compile: bool = False):
        """The step of ``dt`` (ms) behind a :class:`ngvu_torch.integrate.splitting.Stepper` (fixed) or a
        :class:`ngvu_torch.integrate.paced.PacedStepper` (``stepping = paced``, ``dt`` the finest step), shared
        by every synapse with the same options and parameter names (the step reads nothing else from ``self``),
        so a compiled interval is compiled once per process, not once per run or ensemble chunk."""
        from ..integrate.paced import PacedStepper
        from ..integrate.splitting import Stepper

        key = (self.options, dt, self.param_names, compile)
        if key not in _STEPPERS:
            if self.options.stepping is Stepping.PACED:
                pace = Pace(self.options.pace_tol, dt, self.options.pace_dt_max_ms)
                _STEPPERS[key] = PacedStepper(
                    lambda y, p, t, k, keys, t_end, code, lo, hi: self.paced_step(
                        y, p, t, k, keys, t_end, code, lo, hi, pace), dt, compile, sums=STEP_SUMS)
            else:
                _STEPPERS[key] = Stepper(
                    lambda y, p, t, k, keys, code, lo, hi: self.step(y, p, t, k, keys, dt, code, lo, hi), dt,
                    compile, sums=STEP_SUMS)
        return _STEPPERS[key]

    @staticmethod
    def check_dt(dt: float):
        """Reject steps above the stability/accuracy limit of the explicit parts."""
        limit = 0.05
        if not (0 < dt <= limit):
            raise ConfigError(f"--dt {dt} ms: the synapse step must be in (0, {limit}] ms "
                              "(explicit bouton Ca and sensor probabilities; HH spikes need <= 0.05 ms)")


def options_for(preset: str, **changes) -> SynapseOptions:
    """The options of ``preset`` with ``changes`` (option name -> value, checked by name and value)."""
    if preset not in PRESET_OPTIONS:
        raise ConfigError(f"unknown preset {preset!r}; allowed: {', '.join(PRESET_OPTIONS)}")
    unknown = [k for k in changes if k not in _OPTION_KINDS]
    if unknown:
        raise ConfigError(f"unknown synapse option(s) {', '.join(map(repr, unknown))}; allowed: "
                          f"{', '.join(_OPTION_KINDS)}")
    return replace(PRESET_OPTIONS[preset], **changes)


# ---- recorded outputs and the batched-model protocol ------------------------------------------
VARIABLES = {
    "v_pre_glu": ("mV", "Glu bouton membrane potential"),
    "v_pre_gaba": ("mV", "GABA bouton membrane potential"),
    "ca_bouton_glu": ("uM", "Glu bouton cytosolic Ca"),
    "ca_bouton_gaba": ("uM", "GABA bouton cytosolic Ca"),
    "ip3_bouton_glu": ("uM", "Glu bouton IP3"),
    "ip3_bouton_gaba": ("uM", "GABA bouton IP3"),
    "ca_er_glu": ("uM", "Glu bouton ER Ca"),
    "ca_er_gaba": ("uM", "GABA bouton ER Ca"),
    "glu_cleft": ("mM", "cleft glutamate"),
    "gaba_cleft": ("mM", "cleft GABA"),
    "glu_stored": ("1", "Glu bouton releasable vesicle resources R (stored)"),
    "glu_free": ("1", "Glu bouton effective vesicle resources E (free, being released)"),
    "gaba_stored": ("1", "GABA bouton releasable vesicle resources R (stored)"),
    "gaba_free": ("1", "GABA bouton effective vesicle resources E (free, being released)"),
    "epsc": ("nA", "excitatory post-synaptic current I_AMPA + I_NMDA"),
    "ipsc": ("nA", "inhibitory post-synaptic current I_GABAa + I_GABAb"),
    "psp": ("mV", "post-synaptic (spine) membrane potential"),
    "ca_astro": ("uM", "astrocytic Ca"),
    "ip3_astro": ("uM", "astrocytic IP3"),
    "h_astro": ("1", "astrocytic IP3R gate h"),
    "release_events_glu": ("1", "Glu release events per record interval"),
    "release_events_gaba": ("1", "GABA release events per record interval"),
}
EVENT_VARIABLES = ("release_events_glu", "release_events_gaba")
# the outputs of :meth:`Synapse.step` after (y, code), summed per interval by the stepper: release events,
# and astrocytic Ca (nM) and cleft Glu (mM) summed over the steps (the unit's window means)
STEP_SUMS = EVENT_VARIABLES + ("ca_astro_sum", "glu_cleft_sum")
_ROWS = {"v_pre_glu": ("glu_v", 1.0), "v_pre_gaba": ("gaba_v", 1.0), "ca_bouton_glu": ("glu_c", 1e-3),
         "ca_bouton_gaba": ("gaba_c", 1e-3), "ip3_bouton_glu": ("glu_ip3", 1e-3),
         "ip3_bouton_gaba": ("gaba_ip3", 1e-3), "ca_er_glu": ("glu_cer", 1e-3), "ca_er_gaba": ("gaba_cer", 1e-3),
         "glu_cleft": ("glu_cleft", 1.0), "gaba_cleft": ("gaba_cleft", 1.0), "psp": ("post_v", 1.0),
         "glu_stored": ("glu_R", 1.0), "glu_free": ("glu_E", 1.0), "gaba_stored": ("gaba_R", 1.0),
         "gaba_free": ("gaba_E", 1.0),
         "ca_astro": ("astro_ca", 1e-3), "ip3_astro": ("astro_ip3", 1e-3), "h_astro": ("astro_h", 1.0)}


def observe(syn: Synapse, y, p, names) -> dict[str, torch.Tensor]:
    """Recorded variables (output units) at state ``y``."""
    out = {}
    if "epsc" in names or "ipsc" in names:
        i_ampa, i_nmda, i_gabaa, i_gabab = syn.currents(y, p)
        out["epsc"], out["ipsc"] = i_ampa + i_nmda, i_gabaa + i_gabab
    for n in names:
        if n in _ROWS:
            row, scale = _ROWS[n]
            out[n] = y[SCHEMA.idx[row]] * scale
    return {n: out[n] for n in names if n in out}


def batch_columns(request, n_batch: int) -> dict[str, torch.Tensor]:
    """Per-member and per-unit parameter values as per-column vectors ``[members * n_units]``."""
    cols = {}
    for name, v in request.per_member.items():
        cols[name] = torch.as_tensor(v, dtype=torch.float64).reshape(-1).repeat_interleave(request.n_units)
    for name, v in request.per_unit.items():
        cols[name] = torch.as_tensor(v, dtype=torch.float64).reshape(-1)
    for name, v in cols.items():
        if v.numel() != n_batch:
            raise ConfigError(f"{name}: {v.numel()} values for {n_batch} members x units")
    return cols


@dataclass
class SynapseState:
    """A batch of synapses in flight: the padded ``[n_state, width]`` state and its stepper's ``clock`` (fixed:
    the step counter, int64 0-d; paced: each column's time and step counter), status codes, and the named sums
    of the last :meth:`SynapseModel.advance` (:data:`STEP_SUMS`)."""

    syn: Synapse
    stepper: object
    y: torch.Tensor
    p: torch.Tensor
    keys: torch.Tensor
    lo: torch.Tensor
    hi: torch.Tensor
    code: torch.Tensor  # int8 [width]
    clock: object  # the stepper's clock (its ``start``)
    members: int
    n_units: int
    sums: dict = field(default_factory=dict)

    @property
    def batch(self) -> int:
        return self.members * self.n_units


def steps_in(duration_s: float, dt_ms: float, what: str = "synapse step") -> int:
    """Whole number of steps of ``dt_ms`` in ``duration_s`` (ConfigError if it is not a multiple)."""
    n = round(duration_s * 1e3 / dt_ms)
    if n < 1 or abs(n * dt_ms - duration_s * 1e3) > 1e-9 * max(1.0, duration_s * 1e3):
        raise ConfigError(f"duration {duration_s:g} s is not a positive multiple of the {what} {dt_ms:g} ms")
    return n


class SynapseModel(DriverBase):
    """The quadripartite synapse as a driver (:mod:`ngvu_torch.models`), model name ``synapse``."""

    name = "synapse"
    axis = "unit"
    submodels = SUBMODELS
    presets = ("paper", "seed")
    variables = VARIABLES
    record_dt_ms = 1.0
    grain_name = "--dt"
    independent_units = True  # a run may be split by unit (ngvu_torch.workers)

    def build(self, params, **option_changes) -> Synapse:
        return Synapse(params, options_for(params.preset, **option_changes))

    def parse_options(self, options: dict) -> dict:
        """Synapse options (:class:`SynapseOptions` fields, e.g. ``noise=False``), checked by name and value."""
        options_for("paper", **options)
        return dict(options)

    def resolved_options(self, params, request) -> dict:
        """Every option of the run (the preset's, with the request's changes), as plain values."""
        return {k: getattr(v, "value", v) for k, v in vars(options_for(params.preset, **request.options)).items()}

    def dt_ms(self, params, request) -> float:
        dt = request.dt_ms or options_for(params.preset, **request.options).default_dt_ms
        Synapse.check_dt(dt)
        return dt

    def grain_ms(self, params, request) -> float:
        return self.dt_ms(params, request)

    def run_costs(self, params, request) -> tuple[float, float, float]:
        """Expected seconds of the run ``(eager, compiled, compile)`` from the measured :data:`EAGER_STEP`,
        :data:`COMPILED_STEP` and :data:`COMPILE_S` (one free core, float64); paced: :func:`paced_costs` and
        :data:`PACED_COMPILE_S`."""
        batch = request.members * request.n_units
        if options_for(params.preset, **request.options).stepping is Stepping.PACED:
            return (*paced_costs(batch, request.duration_s * 1e3), PACED_COMPILE_S)
        n = request.duration_s * 1e3 / self.dt_ms(params, request)
        return n * EAGER_STEP(batch), n * COMPILED_STEP(batch), COMPILE_S

    def auto_compile(self, params, request) -> bool:
        """Compile when it pays (:func:`ngvu_torch.compile_cache.pays` of :meth:`run_costs`): from about
        7.6e3 fixed steps (0.15 s of ``paper``) at small batches; a cold compile costs about :data:`COMPILE_S`."""
        return pays(*self.run_costs(params, request))

    def init(self, params, request) -> SynapseState:
        syn = self.build(params, **request.options)
        dt = self.dt_ms(params, request)
        members, n_units = request.members, request.n_units
        batch = members * n_units
        dev, dtype = request.device, request.dtype
        cols = {k: v for k, v in batch_columns(request, batch).items() if k in syn.param_names} or None
        y = splitting.pad_columns(syn.init_state(batch, dtype=dtype, device=dev, per_batch=cols), batch)
        p = splitting.pad_columns(syn.param_table(batch, cols, dtype=dtype, device=dev), batch)
        if request.compile:  # the table at full width even where no parameter varies per column: a shared
            # [n_param, 1] table is another input shape, so another graph (a second cold compile) for the same
            # width; eager keeps the shared table (its steps dispatch ~12 % faster with [1]-wide parameter rows)
            p = p.expand(-1, y.shape[1]).contiguous()
        keys = splitting.pad_columns(
            rng.stream_keys(request.seed, request.member_ids.to(dev), n_units, syn.n_streams, request.unit_offset),
            batch)
        lo, hi = SCHEMA.bounds(dtype, dev)
        stepper = syn.stepper(dt, request.compile)
        return SynapseState(syn, stepper, y, p, keys, lo, hi, torch.zeros(y.shape[1], dtype=torch.int8, device=dev),
                            stepper.start(y.shape[1], dev), members, n_units)

    def advance(self, state: SynapseState, duration_s: float, inputs=None) -> SynapseState:
        """Step over ``duration_s`` (a multiple of the step); ``state.sums`` holds the sums of this interval."""
        self.check_inputs(inputs, state.members, state.n_units)
        steps_in(duration_s, state.stepper.dt)
        s = state
        s.y, s.code, s.clock, s.sums = s.stepper.interval(s.y, s.code, s.clock, duration_s * 1e3, s.p, s.keys,
                                                          s.lo, s.hi)
        return s

    def windows(self, state: SynapseState, n: int, window_s: float) -> Windows:
        """Step through ``n`` consecutive windows of ``window_s`` (each a multiple of the step) at once; the record
        of each window's end (:class:`~ngvu_torch.integrate.splitting.Windows`; :meth:`at_window` makes it a state).
        A column's path is the one of ``n`` calls of :meth:`advance`, bitwise; paced, the batch takes fewer steps
        (each column goes on into its next window without waiting for the others)."""
        steps_in(window_s, state.stepper.dt)  # a whole number of steps, or a ConfigError
        s = state
        s.y, s.code, s.clock, ahead = s.stepper.windows(s.y, s.code, s.clock, n, window_s * 1e3, s.p, s.keys, s.lo,
                                                        s.hi)
        s.sums = ahead.at(n - 1)[2]
        return ahead

    @staticmethod
    def at_window(state: SynapseState, ahead: Windows, j: int) -> SynapseState:
        """``state`` as it was at the end of window ``j`` of ``ahead`` (its state, codes and that window's sums;
        the clock stays the latest): what :meth:`observe` and the unit read."""
        y, code, sums = ahead.at(j)
        return replace(state, y=y, code=code, sums=sums)

    @staticmethod
    def columns(state: SynapseState, cols: torch.Tensor) -> SynapseState:
        """The batch columns ``cols`` (``[n]`` int64, each a different member) as a batch of their own, ``n``
        members of one unit, padded to a multiple of :data:`~ngvu_torch.integrate.splitting.PAD` with copies of
        the last: its columns are copies (stepping returns new tensors, so the shared rows stay as they are). A
        column's path depends on nothing but its own state, keys and clock (event-paced: its own time; fixed: the
        shared step counter), so it steps here as it would in ``state``."""
        n, width = cols.numel(), state.y.shape[1]
        idx = splitting.pad_columns(cols.to(state.y.device), n)
        take = lambda x: splitting.take_columns(x, idx, width)  # noqa: E731
        clock = tuple(take(c) for c in state.clock) if isinstance(state.clock, tuple) else state.clock
        return SynapseState(state.syn, state.stepper, take(state.y), take(state.p), take(state.keys), state.lo,
                            state.hi, take(state.code), clock, n, 1)

    @staticmethod
    def put_columns(state: SynapseState, part: SynapseState, cols: torch.Tensor) -> None:
        """Write ``part`` (:meth:`columns` of ``cols``, stepped to the time of ``state``) back into the columns
        ``cols`` of ``state``: their state, status, clock and interval sums."""
        n = cols.numel()
        cols = cols.to(state.y.device)
        state.y[:, cols] = part.y[:, :n]
        state.code[cols] = part.code[:n]
        if isinstance(state.clock, tuple):  # event-paced: each column's time and step counter
            for full, own in zip(state.clock, part.clock):
                full[cols] = own[:n]
        for name, v in part.sums.items():
            state.sums[name][cols] = v[:n]

    def observe(self, state: SynapseState, names) -> dict[str, torch.Tensor]:
        shape = (state.members, state.n_units)
        out = observe(state.syn, state.y, state.p, [n for n in names if n not in EVENT_VARIABLES])
        out |= {n: state.sums[n] for n in names if n in EVENT_VARIABLES}
        return {n: out[n][: state.batch].reshape(shape) for n in names}

    def status(self, state: SynapseState) -> torch.Tensor:
        return status.per_member(state.code[: state.batch], state.n_units)
