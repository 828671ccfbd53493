"""Ensemble store integrity (issue 16): per-chunk sha256, ``ngvu check``, resume of damaged chunks,
refusal of damaged stores by every reader, the writer lock, kill -9 and a dask worker killed mid-chunk.

Each fault ends in a store bitwise equal to an uninterrupted run, or in a refusal naming the problem.
"""

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import zarr

from ngvu_torch.cli import main
from ngvu_torch.ensemble.runner import run_ensemble
from ngvu_torch.ensemble.spec import load_spec
from ngvu_torch.ensemble.store import EnsembleStore, open_checked
from ngvu_torch.errors import ConfigError
from test_ensemble_store import SPEC
from test_ensemble_support import assert_stores_identical, install_toy

TESTS = Path(__file__).resolve().parent


@pytest.fixture
def toy(monkeypatch, tmp_path):
    install_toy(monkeypatch, tmp_path)
    (tmp_path / "spec.toml").write_text(SPEC)  # 11 members in chunks of 4: chunks 0, 1, 2
    spec = load_spec(tmp_path / "spec.toml", out=str(tmp_path / "ref.zarr"))
    run_ensemble(spec, progress=False)
    return tmp_path


def _copy(toy, name):
    import shutil

    shutil.copytree(toy / "ref.zarr", toy / name)
    return load_spec(toy / "spec.toml", out=str(toy / name))


def test_intact_store_checks_ok(toy, capsys):
    assert main(["check", str(toy / "ref.zarr")]) == 0
    assert "ok: 3 chunks, 11 members verified" in capsys.readouterr().out
    assert EnsembleStore(toy / "ref.zarr").verify().ok


@pytest.mark.parametrize("chunk_file, variable", [("x/c/1/0/0", "x"), ("status/c/1", "status"),
                                                  ("peak_x/c/1/0", "peak_x")])
def test_deleted_chunk_is_named_refused_by_readers_and_recomputed(toy, capsys, chunk_file, variable):
    spec = _copy(toy, "d.zarr")
    os.remove(toy / "d.zarr" / chunk_file)
    # ngvu check names chunk and variable; summarize refuses, --allow-incomplete lists members 4-7
    assert main(["check", spec.out]) == 2
    err = capsys.readouterr().err
    assert f"chunk 1: {variable} damaged" in err and err.count("\n") == 1
    assert main(["summarize", spec.out]) == 2
    assert f"chunk 1: {variable} damaged" in capsys.readouterr().err
    assert main(["summarize", spec.out, "--allow-incomplete"]) == 0
    out = capsys.readouterr().out
    assert "4 member(s) missing and left out" in out and "(ok " in out
    ds = open_checked(spec.out, allow_incomplete=True)
    assert ds.sizes["member"] == 7 and ds.attrs["ngvu_missing_members"] == [4, 5, 6, 7]
    with pytest.raises(ConfigError, match=f"missing members 4-7"):
        open_checked(spec.out)
    # resume recomputes exactly that chunk, bitwise as the uninterrupted run
    summary = run_ensemble(spec, progress=False)
    assert (summary.chunks_run, summary.repaired) == (1, {1: [variable]})
    assert f"recomputed damaged chunk 1 ({variable})" in summary.text()
    assert_stores_identical(toy / "ref.zarr", spec.out)
    assert EnsembleStore(spec.out).verify().ok


def test_altered_bytes_are_found(toy, capsys):
    spec = _copy(toy, "a.zarr")
    root = zarr.open_group(spec.out, mode="r+", use_consolidated=False)
    root["mean_x"][9] = 123.0  # a plausible value written behind the store's back
    assert main(["check", spec.out]) == 2
    assert "chunk 2: mean_x damaged" in capsys.readouterr().err
    run_ensemble(spec, progress=False)
    assert_stores_identical(toy / "ref.zarr", spec.out)


def test_deleted_metadata_is_refused_naming_the_variable(toy, capsys):
    spec = _copy(toy, "m.zarr")
    os.remove(toy / "m.zarr" / "x" / "zarr.json")
    assert main(["check", spec.out]) == 2
    assert "variable x: metadata (zarr.json) missing" in capsys.readouterr().err
    with pytest.raises(ConfigError, match=r"variable x: metadata .* rebuild the store with --overwrite"):
        run_ensemble(spec, progress=False)
    assert main(["summarize", spec.out]) == 2
    assert "variable x: metadata" in capsys.readouterr().err
    assert "x" not in open_checked(spec.out, allow_incomplete=True).data_vars
    run_ensemble(spec, overwrite=True, progress=False)
    assert_stores_identical(toy / "ref.zarr", spec.out)


