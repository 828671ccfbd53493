"""Issue 15, every core: a run split across worker processes (by member or by unit) gives the one-process result
bitwise."""

import os
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
import torch
import xarray as xr

from ngvu_torch import workers
from ngvu_torch.cli import main
from ngvu_torch.errors import ConfigError
from ngvu_torch.models import RunRequest


def test_ngvu_cell_two_members_on_two_workers_equals_one_worker_bitwise(tmp_path):
    base = ["cell", "--members", "2", "--duration", "0.05", "--dt", "0.05", "--compile", "no", "--no-progress"]
    assert main([*base, "--workers", "1", "--out", str(tmp_path / "one.zarr")]) == 0
    assert main([*base, "--workers", "2", "--out", str(tmp_path / "two.zarr")]) == 0
    one, two = xr.open_zarr(tmp_path / "one.zarr"), xr.open_zarr(tmp_path / "two.zarr")
    assert list(two.member.values) == [0, 1] and one.sizes == two.sizes
    for name in one.data_vars:
        assert np.array_equal(one[name].values, two[name].values, equal_nan=True), name
    assert not np.array_equal(one.h_astro.values[0], one.h_astro.values[1])  # two members, two noise paths


def test_split_and_part_requests_keep_each_members_rows():
    assert workers.split(5, 2) == [slice(0, 3), slice(3, 5)] and workers.split(1, 4) == [slice(0, 1)]
    req = RunRequest(member_ids=torch.tensor([7, 3, 9]), n_units=2, duration_s=0.05, record=(), record_dt_ms=50.0,
                     per_member={"astrocyte.v_beta": torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64)},
                     per_unit={"astrocyte.v_delta": torch.arange(6.0).reshape(3, 2)},
                     inputs={"radius_um": torch.full((3, 2), 4.5)}, progress=True)
    a, b = (workers.part_request(req, sl, i == 0) for i, sl in enumerate(workers.split(3, 2)))
    assert a.member_ids.tolist() == [7, 3] and b.member_ids.tolist() == [9]
    assert b.per_member["astrocyte.v_beta"].tolist() == [0.3] and b.per_unit["astrocyte.v_delta"].tolist() == [[4, 5]]
    assert a.progress and not b.progress and tuple(b.inputs["radius_um"].shape) == (1, 2)


def test_workers_start_with_the_wider_malloc_cache_and_the_users_tunables_kept(monkeypatch):
    """Spawned workers see ``GLIBC_TUNABLES`` with the tcache count (a spawned process prints it), a user's other
    tunables are kept, a user's own tcache count wins, and this process's environment is restored."""
    probe = [sys.executable, "-c", "import os; print(os.environ['GLIBC_TUNABLES'])"]
    monkeypatch.delenv("GLIBC_TUNABLES", raising=False)
    with workers.worker_environment():
        assert subprocess.run(probe, capture_output=True, text=True, check=True).stdout.strip() == \
            "glibc.malloc.tcache_count=1000"
    assert "GLIBC_TUNABLES" not in os.environ
    for user, seen in (("glibc.malloc.mxfast=0", "glibc.malloc.mxfast=0:glibc.malloc.tcache_count=1000"),
                       ("glibc.malloc.tcache_count=50", "glibc.malloc.tcache_count=50")):
        monkeypatch.setenv("GLIBC_TUNABLES", user)
        with workers.worker_environment():
            assert subprocess.run(probe, capture_output=True, text=True, check=True).stdout.strip() == seen
        assert os.environ["GLIBC_TUNABLES"] == user


def test_default_workers_use_every_core_only_where_it_pays(monkeypatch):
    monkeypatch.setattr(workers, "available_cores", lambda: 2)
    assert workers.default_workers(50, 600.0) == 2  # a long run: every core
    assert workers.default_workers(1, 600.0) == 1  # one member: one process
    assert workers.default_workers(50, 3.0) == 1  # shorter than starting a worker
    assert workers.default_workers(50, None) == 1  # a model without measured costs
    with pytest.raises(ConfigError, match=r"--workers 3: allowed an integer from 1 to 2"):
        workers.check_workers(3)
    assert main(["cell", "--workers", "0", "--out", "x.zarr"]) == 2


def test_one_member_split_by_unit_equals_one_process_bitwise():
    """One member of 40 units on two workers: two parts of 20 units (32 columns each, the whole run 64), each with its
    global units' random streams; with the paired control (a case dim before the unit axis) and its response."""
    from ngvu_torch.models import get_model
    from ngvu_torch.simulation import simulate

    req = RunRequest(member_ids=torch.tensor([3]), n_units=40, duration_s=0.05, record=(), record_dt_ms=50.0)
    assert workers.unit_parts(get_model("unit"), req, 2) == 2
    assert workers.unit_parts(get_model("coupled"), req, 2) == 1  # coupled units: one process
    assert workers.unit_parts(get_model("unit"), replace(req, n_units=10), 2) == 1  # 32 columns either way
    assert workers.unit_parts(get_model("unit"), replace(req, member_ids=torch.tensor([3, 4])), 2) == 1  # by member
    kw = dict(members=[3], n_units=40, duration_s=0.1, compile=False, options={"control": True},
              overrides={"stimulus.glu_period": 25.0}, inputs={"radius_um": torch.linspace(3.0, 6.0, 40)})
    record = ["radius", "ca_astro", "h_astro", "release_events_glu", "dilation_vs_control"]
    one, two = (simulate("unit", record=record, workers=w, **kw) for w in (1, 2))
    assert one.sizes == two.sizes and one.radius.dims == ("member", "case", "unit", "time")
    for name in [*record, "status"]:
        assert np.array_equal(one[name].values, two[name].values, equal_nan=True), name
    assert not np.array_equal(one.h_astro.values[0, 0, 0], one.h_astro.values[0, 0, 20])  # units' own streams
