"""The 37-vessel 1D-0D network against the authors' solver, conservation, the steady limit,
member independence and input checks (float64)."""

import csv
import math
import time

import numpy as np
import pytest
import torch

from ngvu_torch.arterial import simulate
from ngvu_torch.arterial.calibration import calibrate_windkessels
from ngvu_torch.arterial.inflow import TabulatedInflow
from ngvu_torch.arterial.network import load_network
from ngvu_torch.arterial.solver import ArterialModel
from ngvu_torch.errors import ConfigError
from ngvu_torch.params import load_params

ARTERIAL = load_params(["arterial"]).values("arterial")


@pytest.fixture(scope="module")
def periodic():
    """Calibrated outlets, default grid (1 cell/cm, at least one per vessel), to change < 1e-3."""
    return simulate(beats=20, tol=1e-3)


@pytest.fixture(scope="module")
def seed_run_b(shared_dir):
    path = shared_dir / "reference/seed_macro_outputs/last_beat_runB_calibrated_windkessel.csv"
    ref = np.genfromtxt(path, delimiter=",", names=True)[:100]  # 0.01 s samples; row 101 = next beat
    table = shared_dir / "reference/seed_macro_outputs/outlet_mean_flows.csv"
    means = list(csv.DictReader(table.read_text().splitlines()))
    return ref, {int(r["vessel_no"]): float(r["runB_mean_Q_cm3_per_s"]) for r in means}


def _nrms(ours_t, ours, ref_t, ref):
    """RMS difference over the beat normalised by the reference range (peak to peak)."""
    x = np.interp(ref_t, ours_t, ours, period=1.0)
    return float(np.sqrt(np.mean((x - ref) ** 2)) / (ref.max() - ref.min()))


def test_q0_of_vessel37_at_periodicity(periodic):
    r = periodic
    assert bool(r.converged[0]) and int(r.status[0]) == 0
    assert float(r.rel_change[0]) < 1e-3
    print(f"beats to periodicity (tol 1e-3): {int(r.beats[0])}, Q0 = {float(r.q0_vessel37[0]):.4f} cm^3/s, "
          f"from t = 0: {float(r.q0_vessel37_from_start[0]):.4f}, steps/beat {int(r.steps_per_beat[0])}")
    assert float(r.q0_vessel37[0]) == pytest.approx(0.475, rel=0.03)
    # the waveform helper is the outlet flow of vessel 37 and its mean is Q0 (same beat)
    assert float(r.q0_waveform[0].mean()) == pytest.approx(float(r.q0_vessel37[0]), rel=0.01)
    assert r.cfl_max[0] <= ARTERIAL["cfl"] * 1.001


def test_aortic_root_pressure_range(periodic):
    p = periodic.pressure[0, 0, 0].numpy()  # vessel 1, inlet
    print(f"aortic root pressure {p.min():.2f}-{p.max():.2f} mmHg (authors' solver 73.3-125.0)")
    assert 70.0 <= p.min() and p.max() <= 127.0
    assert abs(p.min() - 73.3) < 1.5 and abs(p.max() - 125.0) < 1.5


def test_vessel37_outlet_waveforms_match_authors_solver(periodic, seed_run_b):
    ref, _ = seed_run_b
    t = ref["t_in_beat_s"]
    r = periodic
    e_q = _nrms(r.time, r.flow[0, 36, 2].numpy(), t, ref["v37_outlet_Q_cm3_per_s"])
    e_p = _nrms(r.time, r.pressure[0, 36, 2].numpy(), t, ref["v37_outlet_p_mmHg"])
    e_root = _nrms(r.time, r.pressure[0, 0, 0].numpy(), t, ref["aortic_root_p_mmHg"])
    e_v33 = _nrms(r.time, r.flow[0, 32, 1].numpy(), t, ref["v33_mid_Q_cm3_per_s"])
    print(f"normalised RMS differences: Q37 {e_q:.4f}, p37 {e_p:.4f}, root p {e_root:.4f}, Q33 mid {e_v33:.4f}")
    assert e_q < 0.05 and e_p < 0.05
    assert e_root < 0.05 and e_v33 < 0.05


