"""Oxygen transport in the vessels and the tissue, three presets (pO2 in Pa as the unknown).

Vessel vertex i (control volume: the half-segments at i, volume V_i = sum_e pi R_e^2 L_e / 2) and
tissue cell c (volume V), content C in "content units" (``paper``/``secomb``: cm^3 O2 per cm^3;
``seed``: pO2 units, Pa, as in the released code):

    d/dt [sum_e V_e/2 C_e(P_i)] + sum_e upwind(Q_e C_e(P)) + sum_e D_v alpha_b pi R_e^2 / L_e (P_i - P_j)
        + sum_(h at i) sum_c k_h W_hc (P_i - P3_c) + [outlet] |b_i| C(P_i) = [inlet] b_i C(P_in)
    V alpha_t dP3_c/dt + sum_f (D alpha)_t |f|/h (P3_c - P3_f) - sum_h k_h W_hc (P_(i(h)) - P3_c)
        + V M0 P3_c / (P3_c + P0) = 0

    C_e(P) = alpha_b P + C0 H_e S(P),  S = P^n / (P^n + P50^n)      (:mod:`.haemoglobin`)
    k_h = 1 / (1 / p_wall + 2 pi R0_e K(2 R_e))                        (per wall area of half h)

W_hc is the averaging operator of :mod:`.coupling` (surface area of half-segment h in cell c, from
R0), so sum_c k_h W_hc = (L_e/2) / K(D_e) with the intravascular resistance alone: the wall flux per
length is (P_blood - mean tissue pO2 on the wall) / K(D) as in Secomb's GreensV4.
Q_e, b_i are the flows and boundary fluxes of the pressure solve (:mod:`.flow`) or prescribed
(:mod:`.prescribed`), upwinded on the content (monotone: no pO2 below 0 or above P_in).

Presets (:data:`PRESETS`, parameters in ``params/oxygen_<preset>.toml`` and ``params/micro.toml``):

* ``paper`` (default): Hill binding, K(D), no axial vessel diffusion, rat cortical consumption,
  tissue (D alpha) from the released code's D_t and a stated solubility, inflow 75 mmHg.
* ``secomb``: Secomb's GreensV4 set for brain99 (P50 38, n 3, C0 0.5, alpha_b 3.1e-5, D alpha 6e-10,
  M0 2.5e-3, P0 10.5, H_D 0.4, inflow 50 mmHg, K(D)).
* ``seed``: what the released code computes (dissolved O2 in pO2 units, C = P, wall permeability
  P_v, D_v = 5e-5 m^2/s, consumption m P/(P + K) in Pa/s); ``hill=True`` is its haemoglobin switch
  (C = P + beta S(P), beta = C0 H_D / alpha_b, Secomb's binding values). Its budgets are reported in
  cm^3 O2/s through alpha_b = 3.1e-5 /mmHg.

Implicit Euler (dt = 0.1 s default) and the steady problem are solved by Newton's method (with
pseudo-transient continuation where haemoglobin binds); each Newton system by batched BiCGSTAB
(:mod:`.linalg`) to an Eisenstat-Walker forcing tolerance (inexact Newton, :meth:`OxygenTransport._newton`).
The scheme conserves O2 exactly: delivered = consumed + outflow + change of content up to the Newton
tolerance (:meth:`OxygenTransport.budget`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from tqdm import tqdm

from ..errors import ConfigError
from ..units import MMHG_TO_PA
from . import haemoglobin as hb
from .flow import CoupledFlow
from .linalg import BatchedMatrix, BlockJacobi, Pattern, SeparableInverse, bicgstab

PRESETS = ("paper", "seed", "secomb")
PRESET_SUBMODELS = ("oxygen_paper", "oxygen_secomb")  # parameter files of the paper and secomb presets
CM_TO_M = 1e-2
ETA_MAX = 0.1  # largest relative Krylov residual of a Newton system (Eisenstat-Walker forcing)
GAMMA = 0.9  # Eisenstat-Walker choice 2: eta_k = GAMMA (|F_k| / |F_(k-1)|)^2


def resolve_preset(preset: str | None, hill: bool = False) -> str:
    """The oxygen preset of a run: ``preset``, or when None ``seed`` if ``hill`` else ``paper``;
    ``hill`` is the haemoglobin switch of the seed preset only."""
    if preset is None:
        return "seed" if hill else "paper"
    if preset not in PRESETS:
        raise ConfigError(f"oxygen preset {preset!r}; allowed: {', '.join(PRESETS)}")
    if hill and preset != "seed":
        raise ConfigError(f"hill = true with oxygen preset {preset!r}: hill is the haemoglobin switch of the seed "
                          f"preset ({preset} binds haemoglobin already); allowed: hill with seed only")
    return preset


@dataclass(frozen=True)
class OxygenParams:
    """O2 constants in SI with pO2 in Pa; "content" is cm^3 O2/cm^3 (paper, secomb) or Pa (seed)."""

    preset: str
    alpha_blood: float  # content / Pa
    hb_capacity: float  # content per unit haematocrit (C0; seed --hill: C0 / alpha_b in Pa)
    hb_haematocrit: float  # H_D where no per-segment value is given
    hill: bool
    p50: float  # Pa
    hill_n: float
    alpha_tissue: float  # content / Pa
    d_alpha_tissue: float  # content m^2 / (s Pa)
    d_vessel: float  # m^2/s
    p_wall: float  # m/s, wall permeability of the dissolved O2 (inf: none)
    resistance_scale: float  # factor on K(D) (0: none)
    m0: float  # content / s
    p0: float  # Pa
    po2_inlet: float  # Pa
    m3_o2_per_content: float  # m^3 O2 per (content x m^3): reports budgets in volumes of O2

    @classmethod
    def from_params(cls, ps, preset: str | None = None, hill: bool = False) -> "OxygenParams":
        """The constants of ``preset`` (:func:`resolve_preset`) from the parameter set ``ps``; a preset
        file that ``ps`` does not hold is read with its packaged values."""
        preset = resolve_preset(preset, hill)
        if preset == "seed":
            v = ps.values("micro")
            alpha = v["alpha_blood"] / MMHG_TO_PA  # 1/Pa
            return cls("seed", 1.0, v["hb_capacity"] / alpha, v["hb_haematocrit"], hill, v["hill_p50"] * MMHG_TO_PA,
                       v["hill_n"], 1.0, v["d_tissue"], v["d_vessel"], v["p_wall"], 0.0, v["m_o2"], v["k_o2"],
                       v["po2_inlet"], alpha)
        name = f"oxygen_{preset}"
        v = ps.values(name)
        if not v:
            from ..params.loader import load_params

            v = load_params([name]).values(name)
        per_mmhg = 1 / MMHG_TO_PA
        return cls(preset, v["alpha_blood"] * per_mmhg, v["hb_capacity"], v["hb_haematocrit"], True,
                   v["p50"] * MMHG_TO_PA, v["hill_n"], v["alpha_tissue"] * per_mmhg,
                   v["d_alpha_tissue"] * CM_TO_M**2 * per_mmhg, v["d_vessel"], math.inf, v["resistance_scale"],
                   v["m0"], v["p0"] * MMHG_TO_PA, v["po2_inlet"] * MMHG_TO_PA, 1.0)

    def content(self, p: torch.Tensor, capacity) -> tuple[torch.Tensor, torch.Tensor]:
        """Blood content C(P) (content units) and dC/dP for bound-O2 capacity ``capacity`` = C0 H_D."""
        if not self.hill:
            return self.alpha_blood * p, torch.full_like(p, self.alpha_blood)
        return hb.content(p, self.alpha_blood, capacity, self.p50, self.hill_n)

    def uptake(self, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Michaelis-Menten consumption per volume M0 P/(P + P0) (content/s) and its derivative."""
        p = p.clamp_min(0)
        return self.m0 * p / (p + self.p0), self.m0 * self.p0 / (p + self.p0) ** 2


