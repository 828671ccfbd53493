"""The coupled 3D-1D-0D loop (ngvu_torch.coupled): mass balance, consistency with the parts, feedback,
pulsatile inflow, stimulus regions, the store and the CLI. The full-unit checks that need minutes
(baseline consistency over 60 s, coupling convergence over 20 s, hyperemia) are opt-in
(NGVU_LONG=1, -k coupled_long); CI runs the loop with the vascular block alone (no synapse) and frozen
units on a small network, and the seed unit for one exchange window."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch
import xarray as xr

import ngvu_torch as ngvu
from ngvu_torch.arterial.pica import PicaBeat, sub_step_inflows
from ngvu_torch.cli import main
from ngvu_torch.coupled import CoupledModel, parse_stimulus
from ngvu_torch.errors import ConfigError
from ngvu_torch.micro.synthetic import synthetic_network
from ngvu_torch.models import get_model
from ngvu_torch.params import load_params

LONG = os.environ.get("NGVU_LONG") == "1"
# The coupling error against T = 0.25 s, paper preset over 20 s, max over segments and 1-s records. With the inputs
# held over T (stop 21): T = 1 s radius 7.4 %, flow 16.1 %; T = 0.5 s 2.4 %, 5.7 %: first order in T. With the
# inputs linearized in the radii (2026-12-24): T = 1 s 0.88 %, 1.92 %; T = 0.5 s 0.19 %, 0.39 %: second order
# (held, the same day: T = 1 s 8.3 %, 19.1 %). The bound holds at T = 1 s, with a margin of 1.6.
COUPLING_TOL = {"radius": 0.015, "flow": 0.03}  # T = 1 s and 0.5 s against T = 0.25 s, linearized inputs
SMALL = dict(n_segments=12, n_boundary=4, n_loops=1, through_vessel=False)
FAST = {"inflow": "fixed", "grid": 8, "oxygen_preset": "seed"}  # the linear oxygen: fast steady solves


@pytest.fixture(scope="module")
def net():
    return synthetic_network(1, **SMALL)


def _driver(net, preset="paper", members=1, duration_s=2.0, **options):
    model = get_model("coupled")
    params = load_params(model.submodels, preset)
    request = model.request(params, member_ids=torch.arange(members), duration_s=duration_s, network=net,
                            record=("radius",), options=FAST | options)
    return model, params, request


def test_mass_balance_at_every_node_in_every_beat(net):
    model, params, request = _driver(net, units="vascular")
    state = model.init(params, request)
    state.q0 = state.q0 * 1.5  # a change of the inflow after the calibration: the units respond
    for _ in range(3):
        model.advance(state, 1.0)
        sol, flow = state.micro.sol, state.micro.flow
        e = flow.net.edges
        net_out = torch.zeros_like(sol.p_vessel).index_add_(1, torch.as_tensor(e[:, 0]), sol.flow)
        net_out.index_add_(1, torch.as_tensor(e[:, 1]), -sol.flow)
        residual = net_out + sol.leakage - sol.boundary_flux  # out through segments + wall leakage = boundary in
        scale = sol.flow.abs().max()
        assert float(residual.abs().max() / scale) < 1e-9
        assert float((sol.boundary_flux.sum() - sol.leakage.sum()).abs() / scale) < 1e-9  # closed tissue


def test_batched_flow_solve_is_member_invariant(net):
    """A member's flow does not depend on the other members of the batch (bitwise)."""
    model, params, request = _driver(net, units="frozen")
    flow = model.init(params, request).micro.flow
    r = torch.as_tensor(net.radii)[None] * torch.tensor([[1.0], [1.3], [0.8]])
    q0 = torch.tensor([0.46e-6, 0.3e-6, 0.5e-6], dtype=torch.float64)
    batch = flow.solve(r, q0=q0)
    for m in range(3):
        alone = flow.solve(r[m:m + 1], q0=q0[m:m + 1])
        assert torch.equal(alone.flow[0], batch.flow[m]) and torch.equal(alone.p_tissue[0], batch.p_tissue[m])


