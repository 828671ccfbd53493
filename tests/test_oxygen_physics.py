"""Oxygen presets: Hill content and its inverse, K(D), O2 mass balance (steady and transient) for every
preset, monotone transport, prescribed Secomb flows, the paper preset's physiology on brain99."""

import math
from fractions import Fraction

import numpy as np
import pytest
import torch

from ngvu_torch.errors import ConfigError
from ngvu_torch.micro import haemoglobin as hb
from ngvu_torch.micro.flow import CoupledFlow, FlowParams
from ngvu_torch.micro.grid import Grid3D
from ngvu_torch.micro.network import read_network
from ngvu_torch.micro.prescribed import read_prescribed_flow
from ngvu_torch.micro.transport import PRESET_SUBMODELS, OxygenParams, OxygenTransport, resolve_preset
from ngvu_torch.params.loader import load_params
from ngvu_torch.units import MMHG_TO_PA, PA_TO_MMHG


def test_hill_content_and_inverse_are_exact():
    """C(P) against exact rational arithmetic (n = 3) and P(C(P)) = P, both to 1e-12 over 0-150 mmHg."""
    p = torch.linspace(0.0, 150.0, 3001, dtype=torch.float64)
    alpha, cap, p50 = 3.1e-5, 0.5 * 0.45, 38.0
    c, dc = hb.content(p, alpha, cap, p50, 3.0)
    exact = [float(Fraction(alpha) * Fraction(x) + Fraction(cap) * Fraction(x) ** 3 / (Fraction(x) ** 3 + 38**3))
             for x in p.tolist()]
    np.testing.assert_allclose(c.numpy(), exact, rtol=1e-12, atol=1e-16)
    back = hb.po2_from_content(c, alpha, cap, p50, 3.0)
    assert float((back - p).abs().max()) < 1e-12 * 150
    # derivative against a central difference away from P = 0
    h = 1e-4
    num = (hb.content(p[10:] + h, alpha, cap, p50, 3.0)[0] - hb.content(p[10:] - h, alpha, cap, p50, 3.0)[0]) / (2 * h)
    np.testing.assert_allclose(dc[10:].numpy(), num.numpy(), rtol=1e-6)


def test_intravascular_resistance_table():
    k = hb.intravascular_resistance(np.array([4.0, 4.5, 50.0, 60.0, 3.0])) / hb.K_TABLE_TO_SI
    np.testing.assert_allclose(k, [2.45, 2.225, 0.730, 0.730, 2.45], rtol=1e-14)
    kt = hb.intravascular_resistance(torch.tensor([4.5, 9.0], dtype=torch.float64)) / hb.K_TABLE_TO_SI
    np.testing.assert_allclose(kt.numpy(), [2.225, 1.355], rtol=1e-14)


def test_preset_resolution_keeps_the_hill_switch():
    assert resolve_preset(None) == "paper" and resolve_preset(None, hill=True) == "seed"
    assert resolve_preset("secomb") == "secomb"
    with pytest.raises(ConfigError, match="hill is the haemoglobin switch of the seed preset"):
        resolve_preset("paper", hill=True)
    with pytest.raises(ConfigError, match="oxygen preset 'x'; allowed: paper, seed, secomb"):
        resolve_preset("x")


@pytest.fixture(scope="module")
def brain99(shared_dir):
    path = shared_dir / "data" / "brain99" / "secomb_GreensV4_Brain_network.dat"
    net = read_network(path)
    ps = load_params(["micro", *PRESET_SUBMODELS])
    solved = CoupledFlow(net, Grid3D.around(net.nodes, 8), FlowParams.from_params(ps))
    boxed = CoupledFlow(net, Grid3D(net.box_lo, net.box_hi, (8, 8, 8)), FlowParams.from_params(ps))
    r0 = torch.as_tensor(net.radii)
    radii = r0[None]  # one member: the batch path is the same, CI time halves
    return path, net, ps, solved, boxed, radii


CASES = [("paper", False, "solve"), ("seed", False, "solve"), ("seed", True, "solve"), ("secomb", False, "network")]


