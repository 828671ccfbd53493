"""Property-based CLI test (issue 16): random values for every option of every command.

Each example takes a cheap valid command line and replaces one or two options by random values,
mostly invalid or edge ones (negative, zero, huge, nan, inf, words). It must either pass every check
or exit 2 with exactly one stderr line and nothing written. To keep a valid draw cheap, the work
itself is cut off where it would begin (the time loop, the flow assembly, the arterial model, the
ensemble store, the dask cluster): reaching that point counts as success.
"""

import itertools

import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as hs

from ngvu_torch import simulation, workers
from ngvu_torch.arterial import solver
from ngvu_torch.cli import main
from ngvu_torch.commands import micro
from ngvu_torch.ensemble import distributed
from ngvu_torch.ensemble.store import EnsembleStore

SPEC = """
model = "synapse"
duration_s = 0.002
n_units = 1
members = 2
[record]
variables = ["v_pre_glu"]
dt_ms = 1.0
[params."neuron.g_na"]
dist = "uniform"
low = 100.0
high = 130.0
"""


class WorkStarted(Exception):
    """Raised where a command's work would begin: every check has passed."""


def _work(*args, **kwargs):
    raise WorkStarted


NUMBERS = ["-1", "0", "-0", "1", "2", "3", "0.5", "1e-9", "1e9", "1e308", "-1e308", "nan", "inf", "-inf",
           "2.5e-3", "1000", "-4.5e-06", "999999999999"]
WORDS = ["", "abc", "x=1", "1,2", "cuda:7", "tpu", "float16", "paper", "seed", "auto", "yes", "/no/such/file",
         "micro.gamma=9", "astrocyte.v_beta=0.3", "arterial.period=nan", "neuron.g_na", "--"]
VALUES = hs.sampled_from(NUMBERS + WORDS) | hs.floats(allow_nan=True, allow_infinity=True).map(repr) \
    | hs.integers(-10**6, 10**6).map(str) | hs.text(max_size=6)

COMMANDS = {  # base command line, options with a value, flags
    "synapse": (["--duration", "0.002", "--no-progress"],
                ["--units", "--duration", "--preset", "--seed", "--dt", "--record-dt", "--device", "--dtype",
                 "--set", "--compile"], ["--overwrite"]),
    "cell": (["--duration", "0.05", "--no-progress"],
             ["--units", "--duration", "--preset", "--seed", "--dt", "--record-dt", "--device", "--dtype", "--set",
              "--compile", "--radius-um", "--network"], ["--overwrite", "--plot"]),
    "micro": (["--synthetic", "1", "--grid", "4"],
              ["--network", "--synthetic", "--q0", "--gamma", "--mean-pressure-mmhg", "--grid", "--oxygen",
               "--duration", "--dt", "--record-dt", "--radii-scale", "--members", "--set", "--device"],
              ["--hill", "--overwrite", "--plot"]),
    "arterial": (["--beats", "2", "--samples", "10", "--no-progress"],
                 ["--beats", "--tol", "--cells-per-cm", "--set", "--members", "--network", "--windkessel",
                  "--inflow", "--init", "--samples", "--dtype"], ["--compile", "--plot", "--overwrite"]),
    "ensemble": (["--no-progress"], ["--members", "--chunk-size", "--workers", "--scheduler", "--device", "--dtype",
                                     "--compile"], ["--overwrite"]),
    "summarize": ([], [], ["--plot", "--allow-incomplete"]),
    "check": ([], [], ["--allow-incomplete"]),
}


@pytest.fixture(scope="module")
def cut_off_work():
    mp = pytest.MonkeyPatch()
    mp.setattr(simulation, "single_thread", _work)  # synapse, cell: entered after init, before the loop
    mp.setattr(workers, "run_split", _work)  # a run split over worker processes (their work is not patched)
    mp.setattr(micro, "CoupledFlow", _work)
    mp.setattr(solver, "ArterialModel", _work)
    mp.setattr(EnsembleStore, "prepare", _work)
    mp.setattr(distributed, "dask_client", _work)
    yield
    mp.undo()


_counter = itertools.count()


@settings(max_examples=350, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                  HealthCheck.too_slow])
@given(data=hs.data())
def test_random_values_succeed_or_give_one_line_and_write_nothing(tmp_path, capsys, cut_off_work, data):
    command = data.draw(hs.sampled_from(sorted(COMMANDS)), label="command")
    base, options, flags = COMMANDS[command]
    d = tmp_path / f"ex{next(_counter)}"
    d.mkdir()
    argv = [command, *base]
    if command == "ensemble":
        (d / "spec.toml").write_text(SPEC)
        argv[1:1] = [str(d / "spec.toml")]
    if command in ("summarize", "check"):
        argv.append(data.draw(hs.sampled_from([str(d / "none.zarr"), str(d), "", "x.zarr"]) | hs.text(max_size=5),
                              label="store"))
    else:
        argv += ["--out", str(d / "o.zarr")]
    for opt in data.draw(hs.lists(hs.sampled_from(options), max_size=2, unique=True) if options else hs.just([]),
                         label="options"):
        argv += [opt, data.draw(VALUES, label=opt)]
    argv += data.draw(hs.lists(hs.sampled_from(flags), max_size=1), label="flags")
    capsys.readouterr()
    try:
        rc = main(argv)
    except WorkStarted:
        event(f"{command}: checks passed")
        return
    except SystemExit as e:  # argparse: a value of the wrong type
        rc = e.code
    err = capsys.readouterr().err
    event(f"{command}: exit {rc}")
    if rc == 0:
        return
    assert rc == 2, (argv, err)
    lines = err.strip("\n").split("\n")
    assert len(lines) == 1 and "error:" in lines[0] and "Traceback" not in err, (argv, err)
    assert not (d / "o.zarr").exists() and sorted(p.name for p in d.iterdir()) in ([], ["spec.toml"]), argv
    assert "np.float64" not in err