def test_outlet_mean_flows_match_authors_solver(periodic, seed_run_b):
    _, means = seed_run_b
    r = periodic
    for k, v in enumerate(r.outlet_vessels):
        assert float(r.mean_outlet_flow[0, k]) == pytest.approx(means[int(v)], rel=0.05), int(v)
    # the outlets carry the mean inflow (periodic state: no net storage over a beat)
    assert float(r.mean_outlet_flow[0].sum()) == pytest.approx(485 * 0.6 / math.pi, rel=1e-3)


def test_mass_conservation_at_junctions_and_windkessels():
    """Per step: node balance sum s Q* + q_ext = 0 and total volume (vessels + compliances) change =
    dt (Q_in - venous outflow), relative < 1e-10 (float64), over systole from rest, 2 members."""
    net = load_network()
    m = ArterialModel(net, ARTERIAL, 2, factors={"young_modulus": [1.0, 1.3], "ct": [1.0, 0.5]}, cells_per_cm=2.0)
    s = m.initial_state("rest")
    real, dx = m.grid.real, m.grid.per_slot(m.grid.dx)

    def volume(s):
        return (s.u[:, 0][:, real] * dx[real]).sum(1) + (m.wk.c * s.pc).sum(1)

    dt = torch.full((2, 1), 0.8 / float(m.max_speed(s).max() * 1.05), dtype=torch.float64)
    worst_node = worst_volume = 0.0
    for j in range(int(0.3 / float(dt[0])) + 1):
        v0 = volume(s)
        s, fl = m.step(s, (j + 0.5) * dt[:, 0], dt)
        balance = dt[:, 0] * (fl.q_in - fl.q_venous.sum(1))
        scale = dt[:, 0] * (fl.q_in.abs() + fl.q_venous.abs().sum(1))
        worst_volume = max(worst_volume, float(((volume(s) - v0 - balance).abs() / scale).max()))
        res = m.coupling.residual(s.star[:, 1], s.p_node, fl.q0, fl.q1)
        worst_node = max(worst_node, float((res.abs() / s.star[:, 1].abs().amax(1, keepdim=True)).max()))
    print(f"max relative node residual {worst_node:.2e}, volume balance {worst_volume:.2e}")
    assert worst_node < 1e-10 and worst_volume < 1e-10


def _independent_steady_network(distensible: bool):
    """Steady network solve from the table with scipy (independent of the package's code).

    Friction only (the convective term Q^2/A is neglected): dp/dx = -rho K Q / A(p)^2 with
    K = 2 pi (gamma + 2) mu / rho and mu = 3.2 mPa s. Rigid (A = A0): Poiseuille R = 2 (gamma+2) mu L /
    (pi r^4), a linear network. Distensible (A = A0 (1 + p/G0)^2, the tube law), integrated exactly:
    Q = A0^2 G0 [(1 + p_in/G0)^5 - (1 + p_out/G0)^5] / (5 rho K L). Terminals: Q = (p - 5 mmHg)/R_T.
    """
    from scipy.optimize import fsolve

    from test_arterial_network import _packaged_rows

    rows = _packaged_rows()
    rho, mu, pv, q_in = 1.028, 0.032, 5 * 1333.22387415, 485 * 0.6 / math.pi
    r0 = np.array([float(r["radius_cm"]) for r in rows])
    a0, L = math.pi * r0**2, np.array([float(r["length_cm"]) for r in rows])
    g0 = math.sqrt(math.pi) * np.array([float(r["wall_thickness_cm"]) for r in rows]) * \
        np.array([float(r["young_modulus_MPa"]) for r in rows]) * 1e7 / (0.75 * np.sqrt(a0))
    k = 2 * math.pi * (np.array([float(r["gamma"]) for r in rows]) + 2) * mu / rho
    i, o = (np.array([int(r[c]) for r in rows]) for c in ("inlet_node", "outlet_node"))
    rt = {int(r["outlet_node"]): float(r["RT_calibrated_Pa_s_m3"]) * 1e-5 for r in rows if r["RT_calibrated_Pa_s_m3"]}

    def vessel_flow(p):
        if not distensible:
            return a0**2 * (p[i] - p[o]) / (rho * k * L)
        return a0**2 * g0 * ((1 + p[i] / g0) ** 5 - (1 + p[o] / g0) ** 5) / (5 * rho * k * L)

    def balance(p):
        q = vessel_flow(p)
        out = np.zeros_like(p)
        np.add.at(out, o, q)
        np.add.at(out, i, -q)
        for n, r in rt.items():
            out[n] -= (p[n] - pv) / r
        out[0] += q_in
        return out / q_in

    p = fsolve(balance, np.full(o.max() + 1, 1.2e5), xtol=1e-13)
    q = vessel_flow(p)
    return {int(r["vessel"]): q[v] for v, r in enumerate(rows) if r["RT_calibrated_Pa_s_m3"]}


