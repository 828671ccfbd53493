"""``ngvu figures``: every figure of a coupled run store (the schema of ``ngvu run``), from a fabricated
store: 3 members (one failed), 6 s, a 3 x 4 slice, 5 segments."""

import json
import warnings

import numpy as np
import pytest
import xarray as xr
from zarr.errors import UnstableSpecificationWarning

from ngvu_torch import figures as fg
from ngvu_torch.cli import main
from ngvu_torch.errors import ConfigError

PNG = b"\x89PNG\r\n\x1a\n"
UNIT = {"v_pre_glu": "mV", "v_pre_gaba": "mV", "ca_bouton_glu": "uM", "ca_bouton_gaba": "uM",
        "ip3_bouton_glu": "uM", "ip3_bouton_gaba": "uM", "ca_er_glu": "uM", "ca_er_gaba": "uM",
        "glu_cleft": "mM", "gaba_cleft": "mM", "glu_stored": "1", "glu_free": "1", "gaba_stored": "1",
        "gaba_free": "1", "epsc": "nA", "ipsc": "nA", "psp": "mV", "ca_astro": "uM", "ip3_astro": "uM",
        "h_astro": "1", "radius": "um", "ca_smc": "uM", "ca_ec": "uM", "ip3_smc": "uM", "ip3_ec": "uM",
        "v_smc": "mV", "v_ec": "mV", "no_smc": "uM", "cgmp_smc": "uM", "f_r": "1", "k_perivascular": "mM"}
TRACE = ("v_pre_glu", "v_pre_gaba", "epsc", "ipsc", "psp", "glu_cleft", "gaba_cleft", "glu_free", "gaba_free")
M, S, N, Y, X, V, P = 3, 5, 6, 3, 4, 4, 20  # members, segments, nodes, slice y/x, vessels, beat samples
STATUS = [0, 0, 1]  # member 2 failed (nonfinite): its values are NaN and must stay out of every mean
R0 = np.array([3.0, 4.0, 5.0, 3.5, 4.5])  # um
ACTIVATED = np.array([True, True, False, False, True])


