"""Ensemble spec validation: each kind of bad spec gives its own clear error, and nothing is written."""

from pathlib import Path

import pytest

from ngvu_torch.cli import main
from ngvu_torch.ensemble.spec import load_spec
from ngvu_torch.errors import ConfigError
from test_ensemble_support import install_toy

GOOD = """
model = "toy"
duration_s = 0.2
dt_ms = 1.0
n_units = 2
members = 8
seed = 3
chunk_size = 4
out = "{out}"
[record]
variables = ["x"]
dt_ms = 20.0
[sampler]
method = "lhs"
[params."toy.k"]
dist = "uniform"
low = 1.0
high = 5.0
[qoi.peak]
kind = "max"
variable = "x"
"""


@pytest.fixture
def toy(monkeypatch, tmp_path):
    install_toy(monkeypatch, tmp_path)
    return tmp_path


def _spec(tmp_path, text):
    p = tmp_path / "spec.toml"
    p.write_text(text.format(out=tmp_path / "o.zarr"))
    return p


def test_good_spec_resolves_defaults(toy):
    s = load_spec(_spec(toy, GOOD))
    assert (s.members, s.chunk_size, s.n_chunks, s.sampler) == (8, 4, 2, "lhs")
    assert s.resolved()["params"]["toy.k"] == {"dist": "uniform", "low": 1.0, "high": 5.0, "per": "member",
                                               "unit": "1/s"}
    assert s.resolved()["parameter_values"]["toy.mu"] == 1.0
    with_inputs = load_spec(_spec(toy, GOOD.replace("[sampler]", "[inputs]\nradius_um = 4.5\n[sampler]")))
    assert with_inputs.inputs == {"radius_um": (4.5, 4.5)} and with_inputs.hash() != s.hash()
    # layout does not enter the hash; science does
    assert load_spec(_spec(toy, GOOD), chunk_size=1).hash() == s.hash()
    assert load_spec(_spec(toy, GOOD), members=16).hash() != s.hash()


BAD = [
    # (replace this, by that, message fragments)
    ('seed = 3', 'seed = 3\nsede = 4', ["spec.toml", "unknown key 'sede'", "4"]),
    ('dt_ms = 20.0', 'dt_ms = 20.0\nevery = 2', ["[record]", "unknown key 'every'"]),
    ('dt_ms = 20.0', 'dt_ms = 2.5', ["[record] dt_ms = 2.5", "multiple of the step 1 ms"]),
    ('model = "toy"', 'model = "nope"', ["model", "unknown model 'nope'", "toy"]),
    ('[params."toy.k"]', '[params."toy.kx"]', ["[params.'toy.kx']", "unknown parameter 'toy.kx'", "toy.k"]),
    ('low = 1.0', 'low = 6.0', ["[params.'toy.k']", "low = 6.0", "below high = 5.0"]),
    ('high = 5.0', 'high = 500.0', ["[params.'toy.k']", "[1, 500]", "allowed range of toy.k: [0, 100]"]),
    ('dist = "uniform"\nlow = 1.0\nhigh = 5.0', 'dist = "normal"\nmean = 2.0\nstd = 0.5',
     ["normal(mean=2.0, std=0.5)", "[-inf, inf]", "[0, 100]", "truncnormal"]),
    ('dist = "uniform"\nlow = 1.0\nhigh = 5.0', 'dist = "normal"\nmean = 2.0\nstd = -1.0', ["std = -1.0", "> 0"]),
    ('dist = "uniform"', 'dist = "gamma"', ["dist = 'gamma'", "uniform, normal, lognormal, truncnormal, choice"]),
    ('dist = "uniform"\nlow = 1.0\nhigh = 5.0', 'dist = "choice"\nvalues = [1.0, 2.0]\nweights = [1.0, -1.0]',
     ["weights = [1.0, -1.0]", ">= 0"]),
    ('dist = "uniform"\nlow = 1.0\nhigh = 5.0', 'dist = "uniform"\nlow = 1.0\nhigh = 5.0\nper = "vessel"',
     ["per = 'vessel'", "member, unit"]),
    ('variables = ["x"]', 'variables = ["y"]', ["[record]", "unknown variable 'y'", "x, x2"]),
    ('kind = "max"', 'kind = "median"', ["[qoi.peak]", "kind = 'median'", "time_of_max"]),
    ('variable = "x"', 'variable = "x"\nwindow_s = [0.1, 9.0]', ["[qoi.peak]", "window_s = [0.1, 9.0]", "0.2"]),
    ('kind = "max"', 'kind = "dilation_percent"', ["[qoi.peak]", "need baseline_s"]),
    ('variable = "x"', 'variable = "x"\nper = "member"\nselect = [0, 2]', ["[qoi.peak]", "select = [0, 2]",
                                                                       "0 .. 1 (n_units = 2)"]),
    ('variable = "x"', 'variable = "x"\nselect = [1]', ["[qoi.peak]", "select = [1] needs per = 'member'"]),
    ('[qoi.peak]', '[qoi.x]', ["[qoi.x]", "already used"]),
    ('method = "lhs"', 'method = "halton"', ["[sampler]", "method = 'halton'", "saltelli"]),
    ('seed = 3', 'seed = 3\ndtype = "float16"', ["dtype = 'float16'", "float64, float32"]),
    ('seed = 3', 'seed = 3\ndevice = "tpu"', ["device = 'tpu'"]),
    ('duration_s = 0.2', 'duration_s = -1.0', ["duration_s = -1.0", "positive"]),
    ('duration_s = 0.2', 'duration_s = "long"', ["duration_s = 'long'", "must be int or float"]),
    ('[sampler]', '[set]\n"toy.mu" = 99.0\n[sampler]', ["[set]", "toy.mu = 99.0", "[-10, 10]"]),
    ('out = "{out}"', 'out = "{out}.d"', ["must be a directory ending in .zarr"]),
    ('[sampler]', '[inputs]\nradius_um = [1.0, 2.0, 3.0]\n[sampler]', ["[inputs]", "radius_um = [1.0, 2.0, 3.0]",
                                                                      "n_units = 2"]),
]
SALTELLI = GOOD.replace('method = "lhs"', 'method = "saltelli"')
BAD_SALTELLI = [
    ("members = 8\n", "members = 10\n", ["members = 10", "not a multiple of 2D + 2 = 4 (D = 1)"]),
    ("members = 8\n", "members = 12\n", ["N = 3", "power of two"]),
    ("members = 8\n", "", ["needs members or sampler.base_samples"]),
    ('method = "saltelli"', 'method = "saltelli"\nbase_samples = 4', ["members = 8", "base_samples x 4 = 16"]),
]
BAD = [b for b in BAD if b[2]] + [(o, n, f, SALTELLI) for o, n, f in BAD_SALTELLI]


