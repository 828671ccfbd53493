"""Coupled 3D-1D flow: conservation, level condition, vessel-only limit, torch vs scipy, coupling convergence."""

from dataclasses import replace

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch

from ngvu_torch.blood import pries_viscosity
from ngvu_torch.micro.coupling import surface_coupling
from ngvu_torch.micro.flow import CoupledFlow, FlowParams
from ngvu_torch.micro.grid import Grid3D
from ngvu_torch.micro.network import Network, read_network
from ngvu_torch.params.loader import load_params
from ngvu_torch.units import MMHG_TO_PA


@pytest.fixture(scope="module")
def net(shared_dir):
    return read_network(shared_dir / "data" / "brain99" / "brain99_network.dgf")


@pytest.fixture(scope="module")
def params():
    return FlowParams.from_params(load_params(["micro"]))


@pytest.fixture(scope="module")
def radii(net):
    """Three members: R0, a uniform 10 % dilation, and random +-15 % per segment."""
    r0 = torch.as_tensor(net.radii)
    rng = np.random.default_rng(5)
    return torch.stack([r0, 1.1 * r0, r0 * torch.as_tensor(rng.uniform(0.85, 1.15, net.n_segments))])


@pytest.fixture(scope="module")
def solved(net, params, radii):
    flow = CoupledFlow(net, Grid3D.around(net.nodes, 16), params)
    return flow, flow.solve(radii)


def _node_divergence(net, q):
    e = torch.as_tensor(net.edges)
    return torch.zeros(q.shape[0], net.n_nodes, dtype=q.dtype).index_add_(1, e[:, 0], q).index_add_(1, e[:, 1], -q)


def test_mass_balance_at_every_node_and_per_component(net, solved):
    flow, s = solved
    q_in = s.inflow.max(dim=1).values[:, None]
    node = _node_divergence(net, s.flow) + s.leakage - s.boundary_flux
    assert float((node.abs() / q_in).max()) < 1e-10
    comp = torch.as_tensor(flow.bc.components)
    for c in range(flow.bc.n_components):
        inflow = s.boundary_flux[:, comp == c].clamp_min(0).sum(1)
        outflow = (-s.boundary_flux[:, comp == c]).clamp_min(0).sum(1)
        leak = s.leakage[:, comp == c].sum(1)
        assert torch.allclose(inflow, s.inflow[:, c], rtol=1e-14)
        assert float(((inflow - outflow - leak) / inflow).abs().max()) < 1e-10
    # closed tissue: what leaves the vessels enters the tissue
    assert float((s.leakage.sum(1) / q_in[:, 0]).abs().max()) < 1e-10


def test_leakage_matches_the_coupling_term_and_tissue_balance(net, solved, params):
    flow, s = solved
    w = flow.coupling.node  # independent evaluation of L_p W (p1 - p3 - sigma dpi)
    for m in range(s.p_vessel.shape[0]):
        p1, p3 = s.p_vessel[m].numpy(), s.p_tissue[m].numpy()
        j = params.l_p * (np.asarray(w.sum(axis=1)).ravel() * (p1 - params.sigma_dpi) - w @ p3)
        assert np.allclose(s.leakage[m].numpy(), j, rtol=1e-12, atol=1e-12 * np.abs(j).max())
        # tissue cells: TPFA divergence of the Darcy flux = the leakage received from the vessels
        r, c, v = flow.grid.tpfa(params.k3)
        div = sp.csr_matrix((v, (r, c)), shape=(flow.grid.n_cells,) * 2) @ p3
        source = params.l_p * (w.T @ p1 - np.asarray(w.sum(axis=0)).ravel() * (p3 + params.sigma_dpi))
        assert np.abs(div - source).max() < 1e-8 * np.abs(source).max()
    assert float(s.leakage.abs().sum(1).max() / s.inflow.sum(1).min()) < 1e-2  # leakage is small


def test_mean_capillary_pressure_equals_target(solved, params):
    flow, s = solved
    m = torch.as_tensor(flow.bc.mean_weights)
    mean = (s.p_vessel @ m.T) / MMHG_TO_PA  # [B, C]
    assert float((mean - params.mean_pressure / MMHG_TO_PA).abs().max()) < 0.01
    assert params.mean_pressure / MMHG_TO_PA == 30.0


def test_paper_inflows(solved):
    _, s = solved
    assert s.inflow[0].numpy() * 1e6 == pytest.approx([8.19e-8, 5.75e-8], rel=0.01)  # cm^3/s