@dataclass
class OxygenState:
    po2_vessel: torch.Tensor  # [B, n_nodes] Pa
    po2_tissue: torch.Tensor  # [B, n_cells] Pa
    newton_iterations: int
    krylov_iterations: int
    converged: torch.Tensor | None = None  # [B] bool: the member's Newton solves converged (None: not solved)


class OxygenTransport:
    """Assembly and Newton/BiCGSTAB solves of the O2 problem for given flows (shared pattern).

    ``haematocrit`` [n_seg] (e.g. from a Secomb file) replaces the preset's uniform H_D."""

    def __init__(self, flow: CoupledFlow, params: OxygenParams, haematocrit=None):
        self.flow, self.p = flow, params
        net, grid = flow.net, flow.grid
        n1, n3 = flow.n1, grid.n_cells
        self.n1, self.n = n1, n1 + n3
        i, j = net.edges[:, 0], net.edges[:, 1]
        half = flow.coupling.half.tocoo()
        hnode = net.edges.reshape(-1)[half.row]  # vertex of each half-level entry
        tr, tc, tv = grid.tpfa(params.d_alpha_tissue)
        ij, ji = np.concatenate([i, j, i, j]), np.concatenate([i, i, j, j])
        # entry blocks: [advection 4E | diffusion 4E | vessel diag n1 | tissue diag n3 | exchange 4H | tpfa]
        rows = [ij, ij, np.arange(n1), n1 + np.arange(n3), hnode, hnode, n1 + half.col, n1 + half.col, n1 + tr]
        cols = [ji, np.concatenate([i, j, j, i]), np.arange(n1), n1 + np.arange(n3),
                hnode, n1 + half.col, hnode, n1 + half.col, n1 + tc]
        self.pattern = Pattern(np.concatenate(rows), np.concatenate(cols), self.n)
        e4, nh = 4 * net.n_segments, len(half.data)
        inv = self.pattern.inverse.to(flow.device)
        k = 2 * e4
        self._inv_adv, self._inv_diff = inv[:e4], inv[e4:k]
        self._inv_vdiag, self._inv_tdiag = inv[k:k + n1], inv[k + n1:k + n1 + n3]
        self._inv_exch = inv[k + n1 + n3:k + n1 + n3 + 4 * nh]
        self._adv_rows = torch.as_tensor(ij, device=flow.device)
        self._adv_cols = torch.as_tensor(ji, device=flow.device)
        full = np.zeros(inv.numel())
        full[k + n1 + n3 + 4 * nh:] = tv
        self._shared = self.pattern.coalesce(flow._t(full)[None])
        self._half_w = flow._t(half.data)  # [H] m^2
        self._half_seg = torch.as_tensor(half.row // 2, device=flow.device)
        self._half_cell = torch.as_tensor(half.col, device=flow.device)
        self.tissue_inverse = SeparableInverse(tuple(grid.axis_operator(d) for d in range(3)),
                                               params.d_alpha_tissue * grid.cell_volume, flow.dtype, flow.device)
        self.cell_volume = grid.cell_volume
        self.lengths = flow.lengths
        self.r0 = flow._t(net.radii)
        hd = np.full(net.n_segments, params.hb_haematocrit) if haematocrit is None else np.asarray(haematocrit)
        if hd.shape != (net.n_segments,):
            raise ConfigError(f"oxygen: haematocrit has shape {hd.shape}; allowed: ({net.n_segments},) per segment")
        self.haematocrit = hd
        cap = flow._t(params.hb_capacity * hd)  # [E] C0 H_e
        self._cap_adv = torch.cat([cap, cap, cap, cap])
        # capacity at each vertex for its outlet/inlet flux: that of its (boundary) segment
        cap_node = np.zeros(n1)
        cap_node[net.edges.reshape(-1)] = np.repeat(params.hb_capacity * hd, 2)
        self._cap_node = flow._t(cap_node)
        self._cap = cap

    # -- radii-dependent pieces ------------------------------------------------------------------
    def vessel_volume(self, radii: torch.Tensor, weight: torch.Tensor | None = None) -> torch.Tensor:
        """Vertex control volumes sum_e pi R^2 L / 2 (m^3), [B, n1]; with ``weight`` [E] the weighted sum."""
        v = torch.pi * radii**2 * self.lengths / 2
        if weight is not None:
            v = v * weight
        e = torch.as_tensor(self.flow.net.edges, device=radii.device)
        return radii.new_zeros(radii.shape[0], self.n1).index_add_(1, e[:, 0], v).index_add_(1, e[:, 1], v)

    def exchange_coefficient(self, radii: torch.Tensor) -> torch.Tensor:
        """Wall exchange per wall area k_e = 1 / (1/p_wall + 2 pi R0 K(2R)) (content m/(s Pa)), [B, E]."""
        resist = 1.0 / self.p.p_wall if self.p.p_wall > 0 else math.inf
        if self.p.resistance_scale > 0:
            k_d = hb.intravascular_resistance(2 * radii * 1e6)
            resist = resist + self.p.resistance_scale * 2 * torch.pi * self.r0 * k_d
        return 1.0 / (resist + torch.zeros_like(radii))

    def operators(self, sol, radii: torch.Tensor) -> "_Operators":
        """State-independent parts for the flows of ``sol`` (anything with ``flow`` [B, E] and
        ``boundary_flux`` [B, n1], m^3/s): linear operator (diffusion, exchange, tissue diffusion),
        advection (acting on C(P)), outlet rates |b_i| and inlet sources b_i C(P_in)."""
        if sol.flow.shape[0] != radii.shape[0]:
            raise ConfigError(f"oxygen: flow solution has {sol.flow.shape[0]} members, radii {radii.shape[0]}")
        q = sol.flow
        qp, qm = q.clamp_min(0), (-q).clamp_min(0)
        # rows [i, j, i, j], cols [i, i, j, j]: F_e = Q+ C_i - Q- C_j leaves i, enters j
        adv = torch.cat([qp, -qp, -qm, qm], dim=1)
        g = self.p.d_vessel * self.p.alpha_blood * torch.pi * radii**2 / self.lengths
        diff = torch.cat([g, g, -g, -g], dim=1)
        kw = self.exchange_coefficient(radii)[:, self._half_seg] * self._half_w  # [B, H]
        exch = torch.cat([kw, -kw, -kw, kw], dim=1)
        lin = self._shared.expand(radii.shape[0], -1).clone().index_add_(1, self._inv_diff, diff)
        lin.index_add_(1, self._inv_exch, exch)
        tissue_exchange = kw.new_zeros(kw.shape[0], self.n - self.n1).index_add_(1, self._half_cell, kw)
        b = sol.boundary_flux
        c_in, _ = self.p.content(torch.full_like(b, self.p.po2_inlet), self._cap_node)
        return _Operators(lin, BatchedMatrix(self.pattern, lin), adv, (-b).clamp_min(0), b.clamp_min(0) * c_in,
                          tissue_exchange, self.vessel_volume(radii), self.vessel_volume(radii, self._cap))

    def _vessel_content(self, ops: "_Operators", p1: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """O2 held by each vertex's control volume sum_e V_e/2 C_e(P_i) (content x m^3) and its derivative."""
        if not self.p.hill:
            return ops.volume * self.p.alpha_blood * p1, ops.volume * self.p.alpha_blood
        s, ds = hb.saturation(p1, self.p.p50, self.p.hill_n)
        return ops.volume * self.p.alpha_blood * p1 + ops.cap_volume * s, ops.volume * self.p.alpha_blood + \
            ops.cap_volume * ds

    def _advect(self, ops: "_Operators", p1: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Upwind advection at every vertex [B, n1] and the entries' dC/dP [B, 4E]."""
        cont, dcont = self.p.content(p1[:, self._adv_cols], self._cap_adv)
        return torch.zeros_like(p1).index_add_(1, self._adv_rows, ops.adv_entries * cont), dcont

    def residual(self, c, ops: "_Operators", step: "_Step | None" = None) -> torch.Tensor:
        """Residual [B, n] (content units x m^3/s) of the steady (``step`` None) or implicit-Euler equations."""
        n1 = self.n1
        p1, p3 = c[:, :n1], c[:, n1:]
        cont, _ = self.p.content(p1, self._cap_node)
        res = (ops.lin @ c[..., None])[..., 0]
        res[:, :n1] += self._advect(ops, p1)[0] + ops.outlet * cont - ops.source
        res[:, n1:] += self.cell_volume * self.p.uptake(p3)[0]
        if step is not None:
            res[:, :n1] += (self._vessel_content(ops, p1)[0] - step.old_vessel) / step.dt
            res[:, n1:] += self.cell_volume * self.p.alpha_tissue * (p3 - step.old_tissue) / step.dt
        return res

    def jacobian(self, c, ops: "_Operators", step: "_Step | None" = None):
        """Jacobian (BatchedMatrix) and the tissue diagonal beyond the grid operator [B, n3]."""
        n1 = self.n1
        p1, p3 = c[:, :n1], c[:, n1:]
        _, dcont = self.p.content(p1, self._cap_node)
        vdiag, tdiag = ops.outlet * dcont, self.cell_volume * self.p.uptake(p3)[1]
        if step is not None:
            vdiag = vdiag + self._vessel_content(ops, p1)[1] / step.dt
            tdiag = tdiag + self.cell_volume * self.p.alpha_tissue / step.dt
        jac = ops.lin_values.clone().index_add_(1, self._inv_adv, ops.adv_entries * self._advect(ops, p1)[1])
        jac.index_add_(1, self._inv_vdiag, vdiag).index_add_(1, self._inv_tdiag, tdiag)
        return BatchedMatrix(self.pattern, jac), tdiag + ops.tissue_exchange

    def _newton(self, c, ops, step=None, rtol=1e-11, max_newton=60, live=None):
        """Damped inexact Newton: per member the step is halved until the weighted residual decreases;
        pO2 is kept in [0, inlet value] (maximum principle of the continuous problem). Returns the iterate,
        the Newton and Krylov iterations and ``converged`` [B] (bool): a member whose residual turns non-finite,
        or that has not converged after ``max_newton`` iterations, stops there with ``converged`` False and
        keeps its last iterate, so that the rest of the batch goes on (the drivers give it the status
        ``SOLVER_FAILURE``); members with ``live`` False ([B] bool, e.g. frozen by an earlier failure) are not
        solved, keep ``c`` and have ``converged`` False.

        Each Newton system is solved only as far as the next step needs (Eisenstat & Walker 1996, choice 2):
        BiCGSTAB stops at the relative residual eta_k = GAMMA (|F_k| / |F_(k-1)|)^2, safeguarded by
        GAMMA eta_(k-1)^2 where that exceeds 0.1, at most ETA_MAX and at least ``1e-3 rtol`` (and 1e-13); the
        iteration stays quadratic while the early solves take a few Krylov steps instead of ~25. A member stops
        (keeps its iterate) once its relative change d_k is below ``rtol``, or, after a full step, once the
        error estimate of the iterate, theta / (1 - theta) d_k with the contraction theta = d_k / d_(k-1)
        (Hairer & Wanner, Solving ODEs II, IV.8), is; this spares the last solve that would only confirm the
        change. Every quantity is the member's own, so its result does not depend on how many iterations the
        other members of the batch need (chunk invariance)."""
        krylov = 0
        lo, hi = 0.0, self.p.po2_inlet
        weight = None  # fixed for the whole solve so that the merit function is one function
        res = self.residual(c, ops, step)
        solved = torch.ones(c.shape[0], dtype=torch.bool, device=c.device) if live is None else live
        failed = solved & ~torch.isfinite(res).all(dim=1)
        live = solved & ~failed
        floor = max(1e-3 * rtol, 1e-13)
        eta = torch.full((c.shape[0], 1), ETA_MAX, dtype=c.dtype, device=c.device)
        last = torch.full((c.shape[0],), math.inf, dtype=c.dtype, device=c.device)  # d_(k-1)
        it = 0
        while bool(live.any()) and it < max_newton:
            it += 1
            jac, tdiag = self.jacobian(c, ops, step)
            pre = BlockJacobi.build(jac, self.n1, self.tissue_inverse, tdiag)
            if weight is None:
                weight = jac.diagonal().abs().rsqrt()
            rhs = -torch.where(live[:, None], res, 0.0)[..., None]  # a stopped member: zero, no Krylov work
            dc, info = bicgstab(jac, pre, rhs, weight, rtol=eta.clamp_min(floor))
            krylov += info.iterations
            dc = dc[..., 0]
            merit = (res * weight).norm(dim=1)
            lam = torch.ones_like(merit)
            for _ in range(12):
                trial = (c + lam[:, None] * dc).clamp(lo, hi)
                r_new = self.residual(trial, ops, step)
                merit_new = (r_new * weight).norm(dim=1)
                worse = (merit_new > merit) & live
                if not bool(worse.any()):
                    break
                lam = torch.where(worse, 0.5 * lam, lam)
            change = (trial - c).abs().amax(dim=1) / trial.abs().amax(dim=1).clamp_min(1e-300)
            c, res = torch.where(live[:, None], trial, c), torch.where(live[:, None], r_new, res)
            theta = change / last
            estimate = torch.where((lam == 1) & (theta < 1) & last.isfinite(), theta / (1 - theta) * change, math.inf)
            broken = live & ~torch.isfinite(r_new).all(dim=1)
            failed = failed | broken
            live = live & ~((change < rtol) | (estimate < rtol) | broken)
            last = torch.where(lam == 1, change, math.inf)
            ratio = (merit_new / merit.where(merit > 0, 1.0))[:, None]
            safeguard = GAMMA * eta**2
            eta = torch.where(safeguard > 0.1, torch.maximum(GAMMA * ratio**2, safeguard), GAMMA * ratio**2)
            eta = eta.clamp_max(ETA_MAX)
        return c, it, krylov, solved & ~(failed | live)

    def time_terms(self, c, ops: "_Operators", dt: float) -> "_Step":
        """Old contents of an implicit-Euler step of length ``dt`` from the state ``c`` [B, n]."""
        return _Step(dt, self._vessel_content(ops, c[:, : self.n1])[0], c[:, self.n1:])

    def step(self, c, ops, dt: float, rtol: float = 1e-10, live=None):
        """One implicit-Euler step: (new state, Newton iterations, Krylov iterations, converged [B]; ``live`` as
        :meth:`_newton`)."""
        return self._newton(c, ops, self.time_terms(c, ops, dt), rtol=rtol, live=live)

    def steady(self, sol, radii: torch.Tensor, rtol: float = 1e-11) -> OxygenState:
        """Steady pO2 for the flows of ``sol``.

        Without haemoglobin: Newton from zero (a sub-solution; the uptake is concave). With the
        S-shaped Hill content plain Newton can cycle, so pseudo-transient continuation is used:
        implicit Euler steps with dt doubling from 0.1 s to 1e6 s, then Newton on the steady problem.
        A member whose solve fails (:meth:`_newton`) stops there: ``converged`` False.
        """
        radii = self.flow.check_radii(radii)
        ops = self.operators(sol, radii)
        c = radii.new_zeros(radii.shape[0], self.n)
        its = krylov = 0
        ok = torch.ones(radii.shape[0], dtype=torch.bool, device=radii.device)
        if self.p.hill:
            for dt in 0.1 * 2.0 ** np.arange(24):
                c, it, kr, ok = self.step(c, ops, float(dt), rtol=1e-6, live=ok)
                its, krylov = its + it, krylov + kr
        c, it, kr, ok = self._newton(c, ops, rtol=rtol, live=ok)
        return OxygenState(c[:, : self.n1], c[:, self.n1:], its + it, krylov + kr, ok)

    def transient(self, sol, radii: torch.Tensor, duration: float, dt: float = 0.1,
                  record_every: int = 1, start: OxygenState | None = None, progress: bool = False,
                  rtol: float = 1e-10, live=None):
        """Implicit Euler from ``start`` (zero pO2 by default); returns times, [T, B, n] states and ``converged``
        [B] (bool): a member whose step fails stops there (keeps that state; :meth:`_newton`), as do members with
        ``live`` [B] False from the start; both have ``converged`` False."""
        if not (dt > 0 and duration >= dt):
            raise ConfigError(f"--duration {duration} / dt {dt}: need dt > 0 and duration >= dt")
        radii = self.flow.check_radii(radii)
        ops = self.operators(sol, radii)
        c = (radii.new_zeros(radii.shape[0], self.n) if start is None
             else torch.cat([start.po2_vessel, start.po2_tissue], dim=1))
        steps = int(round(duration / dt))
        times, states = [], []
        ok = torch.ones(c.shape[0], dtype=torch.bool, device=c.device) if live is None else live
        for k in tqdm(range(1, steps + 1), desc="oxygen", disable=not progress):
            c, _, _, ok = self.step(c, ops, dt, rtol=rtol, live=ok)
            if k % record_every == 0 or k == steps:
                times.append(k * dt)
                states.append(c)
        return np.array(times), torch.stack(states), ok

    def budget(self, c: torch.Tensor, ops: "_Operators", old: torch.Tensor | None = None,
               dt: float | None = None) -> dict[str, torch.Tensor]:
        """O2 budget per member in m^3 O2/s for the state ``c`` [B, n]: ``delivered`` (inflow), ``consumed``,
        ``outflow`` and, for an implicit-Euler step of ``dt`` from ``old``, ``storage`` (change of the
        vessel and tissue content per time). Conservation: delivered = consumed + outflow + storage."""
        n1, scale = self.n1, self.p.m3_o2_per_content
        cont, _ = self.p.content(c[:, :n1], self._cap_node)
        out = {"delivered": ops.source.sum(dim=1), "consumed": self.cell_volume * self.p.uptake(c[:, n1:])[0].sum(1),
               "outflow": (ops.outlet * cont).sum(dim=1)}
        if old is not None:
            vessel = self._vessel_content(ops, c[:, :n1])[0] - self._vessel_content(ops, old[:, :n1])[0]
            tissue = self.cell_volume * self.p.alpha_tissue * (c[:, n1:] - old[:, n1:])
            out["storage"] = (vessel.sum(dim=1) + tissue.sum(dim=1)) / dt
        return {k: v * scale for k, v in out.items()}

    def balance(self, state: OxygenState, sol, radii: torch.Tensor) -> dict[str, torch.Tensor]:
        """Steady O2 budget (:meth:`budget`) of ``state`` for the flows of ``sol``."""
        ops = self.operators(sol, self.flow.check_radii(radii))
        return self.budget(torch.cat([state.po2_vessel, state.po2_tissue], dim=1), ops)


def tissue_statistics(po2_mmhg: torch.Tensor, inside: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Per member [B] statistics of tissue pO2 (mmHg) over the cells where ``inside`` [n3] is True:
    mean, SD (population), min, max, 5/10/50/90/95th percentiles (linear interpolation), fraction
    of the cells below 1, 5 and 10 mmHg."""
    x = po2_mmhg if inside is None else po2_mmhg[:, inside]
    q = torch.quantile(x, torch.tensor([0.05, 0.10, 0.50, 0.90, 0.95], dtype=x.dtype, device=x.device), dim=1)
    out = {"mean": x.mean(1), "sd": x.std(1, correction=0), "min": x.amin(1), "max": x.amax(1)}
    out |= {f"p{k}": q[i] for i, k in enumerate((5, 10, 50, 90, 95))}
    out |= {f"below_{t}": (x < t).to(x.dtype).mean(1) for t in (1, 5, 10)}
    return out


STATISTICS = ("mean", "sd", "min", "max", "p5", "p10", "p50", "p90", "p95", "below_1", "below_5", "below_10")


def vessel_mean(po2: torch.Tensor, net) -> torch.Tensor:
    """Length-weighted mean vessel pO2 [B] (weights: the half-segment lengths at each vertex)."""
    w = np.zeros(net.n_nodes)
    np.add.at(w, net.edges.ravel(), np.repeat(net.lengths / 2, 2))
    return (po2 * torch.as_tensor(w / w.sum(), dtype=po2.dtype, device=po2.device)).sum(-1)


@dataclass
class _Operators:
    lin_values: torch.Tensor  # [B, nnz] diffusion + exchange + tissue TPFA
    lin: BatchedMatrix
    adv_entries: torch.Tensor  # [B, 4E] upwind advection entries (act on C(P))
    outlet: torch.Tensor  # [B, n1] |b_i| at outflow nodes
    source: torch.Tensor  # [B, n1] b_i C(P_in) at inflow nodes
    tissue_exchange: torch.Tensor  # [B, n3] sum of k W per cell
    volume: torch.Tensor  # [B, n1] vertex control volumes (m^3)
    cap_volume: torch.Tensor  # [B, n1] sum_e V_e/2 C0 H_e


@dataclass
class _Step:
    dt: float
    old_vessel: torch.Tensor  # [B, n1] vertex O2 content at the start of the step
    old_tissue: torch.Tensor  # [B, n3] tissue pO2 at the start of the step
