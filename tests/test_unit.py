"""The full 0D unit (synapse + vascular block, multirate) and ``ngvu cell``."""

import torch
import xarray as xr

from ngvu_torch.cell.unit import SUBMODELS, UnitModel
from ngvu_torch.cli import main
from ngvu_torch.models import RunRequest
from ngvu_torch.params import load_params


def test_seed_unit_follows_the_authors_collapse():
    """Authors' code (tight replay, notes 9.4): vessel 1 R = 4.500 -> 2.832 um at 0.5 s; astrocytic Ca
    falls from 100 nM to 58-62 nM by about 1 s. The synapse runs at 0.05 ms here to keep the test short:
    the seed radius depends on the synapse only through the slowly varying astrocytic Ca."""
    ps = load_params(SUBMODELS, "seed")
    req = RunRequest(member_ids=torch.arange(1), n_units=2, duration_s=0.5, record=("radius", "ca_astro"),
                     record_dt_ms=100.0, dt_ms=0.05, inputs={"radius_um": torch.tensor([4.5, 2.0])})
    r = UnitModel().run(ps, req)
    assert int(r.status[0]) == 0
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
