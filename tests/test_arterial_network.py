"""Network table, loader validation, steady linear solve, tube law and inflow (cheap checks)."""

import csv
import math

import numpy as np
import pytest
import scipy.sparse
import scipy.sparse.linalg
import torch

from ngvu_torch.arterial.inflow import HalfSineInflow, TabulatedInflow
from ngvu_torch.arterial.network import load_network, member_vessels
from ngvu_torch.arterial.steady import linear_steady_state
from ngvu_torch.arterial.tube_law import area, pressure, stiffness
from ngvu_torch.errors import ConfigError
from ngvu_torch.params import load_params
from ngvu_torch.units import PA_S_M3_TO_DYN_S_CM5, mmhg_to_dyncm2

ARTERIAL = load_params(["arterial"]).values("arterial")


def _packaged_rows():
    from importlib import resources

    with (resources.files("ngvu_torch") / "data" / "arterial_alastruey2007_37.csv").open() as f:
        return list(csv.DictReader(f))


def _write(tmp_path, rows, name="net.csv"):
    path = tmp_path / name
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0].keys()))
        w.writeheader()
        w.writerows(rows)
    return path


def test_packaged_table_agrees_with_the_reference_csv(shared_dir):
    """Every number of our table against the reference transcription (Koppl lengths: ACoA 0.5, v17 9.86)."""
    table = shared_dir / "reference/arterial_network_alastruey2007.csv"
    ref = {r["vessel_id"]: r for r in csv.DictReader(table.read_text().splitlines())}
    for r in _packaged_rows():
        x = ref[r["vessel"]]
        for ours, theirs in [("length_cm", "length_cm_in_koppl_data"), ("radius_cm", "radius_cm"),
                             ("wall_thickness_cm", "wall_thickness_cm"), ("young_modulus_MPa", "young_modulus_MPa"),
                             ("gamma", "gamma_profile"), ("inlet_node", "inlet_node"), ("outlet_node", "outlet_node"),
                             ("RT_calibrated_Pa_s_m3", "RT_koppl_calibrated37_Pa_s_m3"),
                             ("CT_calibrated_m3_Pa", "CT_koppl_calibrated37_m3_Pa")]:
            assert (r[ours] == "") == (x[theirs] == ""), (r["vessel"], ours)
            if r[ours]:
                assert float(r[ours]) == pytest.approx(float(x[theirs]), rel=1e-9), (r["vessel"], ours)
        if x["RT_alastruey2007_1e9_Pa_s_m3"]:
            assert float(r["RT_alastruey_Pa_s_m3"]) == pytest.approx(float(x["RT_alastruey2007_1e9_Pa_s_m3"]) * 1e9)
    net = load_network()
    assert net.n_vessels == 37 and net.n_nodes == 34
    assert (net.terminals + 1).tolist() == [8, 10, 13, 15, 16, 23, 24, 29, 30, 32, 33, 35, 37]


def test_derived_wave_speed_and_impedance_match_reference(shared_dir):
    table = shared_dir / "reference/arterial_network_alastruey2007.csv"
    ref = list(csv.DictReader(table.read_text().splitlines()))
    mv = member_vessels(load_network(), ARTERIAL)
    c0_ref = torch.tensor([float(r["c0_m_s_derived"]) for r in ref], dtype=torch.float64)
    z0_ref = torch.tensor([float(r["Z0_rho_c0_over_A0_Pa_s_m3_derived"]) for r in ref], dtype=torch.float64)
    torch.testing.assert_close(mv.c0[0] / 100, c0_ref, rtol=2e-3, atol=0)
    torch.testing.assert_close(mv.z0[0] / PA_S_M3_TO_DYN_S_CM5, z0_ref, rtol=2e-3, atol=0)
    # Pries in-vivo viscosity at the reference diameters: 3.2005-3.2052 mPa s (arterial_1d.md sec. 3)
    assert 0.032004 < float(mv.mu.min()) and float(mv.mu.max()) < 0.032053


def test_tube_law_round_trip():
    a0 = torch.tensor([0.5, 0.02], dtype=torch.float64)
    g0 = stiffness(torch.tensor([0.1, 0.03], dtype=torch.float64), 4e6, a0)
    p = torch.tensor([1.3e5, -2e3], dtype=torch.float64)
    torch.testing.assert_close(pressure(area(p, a0, g0), a0, g0), p, rtol=1e-13, atol=1e-9)


