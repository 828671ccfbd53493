"""The full 0D unit (synapse + vascular block, multirate) and ``ngvu cell``."""

import os

import numpy as np
import pytest
import torch
import xarray as xr

from ngvu_torch.cell.unit import SUBMODELS, UnitModel
from ngvu_torch.cli import main
from ngvu_torch.models import RunRequest
from ngvu_torch.params import load_params


def test_seed_unit_follows_the_authors_collapse():
    """Authors' code (tight replay, notes 9.4): vessel 1 R = 4.500 -> 2.832 um at 0.5 s; astrocytic Ca
    falls from 100 nM to 58-62 nM by about 1 s. Compiled at the preset's step (0.01 ms): the seed interval that
    the module's other seed runs share (one cold compile for the module; 5e4 compiled steps take seconds)."""
    ps = load_params(SUBMODELS, "seed")
    req = RunRequest(member_ids=torch.arange(1), n_units=2, duration_s=0.5, record=("radius", "ca_astro"),
                     record_dt_ms=100.0, inputs={"radius_um": torch.tensor([4.5, 2.0])})
    r = UnitModel().run(ps, req, compile=True, compile_vascular=False)  # the seed interval of seed_streams
    from ngvu_torch.integrate import status as st

    assert int(r.status[0]) in (st.OK, st.NO_POLE)  # the pole, as in seed_streams: the radius goes on unaffected
    radius = r.variables["radius"][0]
    assert abs(float(radius[0, -1]) - 2.832) < 0.005 * 2.832
    assert float(radius[1, -1]) < 2.0  # every vessel collapses towards ~1.8 um
    ca = r.variables["ca_astro"][0, :, -1]
    assert bool(((ca > 0.055) & (ca < 0.070)).all())


def test_cell_command_dormanns_and_bad_input(tmp_path, capsys):
    out = tmp_path / "d.zarr"
    assert main(["cell", "--preset", "dormanns2015", "--duration", "1", "--record-dt", "500", "--out", str(out),
                 "--no-progress", "--plot"]) == 0
    ds = xr.open_zarr(out)
    assert ds.radius.dims == ("member", "unit", "time") and ds.radius.attrs["units"] == "um"
    assert (tmp_path / "d_radius.png").exists()
    for args, msg in ((["--radius-um", "0"], "--radius-um 0.0: must be > 0 um"),
                      (["--network", str(tmp_path / "none.dat")], "file not found"),
                      (["--preset", "paper", "--record-dt", "7"], "positive multiple of the vascular exchange step")):
        bad = tmp_path / "bad.zarr"
        assert main(["cell", "--duration", "0.1", "--out", str(bad), "--no-progress", *args]) == 2
        assert msg in capsys.readouterr().err
        assert not bad.exists()


def test_cell_network_gives_one_unit_per_segment(tmp_path, shared_dir):
    from ngvu_torch.micro.network import read_network

    path = shared_dir / "data" / "brain99" / "secomb_GreensV4_Brain_network.dat"
    out = tmp_path / "n.zarr"
    assert main(["cell", "--preset", "dormanns2016", "--network", str(path), "--duration", "0.1",
                 "--out", str(out), "--no-progress"]) == 0
    ds = xr.open_zarr(out)
    assert ds.sizes["unit"] == 50 and ds.sizes["time"] == 2
    assert ds.radius.isel(time=0).min() > 0
    assert len(read_network(path).radii_um) == 50


def _unit_windows(monkeypatch, preset, over, req):
    """A 1-unit run of ``req``: the inputs the vascular block got per 50-ms window ``[window, 2]`` (cleft Glu
    mM, astrocytic Ca uM) and the unit's record of release events per window."""
    from ngvu_torch.cell.vascular import Vascular

    seen = []
    advance = Vascular.advance

    def spy(self, y, p, inputs, dt_s, status, substeps=None):
        seen.append((float(inputs["glu_cleft"][0]), float(inputs["ca_astro"][0])))
        return advance(self, y, p, inputs, dt_s, status, substeps)

    monkeypatch.setattr(Vascular, "advance", spy)
    unit = UnitModel().run(load_params(SUBMODELS, preset, over),
                           RunRequest(record=("radius", "release_events_glu"), record_dt_ms=50.0, **req),
                           compile_vascular=False)
    monkeypatch.setattr(Vascular, "advance", advance)
    return torch.tensor(seen, dtype=torch.float64), unit.variables["release_events_glu"][0, 0]


