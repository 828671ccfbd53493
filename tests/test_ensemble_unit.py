"""The ensemble engine on the full unit model: failure isolation; chunk sizes, SIGKILL + resume and a
dask resume give the same store. One 50-ms exchange window (1000 synapse steps of 0.05 ms), 4 members."""

import os
import re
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
from ngvu_torch.errors import ConfigError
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


CONTROL_SPEC = """
model = "unit"
preset = "paper"
duration_s = 0.1
dt_ms = 0.05
n_units = 2
members = 4
seed = 8
chunk_size = 4
[options]
control = true
[set]
"stimulus.glu_start" = 20.0
[record]
variables = ["dilation_vs_control"]
dt_ms = 50.0
[sampler]
method = "lhs"
replicates = 2
[params."stimulus.glu_period"]
dist = "uniform"
low = 5.0
high = 20.0
[qoi]
mean_radius = { kind = "mean", variable = "radius", case = "stimulus", per = "member" }
control_radius_end = { kind = "final", variable = "radius", case = "control" }
peak_dilation = { kind = "max", variable = "dilation_vs_control", per = "member" }
"""


def test_paired_control_shares_the_random_streams(tmp_path):
    """``control = true``: each member runs as specified and again with the preset's stimulus, on the same random
    streams. Both cases equal the separate runs bitwise (the stimulus run with its train; the control with the
    preset's single pulse at t = 0), the response is 100 (R / R_control - 1) of the two, and the QoIs read the case
    they name (numpy on the separate runs)."""
    import ngvu_torch as ngvu

    (tmp_path / "c.toml").write_text(CONTROL_SPEC)
    spec = load_spec(tmp_path / "c.toml", out=str(tmp_path / "c.zarr"))
    assert run_ensemble(spec, progress=False).status_counts == {"ok": 4}
    ds = xr.open_zarr(spec.out)
    ids, period = ds.member.values, ds.sample.sel(param="stimulus.glu_period").values
    kw = dict(preset="paper", members=ids, n_units=2, duration_s=0.1, dt_ms=0.05, seed=8, record=["radius"],
              compile=False)
    stim = ngvu.simulate("unit", overrides={"stimulus.glu_start": 20.0},
                         per_member={"stimulus.glu_period": period}, **kw).radius.values
    ctrl = ngvu.simulate("unit", **kw).radius.values
    assert not np.array_equal(stim, ctrl)  # the train acts
    assert np.array_equal(ds.dilation_vs_control.values, 100.0 * (stim / ctrl - 1.0))
    assert np.array_equal(ds.mean_radius.values, stim.mean(axis=2).mean(axis=1))  # the QoI's order: time, then units
    assert np.array_equal(ds.control_radius_end.values, ctrl[..., -1])
    assert np.array_equal(ds.peak_dilation.values, (100.0 * (stim / ctrl - 1.0)).max(-1).mean(-1))
    both = ngvu.simulate("unit", overrides={"stimulus.glu_start": 20.0}, per_member={"stimulus.glu_period": period},
                         options={"control": True}, **kw)
    assert both.radius.dims == ("member", "case", "unit", "time") and list(both.case.values) == ["stimulus", "control"]
    assert np.array_equal(both.radius.sel(case="stimulus").values, stim)
    assert np.array_equal(both.radius.sel(case="control").values, ctrl)
    from ngvu_torch.cell.unit import UnitModel

    assert "dilation_vs_control" not in UnitModel().default_record(None)  # a plain run records no response


@pytest.mark.parametrize("edit, fragment", [
    (lambda s: s.replace('"stimulus.glu_start" = 20.0', "").replace('[params."stimulus.glu_period"]',
                                                                   '[params."wall.E_act"]').replace(
        "low = 5.0\nhigh = 20.0", "low = 2.0e5\nhigh = 2.4e5"), "control = true needs a stimulus"),
    (lambda s: "\n".join(line for line in s.replace("control = true", "control = false").splitlines()
                         if "case =" not in line), "dilation_vs_control compare the run"),
    (lambda s: s.replace('variables = ["dilation_vs_control"]', 'variables = ["radius"]'),
     "or give the QoI case = 'stimulus' or 'control'"),
    (lambda s: s.replace('case = "control"', 'case = "both"'), "case = 'both'; allowed: stimulus, control"),
    (lambda s: s.replace("control = true", "control = 1"), "control = 1; allowed: true, false"),
])
def test_paired_control_bad_specs_fail_before_work(tmp_path, edit, fragment):
    (tmp_path / "c.toml").write_text(edit(CONTROL_SPEC))
    with pytest.raises(ConfigError, match=re.escape(fragment)):
        load_spec(tmp_path / "c.toml", out=str(tmp_path / "c.zarr"))
    assert not (tmp_path / "c.zarr").exists()


def test_qoi_case_needs_a_run_with_control(tmp_path):
    s = CONTROL_SPEC.replace("[options]\ncontrol = true\n", "").replace(
        'variables = ["dilation_vs_control"]', 'variables = ["radius"]').replace(
        "peak_dilation = { kind = \"max\", variable = \"dilation_vs_control\", per = \"member\" }\n", "")
    (tmp_path / "c.toml").write_text(s)
    with pytest.raises(ConfigError, match="without a case .the run has no paired control."):
        load_spec(tmp_path / "c.toml", out=str(tmp_path / "c.zarr"))
