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

    def _pieces(self, sol: FlowSolution, radii: torch.Tensor):
        """Advection entries [B, 4E] (acting on C(P)), diffusion entries [B, 4E], outlet diag [B, n1],
        inlet source [B, n1]."""
        if sol.flow.shape[0] != radii.shape[0]:
            raise ConfigError(f"oxygen: flow solution has {sol.flow.shape[0]} members, radii {radii.shape[0]}")
        q = sol.flow
        qp, qm = q.clamp_min(0), (-q).clamp_min(0)
        # rows [i, j, i, j], cols [i, i, j, j]: F_e = Q+ C_i - Q- C_j leaves i, enters j
        adv = torch.cat([qp, -qp, -qm, qm], dim=1)
        g = self.p.d_vessel * torch.pi * radii**2 / self.lengths
        diff = torch.cat([g, g, -g, -g], dim=1)
        b = sol.boundary_flux
        outlet = (-b).clamp_min(0)
        c_in, _ = self.p.content(torch.full_like(b, self.p.po2_inlet))
        return adv, diff, outlet, b.clamp_min(0) * c_in

    def residual_and_jacobian(self, c, pieces, mass1, mass3, old_content1, old3):
        """Residual [B, n] and Jacobian (BatchedMatrix) of the (time-discrete) O2 equations."""
        adv, diff, outlet, source = pieces
        n1 = self.n1
        c1, c3 = c[:, :n1], c[:, n1:]
        cont, dcont = self.p.content(c1)
        k, m, v = self.p.k_o2, self.p.m_o2, self.cell_volume
        c3p = c3.clamp_min(0)
        uptake = v * m * c3p / (c3p + k)
        duptake = v * m * k / (c3p + k) ** 2
        bsz = c.shape[0]
        lin = self._shared.expand(bsz, -1).clone().index_add_(1, self._inv_diff, diff)
        lin_mat = BatchedMatrix(self.pattern, lin)
        cols = self._adv_cols
        adv_mat = BatchedMatrix(self.pattern, c.new_zeros(bsz, self.pattern.nnz).index_add_(1, self._inv_adv, adv))
        res = (lin_mat @ c[..., None])[..., 0]
        res[:, :n1] += (adv_mat @ torch.cat([cont, c3], 1)[..., None])[:, :n1, 0] + outlet * cont - source
        res[:, n1:] += uptake
        vdiag, tdiag = outlet * dcont, duptake
        if mass1 is not None:
            res[:, :n1] += mass1 * (cont - old_content1)
            res[:, n1:] += mass3 * (c3 - old3)
            vdiag = vdiag + mass1 * dcont
            tdiag = tdiag + mass3
        jac = lin.clone().index_add_(1, self._inv_adv, adv * dcont[:, cols])
        jac.index_add_(1, self._inv_vdiag, vdiag)
        jac.index_add_(1, self._inv_tdiag, tdiag.expand(bsz, -1))
        return res, BatchedMatrix(self.pattern, jac), tdiag.expand(bsz, -1)

    def _newton(self, c, pieces, mass1=None, mass3=None, old_content1=None, old3=None, rtol=1e-11,
                max_newton=60):
        """Damped Newton: per member the step is halved until the weighted residual decreases;
        pO2 is kept in [0, inlet value] (maximum principle of the continuous problem)."""
        krylov = 0
        lo, hi = 0.0, self.p.po2_inlet
        weight = None  # fixed for the whole solve so that the merit function is one function
        for it in range(1, max_newton + 1):
            res, jac, tdiag = self.residual_and_jacobian(c, pieces, mass1, mass3, old_content1, old3)
            pre = BlockJacobi.build(jac, self.n1, self.tissue_inverse, tdiag + self.tissue_exchange)
            if weight is None:
                weight = jac.diagonal().abs().rsqrt()
            dc, info = bicgstab(jac.__matmul__, pre, -res[..., None], weight, rtol=1e-3 * rtol)
            krylov += info.iterations
            dc = dc[..., 0]
            merit = (res * weight).norm(dim=1)
            step = torch.ones_like(merit)
            for _ in range(12):
                trial = (c + step[:, None] * dc).clamp(lo, hi)
                r_new = self.residual_and_jacobian(trial, pieces, mass1, mass3, old_content1, old3)[0]
                worse = (r_new * weight).norm(dim=1) > merit
                if not bool(worse.any()):
                    break
                step = torch.where(worse, 0.5 * step, step)
            change = (trial - c).abs().amax(dim=1) / trial.abs().amax(dim=1).clamp_min(1e-300)
            c = trial
            if float(change.max()) < rtol:
                return c, it, krylov
        raise RuntimeError(f"oxygen Newton solve did not converge in {max_newton} iterations")

    def steady(self, sol: FlowSolution, radii: torch.Tensor, rtol: float = 1e-11) -> OxygenState:
        """Steady pO2 for the flow solution ``sol``.

        Without haemoglobin: Newton from zero (a sub-solution; the uptake is concave). With the
        S-shaped Hill content plain Newton can cycle, so pseudo-transient continuation is used:
        implicit Euler steps with dt doubling from 0.1 s to 1e6 s, then Newton on the steady problem.
        """
        radii = self.flow.check_radii(radii)
        pieces = self._pieces(sol, radii)
        c = radii.new_zeros(radii.shape[0], self.n)
        its = krylov = 0
        if self.p.hill:
            vol = self.vessel_volume(radii)
            for dt in 0.1 * 2.0 ** np.arange(24):
                old1, _ = self.p.content(c[:, : self.n1])
                c, it, kr = self._newton(c, pieces, vol / dt, self.cell_volume / dt, old1, c[:, self.n1:],
                                         rtol=1e-6)
                its, krylov = its + it, krylov + kr
        c, it, kr = self._newton(c, pieces, rtol=rtol)
        return OxygenState(c[:, : self.n1], c[:, self.n1:], its + it, krylov + kr)

    def transient(self, sol: FlowSolution, radii: torch.Tensor, duration: float, dt: float = 0.1,
                  record_every: int = 1, start: OxygenState | None = None, progress: bool = False,
                  rtol: float = 1e-10):
        """Implicit Euler from ``start`` (zero pO2 by default); returns times and [T, B, n] states."""
        if not (dt > 0 and duration >= dt):
            raise ConfigError(f"--duration {duration} / dt {dt}: need dt > 0 and duration >= dt")
        radii = self.flow.check_radii(radii)
        pieces = self._pieces(sol, radii)
        c = (radii.new_zeros(radii.shape[0], self.n) if start is None
             else torch.cat([start.po2_vessel, start.po2_tissue], dim=1))
        mass1 = self.vessel_volume(radii) / dt
        mass3 = self.cell_volume / dt
        steps = int(round(duration / dt))
        times, states = [], []
        for k in tqdm(range(1, steps + 1), desc="oxygen", disable=not progress):
            old1, _ = self.p.content(c[:, : self.n1])
            c, _, _ = self._newton(c, pieces, mass1, mass3, old1, c[:, self.n1:], rtol=rtol)
            if k % record_every == 0 or k == steps:
                times.append(k * dt)
                states.append(c)
        return np.array(times), torch.stack(states)

    def balance(self, state: OxygenState, sol: FlowSolution, radii: torch.Tensor) -> dict[str, torch.Tensor]:
        """Steady O2 budget per member (pO2 units x m^3/s): delivered, consumed, outflow."""
        _, _, outlet, source = self._pieces(sol, self.flow.check_radii(radii))
        cont, _ = self.p.content(state.po2_vessel)
        c3 = state.po2_tissue.clamp_min(0)
        consumed = (self.cell_volume * self.p.m_o2 * c3 / (c3 + self.p.k_o2)).sum(dim=1)
        return {"delivered": source.sum(dim=1), "consumed": consumed, "outflow": (outlet * cont).sum(dim=1)}