WINDOW_REQ = dict(member_ids=torch.arange(1), n_units=1, duration_s=0.1, seed=3, compile=True)  # two windows


def test_vascular_block_sees_window_means_of_the_paced_steps(monkeypatch):
    """paper (event-paced): the vascular step gets the time means of cleft Glu and astrocytic Ca over its
    50-ms window, sum(x_k h_k) / 50 ms over the synapse's own steps h_k (every step counts, no aliasing of
    1-ms transients; the steps end on the window edges). The synapse alone over the same windows takes the
    same steps (same random streams) and releases the same vesicles in each. Eager paced steps cost ~30 ms
    here, so one window without the spikes at t = 0 (about 600 steps through the releases)."""
    from ngvu_torch.cell import synapse as syn_mod

    over = {"release.a3_glu": 2e3, "stimulus.glu_start": 1e9, "stimulus.gaba_start": 1e9}  # frequent releases
    req = WINDOW_REQ | {"duration_s": 0.05, "compile": False}
    got, unit_events = _unit_windows(monkeypatch, "paper", over, req)
    steps = []
    paced_step = syn_mod.Synapse.paced_step

    def spy(self, y, p, t, k, keys, t_end, code, lo, hi, pace):
        out = paced_step(self, y, p, t, k, keys, t_end, code, lo, hi, pace)
        y1, t1 = out[0], out[2]
        h = t1[0] - t[0]
        if h > 0:
            steps.append((float(t1[0]), float(h), float(y1[self.idx["glu_cleft"], 0]),
                          float(y1[self.idx["astro_ca"], 0]), float(out[4][0])))
        return out

    monkeypatch.setattr(syn_mod.Synapse, "paced_step", spy)
    alone = syn_mod.SynapseModel().run(load_params(syn_mod.SUBMODELS, "paper", over),
                                       RunRequest(record=("release_events_glu",), record_dt_ms=50.0, **req))
    t, h, glu, ca, ev = torch.tensor(steps, dtype=torch.float64).T
    assert abs(float(h.sum()) - 50.0) < 1e-9 and float(t[-1]) == 50.0  # the steps end on the window edge
    assert 50 < len(h) < 0.5 * 50 / 0.02  # paced: far fewer steps than the fine step's 2500
    means = torch.stack([(x * h).sum() / 50.0 for x in (glu, ca * 1e-3)])[None]  # Ca: state nM, input uM
    torch.testing.assert_close(got, means, rtol=1e-10, atol=0)
    assert float(means[0, 0]) > 0  # releases happened
    events = ev.sum()[None]
    assert float(events.sum()) > 0 and torch.equal(unit_events, events)
    assert torch.equal(alone.variables["release_events_glu"][0, 0], events)


def test_vascular_block_sees_window_end_samples_seed(monkeypatch):
    """seed (the authors' code, fixed step of 0.01 ms): the vascular step gets cleft Glu and astrocytic Ca at
    its window end; the unit records the release events of each window (same random streams as the synapse
    alone, recorded at every step). Compiled: the seed interval that the module's other seed runs share."""
    from ngvu_torch.cell import synapse as syn_mod

    over = {"release.a3_glu": 1e4}
    got, unit_events = _unit_windows(monkeypatch, "seed", over, WINDOW_REQ)
    fine = syn_mod.SynapseModel().run(load_params(syn_mod.SUBMODELS, "seed", over),
                                      RunRequest(record=("glu_cleft", "ca_astro", "release_events_glu"),
                                                 record_dt_ms=0.05, **WINDOW_REQ))
    events = fine.variables["release_events_glu"][0, 0].reshape(2, -1).sum(dim=1)
    assert float(events.sum()) > 0 and torch.equal(unit_events, events)
    ends = torch.stack([fine.variables[n][0, 0].reshape(2, -1)[:, -1] for n in ("glu_cleft", "ca_astro")], 1)
    assert torch.equal(got, ends)