def test_frozen_units_give_the_flows_of_ngvu_micro(net):
    model, params, request = _driver(net, units="frozen")
    state = model.init(params, request)
    model.advance(state, 1.0)
    got = model.observe(state, ["flow", "wss", "p_transmural"])
    ref = get_model("capillary").init(params, get_model("capillary").request(
        params, member_ids=torch.arange(1), duration_s=1.0, network=net, record=("flow",),
        options={"grid": 8, "oxygen_preset": "seed"}))
    np.testing.assert_allclose(got["flow"].numpy(), ngvu.models.get_model("capillary").observe(ref, ["flow"])["flow"],
                               rtol=1e-10, atol=0)
    np.testing.assert_allclose(got["wss"].numpy(), ref.sol.wall_shear_stress.numpy(), rtol=1e-10)
    np.testing.assert_allclose(got["p_transmural"].numpy(), ref.sol.transmural.numpy(), rtol=1e-10)
    # oxygen with the radii frozen stays on the steady solve it started from (a fixed point of the implicit step)
    steady = torch.cat([ref.c[:, : ref.flow.n1], ref.c[:, ref.flow.n1:]], 1)
    assert float((state.micro.c - steady).abs().max() / steady.abs().max()) < 1e-8


def test_pulsatile_mean_flow_equals_the_flow_of_the_mean_inflow(net):
    t = np.arange(100) / 100
    wave = 0.46 * (1 + 0.6 * np.sin(2 * np.pi * t) + 0.2 * np.cos(4 * np.pi * t))
    beat = PicaBeat(q0=0.46, q_outlet=wave, path=(1, 37), names=("a", "b"), pressure=np.zeros((2, 100)),
                    flow=np.zeros((2, 100)), status=0, beats=5, period=1.0)
    q = sub_step_inflows(beat, 10)
    assert float(q.mean()) == pytest.approx(0.46, rel=1e-14)
    assert float(q.max() - q.min()) > 0.3  # the waveform is resolved
    model, params, request = _driver(net, units="frozen")
    state = model.init(params, request)
    flow = state.micro.flow
    radii = state.micro.radii
    solve = lambda q0: flow.solve(radii, method="direct", q0=torch.tensor([q0], dtype=torch.float64)).flow  # noqa: E731 (sparse LU)
    pulsatile = torch.stack([solve(float(qj) * 1e-6) for qj in q]).mean(0)
    np.testing.assert_allclose(pulsatile.numpy(), solve(0.46e-6).numpy(), rtol=1e-11)


def test_feedback_acts(net):
    """After a 20 % step of the inflow, two-way units see the new pressure and shear stress and change their
    radius; one-way units (default inputs) do not, so the flows differ where the radii do. (A doubling, used
    before, drives one capillary of this small network to collapse, below 5 % of its radius, even at T = 0.05 s.)"""
    runs = {}
    for coupling in ("two-way", "one-way"):
        model, params, request = _driver(net, units="vascular", coupling=coupling)
        state = model.init(params, request)
        state.q0, state.q_sub = state.q0 * 1.2, state.q_sub * 1.2
        model._set_flow(state, state.q0)
        model.advance(state, 3.0)
        runs[coupling] = model.observe(state, ["radius", "flow"])
    r2, r1 = runs["two-way"]["radius"][0], runs["one-way"]["radius"][0]
    seg = torch.as_tensor(net.radii_um)
    assert float((r1 / seg - 1).abs().max()) < 1e-6  # one-way: no feedback, at rest
    dilated = r2 > r1 * (1 + 1e-3)
    assert bool(dilated.any()), (r2 / r1)
    q2, q1 = runs["two-way"]["flow"][0].abs(), runs["one-way"]["flow"][0].abs()
    # the segment that dilates most carries more flow with the feedback than without
    k = int(torch.argmax(r2 / r1))
    assert float(q2[k]) > float(q1[k])


