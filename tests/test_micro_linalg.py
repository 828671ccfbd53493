"""Building blocks: TPFA grid operator, separable tissue inverse, surface coupling weights, Hill content."""

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch

from ngvu_torch.micro.coupling import surface_coupling
from ngvu_torch.micro.grid import Grid3D
from ngvu_torch.micro.linalg import BatchedMatrix, Pattern, SeparableInverse, bicgstab, cg
from ngvu_torch.micro.network import Network
from ngvu_torch.micro.transport import OxygenParams
from ngvu_torch.units import MMHG_TO_PA

GRID = Grid3D(np.array([0.0, -1e-5, 2e-6]), np.array([6e-5, 4e-5, 3e-5]), (6, 5, 4))


def _tpfa(grid, k):
    r, c, v = grid.tpfa(k)
    return sp.csr_matrix((v, (r, c)), shape=(grid.n_cells,) * 2)


def test_tpfa_is_the_kronecker_sum_of_the_axis_factors_and_conserves():
    k = 7.7e-16
    a = _tpfa(GRID, k)
    mx, my, mz = (sp.csr_matrix(GRID.axis_operator(d)) for d in range(3))
    ix, iy, iz = (sp.identity(GRID.shape[d]) for d in range(3))
    kron = GRID.cell_volume * k * (sp.kron(sp.kron(iz, iy), mx) + sp.kron(sp.kron(iz, my), ix)
                                   + sp.kron(sp.kron(mz, iy), ix))
    assert abs(a - kron).max() < 1e-12 * abs(a).max()
    assert np.abs(a @ np.ones(GRID.n_cells)).max() < 1e-12 * abs(a).max()  # closed box: constants in the kernel
    # a linear field has the exact face fluxes: interior rows vanish, the closed faces do not
    x = GRID.centres()[:, 0]
    assert np.abs((a @ x).reshape(GRID.zyx)[:, :, 1:-1]).max() < 1e-9 * k * GRID.face_area(0)


def test_separable_inverse_is_exact_for_the_shifted_grid_operator():
    k, delta = 2.0, torch.tensor([0.3, 5.0], dtype=torch.float64)
    inv = SeparableInverse(tuple(GRID.axis_operator(d) for d in range(3)), k * GRID.cell_volume)
    rhs = torch.randn(2, GRID.n_cells, 3, dtype=torch.float64)
    got = inv(rhs, delta)
    for b in range(2):
        a = _tpfa(GRID, k) + float(delta[b]) * sp.identity(GRID.n_cells)
        ref = spla.spsolve(a.tocsc(), rhs[b].numpy())
        assert np.abs(got[b].numpy() - ref).max() < 1e-10 * np.abs(ref).max()


def test_batched_krylov_solvers_match_scipy():
    rng = np.random.default_rng(0)
    a = _tpfa(GRID, 1.0).tocoo()
    n = GRID.n_cells
    rows, cols = np.concatenate([a.row, np.arange(n)]), np.concatenate([a.col, np.arange(n)])
    pattern = Pattern(rows, cols, n)
    sym = np.concatenate([a.data, np.full(n, 1e-3)])
    vals = np.stack([sym, sym * 2])
    # a non-symmetric member: upwind-like perturbation of the off-diagonals
    skew = sym.copy()
    off = rows != cols
    skew[off] *= 1 + 0.5 * rng.uniform(-1, 1, off.sum())
    skew[~off] = 0
    diag = -np.bincount(rows[off], skew[off], minlength=n) + 1e-3
    skew[len(a.data):] = diag
    m_sym = BatchedMatrix(pattern, pattern.coalesce(torch.as_tensor(vals)))
    m_ns = BatchedMatrix(pattern, pattern.coalesce(torch.as_tensor(skew[None])))
    b = torch.as_tensor(rng.standard_normal((2, n, 2)))
    w = m_sym.diagonal().rsqrt()
    x, info = cg(m_sym.__matmul__, lambda r: r / m_sym.diagonal()[..., None], b, w, rtol=1e-12)
    for k in range(2):
        assert np.allclose(x[k].numpy(), spla.spsolve(m_sym.scipy(k).tocsc(), b[k].numpy()), rtol=1e-8, atol=1e-8)
    x, info = bicgstab(m_ns, Jacobi(m_ns.diagonal()), b[:1], m_ns.diagonal().abs().rsqrt(), rtol=1e-12)
    assert np.allclose(x[0].numpy(), spla.spsolve(m_ns.scipy(0).tocsc(), b[0].numpy()), rtol=1e-7, atol=1e-8)
    assert float(info.relative_residual.max()) < 1e-11