def test_steady_limit_matches_independent_network_solve(tmp_path):
    """Constant inflow (the mean, 92.63 cm^3/s) for 3 s from the rigid linear steady state (the
    package's init); Windkessel compliances x 0.1 to shorten the transient (the steady state does not
    depend on them). Every outlet's flow must match the independent distensible steady solve within
    2 % (in fact 0.5 %), and must have moved there from the rigid (A = A0) Poiseuille solution, which
    differs by up to 2.9 % (external carotids: their resistance falls as the wall distends)."""
    path = tmp_path / "const.csv"
    q = 485 * 0.6 / math.pi
    path.write_text("t_s,Q_cm3_per_s\n" + "".join(f"{t},{q}\n" for t in (0, 0.25, 0.5, 0.75, 1.0)))
    r = simulate(beats=3, tol=1e-12, init="steady", inflow=TabulatedInflow.from_csv(path), factors={"ct": [0.1]})
    rigid, distensible = _independent_steady_network(False), _independent_steady_network(True)
    ours = {int(v): float(r.mean_outlet_flow[0, k]) for k, v in enumerate(r.outlet_vessels)}
    print("outlet flow / distensible steady:", {v: round(ours[v] / distensible[v], 4) for v in ours})
    print("outlet flow / rigid Poiseuille:", {v: round(ours[v] / rigid[v], 4) for v in ours})
    for v in ours:
        assert ours[v] == pytest.approx(distensible[v], rel=0.02), v
        assert abs(ours[v] - distensible[v]) < 0.5 * abs(rigid[v] - distensible[v]) + 1e-3 * distensible[v], v
    assert float(r.flow[0, 36, 2].std() / r.flow[0, 36, 2].mean()) < 2e-3  # steady over the last beat


def test_members_are_independent():
    """Member 1 of a batch equals the same parameters run alone. The members differ in E, R0, R_T,
    C_T and inflow scale, hence in dt (steps per beat) and in the beats to periodicity: member 1
    stops (is frozen) two beats before member 0 (short 0.3 s beats to stay cheap)."""
    kw = dict(beats=12, tol=1e-2, overrides={"arterial.period": 0.3, "arterial.systole_fraction": 0.5},
              samples_per_beat=20, cells_per_cm=1.0)
    f = {"young_modulus": [1.0, 1.25], "radius": [1.0, 0.95], "rt": [1.0, 1.1], "ct": [0.2, 4.0],
         "inflow": [1.0, 0.9]}
    batch = simulate(members=2, factors=f, **kw)
    alone = simulate(members=1, factors={k: v[1:] for k, v in f.items()}, **kw)
    assert bool(batch.converged.all())
    assert int(batch.beats[0]) > int(batch.beats[1]) == int(alone.beats[0])
    assert int(batch.steps_per_beat[0]) != int(batch.steps_per_beat[1]) == int(alone.steps_per_beat[0])
    for name in ("flow", "pressure", "mean_outlet_flow", "q0_vessel37_from_start"):
        torch.testing.assert_close(getattr(batch, name)[1], getattr(alone, name)[0], rtol=1e-12, atol=1e-12)
    assert not torch.allclose(batch.flow[0], batch.flow[1])


