"""Batched sparse linear algebra for the 3D-1D systems (float64, torch; scipy as the reference).

Members share one sparsity pattern and differ in values: a :class:`Pattern` coalesces the COO
entries of the assembly once, values are ``[batch, nnz]``, and :class:`BatchedMatrix` applies all
members at once as one block-diagonal CSR product. Unknowns are ordered [vessel nodes | tissue cells].

Preconditioner (:class:`BlockJacobi`): the exact inverse of each member's small dense vessel block,
and for the tissue block the shifted separable inverse (s (Mx + My + Mz) + delta_b I)^(-1) of the
uniform-grid operator (Kronecker sum of 1D factors, diagonalised once with ``eigh``), where the
shift delta_b is the mean of the member's extra tissue diagonal (coupling, mass, uptake).

Krylov methods: preconditioned CG (symmetric pressure systems) and BiCGSTAB (upwind transport),
batched over members and right-hand sides, stopping when every ``||r|| / ||b|| <= rtol`` in the
norm weighted by 1/sqrt(diag A) (which balances vessel and tissue rows of very different size).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch


class Pattern:
    """Coalesced sparsity pattern of COO entries (``rows``, ``cols``) of an ``n x n`` matrix."""

    def __init__(self, rows: np.ndarray, cols: np.ndarray, n: int):
        key = rows.astype(np.int64) * n + cols
        uniq, inv = np.unique(key, return_inverse=True)
        self.n = n
        self.row = torch.from_numpy(uniq // n)
        self.col = torch.from_numpy(uniq % n)
        self.inverse = torch.from_numpy(inv.ravel())
        self.nnz = len(uniq)
        self.crow = torch.from_numpy(np.searchsorted(uniq // n, np.arange(n + 1)))
        self.diag = torch.from_numpy(np.searchsorted(uniq, np.arange(n) * (n + 1)))

    def coalesce(self, raw: torch.Tensor) -> torch.Tensor:
        """Values ``[B, nnz]`` from raw entry values ``[B, n_entries]`` (duplicates summed)."""
        out = raw.new_zeros(raw.shape[0], self.nnz)
        return out.index_add_(1, self.inverse.to(raw.device), raw)


class BatchedMatrix:
    """``B`` matrices with a shared :class:`Pattern` and values ``[B, nnz]``."""

    def __init__(self, pattern: Pattern, values: torch.Tensor):
        self.pattern, self.values = pattern, values
        b, n, nnz = values.shape[0], pattern.n, pattern.nnz
        dev = values.device
        idx = torch.int32 if b * max(n, nnz) < 2**31 else torch.int64  # int32 halves the index memory
        arange = torch.arange(b, device=dev, dtype=idx)[:, None]
        crow = (pattern.crow[:-1].to(dev, idx)[None] + nnz * arange).reshape(-1)
        crow = torch.cat([crow, torch.tensor([b * nnz], device=dev, dtype=idx)])
        col = (pattern.col.to(dev, idx)[None] + n * arange).reshape(-1)
        with warnings.catch_warnings():  # "sparse CSR support is in beta"
            warnings.simplefilter("ignore", UserWarning)
            self._csr = torch.sparse_csr_tensor(crow, col, values.reshape(-1), (b * n, b * n),
                                                check_invariants=False)

    @property
    def batch(self) -> int:
        return self.values.shape[0]

    def diagonal(self) -> torch.Tensor:
        return self.values[:, self.pattern.diag.to(self.values.device)]

    def take(self, members: torch.Tensor) -> "BatchedMatrix":
        """The matrices of ``members`` (indices into the batch)."""
        return BatchedMatrix(self.pattern, self.values[members])

    def __matmul__(self, x: torch.Tensor) -> torch.Tensor:
        """``[B, n, K] -> [B, n, K]``."""
        b, n, k = x.shape
        return (self._csr @ x.reshape(b * n, k)).reshape(b, n, k)

    def dense_block(self, n1: int) -> torch.Tensor:
        """The leading ``n1 x n1`` block (vessel unknowns) as dense ``[B, n1, n1]``."""
        p = self.pattern
        sel = (p.row < n1) & (p.col < n1)
        out = self.values.new_zeros(self.batch, n1 * n1)
        out[:, (p.row[sel] * n1 + p.col[sel]).to(self.values.device)] = self.values[:, sel.to(self.values.device)]
        return out.reshape(self.batch, n1, n1)

    def scipy(self, member: int) -> sp.csr_matrix:
        p = self.pattern
        return sp.csr_matrix((self.values[member].cpu().numpy(), p.col.numpy(), p.crow.numpy()), shape=(p.n, p.n))


class SeparableInverse:
    """(s (Mx (+) My (+) Mz) + delta I)^(-1) on [.., z, y, x] fields from dense 1D factors M_d."""

    def __init__(self, factors: tuple[np.ndarray, np.ndarray, np.ndarray], scale: float, dtype=torch.float64,
                 device="cpu"):
        eig = [np.linalg.eigh(m) for m in factors]
        self.q = [torch.as_tensor(v, dtype=dtype, device=device) for _, v in eig]
        lx, ly, lz = (torch.as_tensor(w, dtype=dtype, device=device) for w, _ in eig)
        self.lam = scale * (lz[:, None, None] + ly[None, :, None] + lx[None, None, :])  # [z, y, x]
        self.shape = self.lam.shape

    def _transform(self, f: torch.Tensor, qx, qy_t, qz_t) -> torch.Tensor:
        """Apply qz_t (x) qy_t (x) qx^T-style axis maps to [B, K, z, y, x] with plain matmuls."""
        b, k, nz, ny, nx = f.shape
        f = f @ qx
        f = qy_t @ f
        return (qz_t @ f.reshape(b, k, nz, ny * nx)).reshape(b, k, nz, ny, nx)

    def __call__(self, r: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
        """``r`` [B, n_cells, K], ``delta`` [B] -> [B, n_cells, K]."""
        b, n, k = r.shape
        qx, qy, qz = self.q
        f = r.reshape(b, *self.shape, k).permute(0, 4, 1, 2, 3).contiguous()  # [B, K, z, y, x]
        f = self._transform(f, qx, qy.T, qz.T)  # to the eigenbasis
        f = f / (self.lam + delta[:, None, None, None, None])
        f = self._transform(f, qx.T, qy, qz)  # back
        return f.permute(0, 2, 3, 4, 1).reshape(b, n, k)


@dataclass
class BlockJacobi:
    """Exact dense inverse of the vessel block, shifted separable inverse of the tissue block."""

    n1: int
    vessel_inverse: torch.Tensor  # [B, n1, n1]
    tissue: SeparableInverse
    shift: torch.Tensor  # [B]

    @classmethod
    def build(cls, a: BatchedMatrix, n1: int, tissue: SeparableInverse, tissue_diag_extra: torch.Tensor):
        """``tissue_diag_extra`` [B, n_cells]: the tissue diagonal beyond the grid operator."""
        return cls(n1, member_inverse(a.dense_block(n1)), tissue, tissue_diag_extra.mean(dim=1))

    def take(self, members: torch.Tensor) -> "BlockJacobi":
        """The preconditioner of ``members`` (indices into the batch)."""
        return BlockJacobi(self.n1, self.vessel_inverse[members], self.tissue, self.shift[members])

    def __call__(self, r: torch.Tensor) -> torch.Tensor:
        vessel = member_matmul(self.vessel_inverse, r[:, : self.n1])
        return torch.cat([vessel, self.tissue(r[:, self.n1:], self.shift)], dim=1)


@dataclass
class KrylovInfo:
    iterations: int
    relative_residual: torch.Tensor  # [B, K] in the 1/sqrt(diag)-weighted norm


def member_matmul(a: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``a [B, m, n] @ x [B, n, K]`` as products summed over ``n`` in one fixed order per member, so that a
    member's result is bitwise the same at any position in any batch (chunk invariance). Batched BLAS
    (MKL) takes paths that depend on each member's memory alignment, which differs with its position:
    on an AVX2 CPU a member's pressures moved in the last bits with the batch it was solved in."""
    return (a[..., None] * x[:, None]).sum(dim=2)


