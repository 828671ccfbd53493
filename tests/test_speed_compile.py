"""Issue 15, compile when it pays: the auto rule, the persistent cache, the progress note, the eager fallback,
and the benchmarks' clock (all eager and short: no test here compiles)."""

import importlib.util
import math
import os
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

import ngvu_torch as ngvu
from ngvu_torch import compile_cache
from ngvu_torch.cell import synapse as syn_mod
from ngvu_torch.cell import vascular as vas_mod
from ngvu_torch.cell.unit import UnitModel
from ngvu_torch.integrate.splitting import PAD
from ngvu_torch.models import RunRequest
from ngvu_torch.params import load_params

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


FIXED = {"stepping": "fixed"}


def _request(members: int, duration_s: float, dt_ms=None, options=None) -> RunRequest:
    return RunRequest(member_ids=torch.arange(members), n_units=1, duration_s=duration_s, record=(),
                      record_dt_ms=50.0, dt_ms=dt_ms, options=dict(FIXED if options is None else options))


@pytest.mark.parametrize("duration_s, members, compiles", [
    (0.05, 1, False),  # one window: ~24 s eager against ~130 s of cold compile
    (0.3, 1, True),  # 1.5e4 fixed steps: ~140 s eager against ~130 s (since the scalar C++ of stop 27)
    (1.0, 1, True),  # `ngvu cell --stepping fixed`: ~480 s eager, ~135 s compiled with its compile
    (0.5, 1024, True),
    (3.0, 50, True),
])
def test_auto_compiles_the_unit_when_the_eager_time_exceeds_the_compile_time(duration_s, members, compiles):
    m = UnitModel()
    ps = load_params(m.submodels, "paper")
    eager, compiled, compile_s = m.run_costs(ps, _request(members, duration_s))
    assert m.auto_compile(ps, _request(members, duration_s)) is compiles
    assert (eager > compile_s + compiled) is compiles
    # the 1-s fixed-step run: 5e4 eager steps of 9.4 ms (benchmarks/compile_cost.py, idle, stop 24), cold compiles
    # of 71 s (synapse loop, scalar C++) and 57 s (vascular rhs)
    if (duration_s, members) == (1.0, 1):
        assert 400 < eager < 550 and 110 < compile_s < 150 and compiled < 20


@pytest.mark.parametrize("duration_s, members, compiles", [
    (1.0, 1, False),  # the default `ngvu cell`, paced: ~32 s eager against a 3-min cold compile
    (3.0, 1, False),
    (2.0, 50, False),  # ~90 s eager for the synapse (stop 25); the costs before expected 333 s and compiled
    (60.0, 50, True),  # the paper case of issue 15
    (0.5, 1024, False),  # ~5400 eager batch steps of ~20 ms (~2 min with the vascular windows) against ~3 min
    (5.0, 1024, True),
])
def test_auto_rule_of_the_paced_step(duration_s, members, compiles):
    m = UnitModel()
    ps = load_params(m.submodels, "paper")
    req = _request(members, duration_s, options={})  # paper's default: paced
    eager, compiled, compile_s = m.run_costs(ps, req)
    assert m.auto_compile(ps, req) is compiles
    if (duration_s, members) == (1.0, 1):  # cost model: 24.3 s eager for the synapse (27-28 s measured at stop
        assert 20 < eager < 45 and compile_s > 150  # 25), 0.1 s vascular (4.4 s before spine Ca was exact)
    fixed_eager, fixed_compiled, _ = m.run_costs(ps, _request(members, duration_s))
    assert compiled < fixed_compiled / (3 if members <= 64 else 1)  # measured: x4.9 at 50 units
    if members == 1:
        assert eager < fixed_eager / 5  # one column: ~1.6 steps per ms against 50


