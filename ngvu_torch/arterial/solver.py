"""The batched 1D-0D arterial model: assembly, time stepping, periodicity, recording (cgs inside).

:class:`ArterialModel` puts the pieces together for a batch of members: MUSCL-Hancock on all vessels
(scheme.py), the node solve for junctions, inflow and outlets (junctions.py), RCR outlets
(windkessel.py) and the inflow (inflow.py). :func:`simulate` runs beats until the beat-to-beat
relative change of p and Q at every outlet is below ``tol`` and returns the last beat in mmHg and
cm^3/s. Each member has its own CFL-controlled step (dt = T / n, n a multiple of the samples per
beat, from the largest (|u| + c)/dx of its previous beat), its own beat count, and is frozen once
periodic, so a member's result does not depend on the batch it runs in. One beat is :func:`beat` on
a :class:`BeatLoop` (:func:`start` at t = 0, :func:`result` the last beat); :func:`run` loops over it
until periodic, the arterial driver (driver.py) by whole beats.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch
from tqdm.auto import tqdm

from ..errors import ConfigError
from ..integrate import status as st
from ..params import load_params
from ..units import dyncm2_to_mmhg, mmhg_to_dyncm2
from .inflow import HalfSineInflow
from .junctions import NodeCoupling
from .network import Network, load_network, member_vessels
from .scheme import MusclHancock, PackedGrid
from .steady import linear_steady_state
from .tube_law import area, pressure, wave_speed
from .windkessel import Windkessels

SITES = ("inlet", "mid", "outlet")
# largest sampled node-balance residual (relative to the member's largest end flow) before
# SOLVER_FAILURE; converged solves sit at ~1e-10 (float64) and ~1e-4 (float32, round-off)
NEWTON_TOL = {torch.float64: 1e-3, torch.float32: 1e-2}
# arterial.toml values that may differ per member (ArterialModel); the period is the beat of the loop
PER_MEMBER = ("rho", "poisson_ratio", "haematocrit", "mu_plasma", "p_venous", "qmax", "systole_fraction", "cfl")


@dataclass
class StepFlows:
    """Boundary flows of one step (cm^3/s): inflow [B], outlet Q* and venous outflow [B, n_terminals],
    and the external node flows q0 + q1 P of the node balance [B, n_nodes] (junctions.py)."""

    q_in: torch.Tensor
    q_term: torch.Tensor
    q_venous: torch.Tensor
    q0: torch.Tensor
    q1: torch.Tensor


@dataclass
class State:
    u: torch.Tensor  # [B, 2, slots] (A, Q) per slot
    star: torch.Tensor  # [B, 2, E] boundary (A*, Q*) of every vessel end: starts, then ends
    p_node: torch.Tensor  # [B, n_nodes] node pressures of the last solve
    pc: torch.Tensor  # [B, n_terminals] Windkessel compliance pressures

    def where(self, keep: torch.Tensor, other: "State") -> "State":
        """``other`` for members where ``keep`` [B] is False, self elsewhere."""
        m = keep.view(-1, 1, 1)
        return State(torch.where(m, self.u, other.u), torch.where(m, self.star, other.star),
                     torch.where(m[:, 0], self.p_node, other.p_node), torch.where(m[:, 0], self.pc, other.pc))


class ArterialModel:
    """A batch of members on one network. ``outlets="rcr"`` or ``"matched"`` (R1 = Z0 to p = 0).

    ``arterial`` holds the arterial.toml values (floats); the ones in :data:`PER_MEMBER` may instead be
    ``[B]`` tensors, one value per member (the period, the beat of the loop, is shared). Vessel v gets
    ``max(min_cells, round(L_v cells_per_cm))`` cells. ``compile=True`` fuses the step with
    ``torch.compile`` (a one-off compilation of about a minute; several times faster per step).
    """

    def __init__(self, net: Network, arterial: dict, members: int = 1, factors=None, cells_per_cm: float = 1.0,
                 inflow=None, outlets: str = "rcr", newton_iters: int = 2, min_cells: int = 1, compile: bool = False,
                 dtype=torch.float64, device="cpu"):
        per = {k: torch.as_tensor(v, dtype=torch.float64).cpu().reshape(-1) for k, v in arterial.items()
               if torch.is_tensor(v)}
        for k, v in per.items():
            if k not in PER_MEMBER:
                raise ConfigError(f"per-member arterial.{k}: not allowed; allowed: "
                                  f"{', '.join(f'arterial.{n}' for n in PER_MEMBER)}")
            if v.numel() != members:
                raise ConfigError(f"per-member arterial.{k}: {v.numel()} values; allowed: one per member ({members})")
        cfl = per.get("cfl", torch.tensor([arterial["cfl"]], dtype=torch.float64))
        bad_cfl = [x for x in cfl.tolist() if not 0.0 < x <= 1.0]
        if bad_cfl:
            raise ConfigError(f"arterial.cfl = {bad_cfl[0]!r}; MUSCL-Hancock is stable for 0 < CFL <= 1")
        if not (cells_per_cm > 0 and math.isfinite(cells_per_cm)):
            raise ConfigError(f"cells_per_cm = {cells_per_cm!r}; must be > 0")
        if outlets not in ("rcr", "matched"):
            raise ConfigError(f"outlets = {outlets!r}; allowed: rcr, matched")
        if members < 1:
            raise ConfigError(f"members = {members!r}; must be >= 1")
        self.net, self.members, self.dtype, self.device = net, members, dtype, device
        kw = dict(dtype=dtype, device=device)
        self.cfl, self.newton_iters = per.get("cfl", arterial["cfl"]), newton_iters  # float or [B] (CPU)
        sine = {k: per[k].to(**kw) if k in per else arterial[k] for k in ("qmax", "systole_fraction")}
        self.inflow = inflow or HalfSineInflow(sine["qmax"], arterial["period"], sine["systole_fraction"])
        self.period = self.inflow.period
        col = arterial | {k: v.view(-1, 1) for k, v in per.items()}  # per-member values as [B, 1] columns
        mv = member_vessels(net, col, members, factors, dtype, device)
        if torch.is_tensor(mv.rho):
            mv.rho = mv.rho.to(**kw)
        self.mv = mv
        self.grid = g = PackedGrid(net.length, cells_per_cm, min_cells)
        self.kappa_slot = g.per_slot(mv.kappa)
        self.scheme = MusclHancock(g, self.kappa_slot, g.per_slot(mv.friction))
        self.dx_slot = g.per_slot(g.dx).to(dtype=dtype, device=device)
        nv = net.n_vessels
        node = torch.cat([net.inlet_node, net.outlet_node])
        degree = torch.bincount(node, minlength=net.n_nodes)
        both = lambda x: torch.cat([x, x], dim=1)  # noqa: E731
        self.coupling = NodeCoupling(
            node=node.to(device), sign=torch.cat([-torch.ones(nv), torch.ones(nv)]).to(dtype=dtype, device=device),
            kinetic=(degree[node] >= 2).to(dtype=dtype, device=device), n_nodes=net.n_nodes,
            a0=both(mv.a0), g0=both(mv.g0), c0=both(mv.c0), rho=mv.rho)
        self.term_end = (nv + net.terminals).to(device)
        self.term_node = net.outlet_node[net.terminals].to(device)
        pv = mmhg_to_dyncm2(col["p_venous"]) if outlets == "rcr" else 0.0
        self.p_venous = pv = pv.to(**kw) if torch.is_tensor(pv) else pv
        pv_t = pv if torch.is_tensor(pv) else torch.full((members, 1), pv, dtype=dtype, device=device)
        z0 = mv.z0[:, net.terminals]
        if outlets == "rcr":
            self.wk = Windkessels.from_totals(mv.rt, mv.ct, z0, pv_t, net.terminals + 1)
        else:
            self.wk = Windkessels(z0, torch.zeros_like(z0), mv.ct, pv_t)
        self._step = torch.compile(self._step_tensors, dynamic=False) if compile else self._step_tensors

    # ---- states -------------------------------------------------------------------------------
    def initial_state(self, kind: str = "steady", q_in: torch.Tensor | None = None) -> State:
        """``steady``: the linear steady solution (steady.py) at inflow ``q_in`` [B] (default the
        mean inflow); ``rest``: A = A0, Q = 0, p_c = 0 (the reference code's start)."""
        mv, g, net = self.mv, self.grid, self.net
        b = self.members
        if kind == "rest":
            a_v, q_v = mv.a0, torch.zeros_like(mv.a0)
            u = torch.stack([g.per_slot(a_v), g.per_slot(q_v)], dim=1)
            star = torch.stack([torch.cat([a_v, a_v], 1), torch.cat([q_v, q_v], 1)], dim=1)
            zeros = torch.zeros(b, net.n_nodes, dtype=self.dtype, device=self.device)
            return State(u, star, zeros, torch.zeros_like(mv.rt))
        if kind != "steady":
            raise ConfigError(f"init = {kind!r}; allowed: steady, rest")
        q_in = self.inflow.mean * mv.inflow_scale if q_in is None else q_in
        p_node, q_v = linear_steady_state(net, mv, q_in, self.p_venous)
        p_in, p_out = p_node[:, net.inlet_node], p_node[:, net.outlet_node]
        # cell centres x/L in (0, 1), per slot (ghost values are overwritten before use)
        idx = torch.arange(g.n_slots) - torch.repeat_interleave(g.ghost_first, g.n_cells + 2)
        xi = ((idx - 0.5) / g.per_slot(g.n_cells)).to(dtype=self.dtype, device=self.device)
        p_slot = g.per_slot(p_in) + (g.per_slot(p_out) - g.per_slot(p_in)) * xi
        u = torch.stack([area(p_slot, g.per_slot(mv.a0), g.per_slot(mv.g0)), g.per_slot(q_v)], dim=1)
        a_ends = torch.cat([area(p_in, mv.a0, mv.g0), area(p_out, mv.a0, mv.g0)], 1)
        star = torch.stack([a_ends, torch.cat([q_v, q_v], 1)], dim=1)
        q_t = q_v[:, net.terminals]
        return State(u, star, p_node, self.p_venous + self.wk.r2 * q_t)

    # ---- one step -----------------------------------------------------------------------------
    def step(self, s: State, t_half: torch.Tensor, dt: torch.Tensor):
        """Advance all members by their ``dt`` [B, 1]; the inflow is evaluated at ``t_half`` [B].

        Returns the new state and :class:`StepFlows` (cm^3/s) over the step.
        """
        u, star, p, pc, *flows = self._step(s.u, s.star, s.p_node, s.pc, t_half, dt)
        return State(u, star, p, pc), StepFlows(*flows)

    def _step_tensors(self, u, star, p_node, pc, t_half, dt):
        cp = self.coupling
        q_in = self.inflow(t_half) * self.mv.inflow_scale
        q0 = torch.zeros_like(p_node)
        q1 = torch.zeros_like(p_node)
        q0[:, self.net.inflow_node] = q_in
        w0, w1, wa, wb = self.wk.boundary_terms(pc, dt)
        q0[:, self.term_node] = w0
        q1[:, self.term_node] = w1
        p_new = []

        def boundary(a_end, q_end):
            c = wave_speed(a_end, cp.a0, cp.c0)
            w = q_end / a_end + cp._sign4 * c
            a, q, p = cp.solve(w, star[:, 0], p_node, q0, q1, self.newton_iters)
            p_new.append(p)
            return a, q

        u, star = self.scheme.step(u, dt, star, boundary)
        q_term = star[:, 1, self.term_end]
        pc, q_ven = self.wk.advance(pc, q_term, wa, wb, dt)
        return u, star, p_new[0], pc, q_in, q_term, q_ven, q0, q1

    def max_speed(self, s: State) -> torch.Tensor:
        """max over real cells of (|u| + c)/dx per member [B] (1/s)."""
        a, q = s.u[:, 0], s.u[:, 1]
        c = (1.5 * self.kappa_slot * a.sqrt()).sqrt()
        lam = ((q / a).abs() + c) / self.dx_slot
        return torch.where(self.grid.real.to(self.device), lam, torch.zeros_like(lam)).amax(dim=1)

    def sites(self, s: State):
        """Flow (cm^3/s) and pressure (mmHg) at inlet, mid and outlet of every vessel ``[B, V, 3]``."""
        nv, mv, g = self.net.n_vessels, self.mv, self.grid
        a_mid = 0.5 * (s.u[:, 0, g.mid[0]] + s.u[:, 0, g.mid[1]])
        q_mid = 0.5 * (s.u[:, 1, g.mid[0]] + s.u[:, 1, g.mid[1]])
        a = torch.stack([s.star[:, 0, :nv], a_mid, s.star[:, 0, nv:]], dim=2)
        q = torch.stack([s.star[:, 1, :nv], q_mid, s.star[:, 1, nv:]], dim=2)
        p = pressure(a, mv.a0.unsqueeze(2), mv.g0.unsqueeze(2))
        return q, dyncm2_to_mmhg(p)


@dataclass
class ArterialResult:
    """Last periodic beat of every member (see :func:`simulate`)."""

    time: np.ndarray  # [S] s from the start of the last beat
    flow: torch.Tensor  # [B, V, 3, S] cm^3/s at SITES
    pressure: torch.Tensor  # [B, V, 3, S] mmHg
    outlet_vessels: np.ndarray  # [n_terminals] 1-based vessel numbers
    mean_outlet_flow: torch.Tensor  # [B, n_terminals] cm^3/s, beat mean of Q* (exact step sums)
    q0_vessel37: torch.Tensor  # [B] periodic beat mean at the outlet of vessel 37 (or the last vessel)
    q0_vessel37_from_start: torch.Tensor  # [B] mean from t = 0
    beats: torch.Tensor  # [B] beats simulated
    converged: torch.Tensor  # [B] bool, change < tol
    rel_change: torch.Tensor  # [B] last beat-to-beat relative change at the outlets
    status: torch.Tensor  # [B] int8 codes of ngvu_torch.integrate.status
    steps_per_beat: torch.Tensor  # [B] of the last beat
    cfl_max: torch.Tensor  # [B] largest sampled Courant number
    history: list = field(default_factory=list)  # per beat: rel change [B]

    @property
    def q0_waveform(self) -> torch.Tensor:
        """Q(t) at the outlet of vessel 37 over the last beat [B, S] (cm^3/s)."""
        return self.flow[:, 36 if self.flow.shape[1] > 36 else -1, 2]


def _rel_change(new, old):
    """max over outlets and {Q, p} of ||new - old||_inf / ||new||_inf, per member."""
    num = (new - old).abs().amax(dim=-1)
    den = new.abs().amax(dim=-1).clamp_min(1e-30)
    return (num / den).flatten(1).amax(dim=1)


def simulate(network: Network | str | None = None, *, members: int = 1, overrides=None, factors=None,
             beats: int = 30, tol: float = 1e-3, cells_per_cm: float = 1.0, init: str = "steady",
             inflow=None, windkessel: str = "calibrated", outlets: str = "rcr", samples_per_beat: int = 100,
             min_beats: int = 2, compile: bool = False, dtype=torch.float64, device="cpu",
             progress: bool = False) -> ArterialResult:
    """Run ``members`` realisations until periodic (or ``beats`` beats) and return the last beat.

    ``overrides``: dotted ``arterial.NAME`` values (see params/arterial.toml); ``factors``: per-member
    multiplicative factors (network.FACTORS) of the table values; ``inflow``: an inflow object (default
    the half sine of the parameters). Bad input raises :class:`ConfigError` before any work.
    """
    if not (isinstance(beats, int) and beats >= 1):
        raise ConfigError(f"beats = {beats!r}; must be an integer >= 1")
    if not (tol > 0):
        raise ConfigError(f"tol = {tol!r}; must be > 0")
    if not (isinstance(samples_per_beat, int) and samples_per_beat >= 4):
        raise ConfigError(f"samples_per_beat = {samples_per_beat!r}; must be an integer >= 4")
    net = network if isinstance(network, Network) else load_network(network, windkessel)
    arterial = load_params(["arterial"], overrides=overrides).values("arterial")
    model = ArterialModel(net, arterial, members, factors, cells_per_cm, inflow, outlets, compile=compile,
                          dtype=dtype, device=device)
    return run(model, beats=beats, tol=tol, init=init, samples_per_beat=samples_per_beat, min_beats=min_beats,
               progress=progress)


@dataclass
class BeatLoop:
    """The beat loop in flight (:func:`start`, :func:`beat`, :func:`result`): the state, the last beat's
    samples and the per-member bookkeeping. ``running`` members take the next beat; the others (periodic
    or failed) are frozen with their last beat. Tensors are ``[B, ...]``; ``running``, ``flow``,
    ``pressure``, ``mean_outlet_flow``, ``vol37``, ``lam_max``, ``cfl_max`` on the model's device, the
    rest on the CPU."""

    s: State
    samples: int  # S, samples per beat
    t37: int  # terminal index of vessel 37 (or the last terminal)
    running: torch.Tensor  # [B] bool
    status: torch.Tensor  # [B] int8 codes of ngvu_torch.integrate.status
    n_beats: torch.Tensor  # [B] int64, beats simulated
    flow: torch.Tensor  # [B, V, 3, S] cm^3/s at SITES over the last beat
    pressure: torch.Tensor  # [B, V, 3, S] mmHg
    mean_outlet_flow: torch.Tensor  # [B, n_terminals] cm^3/s, beat mean of Q* (exact step sums)
    rel_change: torch.Tensor  # [B] float64, last beat-to-beat relative change (inf before the first beat)
    converged: torch.Tensor  # [B] bool
    vol37: torch.Tensor  # [B] float64, cm^3 through the outlet of vessel 37 since t = 0
    lam_max: torch.Tensor  # [B] 1/s, largest (|u| + c)/dx of the last beat (+2 %; initial state +10 %)
    cfl_max: torch.Tensor  # [B] largest sampled Courant number
    steps: torch.Tensor  # [B] int64, time steps of the last beat
    history: list = field(default_factory=list)  # per beat: rel change [B] (NaN for frozen members)
    beat: int = 0  # beats taken by the loop; the next beat starts at t = beat T


def start(model: ArterialModel, init: str = "steady", samples_per_beat: int = 100) -> BeatLoop:
    """The beat loop at t = 0 from :meth:`ArterialModel.initial_state` ``init``."""
    b, S, dev, dt_ = model.members, samples_per_beat, model.device, model.dtype
    s = model.initial_state(init)
    nv, nt = model.net.n_vessels, model.net.terminals.numel()
    flow = torch.zeros(b, nv, 3, S, dtype=dt_, device=dev)
    t37 = model.net.terminal_index(37) if model.net.n_vessels >= 37 and 36 in model.net.terminals else nt - 1
    return BeatLoop(
        s=s, samples=S, t37=t37, running=torch.ones(b, dtype=torch.bool, device=dev),
        status=torch.zeros(b, dtype=torch.int8), n_beats=torch.zeros(b, dtype=torch.int64), flow=flow,
        pressure=torch.zeros_like(flow), mean_outlet_flow=torch.zeros(b, nt, dtype=dt_, device=dev),
        rel_change=torch.full((b,), math.inf, dtype=torch.float64), converged=torch.zeros(b, dtype=torch.bool),
        vol37=torch.zeros(b, dtype=torch.float64, device=dev), lam_max=model.max_speed(s) * 1.1,
        cfl_max=torch.zeros(b, dtype=dt_, device=dev), steps=torch.zeros(b, dtype=torch.int64))


def beat(model: ArterialModel, loop: BeatLoop, tol: float, min_beats: int = 2) -> BeatLoop:
    """One beat of every running member (in place; returns ``loop``).

    Member k takes n_k = m_k S steps of dt_k = T / n_k, m_k = ceil(T lam_k / (CFL S)) from the largest
    (|u| + c)/dx of its previous beat, and records the sites every m_k steps. At the end of the beat:
    the beat-mean outlet flows (exact step sums), the statuses (NONFINITE, OUT_OF_RANGE for an area
    <= 0, SOLVER_FAILURE for a node-balance residual above :data:`NEWTON_TOL`), the relative change of
    Q and p at every outlet against the previous beat (:func:`_rel_change`); a member is frozen once
    the change is below ``tol`` after at least ``min_beats`` beats (``tol = 0``: never) or it failed.
    """
    b, S, T, dev, dt_ = model.members, loop.samples, model.period, model.device, model.dtype
    nt, t37 = model.net.terminals.numel(), loop.t37
    s, running, flow, pres = loop.s, loop.running, loop.flow, loop.pressure
    lam = torch.nan_to_num(loop.lam_max, nan=1.0, posinf=1.0).clamp_min(1e-12).cpu().double()
    m = torch.ceil(T * lam / (model.cfl * S)).to(torch.int64).clamp_min(1)  # steps per sample
    loop.steps = torch.where(running.cpu(), m * S, loop.steps)
    dt = (T / (m * S).double()).to(dtype=dt_, device=dev).view(b, 1)
    m_list, run_list = m.tolist(), running.cpu().tolist()
    n_max = max(mi * S for mi, r in zip(m_list, run_list) if r)
    uniform = all(r for r in run_list) and len(set(m_list)) == 1
    n_own = (m * S).to(dev)
    old_flow, old_pres = flow.clone(), pres.clone()
    vol_out = torch.zeros(b, nt, dtype=dt_, device=dev)
    lam_beat = torch.zeros(b, dtype=dt_, device=dev)
    res_beat = torch.zeros(b, dtype=dt_, device=dev)
    t0 = loop.beat * T
    for j in range(n_max):
        rec = [k for k in range(b) if run_list[k] and j % m_list[k] == 0 and j < m_list[k] * S]
        if rec:
            q_s, p_s = model.sites(s)
            lam_s = model.max_speed(s)
            if uniform:
                flow[..., j // m_list[0]], pres[..., j // m_list[0]] = q_s, p_s
                lam_beat = torch.maximum(lam_beat, lam_s)
            else:
                for k in rec:
                    flow[k, ..., j // m_list[k]], pres[k, ..., j // m_list[k]] = q_s[k], p_s[k]
                    lam_beat[k] = torch.maximum(lam_beat[k], lam_s[k])
        t_half = t0 + (j + 0.5) * dt[:, 0]
        new, fl = model.step(s, t_half, dt)
        q_term = fl.q_term
        if rec:  # node balance of this solve, relative to the member's largest end flow
            res = model.coupling.residual(new.star[:, 1], new.p_node, fl.q0, fl.q1).abs().amax(1)
            res = res / new.star[:, 1].abs().amax(1).clamp_min(1e-30)
            res_beat[rec] = torch.maximum(res_beat[rec], res[rec])
        if uniform:
            s = new
            vol_out += dt * q_term
            loop.vol37 += (dt[:, 0] * q_term[:, t37]).double()
        else:
            act = running & (j < n_own)
            s = new.where(act, s)
            w = dt * act.view(b, 1)
            vol_out += w * q_term
            loop.vol37 += (w[:, 0] * q_term[:, t37]).double()
    # end of beat: bookkeeping per running member
    loop.s = s
    was = running.cpu()
    loop.mean_outlet_flow = torch.where(running.view(b, 1), vol_out / T, loop.mean_outlet_flow)
    loop.cfl_max = torch.where(running, torch.maximum(loop.cfl_max, lam_beat * dt[:, 0]), loop.cfl_max)
    loop.lam_max = torch.where(running, lam_beat * 1.02, loop.lam_max)
    loop.n_beats = torch.where(was, loop.n_beats + 1, loop.n_beats)
    a_real = s.u[:, 0][:, model.grid.real.to(dev)]
    finite = torch.isfinite(s.u).flatten(1).all(1) & torch.isfinite(s.pc).all(1)
    bad = (~finite).cpu() & was
    neg = (a_real.amin(1) <= 0).cpu() & was & ~bad
    status = torch.where(bad, torch.tensor(st.NONFINITE, dtype=torch.int8), loop.status)
    status = torch.where(neg, torch.tensor(st.OUT_OF_RANGE, dtype=torch.int8), status)
    fail = (res_beat > NEWTON_TOL.get(dt_, 1e-2)).cpu() & was & ~bad & ~neg
    loop.status = torch.where(fail, torch.tensor(st.SOLVER_FAILURE, dtype=torch.int8), status)
    tv = model.net.terminals.to(dev)
    r = _rel_change(torch.stack([flow[:, tv, 2], pres[:, tv, 2]], 1),
                    torch.stack([old_flow[:, tv, 2], old_pres[:, tv, 2]], 1)).cpu().double()
    r = torch.where(torch.isfinite(r), r, torch.full_like(r, math.inf))
    loop.rel_change = torch.where(was, r, loop.rel_change)
    loop.history.append(torch.where(was, r, torch.full_like(r, math.nan)))
    done = was & (loop.rel_change < tol) & (loop.n_beats >= min_beats)
    loop.converged |= done
    loop.running = running & ~(done | bad | neg | fail).to(dev)
    loop.beat += 1
    return loop


def result(model: ArterialModel, loop: BeatLoop) -> ArterialResult:
    """The last beat of every member and its bookkeeping (see :class:`ArterialResult`); a member that
    finished its beats without converging gets the non-fatal status NOT_PERIODIC."""
    S, T = loop.samples, model.period
    status = torch.where((loop.status == st.OK) & ~loop.converged.cpu(),
                         torch.tensor(st.NOT_PERIODIC, dtype=torch.int8), loop.status)
    t_total = loop.n_beats.to(torch.float64) * T
    return ArterialResult(
        time=np.arange(S) * T / S, flow=loop.flow, pressure=loop.pressure,
        outlet_vessels=(model.net.terminals + 1).numpy(), mean_outlet_flow=loop.mean_outlet_flow,
        q0_vessel37=loop.mean_outlet_flow[:, loop.t37], q0_vessel37_from_start=loop.vol37.cpu() / t_total,
        beats=loop.n_beats, converged=loop.converged, rel_change=loop.rel_change, status=status,
        steps_per_beat=loop.steps, cfl_max=loop.cfl_max.cpu(), history=loop.history)


def run(model: ArterialModel, beats: int, tol: float, init: str = "steady", samples_per_beat: int = 100,
        min_beats: int = 2, progress: bool = False) -> ArterialResult:
    """The beat loop of :func:`simulate` on an assembled model: :func:`beat` until no member runs or
    ``beats`` beats."""
    loop = start(model, init, samples_per_beat)
    bar = tqdm(range(beats), desc="arterial beats", unit="beat", disable=not progress)
    for _ in bar:
        was = loop.running.cpu()
        beat(model, loop, tol, min_beats)
        bar.set_postfix(rel_change=f"{float(loop.rel_change[was].max()) if bool(was.any()) else 0:.2e}")
        if not bool(loop.running.any()):
            break
    return result(model, loop)
