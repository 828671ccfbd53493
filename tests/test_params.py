"""Parameter files: every packaged entry valid; bad files, units, names and ranges rejected clearly."""

import tomllib

import pytest
import torch

from ngvu_torch.cell.synapse import SUBMODELS
from ngvu_torch.errors import ConfigError
from ngvu_torch.params import load_params, parse_overrides
from ngvu_torch.params.loader import PACKAGE_DIR


def test_packaged_files_have_value_unit_range_source():
    for path in PACKAGE_DIR.iterdir():
        if not path.name.endswith(".toml"):
            continue
        doc = tomllib.loads(path.read_text())
        for key, entry in doc.items():
            if key == "meta":
                continue
            assert {"value", "unit", "range", "source"} <= entry.keys(), (path.name, key)
            lo, hi = entry["range"]
            assert lo <= entry["value"] <= hi, (path.name, key)


def test_presets_differ_where_documented():
    paper = load_params(SUBMODELS, "paper")
    seed = load_params(SUBMODELS, "seed")
    assert paper.value("astrocyte.n_beta") == 0.9 and seed.value("astrocyte.n_beta") == 0.3
    assert seed.value("release.a3_glu") == 85.0
    assert seed.origin["neuron.n_glu"] == "preset seed"


def test_overrides_from_python_and_cli_strings():
    ps = load_params(SUBMODELS, "paper", ["astrocyte.v_beta=0.3"])
    assert ps.value("astrocyte.v_beta") == 0.3
    assert load_params(SUBMODELS, "paper", {"astrocyte.v_beta": 0.25}).value("astrocyte.v_beta") == 0.25
    assert parse_overrides(["a.b=1e-3"]) == {"a.b": 1e-3}


@pytest.mark.parametrize("item, message", [
    ("astrocyte.v_betta=0.3", "unknown parameter 'astrocyte.v_betta'; did you mean astrocyte.v_beta"),
    ("astrocyte.v_beta=-1", "astrocyte.v_beta = -1.0 nM/ms is outside the allowed range [0, 100] nM/ms"),
    ("astrocyte.v_beta=abc", "value 'abc' is not a number"),
    ("v_beta=0.3", "expected SUBMODEL.NAME=VALUE"),
])
def test_bad_overrides(item, message):
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]")):
        load_params(SUBMODELS, "paper", [item])


def test_bad_user_file_names_file_field_value(tmp_path):
    f = tmp_path / "mine.toml"
    f.write_text('[astrocyte.v_beta]\nvalue = 0.3\nunit = "uM/s"\n')
    with pytest.raises(ConfigError, match=r"mine.toml: \[astrocyte.v_beta\] unit 'uM/s' is wrong; expected 'nM/ms'"):
        load_params(SUBMODELS, "paper", files=[f])
    f.write_text('[astrocyte.v_beta]\nvalue = 1e6\nunit = "nM/ms"\n')
    with pytest.raises(ConfigError, match=r"mine.toml: astrocyte.v_beta = 1000000.0 nM/ms is outside"):
        load_params(SUBMODELS, "paper", files=[f])
    f.write_text('[astrocyte.nope]\nvalue = 1\nunit = "1"\n')
    with pytest.raises(ConfigError, match="mine.toml: unknown parameter 'astrocyte.nope'"):
        load_params(SUBMODELS, "paper", files=[f])
    with pytest.raises(ConfigError, match="unknown preset 'nope'"):
        load_params(SUBMODELS, "nope")


def test_per_member_table_and_range_check():
    ps = load_params(SUBMODELS, "paper")
    names = ["astrocyte.v_beta", "neuron.g_na"]
    t = ps.table(names, 3, {"astrocyte.v_beta": [0.1, 0.2, 0.3]})
    assert t.shape == (2, 3) and torch.allclose(t[0], torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64))
    assert ps.table(names).shape == (2, 1)
    with pytest.raises(ConfigError, match="per-member astrocyte.v_beta = -1.0"):
        ps.table(names, 2, {"astrocyte.v_beta": [0.1, -1.0]})
