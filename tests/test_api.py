"""The root Python API: the README example exactly as printed, simulate() through every cell model,
and bad input through this layer (shape, record name, option value) failing before any work."""

import re
from pathlib import Path

import numpy as np
import pytest
import torch

import ngvu_torch as ngvu
from ngvu_torch.errors import ConfigError

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_example_runs_as_printed(tmp_path, monkeypatch):
    import matplotlib

    matplotlib.use("Agg")
    code = re.search(r"## Python\n\n```python\n(.*?)```", README.read_text(), re.S).group(1)
    monkeypatch.chdir(tmp_path)
    scope: dict = {}
    exec(compile(code, "README.md", "exec"), scope)
    ds = scope["ds"]
    assert ds.radius.dims == ("member", "unit", "time") and ds.sizes == {"member": 4, "unit": 1, "time": 10}
    assert ds.radius.attrs["units"] == "um" and ds.time.attrs["units"] == "s"
    assert list(ds.status.attrs["flag_values"]) == [0, 1, 2, 3, 4, 5] and (ds.status.values == 0).all()
    assert (ds.member.values == np.arange(4)).all()
    r = ds.radius.values
    assert np.isfinite(r).all() and (abs(r / 4.5 - 1) < 0.1).all()
    assert (tmp_path / "radius.png").stat().st_size > 10_000


def test_simulate_equals_the_driver_run_and_keeps_global_member_ids():
    kw = dict(duration_s=0.004, record=["v_pre_glu", "release_events_glu"], record_dt_ms=1.0, compile=False)
    ds = ngvu.simulate("synapse", members=[7, 3], n_units=2, **kw)
    alone = ngvu.simulate("synapse", members=[3], n_units=2, **kw)
    assert list(ds.member.values) == [7, 3] and ds.v_pre_glu.dims == ("member", "unit", "time")
    assert np.array_equal(ds.v_pre_glu.sel(member=3).values, alone.v_pre_glu.sel(member=3).values)
    assert ds.release_events_glu.attrs["units"] == "1"
    assert '"model": "synapse"' in ds.attrs["config"] and "astrocyte.v_beta" in ds.attrs["parameters"]


def test_vascular_model_runs_the_dormanns_protocol():
    ds = ngvu.simulate("vascular", preset="dormanns2015", n_units=2, duration_s=1.0, record_dt_ms=500.0,
                       inputs={"radius_um": [20.0, 20.0]})
    assert ds.radius.dims == ("member", "unit", "time") and ds.sizes["time"] == 2
    assert np.isfinite(ds.radius.values).all() and int(ds.status.values[0]) == 0


def test_driver_protocol_by_hand_with_changing_inputs():
    """init / advance with new network inputs / observe / status: a higher transmural pressure
    distends the wall (the vascular block alone, so the test is deterministic)."""
    m = ngvu.get_model("vascular")
    ps = ngvu.load_params(m.submodels, "dormanns2015")
    req = m.request(ps, member_ids=torch.arange(2), n_units=1, duration_s=2.0, record=("radius",),
                    inputs={"radius_um": 20.0})
    state = m.init(ps, req)
    state = m.advance(state, 0.5)
    r0 = m.observe(state, ["radius"])["radius"].clone()
    p = torch.tensor([[4000.0], [8000.0]])
    state = m.advance(state, 1.0, {"p_transmural": p})
    r1 = m.observe(state, ["radius"])["radius"]
    assert r1.shape == (2, 1) and float(r1[1, 0]) > float(r1[0, 0]) and torch.isfinite(r0).all()
    assert m.status(state).tolist() == [0, 0]


@pytest.mark.parametrize("kw, message", [
    (dict(inputs={"radius_um": [4.5, 4.5, 4.5]}), "inputs['radius_um']: shape (3,)"),
    (dict(inputs={"radius": 4.5}), "unknown input 'radius'"),
    (dict(record=["radius", "radios"]), "unknown variable(s) ['radios']"),
    (dict(options={"release_law": "sedd"}), "sedd"),
    (dict(options={"noize": False}), "noize"),
    (dict(per_member={"astrocyte.v_beta": [0.5]}), "per_member['astrocyte.v_beta']: shape (1,)"),
    (dict(per_member={"astrocyte.v_beta": [0.5, 1e9]}), "outside the allowed range"),
    (dict(compile="sometimes"), "compile = 'sometimes'"),
    (dict(dtype="float16"), "dtype = 'float16'"),
    (dict(record_dt_ms=70.0), "multiple of the vascular exchange step 50 ms"),
    (dict(members=0), "members = 0"),
])
def test_bad_input_fails_before_any_work(kw, message, monkeypatch):
    from ngvu_torch.cell import vascular

    def no_work(*a, **k):
        raise AssertionError("work started")

    monkeypatch.setattr(vascular.Vascular, "init_state", no_work)
    args = dict(members=2, n_units=2, duration_s=0.1) | kw
    with pytest.raises(ConfigError) as e:
        ngvu.simulate("unit", **args)
    assert message in str(e.value)


def test_load_spec_takes_a_dict(tmp_path):
    spec = ngvu.load_spec({"model": "synapse", "duration_s": 0.002, "members": 2, "out": str(tmp_path / "d.zarr"),
                           "record": {"variables": ["v_pre_glu"], "dt_ms": 1.0}, "options": {"noise": False}})
    assert spec.members == 2 and spec.options == {"noise": False} and spec.compile is False
    summary = ngvu.run_ensemble(spec, progress=False)
    assert summary.status_counts == {"ok": 2}
    with pytest.raises(ConfigError, match=r"spec: \[options\]"):
        ngvu.load_spec({"model": "synapse", "duration_s": 0.002, "members": 2, "out": str(tmp_path / "e.zarr"),
                        "options": {"release_law": "sedd"}})