def test_linearized_inputs_follow_the_radii_within_the_interval(net):
    """A 20 % step of the inflow: the vascular units constrict within a few tenths of a second. Against the run that
    solves the flow every 50-ms window (T = 0.05 s, where held and linearized inputs are the same), at the 0.2-s
    records over 1 s: T = 0.2 s with the inputs held over the interval is off by about 1 % in radius and flow (the
    lag of the feedback, first order in T); with the inputs linearized in the radii (coupling_inputs, the
    default) by less than a tenth of that. Measured: held 0.98 % / 1.45 %, linearized 0.07 % / 0.11 %."""
    def run(dt, inputs):
        model, params, request = _driver(net, units="vascular", duration_s=1.0, coupling_dt_s=dt, oxygen_dt_s=0.05,
                                         coupling_inputs=inputs)
        state = model.init(params, request)
        state.q0, state.q_sub = state.q0 * 1.2, state.q_sub * 1.2
        model._set_flow(state, state.q0)
        out = []
        for _ in range(5):
            model.advance(state, 0.2)
            o = model.observe(state, ["radius", "flow"])
            out.append(torch.stack([o["radius"][0], o["flow"][0]]))
        return torch.stack(out)

    ref = run(0.05, "held")
    err = {inputs: ((run(0.2, inputs) - ref).abs() / ref.abs()).amax(dim=(0, 2)) for inputs in ("held", "linearized")}
    assert float(err["held"].min()) > 5e-3, err
    assert bool((err["linearized"] < 0.1 * err["held"]).all()), err
    assert float(err["linearized"].max()) < 2e-3, err


def test_members_split_across_workers_equal_one_process(net):
    """--workers: the members of a coupled run split across 2 processes (seed vascular units one-way with a sampled
    wall parameter: no rest to find) give bitwise the records of one process; the run attributes join the parts. The extras (the representative unit, the arterial beat)
    are joined by member: join_extras on records of both kinds (torch and numpy)."""
    from ngvu_torch.workers import join_extras

    kw = dict(network=net, preset="seed", members=2, duration_s=0.05, record=["radius", "flow", "po2_vessel"],
              compile=False,
              options=FAST | {"units": "vascular", "coupling": "one-way", "coupling_dt_s": 0.05, "oxygen_dt_s": 0.05},
              per_member={"wall.E_act": torch.tensor([2.0e5, 2.6e5], dtype=torch.float64)})  # members differ
    one, two = (ngvu.simulate("coupled", workers=w, **kw) for w in (1, 2))
    assert sorted(one.data_vars) == sorted(two.data_vars)
    for name in one.data_vars:
        assert np.array_equal(one[name].values, two[name].values, equal_nan=True), name
    info1, info2 = json.loads(one.attrs["coupled"]), json.loads(two.attrs["coupled"])
    assert info2.pop("workers") == 2 and "workers" not in info1
    assert {k: v for k, v in info2.items() if k != "timing_s"} == {k: v for k, v in info1.items() if k != "timing_s"}
    parts = [{"unit_radius": (("member", "unit_time"), torch.full((m, 3), float(m)), "um", "radius"),
              "arterial_flow": (("member", "vessel", "sample"), np.full((m, 2, 4), m), "cm^3/s", "flow")}
             for m in (2, 1)]
    joined = join_extras(parts)
    assert joined["unit_radius"][1].tolist() == [[2.0] * 3, [2.0] * 3, [1.0] * 3]
    assert joined["arterial_flow"][1].shape == (3, 2, 4) and joined["arterial_flow"][2] == "cm^3/s"

def test_seed_one_way_radii_equal_ngvu_cell(net):
    """The authors' pipeline: seed units on their default inputs give bitwise the radii of ngvu cell --network
    (at a 0.05-ms synapse step, eager: 1000 steps per run; the identity does not depend on the step)."""
    run = dict(preset="seed", network=net, duration_s=0.05, record=["radius"], dt_ms=0.05, compile=False)
    ds = ngvu.simulate("coupled", **run,
                       options=FAST | {"coupling": "one-way", "coupling_dt_s": 0.05, "oxygen_dt_s": 0.05, "trace_s": 0.0})
    cell = ngvu.simulate("unit", **run, record_dt_ms=50.0)
    assert np.array_equal(ds.radius.values, cell.radius.values)