def test_auto_rule_follows_the_step_count_and_the_batch():
    m = syn_mod.SynapseModel()
    ps = load_params(m.submodels, "paper")
    # break-even of the synapse at small batches: COMPILE_S / (eager - compiled) per step, ~7.6e3 steps
    per_step = syn_mod.EAGER_STEP(1) - syn_mod.COMPILED_STEP(1)
    n_even = syn_mod.COMPILE_S / per_step
    assert 5e3 < n_even < 2e4
    dt = 0.02
    assert not m.auto_compile(ps, _request(1, round(0.9 * n_even) * dt * 1e-3))
    assert m.auto_compile(ps, _request(1, round(1.1 * n_even) * dt * 1e-3))
    # the seed step (0.01 ms) takes twice the steps for the same duration
    d = round(0.7 * n_even) * dt * 1e-3
    assert not m.auto_compile(ps, _request(1, d)) and m.auto_compile(ps, _request(1, d, dt_ms=0.01))
    # the costs count padded columns: 1 and PAD (32) members cost the same, 33 more
    assert syn_mod.EAGER_STEP(1) == syn_mod.EAGER_STEP(PAD) < syn_mod.EAGER_STEP(PAD + 1)
    assert compile_cache.pays(10.0, 1.0, 8.0) and not compile_cache.pays(10.0, 3.0, 8.0)


def test_cache_goes_to_the_user_cache_unless_the_user_set_it(tmp_path, monkeypatch):
    import torch._inductor.config as inductor_config
    from torch._higher_order_ops.while_loop import while_loop_op

    monkeypatch.delenv(compile_cache.ENV, raising=False)
    monkeypatch.setenv("NGVU_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delitem(inductor_config.unsafe_marked_cacheable_functions, "torch.ops.higher_order.while_loop",
                        raising=False)
    assert not while_loop_op.cacheable()
    assert compile_cache.enable() == tmp_path / "cache" / "inductor"
    assert os.environ[compile_cache.ENV] == str(tmp_path / "cache" / "inductor")
    assert (tmp_path / "cache" / "inductor").is_dir()
    assert while_loop_op.cacheable()  # the stepper's while_loop graphs go into the FX graph cache
    monkeypatch.setenv(compile_cache.ENV, str(tmp_path / "mine"))
    assert compile_cache.enable() == tmp_path / "mine" and os.environ[compile_cache.ENV] == str(tmp_path / "mine")
    # torch's own /tmp default, written into the environment by an inductor cache lookup before enable(): ours wins
    from torch._inductor.runtime.cache_dir_utils import cache_dir, default_cache_dir

    monkeypatch.delenv(compile_cache.ENV)
    assert cache_dir() == os.path.abspath(default_cache_dir()) == os.environ[compile_cache.ENV]
    assert compile_cache.enable() == tmp_path / "cache" / "inductor"
    assert os.environ[compile_cache.ENV] == str(tmp_path / "cache" / "inductor")


def test_enable_keeps_a_graph_per_gathered_width(tmp_path, monkeypatch):
    """A batch of 16384 steps its moving columns 8192, 2048, 512, 128 and 32 wide as well, each width a graph of its own
    (two state ranks for the vascular rhs): enable() raises dynamo's limit of graphs per function (default 8),
    beyond which dynamo would silently run the function eagerly; it never lowers a larger limit."""
    import torch._dynamo.config as dynamo_config

    monkeypatch.setenv(compile_cache.ENV, str(tmp_path))  # enable() keeps the user's cache directory
    # dynamo's own patch: monkeypatch's undo deletes a dynamo config entry (its delattr hides the name)
    with dynamo_config.patch(recompile_limit=8):
        compile_cache.enable()
        assert dynamo_config.recompile_limit == compile_cache.RECOMPILE_LIMIT >= 2 * 6
    with dynamo_config.patch(recompile_limit=500):
        compile_cache.enable()
        assert dynamo_config.recompile_limit == 500


def _no_compiler(fn, **options):
    def fail(*args):
        raise RuntimeError("InvalidCxxCompiler: No working C++ compiler found in torch._inductor.config.cpp.cxx")
    return fail