@pytest.mark.parametrize("case", BAD, ids=lambda c: c[1].splitlines()[-1] if c[1] else "removed")
def test_bad_spec_names_file_key_and_value(toy, case):
    old, new, fragments, base = (*case, GOOD)[:4]
    assert old in base
    with pytest.raises(ConfigError) as e:
        load_spec(_spec(toy, base.replace(old, new, 1)))
    for f in fragments:
        assert f in str(e.value), (f, str(e.value))


def test_sobol_needs_power_of_two_and_saltelli_per_unit_refused(toy):
    text = GOOD.replace('method = "lhs"', 'method = "sobol"').replace("members = 8", "members = 12")
    with pytest.raises(ConfigError, match=r"members = 12 must be a power of two for method = 'sobol'"):
        load_spec(_spec(toy, text))
    text = GOOD.replace('method = "lhs"', 'method = "saltelli"').replace("members = 8", "members = 16")
    text = text.replace('high = 5.0', 'high = 5.0\nper = "unit"')
    with pytest.raises(ConfigError, match="per-member parameters only"):
        load_spec(_spec(toy, text))


def test_cli_bad_spec_exits_2_one_line_nothing_written(toy, capsys):
    spec = _spec(toy, GOOD.replace('high = 5.0', 'high = 500.0'))
    assert main(["ensemble", str(spec), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "toy.k" in err[0] and "500" in err[0]
    assert not (toy / "o.zarr").exists()
    assert main(["ensemble", str(_spec(toy, GOOD)), "--workers", "0"]) == 2
    assert not (toy / "o.zarr").exists()


SHIPPED = sorted((Path(__file__).resolve().parents[1] / "ensembles").glob("*.toml"))


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_shipped_specs_validate(path, tmp_path):
    if 'model = "unit"' in path.read_text():
        pytest.importorskip("ngvu_torch.cell.unit", reason="the unit model has not landed")
    s = load_spec(path, out=str(tmp_path / "o.zarr"))
    assert s.members >= 8 and s.qois
    if path.name == "sobol_unit.toml":
        assert (s.sampler, len(s.params), s.members) == ("saltelli", 6, 64 * (2 * 6 + 2))
        assert load_spec(path, out=str(tmp_path / "o.zarr"), members=128 * 14).members == 1792
    if path.name == "paper_noise.toml":
        assert (s.params, s.preset, s.duration_s) == ((), "paper", 60.0)
