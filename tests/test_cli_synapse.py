"""``ngvu synapse``: the store it writes, and bad arguments rejected before any work."""

import pytest
import xarray as xr

from ngvu_torch.cell.synapse import VARIABLES
from ngvu_torch.cli import main


def test_writes_store_with_named_variables_and_units(tmp_path):
    out = tmp_path / "syn.zarr"
    rc = main(["synapse", "--units", "3", "--duration", "0.01", "--record-dt", "0.5", "--seed", "2",
               "--set", "astrocyte.v_beta=0.3", "--out", str(out), "--no-progress"])
    assert rc == 0
    ds = xr.open_zarr(out)
    for name, (units, _) in VARIABLES.items():
        assert ds[name].dims == ("member", "unit", "time") and ds[name].attrs["units"] == units
    assert ds.sizes == {"member": 1, "unit": 3, "time": 20}
    assert int(ds.status.values[0]) == 0
    assert "astrocyte.v_beta" in ds.attrs["parameters"] and '"seed": 2' in ds.attrs["config"]
    assert float(ds.v_pre_glu.max()) > 0.0  # the t = 0 pulse fires a spike


@pytest.mark.parametrize("args, message", [
    (["--preset", "nope"], "--preset 'nope'"),
    (["--set", "astrocyte.v_beta=1e9"], "outside the allowed range"),
    (["--set", "astro.v_beta=1"], "unknown parameter"),
    (["--duration", "-1"], "--duration -1.0: must be > 0 s"),
    (["--dt", "0.2"], "--dt 0.2 ms: the synapse step must be in (0, 0.05] ms"),
    (["--record-dt", "0.015"], "must be a positive multiple of --dt"),
    (["--record-dt", "1e308"], "must be a positive multiple of --dt"),  # ratio to the step overflows to inf
    (["--dtype", "float16"], "--dtype 'float16'"),
])
def test_bad_arguments_fail_before_work(tmp_path, capsys, args, message):
    out = tmp_path / "bad.zarr"
    rc = main(["synapse", "--duration", "0.01", "--out", str(out), "--no-progress", *args])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]
    assert not out.exists()