def fabricated(case: bool = False) -> xr.Dataset:
    """A Dataset with the schema of ``ngvu run`` (sizes above); ``case``: stimulus and control."""
    rng = np.random.default_rng(0)
    t, tu, tt = np.arange(1.0, 7.0), np.arange(0.0, 6.0001, 0.05), 5.0 + np.arange(500) * 1e-4
    m = np.arange(M)[:, None]

    def var(dims, data, units, long):
        data = np.array(data, dtype=float)
        data[2] = np.nan  # the failed member
        return xr.Variable(dims, data, {"units": units, "long_name": long})

    v = {f"unit_{n}": var(("member", "unit_time"), 1.0 + 0.1 * m + np.sin(tu)[None] * (1 + m), u, n)
         for n, u in UNIT.items()}
    v |= {f"trace_{n}": var(("member", "trace_time"), np.cos(2e3 * tt)[None] + 0.1 * m, UNIT[n], n) for n in TRACE}
    seg_t = np.ones((M, S, len(t)))
    v |= {"radius": var(("member", "segment", "time"), R0[None, :, None] * seg_t * (1 + 0.01 * m[..., None]), "um",
                        "segment radius"),
          "flow": var(("member", "segment", "time"), 1e-7 * seg_t, "cm^3/s", "segment flow"),
          "wss": var(("member", "segment", "time"), 2.0 * seg_t, "Pa", "wall shear stress"),
          "p_transmural": var(("member", "segment", "time"), 3e3 * seg_t, "Pa", "transmural pressure"),
          "po2_vessel": var(("member", "segment", "time"), 60 * seg_t, "mmHg", "vessel pO2"),
          "pressure_vessel": var(("member", "node", "time"), 30 * np.ones((M, N, len(t))), "mmHg", "vessel pressure"),
          "q0": var(("member", "time"), 0.46 * np.ones((M, len(t))), "cm^3/s", "inflow of vessel 37"),
          "po2_tissue_mean": var(("member", "time"), 40 + rng.normal(size=(M, len(t))), "mmHg", "mean tissue pO2")}
    field = rng.uniform(size=(M, len(t), Y, X))
    v |= {"po2_tissue_slice": var(("member", "time", "y", "x"), 20 + 30 * field, "mmHg", "tissue pO2"),
          "pressure_tissue_slice": var(("member", "time", "y", "x"), 25 + field, "mmHg", "tissue pressure"),
          "velocity_tissue_slice": var(("member", "time", "y", "x"), 5 * field, "um/s", "tissue Darcy speed")}
    phase = np.linspace(0, 1, P, endpoint=False)
    beat = np.sin(2 * np.pi * phase)[None, None] * np.arange(1, V + 1)[None, :, None] + m[..., None]
    v |= {"arterial_pressure": var(("member", "vessel", "sample"), 90 + 10 * beat, "mmHg", "arterial pressure"),
          "arterial_flow": var(("member", "vessel", "sample"), 5 + beat, "cm^3/s", "arterial flow")}
    coords = {"member": np.arange(M), "segment": np.arange(S), "node": np.arange(N),
              "time": ("time", t, {"units": "s"}), "unit_time": ("unit_time", tu, {"units": "s"}),
              "trace_time": ("trace_time", tt, {"units": "s"}),
              "y": ("y", 10.0 + 20 * np.arange(Y), {"units": "um"}),
              "x": ("x", 10.0 + 20 * np.arange(X), {"units": "um"}),
              "vessel": [1, 2, 3, 37],
              "vessel_name": ("vessel", ["Ascending aorta", "Aortic arch I", "Brachiocephalic", "PICA-like"]),
              "sample": np.arange(P), "sample_phase": ("sample", phase, {"units": "1"})}
    status = xr.Variable(("member",), np.array(STATUS, dtype=np.int8), {"units": "1", "long_name": "status"})
    ds = xr.Dataset(v | {"status": status}, coords=coords,
                    attrs={"preset": "paper", "representative_segment": 3, "ngvu_torch_store": "run"})
    if not case:
        return ds
    control = ds.copy(deep=True)
    stim = ds.copy(deep=True)
    stim["radius"] = stim["radius"] * xr.DataArray(np.where(ACTIVATED, 1.10, 1.50), dims="segment")
    stim["flow"] = stim["flow"] * xr.DataArray(np.where(ACTIVATED, 1.20, 3.0), dims="segment")
    stim["po2_tissue_mean"] = stim["po2_tissue_mean"] - 2.0
    timed = [n for n in ds.data_vars if set(ds[n].dims) & {"time", "unit_time", "trace_time"}]
    out = xr.concat([stim[timed], control[timed]], dim=xr.DataArray(["stimulus", "control"], dims="case"))
    out = out.assign({n: ds[n] for n in ds.data_vars if n not in timed}).assign_attrs(ds.attrs)
    for n in timed:
        out[n].attrs = ds[n].attrs
    return out.assign(activated=xr.Variable(("segment",), ACTIVATED, {"units": "1", "long_name": "activated"}))


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    path = tmp_path_factory.mktemp("fig") / "run.zarr"
    with warnings.catch_warnings():  # vessel_name: zarr v3 has no specification of fixed-length strings yet
        warnings.simplefilter("ignore", UnstableSpecificationWarning)
        fabricated().to_zarr(path, zarr_format=3, consolidated=False)
    return path


def _pngs(paths):
    for p in paths:
        data = p.read_bytes()
        assert data[:8] == PNG and len(data) > 5000 and fg.is_own_figure(p), p
    return sorted(p.name for p in paths)


