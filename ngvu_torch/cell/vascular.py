"""The vascular block of the 0D NGVU unit: astrocyte endfoot and perivascular K+, SMC/EC, NO
pathway, cross-bridges and the Kelvin-Voigt wall, composed into one stiff ODE system
dy/dt = f(y; p, inputs) stepped by the batched Rosenbrock step of :mod:`ngvu_torch.integrate.implicit`.

Interface (used by the unit composition, ``ngvu_torch/cell/unit.py``)::

    v = Vascular(params, preset)            # preset: paper | seed | dormanns2015 | dormanns2016
    v.schema                                # StateSchema: names, units, physical ranges (33 rows)
    v.input_names                           # ca_astro (uM), glu_cleft (mM), p_transmural (Pa), wss (Pa),
                                            # k_input (-), cotransport (-): each [batch] or [1],
                                            # time-averaged over the slow step by the caller
    p = v.param_table(batch, per_member=None, dtype=..., device=...)   # [n_param, batch|1]
    y = v.init_state(p, radius_um)          # [n_state, batch]; paper: resting state, R0_pas calibrated
    v.rhs(y, p, inputs)                     # dy/dt per second
    v.step(y, p, inputs, dt_s)              # one L-stable ROS2 step (stable at tens of ms)
    y, status = v.advance(y, p, inputs, dt_s, status)   # step + freeze failed members (status codes)
    v.observables(y)                        # radius (um), ca_smc, ca_ec, ip3_smc, ip3_ec (uM), v_smc, v_ec
                                            # (mV), no_smc, cgmp_smc (uM), f_r (-), k_perivascular (mM)

Missing inputs take :meth:`Vascular.default_inputs` (astrocytic Ca ``smc_ec.ca_astro_rest``, no
glutamate, ``wall.P_T``, no imposed shear stress, no K+ stimulus). The wall shear stress seen by eNOS
is ``wss + nitric_oxide.wss_radius_factor R dP/L``: a coupled network should pass ``wss`` and set the
factor to 0.

Presets differ only in parameter values (``params/presets/*.toml``; docs/vascular.md lists every
difference) and in the initial state: ``paper`` starts at its resting state with R0_pas calibrated so
that the resting radius equals ``radius_um``; ``seed`` starts from the authors' code's ``InitCond.m``;
``dormanns2015``/``dormanns2016`` from the Dormanns ``InitCond.m`` (with the NO switches folded in).
:class:`DormannsProtocol` gives the K+ (and glutamate) stimuli of those papers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..batch import distinct
from ..compile_cache import CompileOrEager
from ..errors import ConfigError
from ..integrate import status as st
from ..integrate.implicit import jacobian, ros2_adaptive
from ..integrate.splitting import PAD, pad_columns, plain, take_columns
from ..params.loader import ParamSet
from ..units import pa_to_mmhg
from . import crossbridge, endfoot, nitric_oxide, smc_ec, wall

SUBMODELS = ("smc_ec", "endfoot", "crossbridge", "wall", "nitric_oxide")
PRESETS = ("paper", "seed", "dormanns2015", "dormanns2016")
INPUT_NAMES = ("ca_astro", "glu_cleft", "p_transmural", "wss", "k_input", "cotransport")
SCHEMA = endfoot.SCHEMA + smc_ec.SCHEMA + crossbridge.SCHEMA + wall.SCHEMA + nitric_oxide.SCHEMA
SWITCHES = ("smc_ec.uptake_astro", "endfoot.bk_cleft", "crossbridge.ca_astro_drive", "wall.constant_area",
            "nitric_oxide.buffer_influx", "nitric_oxide.wss_typos", "nitric_oxide.pde_linear")

# Initial states (state units of :data:`SCHEMA`; radius and R0_pas come from the caller and the table).
# Endfoot ions, width, K_p and w_k: InitCond.m of both the Dormanns (envy-you) and the authors' code.
_ASTRO_IC = {"r_k": 0.061, "n_na_k": 0.99796, "n_k_k": 5.52782, "n_hco3_k": 0.58804, "n_cl_k": 0.32879,
             "n_na_s": 4.301041, "n_k_s": 0.0807, "n_hco3_s": 0.432552, "k_p": 3000.0, "w_k": 0.1815e-3}
# Dormanns 2015/2016 InitCond.m (envy-you); the initial nNOS, eNOS and cGMP are multiplied by the code's
# NO switches in :meth:`Vascular.init_state` (dormanns2016) or set to the no-NO values (dormanns2015).
_DORMANNS_IC = _ASTRO_IC | {
    "ca_smc": 0.1649, "s_smc": 1.361, "v_smc": -50.3, "w_smc": 0.234, "ip3_smc": 0.45,
    "ca_ec": 0.5628, "s_ec": 0.8392, "v_ec": -65.24, "ip3_ec": 1.35, "mp": 0.25, "amp": 0.25, "am": 0.25,
    "ca_n": 1e-4, "nnos": 0.3, "no_n": 0.1, "no_k": 0.1, "no_smc": 0.05, "no_ec": 0.05, "cgmp_smc": 12.0,
    "enos": 0.7, "e_b": 1.0 / 3.0, "e_6c": 1.0 / 3.0}
# dormanns2015: Dormanns 2015 has no NO pathway, so NO, nNOS, eNOS and cGMP start (and stay) at 0 and sGC is
# inactive (E_b = 1; K2 = K5 = 0.5 /s, c_w = 0); Ca_n starts at nitric_oxide.Ca_rest_n.
_DORMANNS2015_NO_IC = {"nnos": 0.0, "no_n": 0.0, "no_k": 0.0, "no_smc": 0.0, "no_ec": 0.0, "cgmp_smc": 0.0,
                       "enos": 0.0, "e_6c": 0.0, "e_b": 1.0}
# The authors' code InitCond.m (seed_ngvu_initial_conditions.toml); the ``seed`` preset starts here.
_AUTHORS_IC = _ASTRO_IC | {
    "ca_smc": 0.1, "s_smc": 0.1, "v_smc": -60.0, "w_smc": 0.1, "ip3_smc": 0.1,
    "ca_ec": 0.1, "s_ec": 0.1, "v_ec": -75.0, "ip3_ec": 0.1, "mp": 0.25, "amp": 0.25, "am": 0.25,
    "ca_n": 0.1, "nnos": 0.29521, "no_n": 0.0907, "no_k": 0.0907, "no_smc": 0.045, "no_ec": 0.045,
    "cgmp_smc": 8.0, "enos": 0.7017, "e_b": 1.0, "e_6c": 0.0}

# Pseudo-transient continuation of the paper rest (:meth:`Vascular._rest`; our numerical choices): L-stable
# steps of dt_k = min(REST_DT0_S REST_DT_GROWTH^k, REST_DT_MAX_S), k < REST_STEPS (about 22 min simulated),
# then the rest must have a relative residual |f|/max(|y|, REST_SCALE_FLOOR) below REST_RESIDUAL and no
# Jacobian eigenvalue with real part above REST_GROWTH_RATE.
REST_STEPS = 120
REST_DT0_S = 0.05  # s, first step
REST_DT_GROWTH = 1.1  # step growth factor
REST_DT_MAX_S = 20.0  # s, largest step
REST_SCALE_FLOOR = 1e-3  # state units, floor of the residual scale
REST_RESIDUAL = 1e-6  # 1/s, largest relative residual of a rest
REST_GROWTH_RATE = 1e-6  # 1/s, largest eigenvalue real part of a stable rest

OBSERVABLES = {
    "radius": ("um", "vessel radius"), "ca_smc": ("uM", "SMC Ca"), "ca_ec": ("uM", "EC Ca"),
    "ip3_smc": ("uM", "SMC IP3"), "ip3_ec": ("uM", "EC IP3"), "v_smc": ("mV", "SMC membrane potential"),
    "v_ec": ("mV", "EC membrane potential"), "no_smc": ("uM", "SMC NO"), "cgmp_smc": ("uM", "SMC cGMP"),
    "f_r": ("1", "active cross-bridge fraction F_r"), "k_perivascular": ("mM", "perivascular K+"),
}


_COMPILED_RHS: dict = {}  # (preset, parameter names) -> compiled right-hand side


@dataclass
class FirstSubsteps:
    """Each column's first accepted ROS2 substep (s) of the last window, the first trial substep of the next
    (:func:`~ngvu_torch.integrate.implicit.ros2_adaptive`'s ``h0``): held by a caller that steps window after
    window (the unit's state), ``[padded batch]``; None before the first window (trial: the whole window)."""

    h: torch.Tensor | None = None


class Vascular:
    """Batched vascular block (see the module docstring for the interface)."""

    schema = SCHEMA
    input_names = INPUT_NAMES
    submodels = SUBMODELS
    rtol = 1e-3  # local error tolerance of the bisection inside one slow step
    # state magnitude (state units) below which the error tolerance is absolute: 1e-3 for open
    # probabilities and myosin/sGC fractions, 1e-6 for everything else
    floor = torch.tensor([1e-3 if n in ("w_smc", "mp", "amp", "am", "e_b", "e_6c") else 1e-6
                          for n in SCHEMA.names], dtype=torch.float64)[:, None]

    def __init__(self, params: ParamSet, preset: str):
        if preset not in PRESETS:
            raise ConfigError(f"unknown vascular preset {preset!r}; allowed: {', '.join(PRESETS)}")
        if params.preset != preset:
            raise ConfigError(f"parameters were loaded for preset {params.preset!r} but the vascular block "
                              f"was asked for preset {preset!r}; load them with preset={preset!r}")
        self.params, self.preset = params, preset
        self.param_names = tuple(n for n in params if n.split(".", 1)[0] in SUBMODELS)
        short = [n.split(".", 1)[1] for n in self.param_names]
        if len(set(short)) != len(short):
            raise ConfigError("vascular parameter short names must be unique across sub-models")
        self._short = tuple(short)
        self._idx = {n: i for i, n in enumerate(self.param_names)}
        self._check(params)
        self.ca_n_pole = nitric_oxide.nnos_pole(params.values("nitric_oxide"))
        self._q_cache = (None, {})
        self._rhs = self.rhs

    def compile(self):
        """``torch.compile`` the right-hand side used by :meth:`step` (static shapes: one compile for the
        state and one for the Jacobian's widened state, about a minute each cold). Shared by every block
        with the same preset and parameter names, so it compiles once per process."""
        key = (self.preset, self.param_names)
        if key not in _COMPILED_RHS:
            def rhs(y, p, inputs):  # the parameter rows by name without the (host-side) cache
                return self.rhs(y, p, inputs, q=dict(zip(self._short, p)))

            _COMPILED_RHS[key] = CompileOrEager(rhs, dynamic=False)  # eager where compiling fails
        self._rhs = _COMPILED_RHS[key]

    # ------------------------------------------------------------------ parameters
    @staticmethod
    def _check(params: ParamSet):
        v = params.value
        for name in SWITCHES:
            if v(name) not in (0.0, 1.0):
                raise ConfigError(f"{name} = {v(name)!r} is a switch; allowed: 0 or 1")
        if v("nitric_oxide.nmda_sign") not in (-1.0, 1.0):
            raise ConfigError(f"nitric_oxide.nmda_sign = {v('nitric_oxide.nmda_sign')!r}; allowed: -1 or +1")
        if v("wall.E_act") < v("wall.E_pas"):
            raise ConfigError(f"wall.E_act = {v('wall.E_act')!r} Pa is below wall.E_pas = {v('wall.E_pas')!r} Pa; "
                              "an activated wall must not be softer than the passive one")
        fmax = v("crossbridge.K3") / (v("crossbridge.K3") + v("crossbridge.K4"))
        if v("crossbridge.F_r_max") < 1.0 and abs(v("crossbridge.F_r_max") - fmax) > 1e-9:
            raise ConfigError(f"crossbridge.F_r_max = {v('crossbridge.F_r_max')!r} is inconsistent with "
                              f"K3/(K3 + K4) = {fmax:g}, the maximum of AMp + AM; allowed: {fmax:g} or 1 (unnormalised)")
        if v("endfoot.R_tot") * 1e6 <= _ASTRO_IC["r_k"]:
            raise ConfigError(f"endfoot.R_tot = {v('endfoot.R_tot')!r} m leaves no synaptic cleft beside the "
                              f"astrocyte width {_ASTRO_IC['r_k']} um; allowed: > {_ASTRO_IC['r_k'] * 1e-6:g} m")
        if v("nitric_oxide.r_l_fixed") == 0.0 and v("nitric_oxide.lumen_radius_scale") == 0.0:
            raise ConfigError("nitric_oxide.r_l_fixed and nitric_oxide.lumen_radius_scale are both 0: the "
                              "luminal NO loss 4 D NO_j/r_l^2 needs r_l > 0")

    def param_table(self, batch: int | None = None, per_member=None, dtype=torch.float64, device="cpu"):
        """``[n_param, batch|1]`` rows in the order of :attr:`param_names` (dotted names in ``per_member``)."""
        return self.params.table(self.param_names, batch, per_member, dtype=dtype, device=device)

    def _q(self, p):
        """Parameter rows by short name (cached for the table last used: the hot loop reuses one ``p``)."""
        if self._q_cache[0] is not p:
            self._q_cache = (p, dict(zip(self._short, p)))
        return self._q_cache[1]

    def row(self, p, name: str):
        """Parameter row of dotted ``name``."""
        return p[self._idx[name]]

    # ------------------------------------------------------------------ inputs
    def default_inputs(self, p) -> dict[str, torch.Tensor]:
        """Resting inputs (shape ``[1]`` or ``[batch]`` like ``p``)."""
        zero = torch.zeros_like(self.row(p, "wall.P_T"))
        return {"ca_astro": self.row(p, "smc_ec.ca_astro_rest"), "glu_cleft": zero,
                "p_transmural": self.row(p, "wall.P_T"), "wss": zero, "k_input": zero, "cotransport": zero}

    def _inputs(self, p, inputs):
        unknown = set(inputs or {}) - set(INPUT_NAMES)
        if unknown:
            raise ConfigError(f"unknown vascular input(s) {sorted(unknown)}; allowed: {', '.join(INPUT_NAMES)}")
        return self.default_inputs(p) | dict(inputs or {})

    # ------------------------------------------------------------------ dynamics
    def rhs(self, y, p, inputs=None, q=None):
        """dy/dt (per second) of the ``[n_state, batch]`` state for inputs held constant
        (``q``: the parameter rows by short name, default from ``p``)."""
        u = self._inputs(p, inputs)
        q = self._q(p) if q is None else q
        s = dict(zip(SCHEMA.names, y))
        c_w = nitric_oxide.bk_shift(s["cgmp_smc"], q)
        radius = s["radius"]
        stress = pa_to_mmhg(u["p_transmural"]) * radius / wall.thickness(radius, q)
        d, j_kir = smc_ec.rates(s, q, s["k_p"], stress, u["ca_astro"], c_w)
        d |= endfoot.rates(s, q, j_kir, u["k_input"], u["cotransport"])
        d |= crossbridge.rates(s, q, s["ca_smc"], u["ca_astro"], s["cgmp_smc"])
        d |= wall.rates(s, q, crossbridge.active_fraction(s, q), u["p_transmural"])
        d |= nitric_oxide.rates(s, q, u["glu_cleft"], s["ca_ec"], radius, u["wss"], q["Farad"], q["R_gas"])
        return torch.stack([d[n].expand(y.shape[1:]) for n in SCHEMA.names])

    def step(self, y, p, inputs=None, dt_s: float = 0.05, clamp_radius: bool = False, rtol: float | None = None,
             hold_no=None, substeps: FirstSubsteps | None = None):
        """One L-stable ROS2 step of ``dt_s`` seconds with the inputs held (time-averaged) over it.

        Columns whose ROS2 error estimate exceeds ``rtol`` (default :attr:`rtol`, relative to
        |y| + :attr:`floor` in state units) or that would leave their physical range take shorter
        substeps (:func:`ngvu_torch.integrate.implicit.ros2_adaptive`). ``clamp_radius`` holds R fixed;
        ``hold_no`` (bool ``[batch]``) holds Ca_n and nNOS of those columns; ``substeps`` (:class:`FirstSubsteps`)
        gives each column's first trial substep and takes this step's first accepted ones. The batch is padded to a
        multiple of :data:`~ngvu_torch.integrate.splitting.PAD` columns (every column through the same
        vectorised kernel path), so a column's result does not depend on the batch size (chunk invariance)."""
        batch = y.shape[1]
        if batch % PAD:
            pad = lambda x: pad_columns(x, batch) if torch.is_tensor(x) and x.dim() else x  # noqa: E731
            u = {k: pad(torch.as_tensor(v)) for k, v in (inputs or {}).items()} or None
            out = self.step(pad(y), pad(p), u, dt_s, clamp_radius, rtol, None if hold_no is None else pad(hold_no),
                            substeps)
            return out[:, :batch]
        rtol = self.rtol if rtol is None else rtol
        u = self._inputs(p, inputs)
        width = y.shape[1]
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ConfigError(f"vascular step dt_s = {dt_s!r} s; allowed: a finite step > 0 s")
        for name, val in u.items():
            if val.numel() not in (1, width):
                raise ConfigError(f"vascular input {name} has {val.numel()} values for a batch of {width}; "
                                  f"allowed: 1 or {width}")
        keep = torch.ones(len(SCHEMA), 1, dtype=y.dtype, device=y.device)
        keep[SCHEMA.idx["radius"]] = 0.0 if clamp_radius else 1.0
        if hold_no is not None:
            rows = torch.zeros_like(keep)
            rows[[SCHEMA.idx["ca_n"], SCHEMA.idx["nnos"]]] = 1.0
            keep = keep * (1.0 - rows * hold_no.to(y.dtype))

        def f(z, cols=None):  # the columns cols (None: all) of the parameter, input and keep rows
            k = take_columns(keep, cols, width)
            return (self._rhs(z, take_columns(p, cols, width), {n: take_columns(v, cols, width) for n, v in u.items()})
                    * (k if z.dim() == 2 else k[:, None, :]))

        def error_ratio(y0, y1, err):
            ratio = (err.abs() / (rtol * (y1.abs() + self.floor.to(y1)))).amax(dim=0)
            ratio = torch.where(self.status(y1) == st.OK, ratio, torch.full_like(ratio, math.inf))
            return torch.where(self.status(y0) == st.OK, ratio, torch.zeros_like(ratio))

        ca_n = SCHEMA.idx["ca_n"]
        q = self._q(p)
        drive, decay = nitric_oxide.ca_n_drive(q, u["glu_cleft"], q["Farad"], q["R_gas"])
        moves = keep[ca_n]  # 0 where Ca_n is held

        def exact(y0, y1, err, hs, cols):  # Ca_n: linear with the glutamate held (nitric_oxide.ca_n_exact)
            y1[ca_n] = nitric_oxide.ca_n_exact(y0[ca_n], take_columns(drive, cols, width),
                                               take_columns(decay, cols, width), hs * take_columns(moves, cols, width))
            err[ca_n] = 0.0
            return y1, err

        h0 = None if substeps is None else substeps.h
        if isinstance(self._rhs, CompileOrEager):  # compiled: its graph was traced outside inference mode
            y1, first = ros2_adaptive(f, y, dt_s, error_ratio, h0=h0, exact=exact)
        else:
            with torch.inference_mode():  # eager: ~25 % less dispatch, the same bits (splitting.plain)
                y1, first = ros2_adaptive(f, y, dt_s, error_ratio, h0=h0, exact=exact)
            y1, first = plain(y1, first)
        if substeps is not None:
            substeps.h = first
        return y1

    def status(self, y):
        """Per-column status codes (:mod:`ngvu_torch.integrate.status`) of ``y``: non-finite, out of the
        schema ranges, or NO_POLE where neuronal Ca is at/below the nNOS activation pole
        (:func:`nitric_oxide.nnos_pole`)."""
        lo, hi = SCHEMA.bounds(y.dtype, y.device)
        code = st.check_state(y, lo, hi)
        pole = (y[SCHEMA.idx["ca_n"]] <= self.ca_n_pole) & (code == st.OK)
        return torch.where(pole, torch.full_like(code, st.NO_POLE), code)

    def advance(self, y, p, inputs, dt_s, status, substeps: FirstSubsteps | None = None):
        """Step, then freeze every column with a fatal status (its state stays at the last good value);
        ``substeps``: the first substeps carried from window to window (:class:`FirstSubsteps`).

        A column whose neuronal Ca reaches the nNOS activation pole (only the authors' wrong-signed NMDA
        current gets there) gets NO_POLE: its step is redone from the window start with Ca_n and nNOS
        held at their values there, and they stay held. The authors' loose-tolerance solver steps
        across the pole with a path-dependent nNOS (notes 4.3); the radius does not depend on it."""
        hold = status == st.NO_POLE
        h0 = None if substeps is None else substeps.h
        y_new = self.step(y, p, inputs, dt_s, hold_no=hold, substeps=substeps)
        new = self.status(y_new)
        # a crossing also where it drove other states out of range (nNOS at the pole): the redo holds them
        crossed = (y_new[SCHEMA.idx["ca_n"]] <= self.ca_n_pole) & ~hold & ~st.fatal(status)
        if bool(crossed.any()):
            hold = hold | crossed
            if substeps is not None:  # the redo starts from the same trial substeps (the other columns: same bits)
                substeps.h = h0
            y_new = self.step(y, p, inputs, dt_s, hold_no=hold, substeps=substeps)
            redone = self.status(y_new)
            new = torch.where(crossed & (redone == st.OK), torch.full_like(redone, st.NO_POLE), redone)
        status = st.merge(status, new)
        return torch.where(st.fatal(status), y, y_new), status

    def observables(self, y, p=None) -> dict[str, torch.Tensor]:
        """Recorded quantities (see :data:`OBSERVABLES` for units); ``p`` only matters for per-member F_r_max."""
        s = SCHEMA.as_dict(y)
        q = self._q(self.param_table(dtype=y.dtype, device=y.device) if p is None else p)
        out = {k: s[k] for k in ("radius", "ca_smc", "ca_ec", "ip3_smc", "ip3_ec", "v_smc", "v_ec", "no_smc", "cgmp_smc")}
        out["f_r"] = crossbridge.active_fraction(s, q)
        out["k_perivascular"] = s["k_p"] * 1e-3
        return out

    # ------------------------------------------------------------------ initial state
    def init_state(self, p, radius_um, inputs=None):
        """Initial ``[n_state, batch]`` state for units of initial/segment radius ``radius_um`` (um)."""
        r = torch.as_tensor(radius_um, dtype=p.dtype, device=p.device).reshape(-1)
        if r.numel() == 0 or not bool(torch.isfinite(r).all()) or bool((r <= 0).any()):
            bad = r[~torch.isfinite(r) | (r <= 0)]
            raise ConfigError(f"radius_um = {float(bad[0]) if bad.numel() else 'empty'!r}: every unit needs a "
                              "finite radius > 0 um")
        batch = max(r.numel(), p.shape[1])
        ic = dict(_AUTHORS_IC if self.preset == "seed" else _DORMANNS_IC)
        if self.preset == "dormanns2015":  # no NO pathway: no sGC activity, K2 = K5 = 0.5, c_w = 0
            ic |= _DORMANNS2015_NO_IC | {"ca_n": self.params.value("nitric_oxide.Ca_rest_n")}
        elif self.preset == "dormanns2016":  # the code's nNOS/eNOS/cGMP switches
            nos_n = (self.row(p, "nitric_oxide.V_maxNOS") > 0).to(p.dtype)
            nos_j = ((self.row(p, "nitric_oxide.K_dis") + self.row(p, "nitric_oxide.g_max")) > 0).to(p.dtype)
            ic |= {"nnos": _DORMANNS_IC["nnos"] * nos_n, "enos": _DORMANNS_IC["enos"] * nos_j,
                   "cgmp_smc": _DORMANNS_IC["cgmp_smc"] * torch.maximum(nos_n, nos_j)}
        ic |= {"radius": r.expand(batch), "r0_pas": self.row(p, "wall.R0_pas")}
        y = SCHEMA.stack({k: torch.as_tensor(v, dtype=p.dtype, device=p.device).expand(batch)
                          for k, v in ic.items()}, batch, dtype=p.dtype, device=p.device)
        if self.preset == "paper":  # the rest and its calibration are always found in float64, once per distinct
            # unit (state, parameters, inputs): a column's rest depends on nothing else
            y, p64 = y.double(), p.double().expand(-1, batch)
            u = {k: torch.as_tensor(v, dtype=torch.float64, device=p.device).expand(batch)
                 for k, v in (inputs or {}).items()}
            first, inverse = distinct(torch.cat([y, p64, *(u[k][None] for k in sorted(u))]).T)
            rest = self._rest(y[:, first], p64[:, first], {k: v[first] for k, v in u.items()}, first)
            y = rest[:, inverse].to(p.dtype)
        return y

    def _rest(self, y, p, inputs, units: torch.Tensor):
        """Resting state at the given radius: clamp R, relax the rest to steady state by L-stable steps of
        growing length (pseudo-transient continuation), then calibrate R0_pas (:func:`wall.calibrated_r0_pas`);
        ``units``: the batch index of each column (for the errors)."""
        u = self._inputs(p, inputs)
        for k in range(REST_STEPS):
            y = self.step(y, p, u, min(REST_DT0_S * REST_DT_GROWTH**k, REST_DT_MAX_S), clamp_radius=True,
                          rtol=math.inf)
        f = self.rhs(y, p, u)
        f[SCHEMA.idx["radius"]] = 0.0
        scale = y.abs().clamp_min(REST_SCALE_FLOOR)
        res = (f.abs() / scale).max(dim=0).values
        if not bool(torch.isfinite(y).all()) or bool((res > REST_RESIDUAL).any()):
            b = int(torch.argmax(torch.nan_to_num(res, nan=math.inf)))
            raise ConfigError(f"paper preset: no steady resting state for unit {int(units[b])} (relative residual "
                              f"{float(res[b]):.3g} /s); the parameters (e.g. smc_ec.J_PLC = "
                              f"{float(self.row(p, 'smc_ec.J_PLC').reshape(-1)[b]):g} uM/s) give an oscillating or "
                              "unstable rest, which cannot be calibrated to the segment radius")
        q = self._q(p)
        s = SCHEMA.as_dict(y)
        y = y.clone()
        y[SCHEMA.idx["r0_pas"]] = wall.calibrated_r0_pas(
            s["radius"], crossbridge.active_fraction(s, q), u["p_transmural"].expand_as(s["radius"]), q)
        # an L-stable march can settle on an unstable equilibrium: require linear stability of the rest
        jac = jacobian(lambda z: self.rhs(z, p, u), y)[1]
        keep = [i for i, n in enumerate(SCHEMA.names) if n != "r0_pas"]
        growth = torch.linalg.eigvals(jac[:, keep][:, :, keep]).real.amax(dim=1)
        if bool((growth > REST_GROWTH_RATE).any()):
            b = int(torch.argmax(growth))
            raise ConfigError(f"paper preset: the resting state of unit {int(units[b])} is unstable (growth rate "
                              f"{float(growth[b]):.3g} /s, e.g. vasomotion for smc_ec.J_PLC = "
                              f"{float(self.row(p, 'smc_ec.J_PLC').reshape(-1)[b]):g} uM/s); a resting radius "
                              "cannot be calibrated to the segment radius")
        return y


def smooth_pulse(t, t_on, t_off, ramp):
    """Dormanns/de Kock smooth pulse: (tanh((t - t_on)/ramp) - tanh((t - t_off)/ramp))/2."""
    return 0.5 * (math.tanh((t - t_on) / ramp) - math.tanh((t - t_off) / ramp))


class DormannsProtocol:
    """Stimulus protocols of Dormanns et al. 2015 and 2016 (envy-you ``getRef.m``).

    Neuronal K+ input f(t): Ostby gamma pulse F_input 30 x (1 - x)^4 x, x = (t - t0)/10 s on
    [t0, t0 + 10 s]; f = -F_input on (t0 + L, t0 + 10 s + L); co-transporters on from t0 to
    t0 + 10 s + L (smooth pulse, 0.5 ms ramps). 2015: t0 = 200 s, L = 200 s. 2016: t0 = 400 s,
    L = 200 s, plus cleft glutamate 1846 uM as a smooth pulse over [400, 600] s (ramp ``glu_ramp_s``;
    the 2016 ramp is not in the available code, 1 s is our choice). Inputs are averaged over each
    step with ``n_sub`` midpoint samples.
    """

    def __init__(self, year: int, f_input: float = 2.5, glu_uM: float = 1846.0, glu_ramp_s: float = 1.0,
                 n_sub: int = 16):
        if year not in (2015, 2016):
            raise ConfigError(f"Dormanns protocol year {year!r}; allowed: 2015, 2016")
        self.t0, self.length = (200.0, 200.0) if year == 2015 else (400.0, 200.0)
        self.year, self.f_input, self.glu_mm, self.glu_ramp, self.n_sub = year, f_input, glu_uM * 1e-3, glu_ramp_s, n_sub

    def point(self, t: float) -> dict[str, float]:
        t0, t1 = self.t0, self.t0 + 10.0
        if t0 <= t <= t1:
            x = (t - t0) / 10.0
            f = self.f_input * 30.0 * (1.0 - x) ** 4 * x
        elif t0 + self.length < t < t1 + self.length:
            f = -self.f_input
        else:
            f = 0.0
        out = {"k_input": f, "cotransport": smooth_pulse(t, t0, t1 + self.length, 5e-4)}
        if self.year == 2016:
            out["glu_cleft"] = self.glu_mm * smooth_pulse(t, 400.0, 600.0, self.glu_ramp)
        return out

    def window(self, t: float, dt: float, like: torch.Tensor) -> dict[str, torch.Tensor]:
        """Inputs averaged over [t, t + dt], as tensors shaped like ``like``."""
        pts = [self.point(t + (k + 0.5) * dt / self.n_sub) for k in range(self.n_sub)]
        return {k: torch.full_like(like, sum(x[k] for x in pts) / self.n_sub) for k in pts[0]}
