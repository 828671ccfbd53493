"""The compiled ensemble path: members bitwise independent of the chunk size (and so of the padded
batch width the compiled interval runs at), and compiled artefacts shared per process (a second
chunk of the same configuration does not compile again)."""

import os

import numpy as np
import pytest
import xarray as xr

from ngvu_torch.ensemble.runner import run_ensemble
from ngvu_torch.ensemble.spec import load_spec
from ngvu_torch.simulation import simulate
from test_ensemble_support import assert_stores_identical

SPEC = """
model = "synapse"
preset = "paper"
duration_s = 0.002
n_units = 2
members = 40
seed = 4
compile = true
[options]
stepping = "STEPPING"
[record]
variables = ["v_pre_glu", "h_astro"]
dt_ms = 0.5
[params."stimulus.glu_amplitude"]   # -1000 uA/cm^2 drives the bouton out of its physical range
dist = "choice"
values = [10.0, 10.0, 10.0, -1000.0]
[params."astrocyte.v_beta"]
dist = "uniform"
low = 0.4
high = 0.6
[qoi.glu_release_rate]
kind = "event_rate"
variable = "release_events_glu"
"""


def _frames() -> int:
    from torch._dynamo.utils import counters

    return sum(counters["frames"].values())


LONG = os.environ.get("NGVU_LONG") == "1"


@pytest.mark.parametrize("stepping", [
    "fixed",
    pytest.param("paced", marks=pytest.mark.skipif(not LONG, reason="two cold compiles of the paced step (about 4 "
                                                   "min each on the 2-core CPU); run with NGVU_LONG=1")),
])
def test_compiled_ensemble_is_chunk_invariant_and_compiles_once_per_configuration(tmp_path, stepping):
    (tmp_path / "c.toml").write_text(SPEC.replace("STEPPING", stepping))
    big = load_spec(tmp_path / "c.toml", chunk_size=40, out=str(tmp_path / "big.zarr"))  # batch 80 -> width 128
    assert big.compile is True and big.resolved()["compile"] is True
    run_ensemble(big, progress=False)
    small = load_spec(tmp_path / "c.toml", chunk_size=8, out=str(tmp_path / "small.zarr"))  # 5 chunks, width 64
    frames = []
    from ngvu_torch.ensemble import runner

    real = runner.run_chunk

    def counted(*a):
        out = real(*a)
        frames.append(_frames())
        return out

    runner.run_chunk = counted
    try:
        run_ensemble(small, progress=False)
    finally:
        runner.run_chunk = real
    assert len(frames) == 5 and len(set(frames[1:])) == 1, f"recompiled after the first chunk: {frames}"
    assert_stores_identical(big.out, small.out)
    ds = xr.open_zarr(big.out)
    st = ds.status.values
    assert 0 < (st == 2).sum() < 40 and (st[st != 2] == 0).all()
    assert np.isnan(ds.v_pre_glu.values[st == 2]).all() and np.isfinite(ds.v_pre_glu.values[st == 0]).all()
    # the direct compiled simulate on the same members and parameter values gives the same trajectories
    ids = [int(i) for i in np.flatnonzero(st == 0)[:2]]
    direct = simulate("synapse", members=ids, n_units=2, duration_s=0.002, record=["v_pre_glu"], record_dt_ms=0.5,
                      seed=4, compile=True, options={"stepping": stepping},
                      per_member={n: ds["sample"].sel(param=n).values[ids] for n in ds.param.values})
    assert np.array_equal(direct.v_pre_glu.values, ds.v_pre_glu.values[ids])