def member_inverse(a: torch.Tensor) -> torch.Tensor:
    """The inverse of every ``[n, n]`` member of ``a [B, n, n]``, member by member: LAPACK factorises each in a
    freshly allocated buffer, so (unlike one batched call, see :func:`member_matmul`) the result does not
    depend on the member's position in the batch."""
    return torch.stack([torch.linalg.inv(m) for m in a.unbind(0)])


def member_solve(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a [B, n, n] x = b [B, n]`` member by member (:func:`member_inverse`)."""
    return torch.stack([torch.linalg.solve(m, v) for m, v in zip(a.unbind(0), b.unbind(0))])


def _wnorm(r, w):
    return torch.linalg.vector_norm(r * w[..., None], dim=1)


def cg(matvec, precond, b: torch.Tensor, weight: torch.Tensor, rtol=1e-12, maxiter: int = 2000,
       restarts: int = 5):
    """Preconditioned conjugate gradients on ``[B, n, K]`` right-hand sides (``rtol``: float or [K]).

    When the recursive residual meets ``rtol`` the true residual is recomputed; if rounding made
    them differ (badly scaled systems), CG restarts from the current iterate (iterative refinement).
    Each member and column freezes once it has converged (alpha = 0 from then on), so its result does
    not depend on the other members of the batch: bitwise, whatever the batch (chunk invariance).
    """
    x = torch.zeros_like(b)
    bn = _wnorm(b, weight).clamp_min(torch.finfo(b.dtype).tiny)
    rtol = torch.as_tensor(rtol, dtype=b.dtype, device=b.device)
    done = torch.zeros(b.shape[0], b.shape[2], dtype=torch.bool, device=b.device)
    total = 0
    for _ in range(restarts + 1):
        r = b - matvec(x)
        done = done | (_wnorm(r, weight) / bn <= rtol)
        if bool(done.all()):
            break
        live = ~done
        z = precond(r)
        p = torch.where(live[:, None], z, 0.0)
        rz = (r * z).sum(dim=1)
        for _ in range(maxiter):
            total += 1
            ap = matvec(p)
            alpha = (rz / (p * ap).sum(dim=1).where(live & (rz != 0), torch.ones_like(rz))).where(live, 0.0)[:, None]
            x.addcmul_(alpha, p)
            r.addcmul_(alpha, ap, value=-1.0)
            live = live & ~(_wnorm(r, weight) / bn <= 0.1 * rtol)  # margin for the true residual
            if not bool(live.any()):
                break
            z = precond(r)
            rz_new = (r * z).sum(dim=1)
            beta = (rz_new / rz.where(rz != 0, torch.ones_like(rz))).where(live, 0.0)
            p = torch.where(live[:, None], p.mul_(beta[:, None]).add_(z), 0.0)
            rz = rz_new
    return x, KrylovInfo(total, _wnorm(b - matvec(x), weight) / bn)


def bicgstab(a: "BatchedMatrix", precond: "BlockJacobi", b: torch.Tensor, weight: torch.Tensor,
             x0: torch.Tensor | None = None, rtol: float | torch.Tensor = 1e-10, maxiter: int = 2000):
    """Right-preconditioned BiCGSTAB on ``[B, n, K]`` right-hand sides; ``rtol`` a float or per member ``[B, 1]``.

    A member freezes once all its columns have converged. Once the members still iterating fit half of the
    batch, they are gathered into a narrower one (``a.take``, ``precond.take``), so that a batch pays for
    its members' own iterations rather than for the slowest member's at every width. A member's arithmetic
    does not depend on the batch it is in (member-exact algebra), so the result is the same as without
    gathering, bit for bit."""
    full_a, full_weight = a, weight
    x = torch.zeros_like(b) if x0 is None else x0.clone()
    r = b - a @ x
    bn = full_bn = _wnorm(b, weight).clamp_min(torch.finfo(b.dtype).tiny)
    rtol = torch.as_tensor(rtol, dtype=b.dtype, device=b.device)
    rtol = rtol.expand(b.shape[0], 1) if rtol.dim() else rtol
    out = x
    rows = torch.arange(b.shape[0], device=b.device)  # members of the working batch in ``out``
    rhat = r.clone()
    rho = alpha = omega = torch.ones(b.shape[0], b.shape[2], dtype=b.dtype, device=b.device)
    v = p = torch.zeros_like(b)
    it = 0

    def safe(d):
        return d.where(d.abs() > 0, torch.ones_like(d))

    for it in range(1, maxiter + 1):
        active = _wnorm(r, weight) / bn > rtol
        moving = active.any(dim=1)
        n_moving = int(moving.sum())
        if n_moving == 0:
            it -= 1
            break
        if n_moving <= rows.numel() // 2:  # gather the members still iterating
            out = out.index_copy(0, rows, x)
            keep = torch.nonzero(moving)[:, 0]
            rows, a, precond = rows[keep], a.take(keep), precond.take(keep)
            x, r, rhat, v, p, rho, alpha, omega, bn, weight, active = (
                t[keep] for t in (x, r, rhat, v, p, rho, alpha, omega, bn, weight, active))
            rtol = rtol[keep] if rtol.dim() else rtol
        rho_new = (rhat * r).sum(dim=1)
        beta = (rho_new / safe(rho)) * (alpha / safe(omega))
        p = r + beta[:, None] * (p - omega[:, None] * v)
        ph = precond(p)
        v = a @ ph
        alpha = rho_new / safe((rhat * v).sum(dim=1))
        s = r - alpha[:, None] * v
        sh = precond(s)
        t = a @ sh
        omega = (t * s).sum(dim=1) / safe((t * t).sum(dim=1))
        step = alpha[:, None] * ph + omega[:, None] * sh
        x = torch.where(active[:, None], x + step, x)  # a frozen member's step may be non-finite
        r = torch.where(active[:, None], s - omega[:, None] * t, r)
        rho = rho_new
    x = out.index_copy(0, rows, x)
    return x, KrylovInfo(it, _wnorm(b - full_a @ x, full_weight) / full_bn)


def direct_solve(a: sp.spmatrix, b: np.ndarray) -> np.ndarray:
    """Reference: scipy sparse direct solve (SuperLU) of ``a x = b`` (b [n] or [n, K])."""
    lu = spla.splu(sp.csc_matrix(a), permc_spec="MMD_AT_PLUS_A")
    return lu.solve(np.asarray(b, dtype=np.float64))
