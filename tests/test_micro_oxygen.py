"""Oxygen transport: steady O2 budget, physiological bounds, transient -> steady, Hill option."""

import pytest
import torch

from ngvu_torch.micro.flow import CoupledFlow, FlowParams
from ngvu_torch.micro.grid import Grid3D
from ngvu_torch.micro.network import read_network
from ngvu_torch.micro.transport import OxygenParams, OxygenTransport
from ngvu_torch.params.loader import load_params


@pytest.fixture(scope="module")
def setup(shared_dir):
    net = read_network(shared_dir / "data" / "brain99" / "brain99_network.dgf")
    ps = load_params(["micro"])
    flow = CoupledFlow(net, Grid3D.around(net.nodes, 16), FlowParams.from_params(ps))
    r0 = torch.as_tensor(net.radii)
    radii = torch.stack([r0, 1.15 * r0])
    return flow, ps, radii, flow.solve(radii)


@pytest.fixture(scope="module")
def steady(setup):
    """Steady states without and with haemoglobin: {hill: (transport, state)}."""
    flow, ps, radii, sol = setup
    out = {}
    for hill in (False, True):
        ox = OxygenTransport(flow, OxygenParams.from_params(ps, "seed", hill=hill))
        out[hill] = ox, ox.steady(sol, radii)
    return out


@pytest.mark.parametrize("hill", [False, True])
def test_steady_budget_and_bounds(setup, steady, hill):
    flow, ps, radii, sol = setup
    ox, st = steady[hill]
    b = ox.balance(st, sol, radii)
    imbalance = (b["delivered"] - b["consumed"] - b["outflow"]) / b["delivered"]
    assert float(imbalance.abs().max()) < 1e-10
    assert bool((b["consumed"] > 0).all() and (b["outflow"] > 0).all())
    p_in = ox.p.po2_inlet
    assert bool((st.po2_tissue > 0).all() and (st.po2_tissue < p_in).all())
    assert bool((st.po2_vessel > 0).all() and (st.po2_vessel <= p_in).all())
    # more flow (dilated member) delivers more O2 and raises the tissue pO2
    assert float(b["delivered"][1]) > float(b["delivered"][0])
    assert float(st.po2_tissue[1].mean()) > float(st.po2_tissue[0].mean())


def test_haemoglobin_raises_tissue_oxygen(steady):
    plain, hill = steady[False][1], steady[True][1]
    assert float(hill.po2_tissue.mean()) > 5 * float(plain.po2_tissue.mean())


def test_transient_tends_to_steady(setup, steady):
    flow, ps, radii, sol = setup
    ox, st = steady[False]
    steady = torch.cat([st.po2_vessel, st.po2_tissue], dim=1)
    times, states, converged = ox.transient(sol, radii, duration=12.0, dt=0.5, record_every=4)
    assert bool(converged.all()) and bool(st.converged.all())
    err = [float(((s - steady).abs().max(dim=1).values / steady.abs().max(dim=1).values).max()) for s in states]
    assert times.tolist() == pytest.approx([2.0, 4.0, 6.0, 8.0, 10.0, 12.0])
    assert all(a > b for a, b in zip(err, err[1:]))
    assert err[0] > 1e-3 and err[-1] < 1e-6