def test_a_failing_compile_runs_eagerly_with_one_warning_and_the_eager_results(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv(compile_cache.ENV, raising=False)
    monkeypatch.setenv("NGVU_CACHE_DIR", str(tmp_path))  # enable() sets the cache dir: not the user's
    monkeypatch.setattr(torch, "compile", _no_compiler)
    monkeypatch.setattr(compile_cache, "_failed", None)
    monkeypatch.setattr(syn_mod, "_STEPPERS", {})
    monkeypatch.setattr(vas_mod, "_COMPILED_RHS", {})
    kw = dict(members=2, duration_s=0.05, dt_ms=0.05, record=["radius", "ca_astro", "release_events_glu"])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ds = ngvu.simulate("unit", compile=True, progress=True, **kw)
    fallbacks = [w for w in caught if issubclass(w.category, compile_cache.CompileFallbackWarning)]
    # one warning for the synapse loop and the vascular right-hand side together, naming the reason
    assert len(fallbacks) == 1 and "No working C++ compiler" in str(fallbacks[0].message)
    assert compile_cache.failed().startswith("RuntimeError: InvalidCxxCompiler")
    assert "compiling" in capsys.readouterr().err  # the progress bar said so during the first interval
    eager = ngvu.simulate("unit", compile=False, **kw)
    for name in kw["record"]:
        assert np.array_equal(ds[name].values, eager[name].values), name
    assert (ds.status.values == 0).all()


def test_the_collector_is_paused_while_a_compiled_run_traces_its_first_interval(tmp_path, monkeypatch):
    """The garbage collector is off through init and the first interval of a compiled run (dynamo's tracing: ~1 s
    of full collections per process otherwise) and on again from the second interval; a collector the caller had
    turned off stays off. The compile fails here (no C++ compiler), so the run is eager and short."""
    import gc

    monkeypatch.delenv(compile_cache.ENV, raising=False)
    monkeypatch.setenv("NGVU_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(torch, "compile", _no_compiler)
    monkeypatch.setattr(compile_cache, "_failed", None)
    monkeypatch.setattr(syn_mod, "_STEPPERS", {})
    monkeypatch.setattr(vas_mod, "_COMPILED_RHS", {})
    seen = []
    for name in ("init", "advance"):
        real = getattr(UnitModel, name)
        monkeypatch.setattr(UnitModel, name, lambda self, *a, _real=real, _name=name: seen.append(
            (_name, gc.isenabled())) or _real(self, *a))
    kw = dict(members=1, duration_s=0.15, dt_ms=0.05, record=["radius"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", compile_cache.CompileFallbackWarning)
        ngvu.simulate("unit", compile=True, **kw)
        assert seen == [("init", False), ("advance", False), ("advance", True), ("advance", True)] and gc.isenabled()
        seen.clear()
        ngvu.simulate("unit", compile=False, **kw)
        assert all(on for _, on in seen)
        gc.disable()
        try:
            ngvu.simulate("unit", compile=True, **kw)
            assert not gc.isenabled()
        finally:
            gc.enable()


def _timing():
    spec = importlib.util.spec_from_file_location("_timing", BENCHMARKS / "_timing.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("bad", [0.0, -38.08, math.nan, math.inf, -math.inf])
def test_benchmarks_refuse_a_time_that_is_not_finite_and_positive(bad):
    timing = _timing()
    with pytest.raises(timing.TimingError, match="must be finite and > 0"):
        timing.checked(bad, "engine compiled at batch 50")
    assert timing.checked(0.25) == 0.25


def test_every_benchmark_times_through_the_shared_clock():
    for path in sorted(BENCHMARKS.glob("*.py")):
        if path.name == "_timing.py":
            continue
        text = path.read_text()
        assert "perf_counter() -" not in text, path.name  # raw differences print unchecked times
        if "perf_counter" in text:
            assert "from _timing import" in text, path.name


def test_auto_compiles_the_readme_main_job():
    """`ngvu run` on its default scenario (50 units of the shipped network, 4 s and a 4-s calibration, paced, the
    synapse stepped once, a 1-s trace): ~340 s expected eager against ~3 min of cold compiles. Measured cold
    (stop 26): eager 360 s (units, trace and calibration 291 s), compiled 279 s; stop 27, with the scalar C++ of
    the synapse and the arterial beat on the second core, compiled 140 s (another, faster CPU: 262 s before)."""
    from ngvu_torch.coupled import CoupledModel

    m = CoupledModel()
    ps = load_params(m.submodels, "paper")
    req = m.request(ps, member_ids=torch.arange(1), duration_s=4.0, record=["radius"])
    eager, compiled, compile_s = m.run_costs(ps, req)
    assert m.auto_compile(ps, req) and 300 < eager < 450 and compile_s + compiled < eager
