"""The ensemble engine on the full unit model: failure isolation; chunk sizes, SIGKILL + resume and a
dask resume give the same store. One 50-ms exchange window (1000 synapse steps of 0.05 ms), 4 members."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import xarray as xr

from ngvu_torch.ensemble.runner import run_ensemble
from ngvu_torch.ensemble.spec import load_spec
from ngvu_torch.ensemble.store import EnsembleStore
from test_ensemble_support import assert_stores_identical

pytest.importorskip("ngvu_torch.cell.unit", reason="the unit model has not landed")

SPEC = """
model = "unit"
preset = "paper"
duration_s = 0.05
dt_ms = 0.05
members = 4
seed = 8
chunk_size = 4
[inputs]
radius_um = 4.5
[record]
variables = ["radius", "ca_astro", "h_astro", "ca_smc"]
dt_ms = 50.0
[sampler]
method = "lhs"
[params."stimulus.glu_amplitude"]   # LHS over two values: two members each; -1000 leaves the range
dist = "choice"
values = [10.0, -1000.0]
[params."wall.E_act"]
dist = "uniform"
low = 186400.0
high = 279600.0
[qoi]
radius_end = { kind = "final", variable = "radius" }
mean_ca_astro = { kind = "mean", variable = "ca_astro", per = "member" }
glu_release_rate = { kind = "event_rate", variable = "release_events_glu" }
"""


@pytest.fixture(scope="module")
def ref(tmp_path_factory):
    d = tmp_path_factory.mktemp("unit_ensemble")
    (d / "spec.toml").write_text(SPEC)
    spec = load_spec(d / "spec.toml", out=str(d / "ref.zarr"))
    return d, spec, run_ensemble(spec, progress=False)


def test_failures_isolated(ref):
    d, spec, summary = ref
    ds = xr.open_zarr(spec.out)
    bad = ds.sample.sel(param="stimulus.glu_amplitude").values < 0
    assert bad.sum() == 2 and summary.status_counts == {"ok": 2, "out_of_range": 2}
    assert (ds.status.values == np.where(bad, 2, 0)).all()
    assert np.isnan(ds.radius.values[bad]).all() and np.isnan(ds.radius_end.values[bad]).all()
    r = ds.radius.values[~bad]
    assert np.isfinite(r).all() and (abs(r - 4.5) < 0.5).all()  # paper preset: calibrated rest at 4.5 um


def test_sigkill_then_resume_on_dask_equals_one_chunk_run(ref):
    """Chunk size 2: a one-process CLI run killed after its first chunk, resumed by a 2-worker dask cluster."""
    d, spec, _ = ref
    out = d / "killed.zarr"
    cmd = [sys.executable, "-m", "ngvu_torch.cli", "ensemble", str(d / "spec.toml"), "--out", str(out),
           "--chunk-size", "2", "--workers", "1", "--no-progress"]  # one process: chunk 0 ends first
    proc = subprocess.Popen(cmd, env=dict(os.environ, OMP_NUM_THREADS="1"), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    flags = out / "progress" / "chunk_complete" / "c"
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and proc.poll() is None and not (flags.is_dir() and os.listdir(flags)):
        time.sleep(0.01)
    assert proc.poll() is None, "the run finished before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert EnsembleStore(out).incomplete_chunks() == [1]
    resumed = run_ensemble(load_spec(d / "spec.toml", out=str(out), chunk_size=2), workers=2, progress=False)
    assert (resumed.chunks_run, resumed.chunks_skipped) == (1, 1)
    assert_stores_identical(d / "ref.zarr", out)  # == one chunk of 4 in one process