def _script(tmp_path, body: str) -> list[str]:
    """A python command that installs the toy model (as ``install_toy`` does) and runs ``body``."""
    head = f"""
        import os, sys, signal, time
        sys.path.insert(0, {str(TESTS)!r})
        from ngvu_torch import models
        from ngvu_torch.params import loader
        from pathlib import Path
        loader.PACKAGE_DIR = Path({str(tmp_path / "params")!r})
        models._REGISTRY["toy"] = "test_ensemble_support:ToyModel"
        from ngvu_torch.ensemble.spec import load_spec
        from ngvu_torch.ensemble.store import EnsembleStore
        from ngvu_torch.ensemble.runner import run_ensemble
        spec = load_spec({str(tmp_path / "spec.toml")!r}, out={str(tmp_path / "k.zarr")!r})
    """
    return [sys.executable, "-c", textwrap.dedent(head) + textwrap.dedent(body)]


def test_kill_9_mid_chunk_then_resume_equals_uninterrupted(toy):
    """SIGKILL after chunk 1 wrote half of its arrays: resume recomputes chunks 1 and 2, bitwise."""
    kill = _script(toy, """
        real = EnsembleStore.write_chunk
        def die(self, index, sl, outputs, status):
            if index == 1:
                root = self._root()
                for name in list(outputs)[: len(outputs) // 2]:
                    root[name][sl] = outputs[name]
                os.kill(os.getpid(), signal.SIGKILL)
            real(self, index, sl, outputs, status)
        EnsembleStore.write_chunk = die
        run_ensemble(spec, progress=False)
    """)
    assert subprocess.run(kill, capture_output=True).returncode == -signal.SIGKILL
    spec = load_spec(toy / "spec.toml", out=str(toy / "k.zarr"))
    report = EnsembleStore(spec.out).verify()
    assert report.not_run == [1, 2] and not report.damaged  # the lock died with the process
    assert run_ensemble(spec, progress=False).chunks_run == 2
    assert_stores_identical(toy / "ref.zarr", spec.out)


def test_second_writer_is_refused_naming_the_pid(toy):
    hold = subprocess.Popen(_script(toy, """
        with EnsembleStore(spec.out).lock():
            print("locked", flush=True)
            time.sleep(60)
    """), stdout=subprocess.PIPE, text=True)
    try:
        assert hold.stdout.readline().strip() == "locked"
        spec = load_spec(toy / "spec.toml", out=str(toy / "k.zarr"))
        with pytest.raises(ConfigError, match=f"is being written by pid {hold.pid} on "):
            run_ensemble(spec, progress=False)
        assert not Path(spec.out).exists()  # refused before any work
    finally:
        hold.kill()
        hold.wait()
    run_ensemble(spec, progress=False)  # the lock of a killed process does not outlive it
    assert_stores_identical(toy / "ref.zarr", spec.out)


SLOW = SPEC.replace("duration_s = 0.3", "duration_s = 12.0").replace("members = 11", "members = 4") \
    .replace("chunk_size = 4", "chunk_size = 2")


def test_dask_worker_killed_mid_chunk_store_equals_uninterrupted(monkeypatch, tmp_path):
    """A LocalCluster worker process is SIGKILLed while it runs a chunk; the nanny restarts it, the
    scheduler reruns the chunk, and the store equals the single-process run bitwise."""
    distributed = pytest.importorskip("distributed")
    import logging
    import threading

    install_toy(monkeypatch, tmp_path)
    (tmp_path / "spec.toml").write_text(SLOW)
    ref = load_spec(tmp_path / "spec.toml", out=str(tmp_path / "ref.zarr"))
    run_ensemble(ref, progress=False)
    spec = load_spec(tmp_path / "spec.toml", out=str(tmp_path / "dask.zarr"))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")]))
    killed = []
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None,
                                  silence_logs=logging.CRITICAL) as cluster, distributed.Client(cluster) as client:

        def killer():
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and not any(client.processing().values()):
                time.sleep(0.05)
            time.sleep(0.5)  # inside the chunk's time loop
            pids = client.run(os.getpid)
            for pid in pids.values():
                os.kill(pid, signal.SIGKILL)
                killed.append(EnsembleStore(spec.out).incomplete_chunks())

        t = threading.Thread(target=killer)
        t.start()
        summary = run_ensemble(spec, progress=False, scheduler=cluster.scheduler_address)
        t.join()
    assert killed and killed[0]  # a chunk was running, not yet complete, when its worker died
    assert summary.chunks_run == 2
    assert_stores_identical(ref.out, spec.out)
    assert EnsembleStore(spec.out).verify().ok
