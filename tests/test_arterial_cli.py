"""``ngvu arterial``: the stable command-line contract (short beats to stay cheap)."""

import numpy as np
import pytest
import xarray as xr

from ngvu_torch.cli import main


def test_cli_writes_the_contract_store_and_plots(tmp_path, capsys):
    out = tmp_path / "art.zarr"
    rc = main(["arterial", "--beats", "2", "--tol", "1e-2", "--cells-per-cm", "1", "--members", "2",
               "--set", "arterial.period=0.3", "--set", "arterial.systole_fraction=0.4", "--samples", "20",
               "--out", str(out), "--plot", "--no-progress"])
    assert rc == 0
    ds = xr.open_zarr(out)
    assert ds.flow.dims == ("member", "vessel", "site", "time") and ds.pressure.dims == ds.flow.dims
    assert ds.vessel.values.tolist() == list(range(1, 38))
    assert ds.site.values.tolist() == ["inlet", "mid", "outlet"]
    assert ds.flow.attrs["units"] == "cm^3/s" and ds.pressure.attrs["units"] == "mmHg"
    assert ds.time.attrs["units"] == "s" and ds.time.size == 20 and float(ds.time[0]) == 0.0
    assert float(ds.time[-1]) == pytest.approx(0.3 * 19 / 20)
    for name in ("q0_vessel37", "q0_vessel37_from_start", "beats", "status", "mean_outlet_flow"):
        assert name in ds and "units" in ds[name].attrs
    assert ds.outlet.values.tolist() == [8, 10, 13, 15, 16, 23, 24, 29, 30, 32, 33, 35, 37]
    np.testing.assert_allclose(ds.q0_vessel37.values, ds.mean_outlet_flow.sel(outlet=37).values)
    # 2 beats do not reach tol 1e-2: the beat is stored with the non-fatal status 5 (not_periodic)
    assert ds.beats.values.tolist() == [2, 2] and ds.status.values.tolist() == [5, 5]
    assert not ds.converged.values.any()
    assert "arterial.qmax" in ds.attrs["config"]
    assert (tmp_path / "art_pressure.png").stat().st_size > 1000
    assert (tmp_path / "art_flow.png").stat().st_size > 1000
    assert "Q0 vessel 37" in capsys.readouterr().out


@pytest.mark.parametrize("args, message", [
    (["--set", "arterial.cfl=1.5"], "arterial.cfl = 1.5"),
    (["--set", "arterial.rho"], "expected SUBMODEL.NAME=VALUE"),
    (["--cells-per-cm", "-1"], "--cells-per-cm -1: allowed 0.001 ... 100"),
    (["--beats", "0"], "--beats 0: allowed 1 ... 10000"),
    (["--members", "0"], "--members 0"),
    (["--windkessel", "nope"], "missing column"),
    (["--inflow", "/nonexistent.csv"], "inflow file /nonexistent.csv: file not found"),
])
def test_cli_bad_input_exits_2_before_writing(tmp_path, capsys, args, message):
    out = tmp_path / "bad.zarr"
    assert main(["arterial", "--out", str(out), "--no-progress", *args]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()