class Jacobi:
    """Diagonal preconditioner with the ``take`` of :class:`~ngvu_torch.micro.linalg.BlockJacobi`."""

    def __init__(self, diag):
        self.diag = diag

    def take(self, members):
        return Jacobi(self.diag[members])

    def __call__(self, r):
        return r / self.diag[..., None]


def test_bicgstab_gathers_the_members_still_iterating_bitwise():
    """Members that need more iterations are gathered into a narrower batch once they fit half of it: every
    member's solution is bitwise its solve alone (no gathering), with per-member tolerances."""
    rng = np.random.default_rng(1)
    a = _tpfa(GRID, 1.0).tocoo()
    n = GRID.n_cells
    pattern = Pattern(np.concatenate([a.row, np.arange(n)]), np.concatenate([a.col, np.arange(n)]), n)
    off = a.row != a.col
    vals = []
    for shift in (1e-1, 1e-2, 1e-3, 1e-4, 3e-2):  # weaker shifts: more iterations
        v = np.concatenate([a.data, np.zeros(n)])
        v[:len(a.data)][off] *= 1 + 0.3 * rng.uniform(-1, 1, off.sum())
        v[len(a.data):] = -np.bincount(a.row[off], v[:len(a.data)][off], minlength=n) + shift
        v[:len(a.data)][~off] = 0
        vals.append(v)
    m = BatchedMatrix(pattern, pattern.coalesce(torch.as_tensor(np.stack(vals))))
    b = torch.as_tensor(rng.standard_normal((5, n, 1)))
    w = m.diagonal().abs().rsqrt()
    rtol = torch.tensor([[1e-12], [1e-6], [1e-12], [1e-10], [1e-3]], dtype=torch.float64)
    x, info = bicgstab(m, Jacobi(m.diagonal()), b, w, rtol=rtol)
    iters = []
    for k in range(5):
        one = torch.tensor([k])
        xk, ik = bicgstab(m.take(one), Jacobi(m.diagonal()[one]), b[one], w[one], rtol=rtol[one])
        assert torch.equal(x[k], xk[0]), k
        assert float(ik.relative_residual) <= float(rtol[k])
        iters.append(ik.iterations)
    assert len(set(iters)) >= 4 and info.iterations == max(iters)  # gathering happened: counts differ


def test_surface_weights_are_the_lateral_surfaces_on_exact_circles():
    nodes = np.array([[5e-6, 3e-6, 4e-6], [4.5e-5, 2.5e-5, 2.2e-5], [5.5e-5, 3.5e-5, 2.8e-5]])
    net = Network(nodes, np.array([[0, 1], [1, 2]]), np.array([3e-6, 2e-6]), GRID.lo, GRID.hi)
    c = surface_coupling(net, GRID, 20, 20)
    lengths = net.lengths
    half_area = np.repeat(np.pi * net.radii * lengths, 2)  # each half: 2 pi R L/2
    assert np.asarray(c.half.sum(axis=1)).ravel() == pytest.approx(half_area, rel=1e-13)
    assert c.node_area == pytest.approx([half_area[0], half_area[1] + half_area[2], half_area[3]], rel=1e-13)
    assert c.cell_area.sum() == pytest.approx(2 * np.pi * (net.radii * lengths).sum(), rel=1e-13)
    # weights land only in cells within R (+ a cell diagonal) of the axis
    centres = GRID.centres()[np.unique(c.half.indices)]
    d = np.min([np.linalg.norm(np.cross(centres - nodes[i], (nodes[j] - nodes[i]) / lengths[e]), axis=1)
                for e, (i, j) in enumerate(net.edges)], axis=0)
    assert d.max() <= net.radii.max() + np.linalg.norm(GRID.h) / 2


def test_hill_content_and_derivative():
    """The seed preset's --hill content C = P + beta S(P) (pO2 units): half saturation at P50, dC/dP."""
    from ngvu_torch.params.loader import load_params

    ox = OxygenParams.from_params(load_params(["micro"]), "seed", hill=True)
    beta = ox.hb_capacity * ox.hb_haematocrit
    p = torch.linspace(10.0, 1.2e4, 50, dtype=torch.float64)
    c, dc = ox.content(p, beta)
    s50 = ox.content(torch.tensor([ox.p50], dtype=torch.float64), beta)[0] - ox.p50
    assert float(s50) == pytest.approx(0.5 * beta, rel=1e-12)  # half saturation at P50
    h = 1e-3
    fd = (ox.content(p + h, beta)[0] - ox.content(p - h, beta)[0]) / (2 * h)
    assert torch.allclose(dc, fd, rtol=1e-6)