LONG = os.environ.get("NGVU_LONG") == "1"
# s: the pathwise collapse (0-2.5 s); opt-in (NGVU_LONG=1) also every unit's collapse by 5 s and the first 5 s of
# the stochastic regime. The 0.01-ms seed step takes 1.5e6 compiled steps for 15 s: ~700 s of one CI core; the
# fixture's 2.5 s in CI take 112 s of one core (warm compile cache; the 5 s that CI ran before took 216 s).
SEED_T_END = 15.0 if LONG else 2.5


@pytest.fixture(scope="module")
def seed_streams(shared_dir):
    """50 seed units with the brain99 radii, radius every 50 ms for SEED_T_END s (one compiled synapse run),
    and the authors' across-vessel statistics of their 50 committed streams on the same grid."""
    import numpy as np
    import pandas as pd

    from ngvu_torch.micro.network import read_network

    radii = read_network(shared_dir / "data" / "brain99" / "secomb_GreensV4_Brain_network.dat").radii_um
    req = RunRequest(member_ids=torch.arange(1), n_units=50, duration_s=SEED_T_END, record=("radius",),
                     record_dt_ms=50.0, inputs={"radius_um": torch.as_tensor(radii, dtype=torch.float64)})
    r = UnitModel().run(load_params(SUBMODELS, "seed"), req, compile=True)
    authors = pd.read_csv(shared_dir / "reference" / "seed_ngvu_outputs" / "authors_radius_stats.csv", comment="#")
    return r, r.time_s.numpy(), r.variables["radius"][0].numpy(), authors.set_index(np.round(authors.t_s, 2))


def test_seed_50_units_collapse_as_the_authors_code(seed_streams):
    """Pathwise (deterministic collapse, notes 9.4): vessel 1 4.500 -> 2.832 / 2.152 / 1.788 / 1.758 um at
    0.5 / 1 / 2 / 2.5 s within 0.5 %; the across-vessel mean and std of the authors' 50 streams at 0.5-2 s
    within 0.5 % and 3 %. Members that cross the nNOS pole go on (status NO_POLE) with their radius
    unaffected. (Every unit at 1.81 um by 5 s: the opt-in test below.)"""
    from ngvu_torch.integrate import status as st

    r, t, radius, authors = seed_streams
    assert int(r.status[0]) in (st.OK, st.NO_POLE)
    at = lambda ts: int(round(ts / 0.05)) - 1  # noqa: E731  (records at 0.05, 0.10, ... s)
    for ts, ref in ((0.5, 2.832), (1.0, 2.152), (2.0, 1.788), (2.5, 1.758)):
        assert abs(radius[0, at(ts)] - ref) < 0.005 * ref, (ts, radius[0, at(ts)])
    for ts in (0.5, 1.0, 2.0):
        row = authors.loc[ts]
        assert abs(radius[:, at(ts)].mean() - row.mean_um) < 0.005 * row.mean_um
        assert abs(radius[:, at(ts)].std(ddof=1) - row.std_um) < 0.03 * row.std_um


@pytest.mark.skipif(not LONG, reason="5 s or more of 50 seed units at the authors' 0.01-ms step (the fixture then runs "
                    "15 s, ~12 min of one CI core); run with NGVU_LONG=1 -k collapsed")
def test_seed_50_units_all_collapsed_by_5_s(seed_streams):
    """Pathwise (notes 9.4): by 5 s every one of the 50 vessels has collapsed to 1.81 +- 0.03 um, whatever its
    brain99 radius."""
    _, _, radius, _ = seed_streams
    assert abs(radius[:, int(round(5.0 / 0.05)) - 1] - 1.81).max() < 0.03


@pytest.mark.skipif(not LONG, reason="15 s of 50 seed units at the authors' 0.01-ms step (~12 min of one CI core); "
                    "run with NGVU_LONG=1 -k fluctuate")
