"""The arterial and capillary drivers: the same numbers as their solvers (bitwise where the path is the
same), per-member values and inputs, statuses, and input rejection before any work (short 0.3 s beats
and an 8^3 tissue grid to stay cheap)."""

import time

import numpy as np
import pytest
import torch

from ngvu_torch.arterial import solver
from ngvu_torch.errors import ConfigError
from ngvu_torch.integrate import status as st
from ngvu_torch.integrate.splitting import single_thread
from ngvu_torch.micro.flow import CoupledFlow, FlowParams
from ngvu_torch.micro.grid import Grid3D
from ngvu_torch.micro.synthetic import synthetic_network
from ngvu_torch.micro.transport import OxygenParams, OxygenTransport
from ngvu_torch.models import get_model
from ngvu_torch.params import load_params
from ngvu_torch.simulation import simulate
from ngvu_torch.units import PA_TO_MMHG, m3s_to_cm3s

T = 0.3
SHORT = {"arterial.period": T, "arterial.systole_fraction": 0.5}
ART = dict(overrides=SHORT, options={"samples_per_beat": 20})


def _solver(beats, **kw):
    """``solver.simulate`` running every member exactly ``beats`` beats (min_beats forces them), on one
    CPU thread like :func:`ngvu_torch.simulation.run` (several threads may change last bits)."""
    kw = dict(dict(overrides=SHORT, samples_per_beat=20, tol=1e-300, min_beats=beats), **kw)
    with single_thread("cpu"):
        return solver.simulate(beats=beats, **kw)


@pytest.fixture(scope="module")
def two_beats():
    """The solver's two-beat result (one member)."""
    return _solver(2)


def test_arterial_driver_equals_the_solver_beat_for_beat(two_beats):
    """Two beats recorded once per beat by the shared loop: the last record is bitwise the solver's
    two-beat result (same beat function)."""
    ds = simulate("arterial", duration_s=2 * T, **ART)
    r = two_beats
    assert ds.time.values.tolist() == pytest.approx([T, 2 * T])
    assert ds.q0_vessel37.dims == ("member", "time") and ds.q0_vessel37.attrs["units"] == "cm^3/s"
    assert ds.flow.dims == ("member", "vessel", "site", "sample", "time")
    assert ds.mean_outlet_flow.dims == ("member", "outlet", "time") and ds.outlet.values[-1] == 37
    last = ds.isel(time=-1)
    for name in ("q0_vessel37", "q0_vessel37_from_start", "mean_outlet_flow", "flow", "pressure", "rel_change",
                 "steps_per_beat", "cfl_max"):
        np.testing.assert_array_equal(last[name].values, getattr(r, name).numpy(), err_msg=name)
    np.testing.assert_array_equal(last.flow_mean.values, r.flow.mean(-1).numpy())
    assert ds.beats.values.tolist() == [[1, 2]] and ds.status.values.tolist() == [0]
    assert ds.status.attrs["flag_meanings"].startswith("ok nonfinite")


def test_arterial_driver_advances_whole_beats_and_freezes_with_tol():
    """One advance of four beats with tol = 10: every member is periodic after MIN_BEATS = 2 beats and
    frozen, as in ``solver.simulate(tol=10)``."""
    driver = get_model("arterial")
    params = load_params(["arterial"], overrides=SHORT)
    req = driver.request(params, member_ids=torch.arange(1), duration_s=4 * T, record=("q0_vessel37",),
                         options={"samples_per_beat": 20, "tol": 10.0})
    with single_thread("cpu"):
        state = driver.advance(driver.init(params, req), 4 * T)
        r = solver.simulate(overrides=SHORT, samples_per_beat=20, beats=4, tol=10.0)
    assert state.loop.n_beats.tolist() == r.beats.tolist() == [2]
    obs = driver.observe(state, ["q0_vessel37", "converged", "flow"])
    assert torch.equal(obs["q0_vessel37"], r.q0_vessel37) and torch.equal(obs["flow"], r.flow)
    assert obs["converged"].tolist() == [1]
    with pytest.raises(ConfigError, match="whole beats"):
        driver.advance(state, 1.5 * T)


