"""Coupled 3D-1D blood and interstitial flow (stationary), batched over members with different radii.

Units: SI, volumetric (m^3/s, Pa). Unknowns: vessel pressure p1 at the network vertices
(vertex-centred finite volumes) and tissue pressure p3 per grid cell (cell-centred TPFA).

    vessel vertex i:  sum_e G_e (p1_i - p1_j) + J_i = b_i,     G_e = pi R_e^4 / (8 mu(2 R_e) L_e)
    tissue cell c:    sum_f K3 |f|/h (p3_c - p3_f) - sum_i L_p W_ic (p1_i - p3_c - sigma dpi) = 0
    J_i = L_p sum_c W_ic (p1_i - p3_c - sigma dpi),   dpi = pi_p - pi_int,   K3 = K_t / mu_int

with mu the Pries in-vivo viscosity (H_D = 0.45), W the averaging operator of
:mod:`.coupling` (built once with R0), closed tissue boundary and the per-component boundary
conditions of :mod:`.boundary` (b_i: Murray inflow, area-shared outflow). Unlike the released code
no density enters (it assembles mass fluxes rho G but inserts volume inflows, which scales its
pressure differences by 1/rho_bl = 1/1030; docs/micro.md).

The operator is symmetric positive semi-definite with the constants as null space. It is solved
by superposition: A~ X = [f0, d_1 .. d_(C-1)] with A~ = A + alpha u u^T (u = 1/sqrt(n); the
right-hand sides are compatible, so A~ X solves A X), f0 the boundary fluxes without leakage
and d_c the transfer of a unit leakage from the last component to component c; then
p = X0 + sum_c lambda_c X_c + t 1 with the C level conditions fixing (lambda, t). The reference
path (``method="direct"``) solves the bordered system [[A, -D], [M, 0]] (its one dependent row
dropped) with scipy's sparse LU.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np
import scipy.sparse as sp
import torch

from ..blood import pries_viscosity
from ..errors import ConfigError
from ..meso import MurrayTree
from ..units import CM3_TO_M3, M_TO_UM, MMHG_TO_PA
from .boundary import FlowBoundary, flow_boundary
from .coupling import SurfaceCoupling, surface_coupling
from .grid import Grid3D
from .linalg import (BatchedMatrix, BlockJacobi, Pattern, SeparableInverse, cg, direct_solve, member_matmul,
                     member_solve)
from .network import Network


@dataclass(frozen=True)
class FlowParams:
    """Flow constants in SI (from the ``micro`` parameter set)."""

    k3: float  # m^2/(Pa s)
    l_p: float  # m/(Pa s)
    sigma_dpi: float  # Pa
    haematocrit: float
    q0: float  # m^3/s
    r_root: float  # m
    gamma: float
    mean_pressure: float  # Pa

    @classmethod
    def from_params(cls, ps) -> "FlowParams":
        v = ps.values("micro")
        return cls(k3=v["k_tissue"] / v["mu_interstitial"], l_p=v["l_p"],
                   sigma_dpi=v["sigma"] * (v["pi_plasma"] - v["pi_interstitial"]), haematocrit=v["haematocrit"],
                   q0=v["q0"] * CM3_TO_M3, r_root=v["r_root"], gamma=v["gamma"],
                   mean_pressure=v["mean_pressure"] * MMHG_TO_PA)


@dataclass
class FlowSolution:
    """Batched results ``[B, ...]`` in SI."""

    p_vessel: torch.Tensor  # [B, n_nodes] Pa
    p_tissue: torch.Tensor  # [B, n_cells] Pa
    flow: torch.Tensor  # [B, n_seg] m^3/s, positive from edges[e,0] to edges[e,1]
    velocity: torch.Tensor  # [B, n_seg] m/s, mean velocity Q / (pi R^2), signed like flow
    wall_shear_stress: torch.Tensor  # [B, n_seg] Pa, 4 mu |Q| / (pi R^3)
    transmural: torch.Tensor  # [B, n_seg] Pa, segment mean p1 minus surface-averaged p3
    leakage: torch.Tensor  # [B, n_nodes] m^3/s, J_i (vessel -> tissue)
    boundary_flux: torch.Tensor  # [B, n_nodes] m^3/s, b_i (+ into the network)
    inflow: torch.Tensor  # [B, C] m^3/s
    iterations: int
    relative_residual: float

    def members(self, index: torch.Tensor) -> "FlowSolution":
        """The solution of the members ``index`` (a member's solve does not depend on the others)."""
        return replace(self, **{f.name: getattr(self, f.name)[index] for f in fields(self)
                                if torch.is_tensor(getattr(self, f.name))})


class CoupledFlow:
    """Assembly and batched solve of the coupled pressure problem on one network and grid."""

    def __init__(self, net: Network, grid: Grid3D, params: FlowParams, coupling: SurfaceCoupling | None = None,
                 boundary: FlowBoundary | None = None, dtype=torch.float64, device="cpu"):
        self.net, self.grid, self.p = net, grid, params
        self.coupling = coupling or surface_coupling(net, grid)
        self.bc = boundary or flow_boundary(net)
        self.tree = MurrayTree(params.r_root, params.q0, params.gamma)
        self.dtype, self.device = dtype, device
        n1, n3 = net.n_nodes, grid.n_cells
        self.n1, self.n = n1, n1 + n3
        i, j = net.edges[:, 0], net.edges[:, 1]
        w = self.coupling.node.tocoo()
        lw = params.l_p * w.data
        tr, tc, tv = grid.tpfa(params.k3)
        rows = [np.concatenate([i, j, i, j]), np.arange(n1), w.row, n1 + w.col, n1 + np.arange(n3), n1 + tr]
        cols = [np.concatenate([i, j, j, i]), np.arange(n1), n1 + w.col, w.row, n1 + np.arange(n3), n1 + tc]
        self.pattern = Pattern(np.concatenate(rows), np.concatenate(cols), self.n)
        self._n_net = 4 * net.n_segments
        tissue_coupling = params.l_p * self.coupling.cell_area  # [n3] m^3/(Pa s)
        self.tissue_coupling = self._t(tissue_coupling)
        shared = np.concatenate([np.zeros(self._n_net), params.l_p * self.coupling.node_area, -lw, -lw,
                                 tissue_coupling, tv])
        self._shared = self.pattern.coalesce(self._t(shared)[None])
        self._net_inverse = self.pattern.inverse[: self._n_net].to(device)
        self.tissue_inverse = SeparableInverse(tuple(grid.axis_operator(d) for d in range(3)),
                                               params.k3 * grid.cell_volume, dtype, device)
        # constant exchange source: + L_p sigma dpi (W 1) on vessel rows, - on tissue rows
        self._osmotic = self._t(params.l_p * params.sigma_dpi * np.concatenate(
            [self.coupling.node_area, -self.coupling.cell_area]))
        self.lengths = self._t(net.lengths)

    def _t(self, a) -> torch.Tensor:
        return torch.as_tensor(np.asarray(a), dtype=self.dtype, device=self.device)

    # -- radii-dependent pieces ------------------------------------------------------------
    def check_radii(self, radii: torch.Tensor) -> torch.Tensor:
        r = torch.as_tensor(radii, dtype=self.dtype, device=self.device)
        if r.ndim == 1:
            r = r[None]
        if r.ndim != 2 or r.shape[1] != self.net.n_segments:
            raise ConfigError(f"radii: expected [members, {self.net.n_segments}] (m), got {tuple(r.shape)}")
        bad = ~torch.isfinite(r) | (r <= 0.55e-6)
        if bool(bad.any()):
            m, e = (int(k) for k in torch.nonzero(bad)[0])
            raise ConfigError(f"radii: member {m} segment {e + 1} (numbered from 1) has radius {float(r[m, e]):g} m; "
                              f"the Pries viscosity law needs diameters > 1.1 um (radius > 0.55 um)")
        return r

    def viscosity(self, radii: torch.Tensor) -> torch.Tensor:
        return pries_viscosity(2 * radii * M_TO_UM, self.p.haematocrit)

    def conductance(self, radii: torch.Tensor) -> torch.Tensor:
        """Poiseuille conductance pi R^4 / (8 mu L) (m^3/(Pa s)), [B, n_seg]."""
        return torch.pi * radii**4 / (8 * self.viscosity(radii) * self.lengths)

    def matrix(self, radii: torch.Tensor) -> BatchedMatrix:
        g = self.conductance(radii)
        net_vals = torch.cat([g, g, -g, -g], dim=1)
        values = self._shared.expand(radii.shape[0], -1).clone().index_add_(1, self._net_inverse, net_vals)
        return BatchedMatrix(self.pattern, values)

    def boundary_flux(self, radii: torch.Tensor, q0: torch.Tensor | None = None
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(b0 [B, n1] without leakage, outflow shares [B, n_out], inflows [B, C]) in m^3/s; ``q0`` [B]
        (m^3/s) replaces the Murray root flow of the parameters per member (the arterial inflow)."""
        bc = self.bc
        r_in = radii[:, bc.inlet_segment]
        q_in = self.tree.inflow(r_in) if q0 is None else q0[:, None] * (r_in / self.tree.r0) ** self.tree.gamma  # [B, C]
        area = radii[:, bc.outlet_segment] ** 2
        comp = torch.as_tensor(bc.outlet_component, device=self.device)
        total = area.new_zeros(radii.shape[0], bc.n_components).index_add_(1, comp, area)
        share = area / total[:, comp]
        b = radii.new_zeros(radii.shape[0], self.n1)
        b[:, bc.inlet] = q_in
        b[:, bc.outlets] = -q_in[:, comp] * share
        return b, share, q_in

    def _rhs(self, radii, q0=None):
        """Columns [f0, d_1 .. d_(C-1)] of shape [B, n, C] and the inflows."""
        b0, share, q_in = self.boundary_flux(radii, q0)
        bsz, n_c = radii.shape[0], self.bc.n_components
        rhs = radii.new_zeros(bsz, self.n, n_c)
        rhs[:, : self.n1, 0] = b0
        rhs[:, :, 0] += self._osmotic
        out, comp = self.bc.outlets, self.bc.outlet_component
        last = np.flatnonzero(comp == n_c - 1)
        for c in range(n_c - 1):
            mine = np.flatnonzero(comp == c)
            rhs[:, out[mine], c + 1] += share[:, mine]
            rhs[:, out[last], c + 1] -= share[:, last]
        return rhs, q_in

    # -- solves ------------------------------------------------------------------------------
    def solve(self, radii, method: str = "krylov", rtol: float = 1e-10, maxiter: int = 3000,
              q0: torch.Tensor | None = None) -> FlowSolution:
        """Pressures and derived quantities for radii ``[B, n_seg]`` (m); ``q0`` [B] (m^3/s): the Murray root
        flow per member (default the parameters' ``micro.q0``). At fixed radii the solution is affine in q0."""
        radii = self.check_radii(radii)
        if q0 is not None:
            q0 = torch.as_tensor(q0, dtype=self.dtype, device=self.device).reshape(-1).expand(radii.shape[0])
            if not bool((torch.isfinite(q0) & (q0 >= 0)).all()):
                raise ConfigError(f"q0: {q0.tolist()!r} m^3/s; allowed: finite values >= 0")
        a = self.matrix(radii)
        rhs, q_in = self._rhs(radii, q0)
        if method == "krylov":
            x, it, res = self._solve_krylov(a, rhs, rtol, maxiter)
        elif method == "direct":
            x, it, res = self._solve_direct(a, rhs), 0, 0.0
        else:
            raise ConfigError(f"flow solver method {method!r}; allowed: krylov, direct")
        return self._derive(radii, x, q_in, it, res, q0)

    def _level_conditions(self, x: torch.Tensor) -> torch.Tensor:
        """Coefficients [B, C] = (lambda_1..lambda_(C-1), t) that give each component's weighted
        mean p1 the target value."""
        m = self._t(self.bc.mean_weights)  # [C, n1]
        mx = member_matmul(m.expand(x.shape[0], -1, -1), x[:, : self.n1])  # [B, C, K]
        lhs = torch.cat([mx[:, :, 1:], torch.ones_like(mx[:, :, :1])], dim=2)  # [B, C, C]
        return member_solve(lhs, self.p.mean_pressure - mx[:, :, 0])

    def _solve_krylov(self, a: BatchedMatrix, rhs: torch.Tensor, rtol, maxiter):
        """PCG on the superposition columns, then the level conditions. The transfer columns d_c
        enter multiplied by lambda_c (the small net leakage of a component) and carry level
        offsets ~ 1/(L_p S) that limit their attainable residual, so they get 1e3 rtol; the
        returned residual is that of the combined solution against its own right-hand side."""
        alpha = float(self.tissue_coupling.mean())
        u = 1.0 / np.sqrt(self.n)
        pre = BlockJacobi.build(a, self.n1, self.tissue_inverse, self.tissue_coupling[None].expand(a.batch, -1))
        weight = a.diagonal().rsqrt()

        def matvec(v):
            return (a @ v).add_(v.sum(dim=1, keepdim=True), alpha=alpha * u * u)

        tol = torch.full((rhs.shape[2],), 1e3 * rtol, dtype=rhs.dtype, device=rhs.device)
        tol[0] = rtol
        x, info = cg(matvec, pre, rhs, weight, rtol=tol, maxiter=maxiter)
        coef = self._level_conditions(x)
        n_c = coef.shape[1]
        p = x[:, :, 0] + (x[:, :, 1:] * coef[:, None, : n_c - 1]).sum(dim=2) + coef[:, None, -1]
        b = rhs[:, :, 0] + (rhs[:, :, 1:] * coef[:, None, : n_c - 1]).sum(dim=2)
        res = ((b - (a @ p[..., None])[..., 0]) * weight).norm(dim=1) / (b * weight).norm(dim=1)
        return p, info.iterations, float(res.max())

    def _solve_direct(self, a: BatchedMatrix, rhs: torch.Tensor) -> torch.Tensor:
        """Bordered system [[A, -D], [M, 0]] with the last (dependent) tissue row dropped."""
        n, n1, n_c = self.n, self.n1, self.bc.n_components
        m = sp.hstack([sp.csr_matrix(self.bc.mean_weights), sp.csr_matrix((n_c, n - n1))])
        out = []
        for k in range(a.batch):
            d = sp.csr_matrix(rhs[k, :, 1:].cpu().numpy())
            big = sp.bmat([[a.scipy(k)[:-1], -d[:-1]], [m, None]], format="csc")
            b = np.concatenate([rhs[k, :-1, 0].cpu().numpy(), np.full(n_c, self.p.mean_pressure)])
            out.append(direct_solve(big, b)[:n])
        return self._t(np.stack(out))

    def _derive(self, radii, x, q_in, iterations, residual, q0=None) -> FlowSolution:
        n1, e = self.n1, self.net.edges
        p1, p3 = x[:, :n1], x[:, n1:]
        g = self.conductance(radii)
        q = g * (p1[:, e[:, 0]] - p1[:, e[:, 1]])
        area = torch.pi * radii**2
        wss = 4 * self.viscosity(radii) * q.abs() / (torch.pi * radii**3)
        transmural = 0.5 * (p1[:, e[:, 0]] + p1[:, e[:, 1]]) - self.wall_average(p3)
        leak = self.p.l_p * (self._t(self.coupling.node_area) * (p1 - self.p.sigma_dpi)
                             - self._sparse_apply(self.coupling.node, p3))
        b0, share, _ = self.boundary_flux(radii, q0)
        bflux = self._boundary_with_leakage(b0, share, leak)
        return FlowSolution(p1, p3, q, q / area, wss, transmural, leak, bflux, q_in, iterations, residual)

    def input_sensitivity(self, radii: torch.Tensor, sol: FlowSolution, q0: torch.Tensor | None = None
                          ) -> torch.Tensor:
        """The Jacobian of the units' network inputs by the radii, ``[B, 2, n_seg, n_seg]``: d(transmural,
        wall shear stress)_e / dR_j (Pa/m) at the radii ``radii`` [B, n_seg] (m) of the solution ``sol``, for
        the vessel network alone, the tissue pressure and the exchange held. With the incidence D (+1 at
        edges[e, 0], -1 at edges[e, 1]), L = D diag(G) D^T and the boundary fluxes b(R) (Murray inflow, outflow
        shares):

            L dp/dR_j = db/dR_j - D_j G'_j dP_j,   D^T p = dP,   each component's weighted mean of dp = 0,
            dQ_e/dR_j = delta_ej G'_e dP_e + G_e (D^T dp/dR_j)_e,
            d tau_e/dR_j = 4 / (pi R_e^3) [delta_ej (mu'_e - 3 mu_e / R_e) |Q_e| + mu_e sign(Q_e) dQ_e/dR_j],
            d p_tm,e/dR_j = (dp_a + dp_b) / 2   (a, b the segment's end nodes),

        solved densely (L + sum_c alpha 1_c 1_c^T / n_c: the right-hand sides sum to zero on every component).
        The derivatives of G, mu and b are central differences (relative step 1e-6; G and mu act elementwise,
        b through the inlet and outlet radii alone). The leakage to the tissue, 1e-4-1e-3 of the flow, is left
        out; tests/test_micro_flow.py compares the result with finite differences of the coupled 3D-1D solve."""
        bsz, n_seg, n1 = radii.shape[0], self.net.n_segments, self.n1
        a_idx, b_idx = (torch.as_tensor(self.net.edges[:, k], device=self.device) for k in range(2))
        d = radii.new_zeros(n1, n_seg)
        cols = torch.arange(n_seg, device=self.device)
        d[a_idx, cols], d[b_idx, cols] = 1.0, -1.0
        h = 1e-6 * radii
        g, mu = self.conductance(radii), self.viscosity(radii)
        dg = (self.conductance(radii + h) - self.conductance(radii - h)) / (2 * h)
        dmu = (self.viscosity(radii + h) - self.viscosity(radii - h)) / (2 * h)
        p1 = sol.p_vessel
        dpress = p1[:, a_idx] - p1[:, b_idx]  # [B, E]
        eye = torch.eye(n_seg, dtype=radii.dtype, device=self.device)
        shifted = radii[:, None, :] + h[:, :, None] * eye  # [B, j, E]: R + h_j e_j
        q0_rep = None if q0 is None else q0.repeat_interleave(n_seg)
        bp = self.boundary_flux(shifted.reshape(-1, n_seg), q0_rep)[0].reshape(bsz, n_seg, n1)
        bm = self.boundary_flux((radii[:, None, :] - h[:, :, None] * eye).reshape(-1, n_seg), q0_rep)[0]
        db = (bp - bm.reshape(bsz, n_seg, n1)) / (2 * h[:, :, None])  # [B, j, n1]
        rhs = db.transpose(1, 2) - d[None] * (dg * dpress)[:, None, :]  # [B, n1, j]
        lap = (d[None] * g[:, None, :]) @ d.T[None]  # [B, n1, n1]
        comp = torch.as_tensor(self.bc.components, dtype=torch.long, device=self.device)
        ind = torch.nn.functional.one_hot(comp, self.bc.n_components).to(radii.dtype)  # [n1, C]
        alpha = g.mean(dim=1)[:, None, None]
        reg = ind @ (ind / ind.sum(dim=0)).T  # sum_c 1_c 1_c^T / n_c
        dp = torch.linalg.solve(lap + alpha * reg, rhs)  # [B, n1, j]
        dp = dp - ind @ (self._t(self.bc.mean_weights) @ dp)  # each component's weighted mean fixed
        dq = torch.diag_embed(dg * dpress) + g[:, :, None] * (d.T[None] @ dp)  # [B, e, j]
        q = sol.flow
        dtau = 4 / (torch.pi * radii[:, :, None] ** 3) * (
            torch.diag_embed((dmu - 3 * mu / radii) * q.abs()) + (mu * torch.sign(q))[:, :, None] * dq)
        dtm = 0.5 * (dp[:, a_idx] + dp[:, b_idx])
        return torch.stack([dtm, dtau], dim=1)

    def wall_average(self, f3: torch.Tensor) -> torch.Tensor:
        """A tissue field ``[B, n_cells]`` averaged over each segment's wall surface (the weights W of
        :mod:`.coupling`), ``[B, n_seg]``."""
        half = self.coupling.half
        half_avg = self._sparse_apply(half, f3)  # [B, 2E] sum of w f per half
        seg_area = self._t(np.asarray(half.sum(axis=1)).ravel().reshape(-1, 2).sum(axis=1))
        return half_avg.reshape(-1, self.net.n_segments, 2).sum(dim=2) / seg_area

    def _boundary_with_leakage(self, b0, share, leak):
        """b_i with each component's outflow reduced by its net leakage lambda_c."""
        comp = torch.as_tensor(self.bc.components, device=self.device)
        lam = leak.new_zeros(leak.shape[0], self.bc.n_components).index_add_(1, comp, leak)
        b = b0.clone()
        oc = self.bc.outlet_component
        b[:, self.bc.outlets] += lam[:, oc] * share
        return b

    def _sparse_apply(self, m: sp.csr_matrix, f: torch.Tensor) -> torch.Tensor:
        """``f @ m.T`` for a scipy CSR ``m`` [r, n] and f [B, n] -> [B, r]."""
        coo = m.tocoo()
        rows = torch.as_tensor(coo.row, device=self.device)
        vals = self._t(coo.data)
        out = f.new_zeros(f.shape[0], m.shape[0])
        return out.index_add_(1, rows, f[:, torch.as_tensor(coo.col, device=self.device)] * vals)

    def darcy_velocity(self, p_tissue: torch.Tensor) -> np.ndarray:
        """Tissue Darcy velocity -K3 grad p3 at cell centres, [B, 3, z, y, x] (m/s)."""
        f = p_tissue.cpu().numpy().reshape(p_tissue.shape[0], *self.grid.zyx)
        return -self.p.k3 * self.grid.gradient_at_centres(f)
