"""Surrogates on ensemble stores: the dataset against xarray, the split, a known noisy function, the
Ishigami function's Sobol' indices, checkpoints in a fresh process, and bad input.

The stores are written through the real ensemble path (spec, sampler, runner, store) by a tiny
registered model ``fn`` whose output is a known function of its parameters plus Gaussian noise of
known standard deviation, keyed by (seed, member id) like the real models."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest
import torch
import xarray as xr

from ngvu_torch import models
from ngvu_torch.cli import main
from ngvu_torch.ensemble.runner import run_ensemble
from ngvu_torch.ensemble.spec import load_spec
from ngvu_torch.errors import ConfigError
from ngvu_torch.integrate import status as st
from ngvu_torch.models import RunResult
from ngvu_torch.params import loader
from ngvu_torch.uq.dataset import EnsembleDataset, split_of
from ngvu_torch.uq.evaluation import evaluate
from ngvu_torch.uq.sensitivity import surrogate_sobol
from ngvu_torch.uq.surrogate import Surrogate, TrainConfig, _least_squares

PARAMS = [("x1", 0.0, [-4.0, 4.0]), ("x2", 0.0, [-4.0, 4.0]), ("x3", 0.0, [-4.0, 4.0]), ("kind", 0.0, [0.0, 1.0])]
FN_TOML = '[meta]\nsubmodel = "fn"\nunits = "1"\ndescription = "test functions"\n' + "".join(
    f'[{n}]\nvalue = {v}\nunit = "1"\nrange = {r}\nsource = "test"\n' for n, v, r in PARAMS)


def smooth(x1, x2):
    """Mean and noise sd of the smooth test function (kind 0)."""
    return np.sin(math.pi * x1 / 2) + 0.5 * x2**2, 0.05 + 0.05 * (1 + x2)


def ishigami(x1, x2, x3, a=7.0, b=0.1):
    return np.sin(x1) + a * np.sin(x2) ** 2 + b * x3**4 * np.sin(x1)


class FnModel(models.DriverBase):
    name = "fn"
    axis = "unit"
    submodels = ("fn",)
    presets = ("paper",)
    variables = {"y": ("1", "test output"), "y_true": ("1", "noise-free test output")}

    def run(self, params, request):
        m = request.members
        col = lambda n: request.per_member.get(f"fn.{n}", torch.full((m,), params.value(f"fn.{n}"))).double()  # noqa
        x1, x2, x3 = col("x1").numpy(), col("x2").numpy(), col("x3").numpy()
        if params.value("fn.kind") == 0:
            mean, sd = smooth(x1, x2)
        else:
            mean, sd = ishigami(x1, x2, x3), 0.0 * x1
        eps = np.array([torch.randn(1, generator=torch.Generator().manual_seed(request.seed * 100_003 + int(i)),
                                    dtype=torch.float64).item() for i in request.member_ids])
        n_t = int(request.duration_s / (request.record_dt_ms * 1e-3) + 1e-9)
        t = torch.arange(1, n_t + 1, dtype=torch.float64) * request.record_dt_ms * 1e-3
        out = {"y": torch.as_tensor(mean + sd * eps), "y_true": torch.as_tensor(mean)}
        out = {k: v[:, None, None].expand(m, 1, n_t).to(request.dtype) for k, v in out.items()}
        return RunResult(t, {k: out[k] for k in request.record}, torch.zeros(m, dtype=torch.int8))


@pytest.fixture
def fn(monkeypatch, tmp_path):
    pdir = tmp_path / "params"
    (pdir / "presets").mkdir(parents=True)
    (pdir / "fn.toml").write_text(FN_TOML)
    monkeypatch.setattr(loader, "PACKAGE_DIR", pdir)
    monkeypatch.setitem(models._REGISTRY, "fn", f"{__name__}:FnModel")
    return tmp_path


def make_store(tmp, name, *, members, seed=1, kind=0, replicates=1, chunk_size=64, sampler="lhs", extra=""):
    lo, hi = (-1.0, 1.0) if kind == 0 else (-math.pi, math.pi)
    names = ("x1", "x2") if kind == 0 else ("x1", "x2", "x3")
    text = (f'model = "fn"\nduration_s = 1.0\nmembers = {members}\nseed = {seed}\nchunk_size = {chunk_size}\n'
            f'[set]\n"fn.kind" = {float(kind)}\n[record]\nvariables = ["y"]\ndt_ms = 500.0\n'
            f'[sampler]\nmethod = "{sampler}"\nreplicates = {replicates}\n'
            + "".join(f'[params."fn.{n}"]\ndist = "uniform"\nlow = {lo}\nhigh = {hi}\n' for n in names)
            + '[qoi.y_final]\nkind = "final"\nvariable = "y"\nper = "member"\n'
            '[qoi.y_mean]\nkind = "mean"\nvariable = "y"\nper = "member"\n' + extra)
    (tmp / f"{name}.toml").write_text(text)
    spec = load_spec(tmp / f"{name}.toml", out=str(tmp / f"{name}.zarr"))
    run_ensemble(spec, progress=False)
    return spec.out


def test_dataset_equals_the_store_and_the_split_is_stable(fn):
    a = make_store(fn, "a", members=200, replicates=2, chunk_size=40)
    b = make_store(fn, "b", members=200, replicates=2, chunk_size=25)  # same spec, other chunking
    ds = xr.open_zarr(a)
    d = EnsembleDataset(a, ["y_final", "y"], "train")
    x, y, ids = d.arrays()
    assert np.array_equal(ids, ds.member.values[d.index])
    assert np.array_equal(y[:, 0], ds.y_final.values[d.index]) and np.array_equal(y[:, 1:], ds.y.values[d.index, 0])
    theta = ds.sample.values[d.index]
    assert np.allclose(x, 2 * (theta + 1) / 2 - 1, atol=1e-12)  # uniform(-1, 1): 2 F - 1 is the identity
    xi, yi = d[3]
    assert torch.allclose(xi, torch.as_tensor(x[3], dtype=torch.float32))
    parts = {s: set(EnsembleDataset(a, ["y_final"], s, normalisation=d.normalisation).member_ids) for s in
             ("train", "val", "test")}
    assert not (parts["train"] & parts["val"] or parts["train"] & parts["test"] or parts["val"] & parts["test"])
    assert sum(map(len, parts.values())) == 200
    for s in ("train", "val", "test"):  # replicates of one point share their split
        assert all(m ^ 1 in parts[s] for m in parts[s])
    db = EnsembleDataset(b, ["y_final"], "test", normalisation=d.normalisation)
    assert set(db.member_ids) == parts["test"]
    assert np.allclose(d.normalisation["mean"], [np.mean(y[:, 0]), *np.mean(y[:, 1:], axis=0)])
    assert list(split_of(np.arange(6), 2)) == list(split_of(np.arange(6), 2))


def test_least_squares_baseline_recovers_a_plane_in_any_batching():
    """The baseline's normal equations, accumulated over batches, give the plane's coefficients (two outputs,
    one of them rank-deficient in x3 = x1), the same for one batch or five."""
    rng = np.random.default_rng(0)
    x = torch.as_tensor(rng.uniform(-1, 1, (500, 3)))
    x[:, 2] = x[:, 0]
    y = torch.stack([1.0 + 2.0 * x[:, 0] - 3.0 * x[:, 1], -0.5 + 0.25 * x[:, 1]], dim=1)
    one = _least_squares([(x, y)])
    five = _least_squares(zip(x.split(100), y.split(100)))
    torch.testing.assert_close(one, five, rtol=0, atol=1e-12)
    a = torch.cat([torch.ones(500, 1, dtype=torch.float64), x], dim=1)
    torch.testing.assert_close(a @ one, y, rtol=0, atol=1e-12)
    assert float(one[1, 0]) == pytest.approx(float(one[3, 0]), abs=1e-12)  # minimum norm: x1 and x3 share 2.0


def test_surrogate_recovers_a_known_mean_and_noise(fn):
    train = make_store(fn, "train", members=3000, seed=11)
    sur, report = Surrogate.train(train, ["y_final"], config=TrainConfig(hidden=(64, 64), max_epochs=400,
                                                                          patience=60, batch_size=128))
    assert report["members"]["train"] > 1900 and report["excluded"]["train"] == {"failed": 0, "nonfinite": 0}
    g = np.linspace(-0.95, 0.95, 25)
    x1, x2 = (a.ravel() for a in np.meshgrid(g, g))
    mean, sd = sur.predict({"fn.x1": x1, "fn.x2": x2})
    true_mean, true_sd = smooth(x1, x2)
    span = true_mean.max() - true_mean.min()
    assert np.abs(mean[:, 0] - true_mean).max() < 0.02 * span * 2.5 and np.abs(mean[:, 0] - true_mean).mean() < 0.02 * span
    assert np.abs(sd[:, 0] / true_sd - 1).mean() < 0.2
    fresh = make_store(fn, "fresh", members=1000, seed=12, sampler="montecarlo")  # held out: another seed, sampler
    results, _ = evaluate(sur, fresh)
    # the least-squares plane cannot follow the curvature of sin(pi x1 / 2) + x2^2 / 2: the network leaves less
    # than half of its unexplained variance (measured 0.021 against 0.075; the noise alone leaves about 0.02)
    r = results["y_final"]
    assert 1.0 - r["r2"] < 0.5 * (1.0 - r["linear_r2"]) and r["linear_r2"] > 0.5, r
    assert 0.85 <= results["y_final"]["coverage90"] <= 0.95 and 0.4 <= results["y_final"]["coverage50"] <= 0.6


def test_surrogate_sobol_of_ishigami_matches_the_analytic_indices(fn):
    store = make_store(fn, "ish", members=2048, kind=1, seed=3, chunk_size=512)
    sur, _ = Surrogate.train(store, ["y_final"], config=TrainConfig(hidden=(64, 64), max_epochs=300, patience=40,
                                                                     batch_size=128))
    r = surrogate_sobol(sur, 4096, num_resamples=50)["y_final"]
    a, b = 7.0, 0.1  # Ishigami & Homma 1990; Sobol' & Levitan 1999
    v = a**2 / 8 + b * math.pi**4 / 5 + b**2 * math.pi**8 / 18 + 0.5
    v1, v2, v13 = 0.5 * (1 + b * math.pi**4 / 5) ** 2, a**2 / 8, b**2 * math.pi**8 * (1 / 18 - 1 / 50)
    s1, st = np.array([v1, v2, 0.0]) / v, np.array([v1 + v13, v2, v13]) / v
    assert np.abs(r["S1"] - s1).max() < 0.03 and np.abs(r["ST"] - st).max() < 0.03, (r["S1"], r["ST"])


def test_checkpoint_loads_in_a_fresh_process_with_bitwise_predictions_and_cli(fn, capsys):
    store = make_store(fn, "c", members=300, seed=5, replicates=3)
    out = fn / "m.pt"
    assert main(["surrogate", "train", store, "--targets", "y_final,y_mean", "--out", str(out), "--epochs", "60",
                 "--patience", "20", "--fractions", "0.6,0.2,0.2", "--no-progress"]) == 0
    sur = Surrogate.load(out)
    assert list(sur.meta["fractions"]) == [0.6, 0.2, 0.2]
    theta = np.array([[0.1, -0.3], [0.7, 0.2]])
    mean, sd = sur.predict(theta)
    code = (f"import numpy as np; from ngvu_torch.uq.surrogate import Surrogate; "
            f"m, s = Surrogate.load({str(out)!r}).predict(np.array({theta.tolist()!r})); "
            f"print(m.tobytes().hex(), s.tobytes().hex())")
    hexes = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert hexes == [mean.tobytes().hex(), sd.tobytes().hex()]
    assert main(["surrogate", "eval", str(out), store, "--json", str(fn / "m.json"), "--plots", str(fn / "m")]) == 0
    res = json.loads((fn / "m.json").read_text())
    assert set(res["y_final"]) >= {"r2", "nrmse", "achievable_r2", "coverage50", "coverage90", "linear_r2"}
    assert res["y_final"]["achievable_r2"] > 0.8  # the noise floor from the 3 replicates per point
    assert (fn / "m.parity.png").stat().st_size > 10_000 and (fn / "m.coverage.png").stat().st_size > 10_000
    assert main(["surrogate", "predict", str(out), "--set", "fn.x1=0.1", "--set", "fn.x2=-0.3"]) == 0
    line = next(ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("y_final: "))
    assert float(line.split()[1]) == pytest.approx(mean[0, 0], rel=1e-5)  # one row, not two: float32 round-off
    assert main(["sobol", str(out), "--samples", "256", "--plot", str(fn / "s.png")]) == 0
    assert (fn / "s.png").stat().st_size > 10_000


def test_bad_input_fails_before_work(fn, capsys):
    store = make_store(fn, "d", members=100, seed=2)
    nosample = fn / "nosample.toml"
    nosample.write_text('model = "fn"\nduration_s = 1.0\nmembers = 4\n[record]\nvariables = ["y"]\ndt_ms = 500.0\n')
    bare = load_spec(nosample, out=str(fn / "bare.zarr"))
    run_ensemble(bare, progress=False)
    with pytest.raises(ConfigError, match="no sampled parameters|sampled no parameters"):
        Surrogate.train(bare.out, ["y"])
    with pytest.raises(ConfigError, match="'nope' is not a per-member variable"):
        Surrogate.train(store, ["nope"])
    sur, _ = Surrogate.train(store, ["y_final"], config=TrainConfig(max_epochs=40, patience=10, warmup=5))
    with pytest.raises(ConfigError, match=r"fn.x1 = 2 1 is outside the trained range \[-1, 1\]"):
        sur.predict({"fn.x1": [2.0], "fn.x2": [0.0]})
    wide = make_store(fn, "wide", members=50, seed=3, extra="")
    other = make_store(fn, "other", members=50, seed=3, kind=1)
    assert evaluate(sur, wide)[0]["y_final"]["n"] == 50  # same inputs, other seed: fine
    with pytest.raises(ConfigError, match="another spec"):
        evaluate(sur, other)
    assert main(["surrogate", "train", store, "--targets", "y_final", "--out", str(fn / "x.pt"), "--hidden", "a"]) == 2
    assert "--hidden 'a'" in capsys.readouterr().err
    for bad, msg in (("a,b,c", "--fractions 'a,b,c'"), ("0.5,0.5", "fractions = [0.5, 0.5]")):
        assert main(["surrogate", "train", store, "--targets", "y_final", "--out", str(fn / "x.pt"),
                     "--fractions", bad]) == 2
        assert msg in capsys.readouterr().err
    assert not (fn / "x.pt").exists()
    (fn / "notes.pt").write_text("not a checkpoint")  # --overwrite never replaces what ngvu-torch did not write
    assert main(["surrogate", "train", store, "--targets", "y_final", "--out", str(fn / "notes.pt"), "--overwrite"]) == 2
    assert "not a surrogate checkpoint written by ngvu-torch" in capsys.readouterr().err
    assert (fn / "notes.pt").read_text() == "not a checkpoint"


@pytest.mark.skipif(not __import__("os").environ.get("NGVU_LONG"), reason="the unit design, 256 members x 8 s of 4 "
                    "units with their paired control (about 5 min on 2 cores, compiled); run with NGVU_LONG=1 "
                    "(benchmarks/surrogate_throughput.py prints the same table)")
def test_unit_surrogate_reaches_the_achievable_r2(tmp_path):
    """ensembles/surrogate_unit.toml as shipped (128 points x 2 replicates), split 0.5 / 0.15 / 0.35 for a test split
    of about 100 members: held-out R2 of the mean radius and of the dilation against the paired control >= 90 % of
    the R2 achievable given the replicate noise floor, within twice the standard error of that estimate; both
    achievable R2 must themselves be substantial (> 0.6). Measured 2026-12-24: 0.880 of 0.938 and 0.737 of 0.841.
    Half the design is too few points for the dilation's steep rise with the train's rate (64 points: 0.53 of
    0.80)."""
    _shipped_design_is_learnt(tmp_path, "surrogate_unit.toml", ["mean_radius", "dilation"])


def _shipped_design_is_learnt(tmp_path, name: str, targets: list[str]) -> None:
    """Run ``ensembles/<name>`` as shipped (2 workers), train the default surrogate on the split 0.5 / 0.15 / 0.35 and
    check each target on the test split: achievable R2 > 0.6, and :func:`_reaches_achievable`."""
    from pathlib import Path

    spec = load_spec(Path(__file__).resolve().parents[1] / "ensembles" / name, out=str(tmp_path / "s.zarr"))
    run_ensemble(spec, progress=False, workers=2)
    sur, _ = Surrogate.train(spec.out, targets, fractions=(0.5, 0.15, 0.35))
    res, _ = evaluate(sur, spec.out, "test")
    for q in targets:
        assert res[q]["achievable_r2"] > 0.6, res[q]
        _reaches_achievable(res, q)


def _reaches_achievable(res: dict, q: str) -> None:
    """Held-out R2 >= 90 % of the achievable R2 within twice the standard error of that estimate: it comes from
    the n/2 replicate pairs of the split, so its standard error is about (1 - achievable) sqrt(2 / (n/2))."""
    ach, n = res[q]["achievable_r2"], res[q]["n"]
    se = (1.0 - ach) * math.sqrt(2.0 / (n / 2))
    print(q, res[q], "SE of the achievable R2", se)
    assert res[q]["r2"] >= 0.9 * ach - 2.0 * se, res[q]


@pytest.mark.skipif(not __import__("os").environ.get("NGVU_LONG"), reason="the coupled hyperemia design, 64 members "
                    "x 8 s of 50 units with their paired control (about 17 min on 2 cores); run with NGVU_LONG=1")
def test_coupled_surrogate_learns_the_hyperemic_response(tmp_path):
    """ensembles/surrogate_coupled.toml as shipped: the region's peak and mean dilation against the paired control
    carry a learnable signal (achievable R2 > 0.6 on the test split) and the surrogate reaches 90 % of it
    (measured 2026-12-24: 0.909 of 0.947 and 0.879 of 0.891; the bounds 0.81 and 0.71)."""
    _shipped_design_is_learnt(tmp_path, "surrogate_coupled.toml", ["peak_dilation", "mean_dilation"])