def test_responses_against_the_paired_control(net):
    """With control = true the responses are per-segment comparisons of the two cases, without a case dim (so an
    ensemble store keeps them): dilation and flow increase in %, the wall pO2 change in mmHg; their means over
    the activated segments are the hyperemia figure's. Without control they are refused before work."""
    from ngvu_torch.figures import hyperemia

    resp = ["dilation_vs_control", "flow_increase_vs_control", "po2_change_vs_control"]
    ds = ngvu.simulate("coupled", preset="seed", network=net, duration_s=0.05, dt_ms=0.05, compile=False,
                       record=["radius", "flow", "po2_tissue_wall"] + resp,
                       options=FAST | {"coupling": "one-way", "coupling_dt_s": 0.05, "oxygen_dt_s": 0.05, "trace_s": 0.0,
                                       "control": True,
                                       "stimulus": "segments=0,1;rate_hz=100;start_s=0;duration_s=0.05;amplitude=40"})
    s, c = ds.sel(case="stimulus"), ds.sel(case="control")
    assert all(ds[n].dims == ("member", "segment", "time") for n in resp)
    assert ds.dilation_vs_control.attrs["units"] == "%" and ds.po2_change_vs_control.attrs["units"] == "mmHg"
    np.testing.assert_array_equal(ds.dilation_vs_control, 100 * (s.radius / c.radius - 1))
    np.testing.assert_array_equal(ds.flow_increase_vs_control, 100 * (abs(s.flow) / abs(c.flow) - 1))
    np.testing.assert_array_equal(ds.po2_change_vs_control, s.po2_tissue_wall - c.po2_tissue_wall)
    assert float(abs(ds.dilation_vs_control).max()) > 0  # the train acts within the first window
    h, act = hyperemia(ds), ds.activated.values
    np.testing.assert_allclose(h.dilation, ds.dilation_vs_control.isel(segment=act).mean("segment"), rtol=1e-12)
    np.testing.assert_allclose(h.po2_change, ds.po2_change_vs_control.isel(segment=act).mean("segment"),
                               rtol=1e-12, atol=1e-15)
    model = get_model("coupled")
    with pytest.raises(ConfigError, match="need control = true"):
        model.request(load_params(model.submodels, "paper"), member_ids=torch.arange(1), duration_s=1.0, network=net,
                      record=(resp[0],), options=FAST | {"stimulus": "segments=0"})


def test_the_replayed_synapse_is_bitwise_the_stepped_one(net, monkeypatch):
    """Without stimulus a calibrated run replays the calibration's synapse over W (SynapseTape) instead of
    stepping the same streams again: the radii, flows, recorded synapse variables and the representative
    unit's records and fine traces are bitwise those of a run that steps it again (paper, 12 units, W = 0.05 s
    of a 0.1-s run: past W the synapse goes on from the tape's state; traces over the first 0.05 s)."""
    kw = dict(preset="paper", network=net, duration_s=0.1, compile=False,
              record=["radius", "flow", "ca_astro", "v_pre_glu", "release_events_glu"],
              options=FAST | {"coupling_dt_s": 0.05, "oxygen_dt_s": 0.05, "calibration_s": 0.05, "trace_s": 0.05})
    runs = []
    for replay in (True, False):
        monkeypatch.setattr(CoupledModel, "replay", replay)
        runs.append(ngvu.simulate("coupled", **kw))
    a, b = runs
    assert sorted(a.data_vars) == sorted(b.data_vars)
    assert "trace_v_pre_glu" in a and "unit_ca_astro" in a and a.ca_astro.sizes["time"] == 2
    for name in a.data_vars:
        assert np.array_equal(a[name].values, b[name].values, equal_nan=True), name
    assert float(a.ca_astro.std("time").max()) > 0  # the synapse moves


def test_radius_mean_is_the_time_mean_of_the_window_radii(net):
    """``radius_mean`` is each segment's radius averaged over the 50-ms windows of the record interval: at the
    representative segment it equals the mean of the representative unit's 50-ms records (``unit_radius``) in
    that interval. Its mean over the calibration window is the segment radius (the calibration averages the same
    window ends), up to the two-way feedback that the replay at the baseline inputs does not see."""
    ds = ngvu.simulate("coupled", preset="paper", network=net, duration_s=0.2, compile=False, record=["radius_mean"],
                       options=FAST | {"coupling_dt_s": 0.1, "oxygen_dt_s": 0.05, "trace_s": 0.0})
    rep = int(ds.representative_segment)
    ut, ur = ds.unit_time.values, ds.unit_radius.isel(member=0).values
    for k, t in enumerate(ds.time.values):
        window = (ut > t - 0.1 + 1e-9) & (ut <= t + 1e-9)
        assert window.sum() == 2
        assert float(ds.radius_mean.isel(member=0, segment=rep, time=k)) == pytest.approx(ur[window].mean(), rel=1e-13)
    rel = ds.radius_mean.isel(member=0).mean("time") / ds.segment_radius - 1
    assert float(abs(rel).max()) < 1e-5
    assert ds.radius_mean.attrs["units"] == "um"


