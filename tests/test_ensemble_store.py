"""Store layout, QoIs, resume and refusal, chunk invariance and failure isolation on the toy model."""

import json

import numpy as np
import pytest
import xarray as xr
import zarr

from ngvu_torch import __version__
from ngvu_torch.cli import main
from ngvu_torch.ensemble import runner
from ngvu_torch.ensemble.runner import run_ensemble
from ngvu_torch.ensemble.sampling import sample
from ngvu_torch.ensemble.spec import load_spec
from ngvu_torch.ensemble.store import EnsembleStore
from ngvu_torch.errors import ConfigError
from test_ensemble_support import ToyModel, assert_stores_identical, install_toy

SPEC = """
model = "toy"
duration_s = 0.3
dt_ms = 1.0
n_units = 3
members = 11
seed = 9
chunk_size = 4
[record]
variables = ["x"]
dt_ms = 10.0
[sampler]
method = "montecarlo"
[params."toy.k"]
dist = "uniform"
low = 1.0
high = 20.0
[params."toy.growth"]
dist = "choice"
values = [0.0, 2000.0]
weights = [2.0, 1.0]
[params."toy.mu"]
dist = "truncnormal"
mean = 1.0
std = 0.5
low = 0.2
high = 3.0
per = "unit"
[qoi]  # inline tables work as well as [qoi.<name>] sections
peak_x = { kind = "max", variable = "x" }
mean_x = { kind = "mean", variable = "x", per = "member", window_s = [0.1, 0.3] }
t_peak = { kind = "time_of_max", variable = "x" }
rise = { kind = "dilation_percent", variable = "x2", window_s = [0.2, 0.3], baseline_s = [0.05, 0.1] }
sd_x = { kind = "std", variable = "x" }
crossings = { kind = "event_rate", variable = "up" }
region = { kind = "change", variable = "x", per = "member", select = [2, 0], window_s = [0.2, 0.3], baseline_s = [0.05, 0.1] }
"""


@pytest.fixture
def toy(monkeypatch, tmp_path):
    install_toy(monkeypatch, tmp_path)
    (tmp_path / "spec.toml").write_text(SPEC)
    return tmp_path


def _run(toy, name, **kw):
    spec = load_spec(toy / "spec.toml", out=str(toy / f"{name}.zarr"), **kw)
    return spec, run_ensemble(spec, progress=False)


def test_layout_metadata_and_qois(toy):
    spec, summary = _run(toy, "a")
    ds = xr.open_zarr(spec.out)
    assert dict(ds.sizes) == {"member": 11, "unit": 3, "time": 30, "param": 2, "unit_param": 1}
    np.testing.assert_allclose(ds.time.values, np.arange(1, 31) * 0.01, rtol=1e-15)
    assert ds.x.dims == ("member", "unit", "time") and ds.peak_x.dims == ("member", "unit")
    assert ds.mean_x.dims == ("member",) and ds.sample.dims == ("member", "param")
    for v in list(ds.data_vars) + list(ds.coords):
        assert "units" in ds[v].attrs or v.endswith(("param", "param_units", "param_distribution")), v
    assert ds.t_peak.attrs["units"] == "s" and ds.rise.attrs["units"] == "%" and ds.crossings.attrs["units"] == "1/s"
    assert list(ds.param.values) == ["toy.k", "toy.growth"] and list(ds.param_units.values) == ["1/s", "1/(uM s)"]
    assert json.loads(str(ds.param_distribution.values[1])) == {"dist": "choice", "values": [0.0, 2000.0],
                                                               "weights": [2.0, 1.0], "per": "member"}
    assert ds.attrs["spec_hash"] == spec.hash() and ds.attrs["ngvu_torch_version"] == __version__
    assert ds.attrs["seed"] == 9 and json.loads(ds.attrs["spec"])["members"] == 11
    member, unit = sample(spec)
    np.testing.assert_array_equal(ds.sample.values, member)
    np.testing.assert_array_equal(ds.unit_sample.values, unit)

    # statuses: the large-growth members leave the range, the others run through; outputs of failed ones masked
    status = ds.status.values
    big = member[:, 1] > 0
    assert big.any() and (~big).any()
    assert (status[big] == 2).all() and (status[~big] == 0).all()
    assert summary.status_counts == {"ok": int((~big).sum()), "out_of_range": int(big.sum())}
    assert np.isnan(ds.x.values[big]).all() and np.isnan(ds.peak_x.values[big]).all()

    # QoIs against numpy reductions of the stored trajectories
    x, t = ds.x.values[~big], ds.time.values
    w = (t >= 0.1 - 1e-12) & (t <= 0.3 + 1e-12)
    np.testing.assert_allclose(ds.peak_x.values[~big], x.max(-1), rtol=0, atol=0)
    np.testing.assert_allclose(ds.mean_x.values[~big], x[..., w].mean(-1).mean(-1), rtol=1e-14)
    np.testing.assert_array_equal(ds.t_peak.values[~big], t[x.argmax(-1)])
    np.testing.assert_allclose(ds.sd_x.values[~big], x.std(-1), rtol=1e-12)
    x2 = x**2
    b, p = (t >= 0.05 - 1e-12) & (t <= 0.1 + 1e-12), (t >= 0.2 - 1e-12) & (t <= 0.3 + 1e-12)
    np.testing.assert_allclose(ds.rise.values[~big], 100 * (x2[..., p].max(-1) / x2[..., b].mean(-1) - 1), rtol=1e-10)
    region = x[:, [2, 0]]  # a region's response: the mean change over the selected units only
    np.testing.assert_allclose(ds.region.values[~big], (region[..., p].mean(-1) - region[..., b].mean(-1)).mean(-1),
                               rtol=1e-12)
    assert ds.region.dims == ("member",) and ds.region.attrs["units"] == "uM"
    assert json.loads(ds.region.attrs["qoi"])["select"] == [2, 0]
    # crossings of mu counted by the model every step: at least those visible on the record grid
    mu = ds.unit_sample.values[~big, :, 0]
    seen = ((x[..., :-1] < mu[..., None]) & (x[..., 1:] >= mu[..., None])).sum(-1)
    assert (ds.crossings.values[~big] * 0.3 >= seen - 1e-9).all()