def test_batched_krylov_agrees_with_scipy_direct(solved, radii):
    flow, s = solved
    d = flow.solve(radii, method="direct")
    for name in ("p_vessel", "p_tissue", "flow", "wall_shear_stress"):
        a, b = getattr(s, name), getattr(d, name)
        assert float(((a - b).abs().max(dim=1).values / b.abs().max(dim=1).values).max()) < 1e-8, name
    assert s.relative_residual < 1e-9


def _network_only(net, radii, params):
    """Independent Poiseuille network solve with the same BCs (no wall exchange), per component."""
    r, length = radii, net.lengths
    g = np.pi * r**4 / (8 * pries_viscosity(2e6 * r) * length)
    n = net.n_nodes
    lap = np.zeros((n, n))
    for (i, j), ge in zip(net.edges, g):
        lap[[i, j], [i, j]] += ge
        lap[i, j] -= ge
        lap[j, i] -= ge
    comp, bnd = net.components(), net.boundary_nodes
    p = np.zeros(n)
    for c in np.unique(comp):
        nodes = np.flatnonzero(comp == c)
        ends = [k for k in bnd if comp[k] == c]
        r0 = np.array([net.radii[net.boundary_segment(k)] for k in ends])  # classification by R0
        rb = np.array([r[net.boundary_segment(k)] for k in ends])  # magnitudes by the current radii
        k_in = int(np.argmax(r0))  # first maximum = lowest node index
        q_in = params.q0 * (rb[k_in] / params.r_root) ** params.gamma
        b = np.zeros(n)
        out = [k for i, k in enumerate(ends) if i != k_in]
        b[ends[k_in]] = q_in
        b[out] = -q_in * np.delete(rb, k_in) ** 2 / (np.delete(rb, k_in) ** 2).sum()
        half = np.zeros(n)
        np.add.at(half, net.edges.ravel(), np.repeat(length / 2, 2))
        mw = half[nodes] / half[nodes].sum()
        a = np.vstack([lap[np.ix_(nodes, nodes)], g.mean() * mw])  # rows of comparable size
        p[nodes] = np.linalg.lstsq(a, np.append(b[nodes], g.mean() * params.mean_pressure), rcond=None)[0]
    return g * (p[net.edges[:, 0]] - p[net.edges[:, 1]]), p


def test_vessel_only_limit_matches_network_solve(net, params, radii):
    flow = CoupledFlow(net, Grid3D.around(net.nodes, 16), replace(params, l_p=1e-20))
    s = flow.solve(radii)
    for m in range(radii.shape[0]):
        q_ref, p_ref = _network_only(net, radii[m].numpy(), params)
        assert np.abs(s.flow[m].numpy() - q_ref).max() < 1e-8 * np.abs(q_ref).max()
        assert np.abs(s.flow[m].numpy() / q_ref - 1).max() < 1e-8
        assert np.abs(s.p_vessel[m].numpy() - p_ref).max() < 1e-8 * p_ref.max()


def _dirichlet_faces(grid, k, axes):
    """Boundary faces of ``axes`` with a prescribed value: (cell, face centre, 2 k |face| / h)."""
    idx, cent = np.arange(grid.n_cells).reshape(grid.zyx), grid.centres()
    cells, centres, trans = [], [], []
    for d in axes:
        for end, pos in ((0, grid.lo[d]), (grid.shape[d] - 1, grid.hi[d])):
            c = np.take(idx, end, axis=2 - d).ravel()
            fc = cent[c].copy()
            fc[:, d] = pos
            cells.append(c)
            centres.append(fc)
            trans.append(np.full(c.size, 2 * k * grid.face_area(d) / grid.h[d]))
    return np.concatenate(cells), np.concatenate(centres), np.concatenate(trans)