def test_calibration_replays_with_the_flow_fed_back_converge_to_the_run(net):
    """The calibration's replays with the flow fed back (calibration_feedback) step the vascular block as the
    run does: a run calibrated without them is off its segment radii by exactly the deviation of the first such
    replay, and two of them bring the run's time-mean radius ten times closer to the segment radii."""
    runs = {}
    for fb in (0, 2):
        ds = ngvu.simulate("coupled", preset="paper", network=net, duration_s=0.4, compile=False,
                           record=["radius_mean"], options=FAST | {"coupling_dt_s": 0.1, "oxygen_dt_s": 0.05,
                                                                   "trace_s": 0.0, "calibration_feedback": fb})
        rel = ds.radius_mean.isel(member=0).mean("time") / ds.segment_radius - 1
        runs[fb] = float(abs(rel).max()), json.loads(ds.attrs["coupled"])["calibration_replay_deviation"]
    (err0, dev0), (err2, dev2) = runs[0], runs[2]
    assert len(dev0) == 1 and len(dev2) == 3 and dev2[0] == dev0[0]
    assert err0 == pytest.approx(dev2[1], rel=1e-3)  # the replay with the flow fed back is the run's path
    assert err2 < 0.1 * err0 and dev2[2] < dev2[1]


def test_only_the_representative_columns_step_in_trace_pieces(net):
    """The fine trace steps the representative unit's columns (one per member) in 0.1-ms pieces on a batch of
    their own (coupled.traced_window); every other column steps the 50-ms window as without a trace, bitwise,
    and a member's trace and window inputs do not depend on the other members (paper, eager, 12 units)."""
    from ngvu_torch.coupled import synapse_drive

    model, params, _ = _driver(net)
    o = model.parse_options(FAST)

    def tape(members, trace_s):
        req = model.request(params, member_ids=torch.as_tensor(members), duration_s=0.05, network=net,
                            record=("radius",), options=FAST)
        return synapse_drive(model.unit, model._vascular_params(params, o),
                             model._unit_request(params, req, o, 1, stimulus=False), 0.05, rep=3, trace_s=trace_s)

    plain, traced, alone = tape([0, 1], 0.0), tape([0, 1], 0.05), tape([1], 0.05)
    others = np.setdiff1d(np.arange(24), [3, 15])  # member-major columns: unit 3 of members 0 and 1
    for name in ("ca_astro", "glu_cleft"):
        assert torch.equal(traced.inputs[name][:, others], plain.inputs[name][:, others]), name
        assert torch.equal(alone.inputs[name], traced.inputs[name][:, 12:]), name
    assert len(traced.trace_t) == 500 and traced.trace["v_pre_glu"][0].shape == (2,)
    for name, rows in traced.trace.items():
        assert torch.equal(torch.stack(alone.trace[name])[:, 0], torch.stack(rows)[:, 1]), name
    assert float(torch.stack(traced.trace["v_pre_glu"]).std()) > 0


def test_stimulus_specs(net):
    s = parse_stimulus("segments=0,3;rate_hz=20;start_s=1;duration_s=2")
    assert s.segments == (0, 3) and s.parameters()["stimulus.glu_period"] == 50.0
    assert s.parameters()["stimulus.glu_stop"] == 3000.0
    assert list(np.flatnonzero(s.activated(net))) == [0, 3]
    mid = 0.5 * (net.nodes[net.edges[0, 0]] + net.nodes[net.edges[0, 1]]) * 1e6
    sph = parse_stimulus(f"sphere={mid[0]},{mid[1]},{mid[2]},1;neuron=gaba;burst_n=3;burst_isi_ms=10")
    assert sph.activated(net)[0] and sph.parameters()["stimulus.gaba_burst_n"] == 3.0
    for bad, word in (("segments=0;sphere=1,2,3,4", "exactly one region"), ("rate_hz=20", "exactly one region"),
                      ("segments=0;rate=20", "unknown key"), ("segments=0;neuron=ach", "glu, gaba"),
                      ("segments=0;rate_hz=-1", "rate_hz"), ("segments=0.5", "integer"),
                      ("segments=0;burst_n=5;burst_isi_ms=20;rate_hz=20", "does not fit"),
                      ("sphere=1,2,3", "X,Y,Z,R"), ("segments=0;start_s=x", "not a number")):
        with pytest.raises(ConfigError, match=word):
            parse_stimulus(bad)
    with pytest.raises(ConfigError, match="not in 0 .. 11"):
        parse_stimulus("segments=12").activated(net)
    with pytest.raises(ConfigError, match="no segment"):
        parse_stimulus("sphere=1e4,1e4,1e4,1").activated(net)