def test_chunk_sizes_give_identical_stores_and_failures_stay_isolated(toy):
    """Chunk 1 runs every member alone; 7 and 64 put failing members in the same batch as others."""
    _run(toy, "c1", chunk_size=1)
    _run(toy, "c7", chunk_size=7)
    _run(toy, "c64", chunk_size=64)
    assert_stores_identical(toy / "c1.zarr", toy / "c7.zarr")
    assert_stores_identical(toy / "c1.zarr", toy / "c64.zarr")


def test_crash_mid_chunk_then_resume_equals_uninterrupted(toy, monkeypatch):
    spec, _ = _run(toy, "ref")
    out = str(toy / "crash.zarr")
    spec = load_spec(toy / "spec.toml", out=out)
    real = EnsembleStore.write_chunk

    def crash_in_second_chunk(self, index, sl, outputs, status):
        if index == 1:  # write half of the arrays, then die before the complete flag
            root = self._root()
            for name in list(outputs)[: len(outputs) // 2]:
                root[name][sl] = outputs[name]
            raise KeyboardInterrupt("killed")
        real(self, index, sl, outputs, status)

    monkeypatch.setattr(EnsembleStore, "write_chunk", crash_in_second_chunk)
    with pytest.raises(KeyboardInterrupt):
        run_ensemble(spec, progress=False)
    assert EnsembleStore(out).incomplete_chunks() == [1, 2]
    monkeypatch.setattr(EnsembleStore, "write_chunk", real)
    calls = []
    monkeypatch.setattr(runner, "run_chunk", lambda *a: calls.append(a[-1]) or real_run_chunk(*a))
    summary = run_ensemble(spec, progress=False)
    assert calls == [1, 2] and (summary.chunks_run, summary.chunks_skipped) == (2, 1)
    assert_stores_identical(toy / "ref.zarr", out)
    assert run_ensemble(spec, progress=False).chunks_run == 0  # complete: nothing recomputed
    zarr.open_group(out, mode="r+").attrs["ngvu_ensemble"] = "initializing"  # killed while creating
    assert run_ensemble(spec, progress=False).chunks_run == 3
    assert_stores_identical(toy / "ref.zarr", out)


real_run_chunk = runner.run_chunk


def test_store_of_other_spec_refused_unless_overwrite(toy, capsys, monkeypatch):
    spec, _ = _run(toy, "a")
    other = load_spec(toy / "spec.toml", out=spec.out, members=12)
    with pytest.raises(ConfigError, match="made by a different spec"):
        run_ensemble(other, progress=False)
    with pytest.raises(ConfigError, match="chunk_size = 4, not 3"):
        run_ensemble(load_spec(toy / "spec.toml", out=spec.out, chunk_size=3), progress=False)
    assert run_ensemble(other, overwrite=True, progress=False).members == 12
    (toy / "plain.zarr").mkdir()
    (toy / "plain.zarr" / "data.txt").write_text("not zarr")
    assert main(["ensemble", str(toy / "spec.toml"), "--out", str(toy / "plain.zarr"), "--no-progress"]) == 2
    assert "is not a store written by ngvu-torch" in capsys.readouterr().err
    assert main(["ensemble", str(toy / "spec.toml"), "--out", str(toy / "plain.zarr"), "--overwrite",
                 "--no-progress"]) == 2
    assert "it is never removed, not even with --overwrite" in capsys.readouterr().err
    assert (toy / "plain.zarr" / "data.txt").exists()
    # the model refuses the request in the first chunk (toy: record interval not a multiple of dt)
    bad = load_spec(toy / "spec.toml", out=str(toy / "refused.zarr"))
    monkeypatch.setattr(ToyModel, "run", lambda *a: (_ for _ in ()).throw(ConfigError("record-dt refused")))
    with pytest.raises(ConfigError, match="record-dt refused"):
        run_ensemble(bad, progress=False)
    assert not (toy / "refused.zarr").exists()


def test_summarize_cli_prints_statistics_and_plots(toy, capsys):
    spec, _ = _run(toy, "s")
    assert main(["summarize", spec.out, "--plot"]) == 0
    text = capsys.readouterr().out
    ds = xr.open_zarr(spec.out)
    ok = ds.status.values == 0
    line = next(ln for ln in text.splitlines() if ln.startswith("mean_x "))
    mean, std = (float(v) for v in line.split()[2:4])
    ref = ds.mean_x.values[ok]
    assert mean == pytest.approx(ref.mean(), rel=1e-4) and std == pytest.approx(ref.std(), rel=1e-4)
    assert "out_of_range" in text.splitlines()[0]
    for png in ("s.x.png", "s.qoi.png"):
        assert (toy / png).stat().st_size > 10_000
    assert main(["summarize", str(toy / "missing.zarr")]) == 2


SOBOL = """
model = "toy"
duration_s = 1.0
dt_ms = 10.0
n_units = 1
seed = 5
chunk_size = 100
[set]
"toy.sigma" = 0.0
[record]
variables = []
dt_ms = 10.0
[sampler]
method = "saltelli"
base_samples = 64
[params."toy.mu"]
dist = "uniform"
low = 1.0
high = 3.0
[params."toy.k"]
dist = "uniform"
low = 20.0
high = 40.0
[qoi.x_end]
kind = "final"
variable = "x"
per = "member"
"""


def test_saltelli_store_gives_sobol_indices(toy, capsys):
    """Deterministic toy: x(T) = mu (1 - (1 - k dt)^n) with (1 - k dt)^n < 1e-9, so x(T) ~ mu alone."""
    from ngvu_torch.uq.sensitivity import sobol_indices

    (toy / "sobol.toml").write_text(SOBOL)
    spec = load_spec(toy / "sobol.toml", out=str(toy / "sobol.zarr"))
    assert spec.members == 64 * (2 * 2 + 2)
    run_ensemble(spec, progress=False)
    ds = xr.open_zarr(spec.out)
    mu, k = ds.sample.values.T
    np.testing.assert_allclose(ds.x_end.values, mu * (1 - (1 - k * 0.01) ** 100), rtol=1e-12)  # row order kept
    s = sobol_indices(ds, "x_end")
    assert s["S1"][0] > 0.99 and s["ST"][0] > 0.99
    assert abs(s["S1"][1]) < 0.01 and s["ST"][1] < 1e-6 and s["S2"].shape == (2, 2)
    assert main(["summarize", spec.out]) == 0
    assert "Sobol' indices" in capsys.readouterr().out
    with pytest.raises(ConfigError, match="saltelli"):
        sobol_indices(xr.open_zarr(_run(toy, "mc")[0].out), "mean_x")
