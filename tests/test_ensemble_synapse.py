"""The ensemble engine on the real synapse model: chunk invariance, failure isolation, SIGKILL and
resume, dask. Short runs (2 ms of synapse time, 10 members x 2 units) keep this file near 40 s."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import xarray as xr

from ngvu_torch.cli import main
from ngvu_torch.ensemble.runner import run_ensemble
from ngvu_torch.ensemble.spec import load_spec
from ngvu_torch.ensemble.store import EnsembleStore
from test_ensemble_support import assert_stores_identical

SPEC = """
model = "synapse"
preset = "paper"
duration_s = 0.002
n_units = 2
members = 10
seed = 21
chunk_size = 1
[record]
variables = ["v_pre_glu", "ca_astro", "h_astro"]
dt_ms = 0.1
[sampler]
method = "lhs"
[params."stimulus.glu_amplitude"]   # -1000 uA/cm^2 drives the bouton out of its physical range
dist = "choice"
values = [10.0, 10.0, 10.0, -1000.0]
[params."astrocyte.n_ip3r"]
dist = "uniform"
low = 10.0
high = 40.0
per = "unit"
[qoi.peak_v]
kind = "max"
variable = "v_pre_glu"
[qoi.t_spike]
kind = "time_of_max"
variable = "v_pre_glu"
[qoi.mean_ca_astro]
kind = "mean"
variable = "ca_astro"
per = "member"
[qoi.glu_release_rate]
kind = "event_rate"
variable = "release_events_glu"
"""


@pytest.fixture(scope="module")
def ref(tmp_path_factory):
    """The spec file and its store run with one member per chunk (every member alone)."""
    d = tmp_path_factory.mktemp("synapse_ensemble")
    (d / "spec.toml").write_text(SPEC)
    spec = load_spec(d / "spec.toml", out=str(d / "c1.zarr"))
    summary = run_ensemble(spec, progress=False)
    return d, spec, summary


def test_chunk_sizes_identical_and_failures_isolated(ref):
    d, spec, summary = ref
    for c in (7, 64):
        run_ensemble(load_spec(d / "spec.toml", out=str(d / f"c{c}.zarr"), chunk_size=c), progress=False)
        assert_stores_identical(d / "c1.zarr", d / f"c{c}.zarr")
    ds = xr.open_zarr(d / "c1.zarr")
    amp = ds.sample.sel(param="stimulus.glu_amplitude").values
    bad = amp < 0
    assert bad.any() and (~bad).any()
    assert (ds.status.values[bad] == 2).all() and (ds.status.values[~bad] == 0).all()
    assert summary.status_counts == {"ok": int((~bad).sum()), "out_of_range": int(bad.sum())}
    assert np.isnan(ds.v_pre_glu.values[bad]).all() and np.isnan(ds.peak_v.values[bad]).all()
    ok = ds.isel(member=np.flatnonzero(~bad))
    assert np.isfinite(ok.v_pre_glu.values).all() and (ok.peak_v.values > 0).all()  # the t = 0 pulse spikes
    # noise keyed by member and unit: every unit's IP3R gate path is its own
    h = ok.h_astro.values[:, :, -1].ravel()
    assert np.unique(h).size == h.size


def test_sigkill_then_resume_equals_uninterrupted(ref):
    d, spec, _ = ref
    out = d / "killed.zarr"
    cmd = [sys.executable, "-m", "ngvu_torch.cli", "ensemble", str(d / "spec.toml"), "--out", str(out),
           "--no-progress"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    flags = out / "progress" / "chunk_complete" / "c"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if flags.is_dir() and len(os.listdir(flags)) >= 3:
            break
        time.sleep(0.01)
    assert proc.poll() is None, "the run finished before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    todo = EnsembleStore(out).incomplete_chunks()
    assert 0 < len(todo) < spec.n_chunks
    assert main(["ensemble", str(d / "spec.toml"), "--out", str(out), "--no-progress"]) == 0
    assert EnsembleStore(out).incomplete_chunks() == []
    assert_stores_identical(d / "c1.zarr", out)  # no member missing, duplicated or altered


def test_dask_local_cluster_two_workers_equals_local_run(ref):
    d, spec, _ = ref
    spec = load_spec(d / "spec.toml", out=str(d / "dask.zarr"), chunk_size=3)
    summary = run_ensemble(spec, workers=2, progress=False)
    assert (summary.chunks_run, summary.phases["model"] > 0) == (4, True)
    assert_stores_identical(d / "c1.zarr", d / "dask.zarr")