def test_bad_options_are_refused_before_work(net):
    for options, word in (({"coupling": "both"}, "two-way, one-way"), ({"units": "half"}, "full, vascular"),
                          ({"coupling_dt_s": 0.07}, "multiple of"), ({"control": True}, "needs a stimulus"),
                          ({"pulsatile": True, "coupling_dt_s": 0.5}, "heart period"),
                          ({"pulsatile": True, "substeps": 3}, "divide"), ({"noise": False, "units": "vascular"},
                                                                          "options of the NGVU unit"),
                          ({"substeps": 0}, "integer >= 1"), ({"coupling_inputs": "lagged"}, "linearized, held"),
                          ({"coupling": "one-way", "coupling_inputs": "linearized"}, "needs coupling = 'two-way'"),
                          ({"units": "vascular", "stimulus": "segments=0"}, "drives the units' synapses")):
        with pytest.raises(ConfigError, match=word):
            _driver(net, **options)
    with pytest.raises(ConfigError, match="preset seed with coupling = 'two-way'"):
        _driver(net, preset="seed", units="vascular")
    _driver(net, preset="seed", units="frozen")  # held radii: nothing is fed back
    with pytest.raises(ConfigError, match="need units = full"):
        model = get_model("coupled")
        params = load_params(model.submodels, "paper")
        model.request(params, member_ids=torch.arange(1), duration_s=1.0, network=net, record=("ca_astro",),
                      options=FAST | {"units": "vascular"})


def test_cli_store_figures_and_vtk(tmp_path):
    out = tmp_path / "run.zarr"
    rc = main(["run", "--units", "frozen", "--inflow", "fixed", "--grid", "8", "--duration", "2", "--members", "2",
               "--out", str(out), "--plot", "--vtk", str(tmp_path / "vtk"), "--no-progress"])
    assert rc == 0
    ds = xr.open_zarr(out)
    for name in ("radius", "radius_mean", "flow", "wss", "p_transmural", "po2_vessel", "pressure_vessel",
                 "po2_tissue_slice", "pressure_tissue_slice", "velocity_tissue_slice", "q0", "po2_tissue_mean", "status"):
        assert "units" in ds[name].attrs, name
    assert ds.radius.dims == ("member", "segment", "time")
    assert ds.pressure_vessel.dims == ("member", "node", "time")
    assert ds.po2_tissue_slice.dims == ("member", "time", "y", "x")
    assert ds.y.attrs["units"] == "um"
    assert json.loads(ds.attrs["coupled"])["inflow"].startswith("fixed")
    np.testing.assert_allclose(ds.radius.isel(time=-1).values / ds.segment_radius.values, 1.0, atol=1e-6)
    figs = sorted(p.name for p in (tmp_path / "run_figures").iterdir())
    assert "slice_flow.png" in figs and "slice_po2.png" in figs  # frozen units: no unit figures
    assert (tmp_path / "vtk" / "network.pvd").is_file() and (tmp_path / "vtk" / "tissue.pvd").is_file()
    assert main(["run", "--units", "frozen", "--out", str(out), "--no-progress"]) == 2  # exists
    assert main(["run", "--record", "nope", "--out", str(tmp_path / "x.zarr")]) == 2
    assert main(["run", "--oxygen-dt", "0.3", "--out", str(tmp_path / "x.zarr")]) == 2  # 1 s is no multiple
    assert main(["run", "--oxygen-dt", "-1", "--out", str(tmp_path / "x.zarr")]) == 2
    assert not (tmp_path / "x.zarr").exists()


@pytest.mark.skipif(not LONG, reason="full NGVU units over 60 s (about 7 min with a warm compile cache, three "
                    "calibration replays); run with NGVU_LONG=1 -k coupled_long")