def _independent_linear_solve(rt_col):
    """Poiseuille R = 2 (gamma+2) mu L / (pi r^4) (mu 3.2 mPa s) + R_T to 5 mmHg, scipy, from the table."""
    rows = _packaged_rows()
    mu = 0.032
    nodes = sorted({int(r[k]) for r in rows for k in ("inlet_node", "outlet_node")})
    n = len(nodes)
    lap = scipy.sparse.lil_matrix((n, n))
    rhs = np.zeros(n)
    pv = mmhg_to_dyncm2(5.0)
    for r in rows:
        i, o = int(r["inlet_node"]), int(r["outlet_node"])
        g = math.pi * float(r["radius_cm"]) ** 4 / (2 * (float(r["gamma"]) + 2) * mu * float(r["length_cm"]))
        lap[i, i] += g
        lap[o, o] += g
        lap[i, o] -= g
        lap[o, i] -= g
        if r[rt_col]:
            gt = 1.0 / (float(r[rt_col]) * PA_S_M3_TO_DYN_S_CM5)
            lap[o, o] += gt
            rhs[o] += gt * pv
    rhs[0] += 485 * 0.6 / math.pi
    p = scipy.sparse.linalg.spsolve(lap.tocsr(), rhs)
    flows = {int(r["vessel"]): (p[int(r["outlet_node"])] - pv) / (float(r[rt_col]) * PA_S_M3_TO_DYN_S_CM5)
             for r in rows if r[rt_col]}
    return p, flows


def test_linear_steady_state_reproduces_the_note_and_an_independent_solve():
    p_ind, flows = _independent_linear_solve("RT_calibrated_Pa_s_m3")
    assert flows[37] == pytest.approx(0.466, abs=0.002)  # arterial_1d.md sec. 4.3
    net = load_network()
    mv = member_vessels(net, ARTERIAL)
    p, q = linear_steady_state(net, mv, torch.tensor([485 * 0.6 / math.pi], dtype=torch.float64), mmhg_to_dyncm2(5))
    for v, qv in flows.items():
        assert float(q[0, v - 1]) == pytest.approx(qv, rel=2e-3)  # viscosity 3.20 vs 3.2 mPa s
    assert float(p[0, 0]) / mmhg_to_dyncm2(1.0) == pytest.approx(101.0, abs=0.5)


def test_inflow_half_sine_and_table(tmp_path):
    f = HalfSineInflow(485.0, 1.0, 0.3)
    t = torch.tensor([0.0, 0.15, 0.3, 0.5, 1.15, 7.999], dtype=torch.float64)
    torch.testing.assert_close(f(t), torch.tensor([0.0, 485.0, 485 * math.sin(math.pi), 0, 485, 0],
                                                  dtype=torch.float64), atol=1e-9, rtol=1e-12)
    assert f.mean == pytest.approx(92.628, rel=1e-4)
    ts = np.linspace(0, 1, 201)
    path = tmp_path / "in.csv"
    np.savetxt(path, np.c_[ts, 3 + np.sin(2 * np.pi * ts)], delimiter=",", header="t_s,Q_cm3_per_s", comments="")
    tab = TabulatedInflow.from_csv(path)
    tt = torch.linspace(0, 3, 71, dtype=torch.float64)
    torch.testing.assert_close(tab(tt), 3 + torch.sin(2 * math.pi * tt), atol=1e-6, rtol=0)
    assert tab.mean == pytest.approx(3.0, rel=1e-9)


@pytest.mark.parametrize("edit, message", [
    (lambda rows: rows[4].update(length_cm="-2"), "length_cm = -2.0; must be > 0"),
    (lambda rows: rows[9].update(radius_cm="0"), "radius_cm = 0.0; must be > 0"),
    (lambda rows: rows[3].update(young_modulus_MPa="abc"), "is not a number"),
    (lambda rows: [r.update(inlet_node="40", outlet_node="41") for r in rows[9:10]], "inflow node"),
    (lambda rows: rows[9].update(RT_calibrated_Pa_s_m3="0"), "both must be > 0"),
    (lambda rows: rows[2].update(vessel="7"), "numbered 1..V"),
    (lambda rows: rows[2].update(outlet_node="1"), "self loop"),
])
def test_bad_network_files_fail_with_clear_errors(tmp_path, edit, message):
    rows = _packaged_rows()
    edit(rows)
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(".", r"\.")):
        load_network(_write(tmp_path, rows))


def test_disconnected_network_is_rejected(tmp_path):
    rows = _packaged_rows()
    for k, (i, o) in enumerate([(50, 51), (51, 52), (52, 50)]):  # a closed loop apart from the tree
        rows.append(dict(rows[36], vessel=str(38 + k), name=f"island {k}", inlet_node=str(i), outlet_node=str(o)))
    with pytest.raises(ConfigError, match=r"disconnected; node\(s\) \[50, 51, 52\] \(vessels \[38, 39, 40\]\)"):
        load_network(_write(tmp_path, rows))


def test_missing_file_column_and_windkessel_set(tmp_path):
    with pytest.raises(ConfigError, match="file not found"):
        load_network(tmp_path / "nope.csv")
    with pytest.raises(ConfigError, match="Windkessel sets in the file: alastruey, calibrated"):
        load_network(windkessel="koppl")