def test_averaging_coupling_converges_on_manufactured_straight_vessel():
    """A vessel of radius R along z at fixed p1 = P in tissue with the exact radial solution
    p3 = pR (r < R), pR - q/(2 pi K3) ln(r/R) (r > R), q = 2 pi R L_p (P - pR), prescribed on the
    x/y faces (z faces closed). Strong exchange (L_p R / K3 = 5e3) makes the tissue near the vessel
    matter. Observed order of the cell-wise L2 error: about 1.4 (first order or better asserted)."""
    r, half, lz, k3, lp, p, pr = 4e-6, 40e-6, 20e-6, 1e-18 / 1.3e-3, 1e-9, 4000.0, 3000.0
    q = 2 * np.pi * r * lp * (p - pr)

    def exact(x, y):
        d = np.hypot(x, y)
        return np.where(d < r, pr, pr - q / (2 * np.pi * k3) * np.log(np.maximum(d, r) / r))

    ns, errs, leak_err = [8, 16, 32, 64], [], []
    for n in ns:
        x0 = np.array([0.31, 0.17]) * 2 * half / n  # same position relative to the cells on every grid
        nodes = np.array([[x0[0], x0[1], 0.0], [x0[0], x0[1], lz / 2], [x0[0], x0[1], lz]])
        vessel = Network(nodes, np.array([[0, 1], [1, 2]]), np.array([r, r]), np.array([-half, -half, 0.0]),
                         np.array([half, half, lz]))
        grid = Grid3D(np.array([-half, -half, 0.0]), np.array([half, half, lz]), (n, n, 2))
        w = surface_coupling(vessel, grid, 20, 40).node
        rr, cc, vv = grid.tpfa(k3)
        cells, faces, trans = _dirichlet_faces(grid, k3, (0, 1))
        w3 = np.asarray(w.sum(axis=0)).ravel()
        a = sp.csr_matrix((vv, (rr, cc)), shape=(grid.n_cells,) * 2) + sp.diags(
            np.bincount(cells, trans, minlength=grid.n_cells) + lp * w3)
        rhs = np.bincount(cells, trans * exact(faces[:, 0] - x0[0], faces[:, 1] - x0[1]),
                          minlength=grid.n_cells) + lp * w3 * p
        p3 = spla.spsolve(a.tocsc(), rhs)
        c = grid.centres()
        errs.append(np.sqrt(np.mean((p3 - exact(c[:, 0] - x0[0], c[:, 1] - x0[1])) ** 2)) / (p - pr))
        leak_err.append(abs(lp * (w.sum() * p - (w @ p3).sum()) / (q * lz) - 1))
    order = -np.polyfit(np.log(ns), np.log(errs), 1)[0]
    assert all(e1 > e2 for e1, e2 in zip(errs, errs[1:]))
    assert order > 1.0, (errs, order)
    assert leak_err[-1] < 0.02 and leak_err[-1] < leak_err[0] / 10


def test_brain99_flow_matches_the_notes_network_check(net, solved):
    """Notes microcirculation_3d1d.md sec. 3.2 ('paper-like variant', Poiseuille + Pries, q = 0.46):
    main-bed dp_max 43.7 mmHg, max flow 4.9 nl/min, median velocity 0.38 mm/s, isolated vessel
    dp 3.2 mmHg at 3.45 nl/min, outlet flows 0.88 (R 3.5), 0.65 (3.0), 0.45 (2.5), 0.29 (2.0) nl/min."""
    flow, s = solved
    nl_min = 1e12 * 60
    comp = flow.bc.components
    p = s.p_vessel[0].numpy() / MMHG_TO_PA
    main, iso = (0, 1) if (comp == 0).sum() > (comp == 1).sum() else (1, 0)
    assert np.ptp(p[comp == main]) == pytest.approx(43.7, abs=0.1)  # 43.63 coupled, 43.65 leakage-free
    assert np.ptp(p[comp == iso]) == pytest.approx(3.2, abs=0.05)
    q = s.flow[0].abs().numpy() * nl_min
    assert q.max() == pytest.approx(4.9, abs=0.05)
    assert np.median(s.velocity[0].abs().numpy()) * 1e3 == pytest.approx(0.38, abs=0.005)
    out = -s.boundary_flux[0, flow.bc.outlets].numpy() * nl_min
    r_out = net.radii_um[flow.bc.outlet_segment]
    for r, ref in ((3.5, 0.88), (3.0, 0.65), (2.5, 0.45), (2.0, 0.29)):
        assert out[(r_out == r) & (comp[flow.bc.outlets] == main)] == pytest.approx(ref, abs=0.005)
    assert out[comp[flow.bc.outlets] == iso] == pytest.approx(3.45, abs=0.005)


def test_inflow_ends_are_the_same_vessels_in_both_file_formats(shared_dir):
    """Largest R0 per component (ties: lowest node index) picks the 4.5 um vessel (Secomb node 49)
    and, of the two 4.0 um ends, Secomb node 4 (GreensV4's inflow end) in both formats."""
    from ngvu_torch.micro.boundary import flow_boundary

    d = shared_dir / "data" / "brain99"
    sec, dgf = (read_network(d / f) for f in ("secomb_GreensV4_Brain_network.dat", "brain99_network.dgf"))
    a, b = flow_boundary(sec), flow_boundary(dgf)
    key = lambda net, bc: sorted(map(tuple, np.round(net.nodes[bc.inlet] * 1e6, 3)))  # noqa: E731
    assert key(sec, a) == key(dgf, b)
    assert sorted(sec.radii_um[a.inlet_segment]) == [4.0, 4.5]
    assert sorted(np.round(sec.nodes[a.inlet] * 1e6, 1).tolist()) == [[0.0, 108.0, 87.0], [105.0, 119.0, 140.0]]
    assert len(a.outlets) == 10 and set(a.outlet_component) == {0, 1}