def test_coupled_long_baseline_consistency():
    """Paper preset, no stimulus: every segment's time-mean radius over the first 60 s equals its network
    radius within 2 % (the calibration of ngvu_torch.coupled), with the astrocytic fluctuations kept. The time
    mean is that of every 50-ms window (``radius_mean``), the samples the calibration averages. Measured on
    2026-12-22: 0.27 % with the default two calibration replays with the flow fed back (0.32 % from the sixty 1-s
    samples of ``radius``); 3.6 % without them, where the radii swing by 5-14 % (SD over the mean) and the mean
    flows exceed the baseline flows by 10-33 % (docs/coupled.md)."""
    ds = ngvu.simulate("coupled", duration_s=60.0, record=["radius", "radius_mean"],
                       options={"inflow": "fixed", "grid": 16}, compile=True)
    rel = ds.radius_mean.isel(member=0).mean("time") / ds.segment_radius
    sampled = ds.radius.isel(member=0).mean("time") / ds.segment_radius
    print(f"largest |time-mean radius / segment radius - 1|: {float(abs(rel - 1).max()):.4f} (the 1-s samples: "
          f"{float(abs(sampled - 1).max()):.4f})")
    assert float(abs(rel - 1).max()) < 0.02
    assert float(ds.unit_radius.std()) > 0.01 * float(ds.unit_radius.mean())  # the fluctuations are kept


@pytest.mark.skipif(not LONG, reason="full NGVU units, four runs of 20 s (15 min in all on the 2-core CPU, a cold "
                    "compile included); run with NGVU_LONG=1 -k coupling_convergence")
def test_coupled_long_coupling_convergence():
    """Paper preset, 50 units, 20 s, two-way at T = 1, 0.5 and 0.25 s with the default linearized inputs (the same
    random streams, the same oxygen step): the radius and flow of every segment at the common 1-s records differ
    by no more than COUPLING_TOL from T = 0.25 s; the difference is second order in T (the 1-s difference is 3.5-7
    times the 0.5-s one; c T^2 gives (1 - 1/16) / (1/4 - 1/16) = 5), and a quarter or less of that with the inputs
    held over T = 1 s (the first-order lag of the feedback). About 15 min on this CPU with a cold compile."""
    cases = ((1.0, "linearized"), (0.5, "linearized"), (0.25, "linearized"), (1.0, "held"))
    runs = {c: ngvu.simulate("coupled", duration_s=20.0, record=["radius", "flow"], compile=True,
                             options={"inflow": "fixed", "grid": 16, "coupling_dt_s": c[0], "coupling_inputs": c[1],
                                      "oxygen_dt_s": 0.05, "trace_s": 0.0})
            for c in cases}
    ref = runs[(0.25, "linearized")]
    common = runs[(1.0, "linearized")].time.values
    diff = {}
    for c in (cases[0], cases[1], cases[3]):
        a, b = runs[c].sel(time=common), ref.sel(time=common)
        diff[c] = {v: float((abs(a[v] - b[v]) / abs(b[v])).max()) for v in ("radius", "flow")}
    print("coupling convergence against T = 0.25 s, linearized (max relative difference):", diff)
    for v, tol in COUPLING_TOL.items():
        assert diff[(1.0, "linearized")][v] < tol and diff[(0.5, "linearized")][v] < tol, (v, diff)
        assert 3.5 < diff[(1.0, "linearized")][v] / diff[(0.5, "linearized")][v] < 7.0, (v, diff)
        assert diff[(1.0, "linearized")][v] < 0.25 * diff[(1.0, "held")][v], (v, diff)


@pytest.mark.skipif(not LONG, reason="full NGVU units with a paired control over 12 s (about 15 min of one core); "
                    "run with NGVU_LONG=1 -k coupled_long")