def test_arterial_per_member_values_equal_the_member_run_alone(two_beats):
    """Members with their own Qmax and venous pressure: member 1 equals a run with those values set,
    member 0 (the packaged values) the shared run."""
    ds = simulate("arterial", members=2, duration_s=2 * T, per_member={"arterial.qmax": [485.0, 400.0],
                                                                      "arterial.p_venous": [5.0, 8.0]}, **ART)
    alone = _solver(2, overrides=SHORT | {"arterial.qmax": 400.0, "arterial.p_venous": 8.0})
    last = ds.isel(time=-1)
    for name in ("q0_vessel37", "flow", "pressure", "mean_outlet_flow"):
        np.testing.assert_allclose(last[name].values[1], getattr(alone, name).numpy()[0], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(last[name].values[0], getattr(two_beats, name).numpy()[0], rtol=1e-12,
                                   atol=1e-12)
    assert abs(float(last.q0_vessel37[0] - last.q0_vessel37[1])) > 1e-3


@pytest.mark.parametrize("kwargs, message", [
    (dict(options={"init": "cold"}), r"options: init = 'cold'; allowed: steady, rest"),
    (dict(options={"samples_per_beat": 2}), r"options: samples_per_beat = 2; allowed: an integer >= 4"),
    (dict(options={"cells": 1}), r"unknown option\(s\) cells of model arterial; allowed: cells_per_cm"),
    (dict(options={"tol": -1.0}), r"options: tol = -1.0; allowed: a finite number >= 0"),
    (dict(options={"windkessel": "nope"}), "missing column"),
    (dict(per_member={"arterial.period": [0.3]}), r"per_member: arterial.period cannot differ per member"),
    (dict(per_member={"arterial.qmax": [3000.0]}), r"arterial.qmax = 3000.0 cm\^3/s is outside the allowed range"),
    (dict(n_units=5), "n_units = 5 but the network .* has 37 vessels"),
    (dict(record_dt_ms=450.0), r"--record-dt 450 ms must be a positive multiple of the beat period 300 ms"),
    (dict(dt_ms=0.1), "dt_ms = 0.1: model arterial takes CFL-controlled steps"),
    (dict(inputs={"radius_um": 1.0}), "unknown input 'radius_um' of model arterial"),
])
def test_arterial_bad_input_fails_before_work(kwargs, message):
    t = time.perf_counter()
    kw = dict(members=1, duration_s=T, overrides=SHORT) | kwargs
    with pytest.raises(ConfigError, match=message):
        simulate("arterial", **kw)
    assert time.perf_counter() - t < 2.0


@pytest.fixture(scope="module")
def capillary_reference():
    """The micro objects as ``ngvu micro`` builds them (synthetic network 0, 8^3 grid)."""
    net = synthetic_network(0)
    ps = load_params(["micro"])
    flow = CoupledFlow(net, Grid3D.around(net.nodes, 8), FlowParams.from_params(ps))
    ox = OxygenTransport(flow, OxygenParams.from_params(ps))
    return net, flow, ox


def test_capillary_driver_wraps_the_flow_and_the_oxygen_solvers(capillary_reference):
    """Flow at the network radii and two implicit-Euler oxygen steps from the steady state: bitwise the
    solvers' own results."""
    net, flow, ox = capillary_reference
    ds = simulate("capillary", duration_s=0.2, record_dt_ms=100.0, options={"grid": 8})
    radii = torch.as_tensor(net.radii)[None]
    sol = flow.solve(radii)
    _, c, _ = ox.transient(sol, radii, 0.2, 0.1, start=ox.steady(sol, radii))
    assert ds.flow.dims == ("member", "segment", "time") and ds.sizes["segment"] == net.n_segments
    assert ds.po2_tissue_mean.dims == ("member", "time") and ds.po2_segment.attrs["units"] == "mmHg"
    np.testing.assert_array_equal(ds.flow.values[..., -1], m3s_to_cm3s(sol.flow).numpy())
    np.testing.assert_array_equal(ds.wall_shear_stress.values[..., -1], sol.wall_shear_stress.numpy())
    np.testing.assert_array_equal(ds.radius.values[..., -1], net.radii[None] * 1e6)
    e = net.edges
    pv = c[-1, :, : flow.n1].numpy()
    po2_mmhg = 0.5 * (pv[:, e[:, 0]] + pv[:, e[:, 1]]) * PA_TO_MMHG
    np.testing.assert_allclose(ds.po2_segment.values[..., -1], po2_mmhg, rtol=1e-14)
    np.testing.assert_allclose(ds.po2_tissue_mean.values[:, -1], c[-1, :, flow.n1:].mean(1).numpy() * PA_TO_MMHG,
                               rtol=1e-14)
    assert ds.status.values.tolist() == [0]


def test_capillary_radius_input_resolves_the_flow_and_flags_bad_members(capillary_reference):
    """A new radius input solves the flow at those radii; a member whose input is below the Pries
    range gets OUT_OF_RANGE and keeps its radii."""
    net, flow, _ = capillary_reference
    driver = get_model("capillary")
    params = load_params(["micro"])
    req = driver.request(params, member_ids=torch.arange(2), duration_s=0.1, record=("flow",),
                         options={"grid": 8})
    state = driver.init(params, req)
    r_um = torch.as_tensor(net.radii_um).repeat(2, 1)
    new = r_um.clone()
    new[0] *= 1.1
    new[1, 3] = 0.3
    state = driver.advance(state, 0.1, {"radius_um": new})
    obs = driver.observe(state, ["flow", "radius"])
    assert driver.status(state).tolist() == [st.OK, st.OUT_OF_RANGE]
    torch.testing.assert_close(obs["radius"], torch.stack([new[0], r_um[1]]), rtol=1e-15, atol=0)
    expect = m3s_to_cm3s(flow.solve(obs["radius"] * 1e-6).flow)
    torch.testing.assert_close(obs["flow"], expect, rtol=1e-9, atol=0)
    with pytest.raises(ConfigError, match=r"inputs\['radius_um'\]: shape \(3,\)"):
        driver.advance(state, 0.1, {"radius_um": torch.ones(3)})


def test_capillary_members_alike_share_one_steady_solve(capillary_reference, monkeypatch):
    """The steady start is solved once per distinct pair of radii and root flow: members 0 and 2 alike, member 1
    another q0, two solves for three members, bitwise each member's solve alone (paper oxygen, Hill binding)."""
    driver = get_model("capillary")
    params = load_params(["micro"])
    solves = []
    steady = OxygenTransport.steady
    monkeypatch.setattr(OxygenTransport, "steady", lambda self, sol, radii, **kw: solves.append(radii.shape[0])
                        or steady(self, sol, radii, **kw))

    def start(q0):
        req = driver.request(params, member_ids=torch.arange(len(q0)), duration_s=0.1, record=("flow",),
                             inputs={"q0": q0}, options={"grid": 8})
        return driver.init(params, req).c

    both = start([0.4, 0.5, 0.4])
    assert solves == [2]
    for m, q0 in enumerate([0.4, 0.5, 0.4]):
        assert torch.equal(both[m], start([q0])[0])
    assert not torch.equal(both[0], both[1])


def test_capillary_failed_oxygen_solve_is_a_member_status(capillary_reference):
    """A member whose oxygen Newton solve fails (here a non-finite pO2) gets SOLVER_FAILURE, keeps its state and is
    not solved again, while the other members go on bitwise as without it; a solve that runs out of iterations
    reports its members as not converged instead of raising, and members not live are not touched."""
    net, flow, ox = capillary_reference
    driver = get_model("capillary")
    params = load_params(["micro"])
    req = driver.request(params, member_ids=torch.arange(3), duration_s=0.2, record=("flow",), options={"grid": 8})
    clean, bad = driver.init(params, req), driver.init(params, req)
    bad.c = bad.c.clone()
    bad.c[1, 0] = float("nan")
    clean, bad = driver.advance(clean, 0.1), driver.advance(bad, 0.1)
    assert driver.status(clean).tolist() == [st.OK] * 3
    assert driver.status(bad).tolist() == [st.OK, st.SOLVER_FAILURE, st.OK]
    assert torch.equal(bad.c[[0, 2]], clean.c[[0, 2]])
    frozen = bad.c[1].clone()
    clean, bad = driver.advance(clean, 0.1), driver.advance(bad, 0.1)
    assert torch.equal(bad.c[[0, 2]], clean.c[[0, 2]])
    torch.testing.assert_close(bad.c[1], frozen, rtol=0, atol=0, equal_nan=True)
    assert driver.status(bad).tolist() == [st.OK, st.SOLVER_FAILURE, st.OK]
    radii = torch.as_tensor(net.radii)[None].repeat(2, 1)
    ops = ox.operators(flow.solve(radii), radii)
    start = torch.zeros(2, ox.n, dtype=radii.dtype)
    c, iterations, _, converged = ox._newton(start, ops, max_newton=1, live=torch.tensor([True, False]))
    assert iterations == 1 and converged.tolist() == [False, False]
    assert bool((c[0] > 0).any()) and torch.equal(c[1], start[1])


@pytest.mark.parametrize("kwargs, message", [
    (dict(options={"oxygen_dt_s": 0.0}), r"options: oxygen_dt_s = 0.0; allowed: a finite number > 0 s"),
    (dict(options={"grid": 1}), r"options: grid = 1; allowed: an integer >= 2"),
    (dict(options={"hill": "yes"}), r"options: hill = 'yes'; allowed: true, false"),
    (dict(options={"dt": 0.1}), r"unknown option\(s\) dt of model capillary"),
    (dict(inputs={"radius_um": 0.3}), r"inputs\['radius_um'\]: member 0 segment 1 \(numbered from 1\) = 0.3 um; allowed: > 0.55 um"),
    (dict(inputs={"radius_um": [1.0, 2.0]}), r"inputs\['radius_um'\]: shape \(2,\)"),
    (dict(per_member={"micro.q0": [0.4]}), "per_member: model capillary shares its micro parameters"),
    (dict(record_dt_ms=150.0), "must be a positive multiple of the oxygen step 100 ms"),
    (dict(n_units=3), "n_units = 3 but the network synthetic.* has 50 segments"),
    (dict(network="/no/such/net.dat"), "not found"),
])
def test_capillary_bad_input_fails_before_work(kwargs, message):
    t = time.perf_counter()
    kw = dict(duration_s=0.1, record_dt_ms=100.0, options={"grid": 8}) | kwargs
    with pytest.raises(ConfigError, match=message):
        simulate("capillary", **kw)
    assert time.perf_counter() - t < 2.0