def test_float32_stays_within_tolerance_of_float64():
    """Throughput dtype, two short beats: float32 flows at every site within 2e-3 of the float64 beat
    range (measured 1.1e-3, small cerebral vessels, where neighbouring cells' areas differ by ~1e-5
    relative), pressures within 1e-3 of their level (measured: a uniform 0.05 mmHg, 5e-4); at
    periodicity Q0 agrees to 1.4e-4 (benchmark --accuracy)."""
    kw = dict(beats=2, tol=1e-12, overrides={"arterial.period": 0.3, "arterial.systole_fraction": 0.5},
              samples_per_beat=20)
    r64, r32 = simulate(dtype=torch.float64, **kw), simulate(dtype=torch.float32, **kw)
    assert r32.flow.dtype == torch.float32
    q64, q32 = r64.flow[0], r32.flow[0].double()
    scale = (q64.amax(-1) - q64.amin(-1)).clamp_min(1e-3 * q64.abs().amax())
    assert float(((q32 - q64).abs().amax(-1) / scale).max()) < 2e-3
    p64, p32 = r64.pressure[0], r32.pressure[0].double()
    assert float(((p32 - p64).abs().amax(-1) / p64.abs().amax(-1)).max()) < 1e-3


def test_unconverged_node_solve_is_flagged():
    """Without Newton iterations the node balance is not met: every member gets SOLVER_FAILURE."""
    from ngvu_torch.arterial.solver import run
    from ngvu_torch.integrate import status as st

    arterial = load_params(["arterial"], overrides={"arterial.period": 0.3}).values("arterial")
    model = ArterialModel(load_network(), arterial, 2, cells_per_cm=1.0, newton_iters=0)
    r = run(model, beats=2, tol=1e-12, samples_per_beat=10)
    assert r.status.tolist() == [st.SOLVER_FAILURE] * 2 and r.beats.tolist() == [1, 1]


@pytest.mark.parametrize("kwargs, message", [
    (dict(overrides={"arterial.cfl": 1.5}), r"arterial.cfl = 1.5 1 is outside the allowed range \[0.01, 1\]"),
    (dict(cells_per_cm=0.0), "cells_per_cm = 0.0; must be > 0"),
    (dict(factors={"radius": [-1.0]}), "factor radius: values must be finite and > 0"),
    (dict(factors={"young": [1.0]}), "factor 'young' is unknown"),
    (dict(members=2, factors={"rt": [1.0]}), r"factor rt: shape \(1,\); expected \(2,\)"),
    (dict(factors={"rt": [0.01]}), "Windkessel of terminal vessel 8: R_T = .* must exceed R1"),
    (dict(beats=0), "beats = 0; must be an integer >= 1"),
    (dict(init="cold"), "init = 'cold'; allowed: steady, rest"),
])
def test_bad_input_fails_before_work(kwargs, message):
    t = time.perf_counter()
    with pytest.raises(ConfigError, match=message):
        simulate(**kwargs)
    assert time.perf_counter() - t < 2.0


def test_windkessel_calibration_reproduces_calibrated_37(shared_dir):
    table = shared_dir / "reference/arterial_network_alastruey2007_windkessel.csv"
    rows = list(csv.DictReader(table.read_text().splitlines()))
    cal = calibrate_windkessels()
    assert cal.c_1d == pytest.approx(4.2905e-9, rel=1e-3)  # arterial_1d.md sec. 4
    assert cal.c_available == pytest.approx(5.1595e-9, rel=1e-3)
    assert float(cal.flow_fraction.sum()) == pytest.approx(1.0, rel=1e-12)
    net = load_network()
    for row in rows:
        k = net.terminal_index(int(row["vessel_id"]))
        assert float(cal.rt[k]) == pytest.approx(float(row["RT_koppl_calibrated37_Pa_s_m3"]), rel=0.05)
        assert float(cal.ct[k]) == pytest.approx(float(row["CT_koppl_calibrated37_m3_Pa"]), rel=0.05)
        assert float(cal.flow_fraction[k]) == pytest.approx(float(row["flow_fraction_z_37"]), rel=0.05)
    applied = cal.apply(net)
    assert torch.allclose(applied.rt, net.rt, rtol=0.05)