def test_every_figure_of_a_store_is_written_and_the_cli_prints_it(store, capsys):
    assert main(["figures", str(store)]) == 0
    out = capsys.readouterr().out
    folder = store.with_name("run_figures")
    names = [f"{n}.png" for n in fg.NAMES if n != "hyperemia"]
    assert _pngs([folder / n for n in names]) == sorted(names)
    assert all(f"wrote {folder / n}" in out for n in names)
    assert "skipped hyperemia.png: needs case (stimulus, control)" in out
    # a second run replaces its own PNGs; a foreign file of the same name is refused, before any work
    (folder / "psp.png").write_bytes(PNG + b"not ours")
    (folder / "radius.png").unlink()
    assert main(["figures", str(store), "--out", str(folder)]) == 2
    err = capsys.readouterr().err
    assert "psp.png exist(s) and were not written by ngvu figures" in err
    assert (folder / "psp.png").read_bytes() == PNG + b"not ours" and not (folder / "radius.png").exists()


def test_means_and_bands_leave_out_the_failed_member(store):
    ds = fg.open_store(store)
    fig = fg.figure(ds, "radius")
    top, bottom = fig.axes[:2]
    expect = ds["unit_radius"].isel(member=[0, 1]).mean("member").values
    np.testing.assert_allclose(top.lines[0].get_ydata(), expect, rtol=1e-12)  # NaN member 2 left out
    band = top.collections[0].get_paths()[0].vertices[:, 1]
    lo, hi = np.percentile(ds["unit_radius"].isel(member=[0, 1]).values, (5, 95), axis=0)
    assert band.min() == pytest.approx(lo.min()) and band.max() == pytest.approx(hi.max())
    rep = [ln for ln in bottom.lines if ln.get_label() == "segment 3 (representative)"]
    np.testing.assert_allclose(rep[0].get_ydata(), R0[3] * 1.005, rtol=1e-12)  # mean of factors 1.00, 1.01
    assert "preset paper, 2 members, mean and 5-95 % band; 1 of 3 left out (failed status)" in fig.texts[0].get_text()
    assert top.get_ylabel() == "radius (um)" and top.get_xlabel() == "time (s)"
    # the synapse's free resources come from the fine traces (ms), the stored ones from the unit records
    syn = fg.figure(ds, "synapse")
    assert [a.get_xlabel() for a in syn.axes[:3]] == ["time (s)", "time (ms)", "time (ms)"]
    arterial = fg.figure(ds, "arterial").axes[0]
    assert [t.get_text() for t in arterial.get_legend().get_texts()][-1] == "37 PICA-like"


def test_slice_panels_at_the_nearest_stored_times():
    assert fg.slice_times(np.arange(1.0, 7.0)).tolist() == [0, 1, 2, 3, 4, 5]  # 6 s: t = 1 ... 6 s
    assert fg.slice_times(np.arange(0.0, 65.5, 2.0)).tolist() == [5, 10, 15, 20, 25, 30]  # 10 ... 60 s
    assert fg.slice_times(np.array([0.0, 0.7, 3.0])).tolist() == [1, 1, 1, 2, 2, 2]  # 0.5, 1, 1.5 ... 3 s


def test_a_store_without_unit_variables_skips_their_figures(tmp_path):
    ds = fabricated()
    ds = ds.drop_vars([n for n in ds.data_vars if n.startswith("unit_") or n.endswith("_tissue_slice")])
    lines = []
    assert fg.make_figures(ds, tmp_path / "f", report=lambda line: None)
    files = fg.make_figures(ds, tmp_path / "f", report=lines.append)  # its own PNGs are replaced
    assert _pngs(files) == ["arterial.png", "psp.png", "spikes.png"]
    assert "skipped bouton.png: needs unit_ip3_bouton_glu, unit_ip3_bouton_gaba, unit_ca_er_glu, unit_ca_er_gaba; " \
           "missing unit_ip3_bouton_glu, unit_ip3_bouton_gaba, unit_ca_er_glu, unit_ca_er_gaba" in lines
    synapse = [ln for ln in lines if ln.startswith("skipped synapse.png")]
    assert synapse and synapse[0].endswith("missing unit_glu_stored, unit_gaba_stored")  # the rest: traces
    assert any(ln.startswith("skipped radius.png: needs unit_radius, radius; missing unit_radius") for ln in lines)
    assert "skipped slice_po2.png: needs po2_tissue_slice; missing po2_tissue_slice" in lines


