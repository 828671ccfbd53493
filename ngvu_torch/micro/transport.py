"""Oxygen transport in the vessels and the tissue (pO2 in Pa as the transported variable).

Vessel vertex i (volume V_i = sum_e pi R_e^2 L_e / 2) and tissue cell c (volume V):

    V_i dC(P_i)/dt + sum_e upwind(Q_e C(P)) + sum_e D_v pi R_e^2 / L_e (P_i - P_j)
        + P_v sum_c W_ic (P_i - P3_c) + [outlet] |b_i| C(P_i) = [inlet] b_i C(P_in)
    V dP3_c/dt + sum_f D_t |f|/h (P3_c - P3_f) - P_v sum_i W_ic (P_i - P3_c) + V m P3_c / (P3_c + K) = 0

with the flows Q_e and boundary fluxes b_i of the pressure solve, W the averaging operator,
inlet value P_in (75 mmHg) at the inflow vessels and zero-gradient (upwind) outflow. Without
haemoglobin C(P) = P (the released code: dissolved O2 only, in pO2 units). With ``hill=True``
the blood content in pO2 units is C(P) = P + beta S(P), S = P^n / (P^n + P50^n),
beta = C0 H_D / alpha (Secomb GreensV4: C0 = 0.5, H_D = 0.4, alpha = 3.1e-5 /mmHg, n = 3,
P50 = 38 mmHg), assuming the tissue solubility equals alpha. Diffusion and wall exchange act on
the dissolved pO2.

Implicit Euler (dt = 0.1 s default) and the steady problem are both solved by Newton's method;
each Newton system is solved by batched BiCGSTAB (:mod:`.linalg`). The scheme conserves O2
exactly: in the steady state delivered = consumed + outflow up to the solver tolerance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from tqdm import tqdm

from ..errors import ConfigError
from ..units import MMHG_TO_PA
from .flow import CoupledFlow, FlowSolution
from .linalg import BatchedMatrix, BlockJacobi, Pattern, SeparableInverse, bicgstab


@dataclass(frozen=True)
class OxygenParams:
    d_tissue: float  # m^2/s
    d_vessel: float  # m^2/s
    p_wall: float  # m/s
    m_o2: float  # Pa/s
    k_o2: float  # Pa
    po2_inlet: float  # Pa
    hill: bool = False
    p50: float = 38.0 * MMHG_TO_PA  # Pa
    hill_n: float = 3.0
    beta: float = 0.0  # Pa, C0 H_D / alpha

    @classmethod
    def from_params(cls, ps, hill: bool = False) -> "OxygenParams":
        v = ps.values("micro")
        alpha = v["alpha_blood"] / MMHG_TO_PA  # 1/Pa
        return cls(v["d_tissue"], v["d_vessel"], v["p_wall"], v["m_o2"], v["k_o2"], v["po2_inlet"], hill,
                   v["hill_p50"] * MMHG_TO_PA, v["hill_n"], v["hb_capacity"] * v["hb_haematocrit"] / alpha)

    def content(self, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Blood O2 content in pO2 units C(P) and dC/dP."""
        if not self.hill:
            return p, torch.ones_like(p)
        x = (p.clamp_min(0) / self.p50) ** self.hill_n
        s = x / (1 + x)
        ds = self.hill_n * x / (p.clamp_min(1e-30) * (1 + x) ** 2)
        return p + self.beta * s, 1 + self.beta * ds


@dataclass
class OxygenState:
    po2_vessel: torch.Tensor  # [B, n_nodes] Pa
    po2_tissue: torch.Tensor  # [B, n_cells] Pa
    newton_iterations: int
    krylov_iterations: int