def test_coupled_long_hyperemia():
    """Functional hyperemia (paper preset, 50 units, two-way, fixed inflow): a 20-Hz Glu train from 4 to 6 s
    on the segments in a sphere of 40 um around the box centre, against the paired control (same streams, no
    stimulus). NGVU_KEEP=DIR keeps the run as DIR/hyperemia.zarr."""
    ds = ngvu.simulate("coupled", duration_s=12.0, compile=True,
                       record=["radius", "flow", "po2_tissue_wall", "po2_tissue_mean"],
                       options={"inflow": "fixed", "grid": 16, "coupling_dt_s": 0.5, "trace_s": 0.0,
                                "stimulus": "sphere=75,80,70,40;rate_hz=20;start_s=4;duration_s=2",
                                "control": True})
    if os.environ.get("NGVU_KEEP"):
        from ngvu_torch.outputs import write_dataset
        write_dataset(ds, os.path.join(os.environ["NGVU_KEEP"], "hyperemia.zarr"))
    check_hyperemia(ds, start_s=4.0)


def check_hyperemia(ds, start_s: float) -> dict:
    """The activated segments dilate, carry more flow and the tissue pO2 next to them rises, against the
    control, in the response after the train (the astrocytic Ca wave and the SR uptake take seconds: the
    measured dilation peaks ~4.5 s after the train); before it the cases differ by less than 1 % of the
    peak (the activated units' train replaces their background pulse at t = 0).
    The flow gain is far below R^4 scaling: the inflow is fixed and a dilated capillary draws flow only
    from its parallel paths."""
    from ngvu_torch.figures import hyperemia

    assert int(ds.activated.sum()) >= 1
    h = hyperemia(ds).isel(member=0)
    before, after = h.sel(time=slice(None, start_s)), h.sel(time=slice(start_s + 0.5, None))
    peak = {v: float(after[v].max()) for v in after}
    print("hyperemia: before the train max |difference|", {v: float(abs(before[v]).max()) for v in before},
          "after it, peak", peak, "mean", {v: float(after[v].mean()) for v in after})
    for v in ("dilation", "flow_increase"):  # before: only the background pulse at t = 0 that the train replaces
        assert float(abs(before[v]).max()) < 0.01 * peak[v], v
    assert peak["dilation"] > 1.5 and float(after.dilation.mean()) > 0.5  # %
    assert peak["flow_increase"] > 0.1 and float(after.flow_increase.mean()) > 0.0  # %
    assert peak["po2_change"] > 0.02 and float(after.po2_change.mean()) > 0.0  # mmHg
    return peak

ENSEMBLE = """
model = "coupled"
preset = "paper"
duration_s = 0.1
n_units = 50
members = 2
compile = false
seed = 3
chunk_size = {chunk}
[options]
network = "synthetic:0"
units = "vascular"
inflow = "fixed"
grid = 8
oxygen_preset = "seed"
coupling_dt_s = 0.05
oxygen_dt_s = 0.05
[record]
variables = ["radius", "flow", "wss"]
dt_ms = 50.0
[sampler]
method = "lhs"
[params."wall.E_act"]
dist = "uniform"
low = 186400.0
high = 279600.0
[qoi]
mean_radius = {{ kind = "mean", variable = "radius" }}
"""


def test_ensemble_of_the_coupled_model_is_chunk_invariant(tmp_path):
    """Registered in the ensemble layer: 2 members with a sampled unit parameter (vascular units, the fast
    path; full units run the same loop), chunks of 2 and 1 give bitwise the same store (the batched flow
    solve freezes converged members, the vascular block pads to 64 columns); a non-segment variable is
    refused in [record]."""
    from ngvu_torch.ensemble.runner import run_ensemble
    from ngvu_torch.ensemble.spec import load_spec
    from test_ensemble_support import assert_stores_identical

    stores = []
    for chunk in (2, 1):
        (tmp_path / f"c{chunk}.toml").write_text(ENSEMBLE.format(chunk=chunk))
        spec = load_spec(tmp_path / f"c{chunk}.toml", out=str(tmp_path / f"c{chunk}.zarr"))
        assert run_ensemble(spec, progress=False).status_counts == {"ok": 2}
        stores.append(spec.out)
    assert_stores_identical(*stores)
    ds = xr.open_zarr(stores[0])
    assert ds.radius.dims == ("member", "unit", "time") and ds.radius.attrs["units"] == "um"
    assert float(ds.sample.std()) > 0 and np.isfinite(ds.mean_radius.values).all()
    bad = ENSEMBLE.format(chunk=2).replace('"radius", "flow", "wss"', '"radius", "q0"')
    (tmp_path / "bad.toml").write_text(bad)
    with pytest.raises(ConfigError, match="'q0' has dims"):
        load_spec(tmp_path / "bad.toml")
