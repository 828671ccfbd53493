"""Outputs, statuses and messages of the single-run commands (issue 16).

An existing output is refused unless ``--overwrite``, and even then only a store written by
ngvu-torch is removed; writing goes to a temporary sibling renamed on success; an unwritable
``--out`` and out-of-range values are refused in one line (exit 2) before any work.
"""

import os

import pytest
import xarray as xr

from ngvu_torch import simulation
from ngvu_torch.cli import build_parser, main
from ngvu_torch.integrate import status as st
from ngvu_torch.outputs import MARKER, is_own_store

FAST = {  # the cheapest run of each command
    "synapse": ["--duration", "0.002", "--no-progress"],
    "cell": ["--duration", "0.05", "--no-progress"],
    "micro": ["--synthetic", "1", "--grid", "4"],
    "arterial": ["--beats", "2", "--tol", "1e-2", "--samples", "10", "--set", "arterial.period=0.3",
                 "--no-progress"],
}


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


@pytest.mark.parametrize("command", list(FAST))
def test_existing_directory_is_never_deleted(tmp_path, capsys, command):
    out = tmp_path / "X.zarr"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    assert main([command, "--out", str(out), *FAST[command]]) == 2
    assert "exists; use --overwrite" in _one_error_line(capsys)
    assert main([command, "--out", str(out), "--overwrite", *FAST[command]]) == 2
    assert "is not a store written by ngvu-torch" in _one_error_line(capsys)
    assert (out / "notes.txt").read_text() == "mine"


def test_overwrite_replaces_only_an_own_store_via_a_temporary_sibling(tmp_path, capsys, monkeypatch):
    out = tmp_path / "s.zarr"
    assert main(["synapse", "--out", str(out), *FAST["synapse"]]) == 0
    assert is_own_store(out) and xr.open_zarr(out).attrs[MARKER] == "run"
    assert main(["synapse", "--out", str(out), *FAST["synapse"]]) == 2  # no --overwrite
    assert "exists; use --overwrite" in _one_error_line(capsys)
    seen = []
    real = xr.Dataset.to_zarr
    monkeypatch.setattr(xr.Dataset, "to_zarr",
                        lambda self, path, **kw: seen.append(str(path)) or real(self, path, **kw))
    assert main(["synapse", "--out", str(out), "--overwrite", "--seed", "3", *FAST["synapse"]]) == 0
    assert seen == [f"{out}.tmp-{os.getpid()}"]
    assert '"seed": 3' in xr.open_zarr(out).attrs["config"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.zarr"]


def test_a_run_killed_while_writing_leaves_no_store(tmp_path, monkeypatch):
    out = tmp_path / "k.zarr"

    def killed(self, path, **kw):
        os.makedirs(path)
        (path / "zarr.json").write_text("{}")  # half written
        raise KeyboardInterrupt

    monkeypatch.setattr(xr.Dataset, "to_zarr", killed)
    with pytest.raises(KeyboardInterrupt):
        main(["synapse", "--out", str(out), *FAST["synapse"]])
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("command", list(FAST))
def test_unwritable_out_is_refused_before_any_work(tmp_path, capsys, monkeypatch, command):
    monkeypatch.setattr(simulation, "run", lambda *a: pytest.fail("work started"))
    (tmp_path / "file").write_text("")
    assert main([command, "--out", str(tmp_path / "file" / "o.zarr"), *FAST[command]]) == 2
    assert "is not an existing directory" in _one_error_line(capsys)
    if os.geteuid() != 0:  # root writes anywhere
        ro = tmp_path / "ro"
        ro.mkdir(mode=0o500)
        assert main([command, "--out", str(ro / "o.zarr"), *FAST[command]]) == 2
        assert "cannot write in" in _one_error_line(capsys)


@pytest.mark.parametrize("argv, message", [
    (["micro", "--synthetic", "-1"], "--synthetic -1: the seed must be an integer >= 0"),
    (["micro", "--gamma", "4"], "--gamma: micro.gamma = 4.0"),
    (["micro", "--grid", "100000"], "--grid 100000: allowed 2 ... 256"),
    (["cell", "--radius-um", "1000"], "--radius-um 1000.0: must be > 0 um and <= 50 um"),
    (["cell", "--radius-um", "nan"], "--radius-um nan: must be > 0 um"),
    (["synapse", "--set", "astrocyte.v_beta=0.3", "--set", "astrocyte.v_beta=0.4"],
     "astrocyte.v_beta is already set (to 0.3)"),
])
def test_bad_values_give_one_line_naming_the_option(tmp_path, capsys, argv, message):
    out = tmp_path / "o.zarr"
    assert main([*argv, "--out", str(out), "--no-progress"] if argv[0] != "micro"
                else [*argv, "--out", str(out)]) == 2
    line = _one_error_line(capsys)
    assert message in line and "np.float64" not in line
    assert not out.exists()


def test_cell_help_gives_the_real_record_default(capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args(["cell", "--help"])
    assert "record interval in ms (default 50)" in " ".join(capsys.readouterr().out.split())


def test_non_periodic_arterial_run_gets_its_status(tmp_path, capsys, monkeypatch):
    """A beat loop that ends unconverged (here: stopped before any beat, cheap) gets NOT_PERIODIC,
    stored by ``ngvu arterial`` and named in its closing line."""
    from ngvu_torch.arterial import solver
    from ngvu_torch.arterial.network import load_network
    from ngvu_torch.commands import arterial as command
    from ngvu_torch.params import load_params

    model = solver.ArterialModel(load_network(), load_params(["arterial"]).values("arterial"), 2, cells_per_cm=1.0)
    r = solver.result(model, solver.start(model, "rest", samples_per_beat=10))
    assert r.status.tolist() == [st.NOT_PERIODIC] * 2 and not r.converged.any()
    monkeypatch.setattr(command, "simulate", lambda *a, **kw: r)
    out = tmp_path / "a.zarr"
    assert main(["arterial", "--beats", "2", "--samples", "10", "--out", str(out), "--no-progress"]) == 0
    ds = xr.open_zarr(out)
    assert ds.status.values.tolist() == [st.NOT_PERIODIC] * 2
    assert "not_periodic" in ds.status.attrs["flag_meanings"].split()
    assert "2 member(s) not_periodic (beat not periodic to the tolerance" in capsys.readouterr().out


def test_closing_lines_name_every_non_zero_status():
    line = st.summary([0, 4, 4, 1, -1])
    assert line == (", 1 member(s) not_run (not run), 1 member(s) nonfinite (a state became NaN or Inf), "
                    "2 member(s) no_pole (neuronal Ca reached the nNOS pole; Ca_n and nNOS held, outputs kept)")
    assert st.summary([0, 0]) == ""
    assert not bool(st.fatal(st.torch.tensor([st.NOT_PERIODIC])).any())