class OxygenTransport:
    """Assembly and Newton/BiCGSTAB solves of the O2 problem for given flows (shared pattern)."""

    def __init__(self, flow: CoupledFlow, params: OxygenParams):
        self.flow, self.p = flow, params
        net, grid, w = flow.net, flow.grid, flow.coupling.node.tocoo()
        n1, n3 = flow.n1, flow.grid.n_cells
        self.n1, self.n = n1, n1 + n3
        i, j = net.edges[:, 0], net.edges[:, 1]
        tr, tc, tv = grid.tpfa(params.d_tissue)
        pw = params.p_wall * w.data
        # entry blocks: [advection 4E | diffusion 4E | vessel diag n1 | tissue diag n3 | shared exchange + tpfa]
        rows = [np.concatenate([i, j, i, j]), np.concatenate([i, j, i, j]), np.arange(n1), n1 + np.arange(n3),
                np.arange(n1), w.row, n1 + w.col, n1 + np.arange(n3), n1 + tr]
        cols = [np.concatenate([i, i, j, j]), np.concatenate([i, j, j, i]), np.arange(n1), n1 + np.arange(n3),
                np.arange(n1), n1 + w.col, w.row, n1 + np.arange(n3), n1 + tc]
        self.pattern = Pattern(np.concatenate(rows), np.concatenate(cols), self.n)
        e4 = 4 * net.n_segments
        inv = self.pattern.inverse.to(flow.device)
        self._inv_adv, self._inv_diff = inv[:e4], inv[e4:2 * e4]
        self._inv_vdiag, self._inv_tdiag = inv[2 * e4:2 * e4 + n1], inv[2 * e4 + n1:2 * e4 + n1 + n3]
        self._adv_rows = torch.as_tensor(np.concatenate([i, j, i, j]), device=flow.device)
        self._adv_cols = torch.as_tensor(np.concatenate([i, i, j, j]), device=flow.device)
        shared_raw = np.concatenate([params.p_wall * flow.coupling.node_area, -pw, -pw,
                                     params.p_wall * flow.coupling.cell_area, tv])
        full = np.zeros(inv.numel())
        full[2 * e4 + n1 + n3:] = shared_raw
        self._shared = self.pattern.coalesce(flow._t(full)[None])
        self.tissue_inverse = SeparableInverse(tuple(grid.axis_operator(d) for d in range(3)),
                                               params.d_tissue * grid.cell_volume, flow.dtype, flow.device)
        self.tissue_exchange = flow._t(params.p_wall * flow.coupling.cell_area)
        self.cell_volume = grid.cell_volume
        self.lengths = flow.lengths

    def vessel_volume(self, radii: torch.Tensor) -> torch.Tensor:
        """Vertex control volumes sum_e pi R^2 L / 2 (m^3), [B, n1]."""
        v = torch.pi * radii**2 * self.lengths / 2
        e = torch.as_tensor(self.flow.net.edges, device=radii.device)
        return radii.new_zeros(radii.shape[0], self.n1).index_add_(1, e[:, 0], v).index_add_(1, e[:, 1], v)

    def operators(self, sol: FlowSolution, radii: torch.Tensor) -> "_Operators":
        """State-independent parts for the flows of ``sol``: linear operator (diffusion, exchange),
        advection (acting on C(P)), outlet rates |b_i| and inlet sources b_i C(P_in)."""
        if sol.flow.shape[0] != radii.shape[0]:
            raise ConfigError(f"oxygen: flow solution has {sol.flow.shape[0]} members, radii {radii.shape[0]}")
        q = sol.flow
        qp, qm = q.clamp_min(0), (-q).clamp_min(0)
        # rows [i, j, i, j], cols [i, i, j, j]: F_e = Q+ C_i - Q- C_j leaves i, enters j
        adv = torch.cat([qp, -qp, -qm, qm], dim=1)
        g = self.p.d_vessel * torch.pi * radii**2 / self.lengths
        diff = torch.cat([g, g, -g, -g], dim=1)
        lin = self._shared.expand(radii.shape[0], -1).clone().index_add_(1, self._inv_diff, diff)
        b = sol.boundary_flux
        c_in, _ = self.p.content(torch.full_like(b, self.p.po2_inlet))
        return _Operators(lin, BatchedMatrix(self.pattern, lin), adv, (-b).clamp_min(0), b.clamp_min(0) * c_in)

    def _advect(self, ops: "_Operators", cont: torch.Tensor) -> torch.Tensor:
        """Upwind advection sum_e F_e at every vertex [B, n1] for contents ``cont`` [B, n1]."""
        return torch.zeros_like(cont).index_add_(1, self._adv_rows, ops.adv_entries * cont[:, self._adv_cols])

    def _uptake(self, c3):
        """Michaelis-Menten uptake V m P/(P + K) per cell and its derivative."""
        k, m, v = self.p.k_o2, self.p.m_o2, self.cell_volume
        c3 = c3.clamp_min(0)
        return v * m * c3 / (c3 + k), v * m * k / (c3 + k) ** 2

    def residual(self, c, ops: "_Operators", step: "_Step | None" = None) -> torch.Tensor:
        """Residual [B, n] of the steady (``step`` None) or implicit-Euler O2 equations."""
        n1 = self.n1
        cont, _ = self.p.content(c[:, :n1])
        res = (ops.lin @ c[..., None])[..., 0]
        res[:, :n1] += self._advect(ops, cont) + ops.outlet * cont - ops.source
        res[:, n1:] += self._uptake(c[:, n1:])[0]
        if step is not None:
            res[:, :n1] += step.mass1 * (cont - step.old_content1)
            res[:, n1:] += step.mass3 * (c[:, n1:] - step.old3)
        return res

    def jacobian(self, c, ops: "_Operators", step: "_Step | None" = None):
        """Jacobian (BatchedMatrix) and the tissue diagonal beyond the grid operator [B, n3]."""
        _, dcont = self.p.content(c[:, : self.n1])
        vdiag, tdiag = ops.outlet * dcont, self._uptake(c[:, self.n1:])[1]
        if step is not None:
            vdiag, tdiag = vdiag + step.mass1 * dcont, tdiag + step.mass3
        jac = ops.lin_values.clone().index_add_(1, self._inv_adv, ops.adv_entries * dcont[:, self._adv_cols])
        jac.index_add_(1, self._inv_vdiag, vdiag).index_add_(1, self._inv_tdiag, tdiag)
        return BatchedMatrix(self.pattern, jac), tdiag + self.tissue_exchange

    def _newton(self, c, ops, step=None, rtol=1e-11, max_newton=60):
        """Damped Newton: per member the step is halved until the weighted residual decreases;
        pO2 is kept in [0, inlet value] (maximum principle of the continuous problem)."""
        krylov = 0
        lo, hi = 0.0, self.p.po2_inlet
        weight = None  # fixed for the whole solve so that the merit function is one function
        res = self.residual(c, ops, step)
        for it in range(1, max_newton + 1):
            jac, tdiag = self.jacobian(c, ops, step)
            pre = BlockJacobi.build(jac, self.n1, self.tissue_inverse, tdiag)
            if weight is None:
                weight = jac.diagonal().abs().rsqrt()
            dc, info = bicgstab(jac.__matmul__, pre, -res[..., None], weight, rtol=1e-3 * rtol)
            krylov += info.iterations
            dc = dc[..., 0]
            merit = (res * weight).norm(dim=1)
            lam = torch.ones_like(merit)
            for _ in range(12):
                trial = (c + lam[:, None] * dc).clamp(lo, hi)
                r_new = self.residual(trial, ops, step)
                worse = (r_new * weight).norm(dim=1) > merit
                if not bool(worse.any()):
                    break
                lam = torch.where(worse, 0.5 * lam, lam)
            change = (trial - c).abs().amax(dim=1) / trial.abs().amax(dim=1).clamp_min(1e-300)
            c, res = trial, r_new
            if float(change.max()) < rtol:
                return c, it, krylov
        raise RuntimeError(f"oxygen Newton solve did not converge in {max_newton} iterations")

    def time_terms(self, c, radii, dt: float) -> "_Step":
        """Mass terms of an implicit-Euler step of length ``dt`` from the state ``c`` [B, n]."""
        old1, _ = self.p.content(c[:, : self.n1])
        return _Step(self.vessel_volume(radii) / dt, self.cell_volume / dt, old1, c[:, self.n1:])

    def step(self, c, ops, radii, dt: float, rtol: float = 1e-10):
        """One implicit-Euler step: (new state, Newton iterations, Krylov iterations)."""
        return self._newton(c, ops, self.time_terms(c, radii, dt), rtol=rtol)

    def steady(self, sol: FlowSolution, radii: torch.Tensor, rtol: float = 1e-11) -> OxygenState:
        """Steady pO2 for the flow solution ``sol``.

        Without haemoglobin: Newton from zero (a sub-solution; the uptake is concave). With the
        S-shaped Hill content plain Newton can cycle, so pseudo-transient continuation is used:
        implicit Euler steps with dt doubling from 0.1 s to 1e6 s, then Newton on the steady problem.
        """
        radii = self.flow.check_radii(radii)
        ops = self.operators(sol, radii)
        c = radii.new_zeros(radii.shape[0], self.n)
        its = krylov = 0
        if self.p.hill:
            for dt in 0.1 * 2.0 ** np.arange(24):
                c, it, kr = self.step(c, ops, radii, float(dt), rtol=1e-6)
                its, krylov = its + it, krylov + kr
        c, it, kr = self._newton(c, ops, rtol=rtol)
        return OxygenState(c[:, : self.n1], c[:, self.n1:], its + it, krylov + kr)

    def transient(self, sol: FlowSolution, radii: torch.Tensor, duration: float, dt: float = 0.1,
                  record_every: int = 1, start: OxygenState | None = None, progress: bool = False,
                  rtol: float = 1e-10):
        """Implicit Euler from ``start`` (zero pO2 by default); returns times and [T, B, n] states."""
        if not (dt > 0 and duration >= dt):
            raise ConfigError(f"--duration {duration} / dt {dt}: need dt > 0 and duration >= dt")
        radii = self.flow.check_radii(radii)
        ops = self.operators(sol, radii)
        c = (radii.new_zeros(radii.shape[0], self.n) if start is None
             else torch.cat([start.po2_vessel, start.po2_tissue], dim=1))
        steps = int(round(duration / dt))
        times, states = [], []
        for k in tqdm(range(1, steps + 1), desc="oxygen", disable=not progress):
            c, _, _ = self.step(c, ops, radii, dt, rtol=rtol)
            if k % record_every == 0 or k == steps:
                times.append(k * dt)
                states.append(c)
        return np.array(times), torch.stack(states)

    def balance(self, state: OxygenState, sol: FlowSolution, radii: torch.Tensor) -> dict[str, torch.Tensor]:
        """Steady O2 budget per member (pO2 units x m^3/s): delivered, consumed, outflow."""
        ops = self.operators(sol, self.flow.check_radii(radii))
        cont, _ = self.p.content(state.po2_vessel)
        return {"delivered": ops.source.sum(dim=1), "consumed": self._uptake(state.po2_tissue)[0].sum(dim=1),
                "outflow": (ops.outlet * cont).sum(dim=1)}


@dataclass
class _Operators:
    lin_values: torch.Tensor  # [B, nnz] diffusion + exchange + tissue TPFA
    lin: BatchedMatrix
    adv_entries: torch.Tensor  # [B, 4E] upwind advection entries (act on C(P))
    outlet: torch.Tensor  # [B, n1] |b_i| at outflow nodes
    source: torch.Tensor  # [B, n1] b_i C(P_in) at inflow nodes


@dataclass
class _Step:
    mass1: torch.Tensor  # [B, n1] V_i / dt
    mass3: float  # V / dt
    old_content1: torch.Tensor  # [B, n1] C(P^n)
    old3: torch.Tensor  # [B, n3] P3^n