def test_seed_50_units_fluctuate_as_the_authors_streams(seed_streams):
    """Statistical (after 7 s the 50 streams diverge through the release and IP3R noise): over 10-15 s the
    pooled mean, std and 5-95 % range and the across-unit std agree with the authors' 50 streams over
    the same window. Tolerances: a few standard errors for 50 streams with ~8-16 s correlation time."""
    import numpy as np

    _, t, radius, authors = seed_streams
    window = (t > 10.0 - 1e-9) & (t <= SEED_T_END + 1e-9)
    ours = radius[:, window]
    ref = authors.loc[np.round(t[window], 2)]
    assert abs(ours.mean() - ref.mean_um.mean()) < 0.045  # ~3 standard errors
    pooled_ref = np.sqrt((ref.std_um**2).mean() * 49 / 50 + ref.mean_um.var(ddof=0))
    assert 0.6 * pooled_ref < ours.std() < 1.6 * pooled_ref
    across = ours.std(axis=0, ddof=1).mean()
    across_ref = ref.std_um.mean()
    assert 0.5 * across_ref < across < 1.6 * across_ref
    q05, q95 = np.quantile(ours, [0.05, 0.95])
    assert abs(q05 - ref.q05_um.mean()) < 0.07 and abs(q95 - ref.q95_um.mean()) < 0.07


LONG_T_END = 600.0  # s


@pytest.mark.skipif(not LONG,
                    reason="600 s of the paper unit take ~45 min of one core, beyond the 15-min CI budget; "
                           "run with NGVU_LONG=1 (benchmarks/unit_long_run.py prints the full range table)")
def test_paper_unit_keeps_every_state_in_range_for_600_s():
    """Paper preset, 50 units (radii 2-4.5 um), seed 0, default stimulus, LONG_T_END s: every synapse state after
    each step and every vascular state after each window stays in its physical range (status OK); the
    radius stays within 0.5-1.5 of the segment radius (the vasomotion of the oscillating paper astrocyte
    spans 0.79-1.13 in this run: benchmarks/unit_long_run.py runs the same members, docs/unit.md)."""
    from ngvu_torch.integrate import status as st

    radii = torch.linspace(2.0, 4.5, 50, dtype=torch.float64)
    req = RunRequest(member_ids=torch.arange(1), n_units=50, duration_s=LONG_T_END, record=("radius",),
                     record_dt_ms=1000.0, inputs={"radius_um": radii})
    r = UnitModel().run(load_params(SUBMODELS, "paper"), req, compile=True)
    assert int(r.status[0]) == st.OK
    ratio = r.variables["radius"][0].numpy() / radii.numpy()[:, None]
    assert float(r.time_s[-1]) == pytest.approx(LONG_T_END)
    assert 0.5 < ratio.min() and ratio.max() < 1.5


def test_synapse_look_ahead_is_window_by_window_bitwise(monkeypatch):
    """The unit steps its synapse up to LOOKAHEAD_WINDOWS windows ahead of the vascular block (each column on into
    its next window without waiting for the others): every variable, the release events summed over a record
    interval of two windows and the status equal those of window-by-window stepping bitwise, with the columns of a
    frozen member (saturated SERCA: out of range in its first window) among them, and the look-ahead never runs past
    the run."""
    import ngvu_torch.cell.unit as unit_mod
    from ngvu_torch import simulate

    kw = dict(members=2, n_units=3, duration_s=0.3, record_dt_ms=100.0, compile=False, seed=3,
              per_member={"neuron.v3": torch.tensor([90.0, 1e4]), "neuron.k3": torch.tensor([100.0, 1.0])})
    seen = []
    windows = unit_mod.UnitModel._lookahead
    monkeypatch.setattr(unit_mod.UnitModel, "_lookahead", staticmethod(lambda s: seen.append(windows(s)) or seen[-1]))
    monkeypatch.setattr(unit_mod, "LOOKAHEAD_WINDOWS", 4)
    ahead = simulate("unit", **kw)
    assert seen == [4, 2]  # 6 windows: never past the run's end
    monkeypatch.setattr(unit_mod, "LOOKAHEAD_WINDOWS", 1)
    plain = simulate("unit", **kw)
    assert int(plain.status[1]) != 0 and int(plain.status[0]) == 0
    for name in plain.data_vars:
        assert np.array_equal(ahead[name].values, plain[name].values, equal_nan=True), name