def test_single_component_network(params):
    """C = 1 (no transfer columns): torch agrees with scipy, the level condition holds, mass balances."""
    from ngvu_torch.micro.synthetic import synthetic_network

    net = synthetic_network(11, through_vessel=False)
    flow = CoupledFlow(net, Grid3D.around(net.nodes, 8), params)
    r = torch.as_tensor(net.radii)[None] * torch.tensor([[1.0], [0.9]], dtype=torch.float64)
    s, d = flow.solve(r), flow.solve(r, method="direct")
    assert float((s.p_vessel - d.p_vessel).abs().max() / d.p_vessel.abs().max()) < 1e-8
    node = _node_divergence(net, s.flow) + s.leakage - s.boundary_flux
    assert float((node.abs().max(dim=1).values / s.inflow[:, 0]).max()) < 1e-10
    mean = s.p_vessel @ torch.as_tensor(flow.bc.mean_weights).T / MMHG_TO_PA
    assert float((mean - 30).abs().max()) < 0.01


def test_a_member_solution_does_not_depend_on_its_place_in_the_batch():
    """Chunk invariance of the batched solves: each member of a batch of three (different radii) gives bitwise
    the flow and steady oxygen of that member solved alone. The shipped synthetic network has an odd number of
    vessel nodes, so the members' vessel blocks sit at differently aligned offsets: batched MKL kernels gave
    other last bits there on an AVX2 CPU (linalg.member_matmul)."""
    from ngvu_torch.micro.synthetic import synthetic_network
    from ngvu_torch.micro.transport import OxygenParams, OxygenTransport

    net = synthetic_network(0)
    ps = load_params(["micro"])
    flow = CoupledFlow(net, Grid3D.around(net.nodes, 8), FlowParams.from_params(ps))
    assert flow.n1 % 2 == 1
    r0 = torch.as_tensor(net.radii)
    jitter = torch.as_tensor(np.random.default_rng(2).uniform(0.9, 1.1, net.n_segments))
    radii = torch.stack([r0, 1.1 * r0, r0 * jitter])
    oxygen = OxygenTransport(flow, OxygenParams.from_params(ps, "paper"))

    def solve(r):
        sol = flow.solve(r)
        o2 = oxygen.steady(sol, r)
        return sol.p_vessel, sol.p_tissue, sol.flow, sol.wall_shear_stress, sol.transmural, o2.po2_vessel, o2.po2_tissue

    together = solve(radii)
    for m in range(3):
        alone = solve(radii[m:m + 1])
        for name, a, b in zip(("p_vessel", "p_tissue", "flow", "wss", "transmural", "po2_vessel", "po2_tissue"),
                              together, alone):
            assert torch.equal(a[m], b[0]), (m, name, float((a[m] - b[0]).abs().max()))


def test_input_sensitivity_matches_differences_of_the_coupled_solve(net, solved, radii):
    """The Jacobian of (transmural pressure, wall shear stress) by the radii of the vessel network alone
    (CoupledFlow.input_sensitivity, the tissue held) against central differences of the coupled 3D-1D direct solve
    (relative step 1e-5) for four segments of the perturbed member, column by column, relative to the column's
    largest entry. Measured: the shear stress within 0.06 %, the vessel-pressure part of the transmural pressure
    within 0.06 %, the transmural pressure within 4.3 % (the tissue pressure next to the wall follows the vessel
    pressure by a few per cent; left out)."""
    flow, s = solved
    r = radii[2:3]
    jac = flow.input_sensitivity(r, flow.solve(r, method="direct"))[0]  # [2, e, j]
    e = torch.as_tensor(net.edges)
    for j in (0, 7, 20, int(flow.bc.inlet_segment[0])):
        h = 1e-5 * float(r[0, j])
        plus, minus = r.clone(), r.clone()
        plus[0, j] += h
        minus[0, j] -= h
        a, b = flow.solve(plus, method="direct"), flow.solve(minus, method="direct")
        d = lambda x, y: (x - y)[0] / (2 * h)  # noqa: E731
        dp1 = d(a.p_vessel, b.p_vessel)
        checks = ((jac[1, :, j], d(a.wall_shear_stress, b.wall_shear_stress), 2e-3),
                  (jac[0, :, j], 0.5 * (dp1[e[:, 0]] + dp1[e[:, 1]]), 2e-3),
                  (jac[0, :, j], d(a.transmural, b.transmural), 0.08))
        for k, (mine, fd, tol) in enumerate(checks):
            assert float((mine - fd).abs().max()) < tol * float(fd.abs().max()), (j, k)