@pytest.mark.parametrize("preset, hill, flows", CASES)
def test_o2_mass_balance_steady_and_transient(brain99, preset, hill, flows):
    """delivered = consumed + outflow (steady) and + change of content (each implicit-Euler step), to
    round-off; pO2 stays in [0, P_in] everywhere."""
    path, net, ps, solved, boxed, radii = brain99
    if flows == "network":
        flow, sol = boxed, read_prescribed_flow(path, net, members=1)
        ox = OxygenTransport(flow, OxygenParams.from_params(ps, preset, hill), sol.haematocrit)
    else:
        flow = solved
        sol = flow.solve(radii)
        ox = OxygenTransport(flow, OxygenParams.from_params(ps, preset, hill))
    st = ox.steady(sol, radii)
    b = ox.balance(st, sol, radii)
    assert float(((b["delivered"] - b["consumed"] - b["outflow"]) / b["delivered"]).abs().max()) < 1e-11
    p_in = ox.p.po2_inlet
    c = torch.cat([st.po2_vessel, st.po2_tissue], dim=1)
    assert bool((c >= 0).all() and (c <= p_in * (1 + 1e-14)).all())
    # transient from a state at 60 % of the steady pO2: every step conserves O2
    ops = ox.operators(sol, radii)
    old = 0.6 * c
    for dt in (0.05, 0.5):
        new, _, _, _ = ox.step(old, ops, dt)
        bt = ox.budget(new, ops, old, dt)
        err = (bt["delivered"] - bt["consumed"] - bt["outflow"] - bt["storage"]).abs() / bt["delivered"]
        assert float(err.max()) < 1e-9, (dt, err)
        assert bool((new >= 0).all() and (new <= p_in * (1 + 1e-14)).all())
        old = new
    # budgets are volumes of O2 per time: consumption of the order M0 x box volume
    assert 1e-16 < float(b["consumed"].min()) < 1e-13  # m^3 O2/s (1e-10 .. 1e-7 cm^3/s)


def test_prescribed_flows_and_refusal(brain99, tmp_path):
    path, net, ps, *_ = brain99
    pf = read_prescribed_flow(path, net)
    b = pf.boundary_flux[0].numpy() * 60e12  # nl/min
    assert b[b > 0].sum() == pytest.approx(13.0, rel=1e-12) and b.sum() == pytest.approx(0.0, abs=1e-12)
    assert len(pf.outflow_nodes) == 4 and np.all(pf.haematocrit == 0.4)
    lines = path.read_text().splitlines()
    lines[8] = lines[8].replace("7.50", "7.40")  # segment 1 (21 -> 49)
    bad = tmp_path / "bad.dat"
    bad.write_text("\n".join(lines))
    with pytest.raises(ConfigError, match=r"do not balance at interior node 21 \(net inflow 0.1 nl/min"):
        read_prescribed_flow(bad, read_network(bad))


def test_paper_preset_on_brain99_is_physiological(brain99):
    """Solved flows, paper preset: no anoxic tissue from a parameter or unit error; the consumption
    is M0 x volume within the Michaelis-Menten saturation, the extraction is brain-like."""
    _, net, ps, solved, _, radii = brain99
    sol = solved.solve(radii[:1])
    ox = OxygenTransport(solved, OxygenParams.from_params(ps, "paper"))
    st = ox.steady(sol, radii[:1])
    b = ox.balance(st, sol, radii[:1])
    m0_volume = ox.p.m0 * solved.grid.cell_volume * solved.grid.n_cells
    assert 0.9 < float(b["consumed"][0]) / m0_volume < 1.0
    assert 0.1 < float(b["consumed"][0] / b["delivered"][0]) < 0.5
    pt = st.po2_tissue[0] * PA_TO_MMHG
    assert float(pt.min()) > 1.0 and 15 < float(pt.mean()) < 45
    assert float(st.po2_vessel.max()) <= 75 * MMHG_TO_PA * (1 + 1e-14)


def test_seed_preset_budget_units():
    """seed budgets are pO2-unit fluxes converted with alpha_b = 3.1e-5 /mmHg."""
    ps = load_params(["micro"])
    p = OxygenParams.from_params(ps, "seed")
    assert p.m3_o2_per_content == pytest.approx(3.1e-5 / MMHG_TO_PA) and math.isinf(
        OxygenParams.from_params(ps, "paper").p_wall)
