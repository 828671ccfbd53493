"""``ngvu micro``: the stable output contract and input rejection before any work."""

import numpy as np
import pytest
import xarray as xr

from ngvu_torch.cli import main


def test_micro_synthetic_steady_writes_the_contract(tmp_path):
    out = tmp_path / "m.zarr"
    assert main(["micro", "--synthetic", "2", "--grid", "8", "--members", "2", "--radii-scale", "1.05",
                 "--out", str(out), "--plot", "--no-progress"]) == 0
    ds = xr.open_zarr(out, consolidated=False)
    expect = {"pressure_vessel": ("mmHg", ("member", "node")), "flow": ("cm^3/s", ("member", "segment")),
              "velocity": ("mm/s", ("member", "segment")), "wall_shear_stress": ("Pa", ("member", "segment")),
              "pressure_tissue": ("mmHg", ("member", "z", "y", "x")), "po2_tissue": ("mmHg", ("member", "z", "y", "x")),
              "po2_vessel": ("mmHg", ("member", "node")), "inflow": ("cm^3/s", ("member", "component"))}
    for name, (units, dims) in expect.items():
        assert ds[name].attrs["units"] == units and ds[name].dims == dims, name
    assert ds.sizes["z"] == 8 and ds.sizes["segment"] == 50 and ds.sizes["member"] == 2
    # velocity and flow are consistent with the stored radii: v = Q / (pi R^2)
    q = ds["flow"].values * 1e-6
    r = ds["radius"].values * 1e-6
    assert np.allclose(ds["velocity"].values * 1e-3, q / (np.pi * r**2), rtol=1e-12)
    assert (tmp_path / "m_velocity.png").stat().st_size > 0 and (tmp_path / "m_po2.png").stat().st_size > 0
    assert (ds["status"].values == 0).all()


def test_micro_network_transient(tmp_path, shared_dir):
    out = tmp_path / "t.zarr"
    net = shared_dir / "data" / "brain99" / "brain99_network.dgf"
    assert main(["micro", "--network", str(net), "--grid", "8", "--oxygen", "transient", "--duration", "1.0",
                 "--dt", "0.5", "--record-dt", "0.5", "--out", str(out), "--no-progress"]) == 0
    ds = xr.open_zarr(out, consolidated=False)
    assert ds["po2_tissue"].dims == ("member", "time", "z", "y", "x")
    assert ds["time"].values.tolist() == [0.5, 1.0]
    assert ds["inflow"].values[0] * 1 == pytest.approx([8.19e-8, 5.75e-8], rel=0.01)


@pytest.mark.parametrize("argv, words", [
    (["--gamma", "4"], "micro.gamma"),
    (["--q0", "-1"], "micro.q0"),
    (["--grid", "1"], "--grid"),
    (["--members", "0"], "--members"),
    (["--radii-scale", "-2"], "--radii-scale"),
    (["--network", "/no/such/file.dat"], "not found"),
    (["--oxygen", "transient", "--duration", "0"], "--duration"),
    (["--set", "micro.l_p=0"], "micro.l_p"),
    (["--device", "tpu"], "--device"),
])
def test_bad_input_is_rejected_before_writing(tmp_path, capsys, argv, words):
    out = tmp_path / "bad.zarr"
    assert main(["micro", "--out", str(out), "--grid", "8"] + argv) == 2
    assert words in capsys.readouterr().err
    assert not out.exists()


def test_micro_network_flows_secomb_preset_summary_and_plots(tmp_path, shared_dir, capsys):
    """--flows network --oxygen-preset secomb: O2 budget per member in the store and the summary line,
    the grid on the file's box, histogram and network PNGs."""
    out = tmp_path / "s.zarr"
    net = shared_dir / "data" / "brain99" / "secomb_GreensV4_Brain_network.dat"
    assert main(["micro", "--network", str(net), "--flows", "network", "--oxygen-preset", "secomb", "--grid", "6",
                 "--out", str(out), "--plot", "--no-progress"]) == 0
    line = capsys.readouterr().out
    assert "oxygen secomb, flows network" in line and "extraction" in line and "outflow nodes" in line
    ds = xr.open_zarr(out, consolidated=False)
    for name in ("o2_consumption", "o2_delivery", "o2_outflow"):
        assert ds[name].attrs["units"] == "cm^3/s" and ds[name].dims == ("member",)
    d, c, o = (float(ds[n][0]) for n in ("o2_delivery", "o2_consumption", "o2_outflow"))
    assert d == pytest.approx(c + o, rel=1e-10)
    assert float(ds["x"][0]) == pytest.approx(150 / 12) and "pressure_vessel" not in ds
    assert float(ds["inflow"].sum()) * 6e7 == pytest.approx(13.0, rel=1e-12)  # nl/min
    assert float(ds["po2_tissue_p50"][0]) > 0 and float(ds["po2_vessel"].max()) <= 50.0 + 1e-9
    for png in ("s_po2.png", "s_po2_histogram.png", "s_po2_network.png"):
        assert (tmp_path / png).stat().st_size > 0


@pytest.mark.parametrize("argv, words", [
    (["--hill", "--oxygen-preset", "paper"], "hill is the haemoglobin switch of the seed preset"),
    (["--flows", "network"], "--flows network: needs --network PATH"),
])
def test_oxygen_options_are_checked_before_writing(tmp_path, capsys, argv, words):
    out = tmp_path / "bad.zarr"
    assert main(["micro", "--out", str(out), "--grid", "8"] + argv) == 2
    assert words in capsys.readouterr().err
    assert not out.exists()
