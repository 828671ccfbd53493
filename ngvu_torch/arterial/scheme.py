"""MUSCL-Hancock finite volumes for the 1D blood-flow equations on all vessels in one tensor.

Conservative form on each vessel (cm, g, s), U = (A, Q):

    dA/dt + dQ/dx = 0
    dQ/dt + d/dx (Q^2/A + kappa A^(3/2)) = -K_R Q/A,    K_R = 2 pi (gamma + 2) nu

(kappa A^(3/2) = int A/rho dp/dA dA, see tube_law.py; nu = mu/rho kinematic viscosity; the form with
pi is the one of the reference code, see docs/arterial.md). Every vessel is split into n_v equal
cells; the cells of all vessels sit in one row per member, each vessel framed by two ghost slots:

    [g | c_0 ... c_{n_0-1} | g][g | c_0 ... | g] ...      state U: [batch, 2, slots]

One step (Toro, Riemann Solvers, Sec. 14.4): ghosts are set to 2 U* - U_cell from the last boundary
states U*, so that the reconstruction at a vessel end is centred on U*; MC-limited slopes; the
half-step (Hancock) evolution of both face values of every cell; HLL fluxes on interior faces; the
boundary faces take their flux from the node solve (junctions.py) fed with the outgoing invariants
of the evolved end states; the update with the friction source at the half step. Second order in
space and time for smooth flows, conservative to round-off (the face fluxes telescope).
"""

from __future__ import annotations

import torch


class PackedGrid:
    """Slot layout of the vessels (``n_cells[v] = max(min_cells, round(L_v * cells_per_cm))``)."""

    def __init__(self, lengths: torch.Tensor, cells_per_cm: float, min_cells: int = 1):
        n = [max(min_cells, int(round(float(L) * cells_per_cm))) for L in lengths]
        offsets = torch.tensor([0] + n[:-1]).cumsum(0) + 2 * torch.arange(len(n))
        self.n_cells = torch.tensor(n)
        self.dx = lengths / self.n_cells
        self.n_slots = int(self.n_cells.sum()) + 2 * len(n)
        self.vessel = torch.repeat_interleave(torch.arange(len(n)), self.n_cells + 2)
        self.first, self.last = offsets + 1, offsets + self.n_cells
        self.ghost_first, self.ghost_last = offsets, offsets + self.n_cells + 1
        # midpoint of each vessel: mean of the two cells around x = L/2 (the middle cell if n is odd)
        self.mid = torch.stack([offsets + 1 + (self.n_cells - 1) // 2, offsets + 1 + self.n_cells // 2])
        real = torch.ones(self.n_slots, dtype=torch.bool)
        real[self.ghost_first] = False
        real[self.ghost_last] = False
        self.real = real

    def per_slot(self, x: torch.Tensor) -> torch.Tensor:
        """Per-vessel values ``[..., V]`` spread to the slots ``[..., slots]``."""
        return x[..., self.vessel]


def flux(a, q, kappa):
    """Physical flux (Q, Q^2/A + kappa A^(3/2))."""
    return torch.stack([q, q * q / a + kappa * a * a.sqrt()], dim=1)


def _mc_limited(a, b):
    """Monotonized-central slope from the left and right differences ``a``, ``b``."""
    m = torch.minimum(torch.minimum(a.abs(), b.abs()) * 2.0, (a + b).abs() * 0.5)
    return (torch.sign(a) + torch.sign(b)) * 0.5 * m


def _hll(ul, ur, kappa):
    """HLL flux between left/right states ``[B, 2, F]`` with wave speeds u -+ c."""
    al, ql, ar, qr = ul[:, 0], ul[:, 1], ur[:, 0], ur[:, 1]
    vl, vr = ql / al, qr / ar
    cl, cr = (1.5 * kappa * al.sqrt()).sqrt(), (1.5 * kappa * ar.sqrt()).sqrt()
    sl = torch.minimum(vl - cl, vr - cr).clamp(max=0.0).unsqueeze(1)
    sr = torch.maximum(vl + cl, vr + cr).clamp(min=0.0).unsqueeze(1)
    fl, fr = flux(al, ql, kappa), flux(ar, qr, kappa)
    return (sr * fl - sl * fr + sl * sr * (ur - ul)) / (sr - sl)


class MusclHancock:
    """One explicit step for all members; per-slot parameters ``kappa``, ``friction`` are ``[B, slots]``."""

    def __init__(self, grid: PackedGrid, kappa: torch.Tensor, friction: torch.Tensor):
        self.g = grid
        self.kappa_in = kappa[:, 1:-1]
        self.kappa_face = self.kappa_in[:, :-1]
        self.friction = friction[:, 1:-1]
        dtype = kappa.dtype
        self.inv_dx = (1.0 / grid.per_slot(grid.dx)).to(dtype=dtype, device=kappa.device)[1:-1]
        self.start_in = (grid.first - 1).to(kappa.device)
        self.end_in = (grid.last - 1).to(kappa.device)
        dev = kappa.device
        self.first, self.last = grid.first.to(dev), grid.last.to(dev)
        self.ghost_first, self.ghost_last = grid.ghost_first.to(dev), grid.ghost_last.to(dev)
        self.start_face = grid.ghost_first.to(dev)
        self.end_face = (grid.first + grid.n_cells - 1).to(dev)
        self.kappa_ends = torch.cat([kappa[:, grid.first], kappa[:, grid.last]], dim=1)

    def step(self, u, dt, ustar, boundary):
        """Advance ``u`` [B, 2, slots] by ``dt`` [B, 1]; ``ustar`` [B, 2, E] last boundary states.

        ``boundary(a_end, q_end)`` maps the evolved end states [B, E] (starts, then ends) to the
        boundary states (A*, Q*) [B, E]. Returns the new state and the new ``ustar``.
        """
        nv = self.first.numel()
        u = u.clone()
        u[:, :, self.ghost_first] = 2.0 * ustar[:, :, :nv] - u[:, :, self.first]
        u[:, :, self.ghost_last] = 2.0 * ustar[:, :, nv:] - u[:, :, self.last]
        d = u.diff(dim=2)
        half_slope = 0.5 * _mc_limited(d[..., :-1], d[..., 1:])
        uc = u[..., 1:-1]
        ul, ur = uc - half_slope, uc + half_slope
        lam = dt.unsqueeze(1) * self.inv_dx
        corr = 0.5 * lam * (flux(ur[:, 0], ur[:, 1], self.kappa_in) - flux(ul[:, 0], ul[:, 1], self.kappa_in))
        corr[:, 1] += (0.5 * dt) * self.friction * uc[:, 1] / uc[:, 0]
        ul, ur = ul - corr, ur - corr
        a_end = torch.cat([ul[:, 0, self.start_in], ur[:, 0, self.end_in]], dim=1)
        q_end = torch.cat([ul[:, 1, self.start_in], ur[:, 1, self.end_in]], dim=1)
        a_star, q_star = boundary(a_end, q_end)
        f = torch.zeros(u.shape[0], 2, u.shape[2] - 1, dtype=u.dtype, device=u.device)
        f[..., 1:-1] = _hll(ur[..., :-1], ul[..., 1:], self.kappa_face)
        fb = flux(a_star, q_star, self.kappa_ends)
        f[..., self.start_face] = fb[..., :nv]
        f[..., self.end_face] = fb[..., nv:]
        uh = 0.5 * (ul + ur)
        new = uc - lam * (f[..., 1:] - f[..., :-1])
        new[:, 1] -= dt * self.friction * uh[:, 1] / uh[:, 0]
        u[..., 1:-1] = new
        return u, torch.stack([a_star, q_star], dim=1)
