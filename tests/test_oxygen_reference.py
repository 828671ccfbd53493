"""Reference comparison (opt-in, NGVU_LONG=1): brain99, Secomb's parameter set, the flows of his
network.dat, finite volumes at 32^3 against the independent Green's-function solution (16^3 tissue
points, mirror images for the closed box). Measured on this 2-core machine: about 6 min under load
(Green's 90 s, finite volumes 270 s); the numbers are in docs/micro.md."""

import os

import numpy as np
import pytest
import torch

from ngvu_torch.micro.flow import CoupledFlow, FlowParams
from ngvu_torch.micro.greens import solve_greens
from ngvu_torch.micro.grid import Grid3D
from ngvu_torch.micro.network import read_network
from ngvu_torch.micro.prescribed import read_prescribed_flow
from ngvu_torch.micro.transport import (PRESET_SUBMODELS, OxygenParams, OxygenTransport, tissue_statistics,
                                        vessel_mean)
from ngvu_torch.params.loader import load_params
from ngvu_torch.units import PA_TO_MMHG

pytestmark = pytest.mark.skipif(os.environ.get("NGVU_LONG") != "1",
                                reason="Green's-function reference comparison takes about 6 min; run with NGVU_LONG=1")


def test_finite_volumes_agree_with_the_greens_function_solution(shared_dir):
    path = shared_dir / "data" / "brain99" / "secomb_GreensV4_Brain_network.dat"
    net = read_network(path)
    ps = load_params(["micro", *PRESET_SUBMODELS])
    params = OxygenParams.from_params(ps, "secomb")
    pf = read_prescribed_flow(path, net)
    g = solve_greens(net, pf.flow[0].numpy(), pf.haematocrit, params, m=16)
    flow = CoupledFlow(net, Grid3D(net.box_lo, net.box_hi, (32, 32, 32)), FlowParams.from_params(ps))
    radii = torch.as_tensor(net.radii)[None]
    ox = OxygenTransport(flow, params, haematocrit=pf.haematocrit)
    st = ox.steady(pf, radii)
    fv = tissue_statistics(st.po2_tissue * PA_TO_MMHG)
    gs = tissue_statistics(torch.as_tensor(g.po2_tissue)[None] * PA_TO_MMHG)
    assert abs(float(fv["mean"] - gs["mean"])) < 1.5
    for k in ("p10", "p50", "p90"):
        assert abs(float(fv[k] - gs[k])) < 2.5, k
    consumed = float(ox.balance(st, pf, radii)["consumed"][0])
    assert abs(consumed / g.consumed - 1) < 0.05
    assert (g.delivered - g.consumed - g.outflow) / g.delivered == pytest.approx(0, abs=1e-10)
    g_mean = (g.po2_blood * g.sub_length).sum() / g.sub_length.sum()
    assert abs(float(vessel_mean(st.po2_vessel, net)[0]) - g_mean) * PA_TO_MMHG < 2.0
    out = pf.outflow_nodes
    np.testing.assert_allclose(st.po2_vessel[0, out].numpy() * PA_TO_MMHG, g.po2_node[out] * PA_TO_MMHG, atol=2.0)