def test_stimulus_and_control_give_the_hyperemia_figure(tmp_path):
    ds = fabricated(case=True)
    ds = ds.drop_vars([n for n in ds.data_vars if n.startswith(("trace_", "unit_", "velocity", "po2_tissue_slice"))
                       and n not in ("unit_radius", "unit_psp")])
    h = fg.hyperemia(ds).isel(member=[0, 1])
    np.testing.assert_allclose(h["dilation"].values, 10.0, rtol=1e-12)  # activated only (others +50 %)
    np.testing.assert_allclose(h["flow_increase"].values, 20.0, rtol=1e-12)
    np.testing.assert_allclose(h["po2_change"].values, -2.0, rtol=1e-12)
    files = fg.make_figures(ds, tmp_path / "f", report=lambda line: None)
    assert _pngs(files) == ["arterial.png", "hyperemia.png", "psp_control.png", "psp_stimulus.png",
                            "radius_control.png", "radius_stimulus.png"]  # the beat has no case dim: one
    title = fg.figure(ds, "psp", "control").texts[0].get_text()
    assert title.endswith("case control")
    with pytest.raises(ConfigError, match="case None; allowed stimulus, control"):
        fg.figure(ds, "psp")
    hyperemia = fg.figure(ds, "hyperemia")
    np.testing.assert_allclose(hyperemia.axes[0].lines[0].get_ydata(), 10.0, rtol=1e-12)
    assert "3 of 5 segments activated" in hyperemia.texts[0].get_text()
    assert "(box mean)" in hyperemia.texts[0].get_text()
    # with the tissue pO2 next to each segment, the change is the activated segments' mean of it
    wall = ds["po2_vessel"] * 0.5
    raised = xr.DataArray(np.where(ACTIVATED, 3.0, -40.0), dims="segment") * (ds.case == "stimulus")
    ds["po2_tissue_wall"] = (wall + raised).assign_attrs(units="mmHg", long_name="tissue pO2 at the vessel wall")
    np.testing.assert_allclose(fg.hyperemia(ds)["po2_change"].isel(member=[0, 1]).values, 3.0, rtol=1e-12)
    assert "next to them" in fg.figure(ds, "hyperemia").texts[0].get_text()
    assert not fg.figure(ds, "hyperemia").axes[0].patches  # no stimulus in the attributes: no train drawn
    ds.attrs["config"] = json.dumps({"options": {"stimulus": {"start_s": 1.0, "duration_s": 2.0}}})
    (span,) = fg.figure(ds, "hyperemia").axes[0].patches  # the train, from the resolved options
    assert span.get_label() == "stimulus train"
    with pytest.raises(ConfigError, match="needs case .*po2_tissue_wall or po2_tissue_mean.*lacks po2_tissue_wall or "):
        fg.hyperemia(ds.drop_vars(["po2_tissue_wall", "po2_tissue_mean"]))


def test_cli_refuses_what_is_no_coupled_store(tmp_path, capsys):
    assert main(["figures", str(tmp_path / "missing.zarr")]) == 2
    assert "missing.zarr: not a zarr store" in capsys.readouterr().err
    (tmp_path / "file.zarr").write_text("x")
    assert main(["figures", str(tmp_path / "file.zarr")]) == 2
    other = tmp_path / "other.zarr"
    foreign = xr.Dataset({"status": ("member", np.zeros(2, np.int8)), "z": ("member", np.ones(2))})
    foreign.to_zarr(other, consolidated=False)
    assert main(["figures", str(other)]) == 2
    err = capsys.readouterr().err
    assert "file.zarr: not a zarr store" in err and "has the variables of no figure" in err
    assert not (tmp_path / "other_figures").exists()
