"""brain99 fetch (ngvu_torch.data) against a local http.server, network specs and ``ngvu data``."""

import functools
import hashlib
import http.server
import socket
import threading
from contextlib import contextmanager

import numpy as np
import pooch
import pytest

from ngvu_torch import data
from ngvu_torch.cli import main
from ngvu_torch.errors import ConfigError
from ngvu_torch.micro.synthetic import synthetic_network

SHA = "648b8f4a77c239b17b9abfa41f4c45c8b1ba83062144c1b5c736006c89b7ea65"
NAME = "secomb_GreensV4_Brain_network.dat"


@pytest.fixture
def brain99_dir(shared_dir):
    d = shared_dir / "data" / "brain99"
    if not (d / NAME).is_file():
        pytest.skip(f"{d / NAME} not found (CI provides ../shared/data/brain99 beside the checkout)")
    return d


class _Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args):
        pass


@contextmanager
def serve(directory):
    """``directory`` over HTTP on 127.0.0.1 (a free port) from a thread; yields the base URL."""
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(_Quiet, directory=str(directory)))
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{httpd.server_address[1]}/"
    finally:
        httpd.shutdown()
        httpd.server_close()
        thread.join()


def closed_port_url() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    return f"http://127.0.0.1:{port}/"  # nothing listens there any more


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """An empty (not yet existing) cache directory selected through NGVU_DATA_DIR."""
    d = tmp_path / "cache" / "ngvu"
    monkeypatch.setenv("NGVU_DATA_DIR", str(d))
    monkeypatch.delenv("NGVU_DATA_URL", raising=False)
    return d


def test_shared_file_has_the_pinned_sha256(brain99_dir):
    assert data.BRAIN99.sha256 == SHA
    assert hashlib.sha256((brain99_dir / NAME).read_bytes()).hexdigest() == SHA
    assert data.BRAIN99.url == ("https://raw.githubusercontent.com/secomb/GreensV4/"
                                "c5177527e5b3a5762cb9a3bb3afcf70a7a8d7a02/Brain/network.dat")


def test_defaults_and_overrides(monkeypatch, tmp_path):
    monkeypatch.delenv("NGVU_DATA_DIR", raising=False)
    monkeypatch.delenv("NGVU_DATA_URL", raising=False)
    assert data.data_dir() == pooch.os_cache("ngvu-torch")
    assert data.source_url("brain99") == data.BRAIN99.url
    monkeypatch.setenv("NGVU_DATA_URL", "http://mirror.example/ngvu/")
    assert data.source_url("brain99") == "http://mirror.example/ngvu/" + NAME
    monkeypatch.setenv("NGVU_DATA_URL", "ftp://x/")
    with pytest.raises(ConfigError, match="NGVU_DATA_URL='ftp://x/': allowed: an http"):
        data.source_url("brain99")
    (tmp_path / "file").write_text("")
    monkeypatch.setenv("NGVU_DATA_DIR", str(tmp_path / "file"))
    with pytest.raises(ConfigError, match="NGVU_DATA_DIR=.*is not a directory"):
        data.data_dir()


def test_fetch_from_a_local_server_then_resolve(brain99_dir, cache, monkeypatch, capsys):
    with pytest.raises(ConfigError, match="not fetched yet.*run `ngvu data fetch brain99`"):
        data.resolve_network("brain99")  # never a download as a side effect
    assert not cache.exists()
    with serve(brain99_dir) as url:
        monkeypatch.setenv("NGVU_DATA_URL", url)
        assert main(["data", "fetch", "brain99"]) == 0
    out = capsys.readouterr().out
    path = cache / NAME
    assert f"brain99: {path}" in out and "3d-network-data-brain-1999" in out and "Microcirculation 7:237-247" in out
    assert path.read_bytes() == (brain99_dir / NAME).read_bytes()
    assert sorted(p.name for p in cache.iterdir()) == [NAME]  # no temporary file left
    net = data.resolve_network("brain99")
    assert (net.n_segments, net.n_nodes) == (50, 49)
    assert np.allclose(net.box_hi * 1e6, [150.0, 160.0, 140.0])
    # once cached, fetch needs no server
    monkeypatch.setenv("NGVU_DATA_URL", closed_port_url())
    assert data.fetch("brain99") == path
    assert main(["data", "list"]) == 0 and main(["data"]) == 0
    out = capsys.readouterr().out
    assert out.count(f"brain99: cached ({path})") == 2


def test_wrong_checksum_keeps_nothing(tmp_path, cache, monkeypatch):
    served = tmp_path / "served"
    served.mkdir()
    body = b"not the brain99 network\n"
    (served / NAME).write_bytes(body)
    with serve(served) as url:
        monkeypatch.setenv("NGVU_DATA_URL", url)
        with pytest.raises(ConfigError) as e:
            data.fetch("brain99")
    msg = str(e.value)
    assert f"SHA-256 {hashlib.sha256(body).hexdigest()}, expected {SHA}" in msg and "was not kept" in msg
    assert not cache.exists() and not cache.parent.exists()  # the directories it created are gone again
    # into an existing cache directory with a file of the user's: that file stays, nothing is added
    cache.mkdir(parents=True)
    (cache / "user.txt").write_text("mine")
    with serve(served) as url:
        monkeypatch.setenv("NGVU_DATA_URL", url)
        with pytest.raises(ConfigError, match="was not kept"):
            data.fetch("brain99")
    assert sorted(p.name for p in cache.iterdir()) == ["user.txt"]


def test_a_different_file_at_the_cache_path_is_never_replaced(cache, monkeypatch):
    cache.mkdir(parents=True)
    (cache / NAME).write_text("edited by hand\n")
    monkeypatch.setenv("NGVU_DATA_URL", closed_port_url())
    for call in (data.fetch, data.resolve_network):
        with pytest.raises(ConfigError, match=f"has SHA-256 [0-9a-f]{{64}}, expected {SHA}.*move it away"):
            call("brain99")
    assert (cache / NAME).read_text() == "edited by hand\n"
    assert data.cache_state("brain99") == "mismatch"


def test_unreachable_server_says_what_to_do(cache, monkeypatch, capsys):
    url = closed_port_url()
    monkeypatch.setenv("NGVU_DATA_URL", url)
    with pytest.raises(ConfigError) as e:
        data.fetch("brain99")
    msg = str(e.value)
    assert f"the URL {url}{NAME} could not be reached" in msg and "retry online" in msg
    assert f"put it at exactly {cache / NAME}" in msg and data.BRAIN99.url in msg
    assert not cache.parent.exists()
    assert main(["data", "fetch", "brain99"]) == 2
    assert "could not be reached" in capsys.readouterr().err


def test_network_specs(tmp_path):
    net = data.resolve_network("synthetic:3")
    ref = synthetic_network(3)
    assert np.array_equal(net.nodes, ref.nodes) and np.array_equal(net.edges, ref.edges)
    for bad in ("synthetic:x", "synthetic:-1", "synthetic:", "synthetic:2.5"):
        with pytest.raises(ConfigError, match=r"--network 'synthetic:.*': SEED must be an integer >= 0"):
            data.resolve_network(bad)
    with pytest.raises(ConfigError, match="file not found"):
        data.resolve_network(tmp_path / "missing.dat")


def test_any_other_spec_is_a_path(brain99_dir):
    net = data.resolve_network(str(brain99_dir / "brain99_network.dgf"))
    assert (net.n_segments, net.n_nodes) == (50, 49) and net.source.endswith("brain99_network.dgf")


def test_cli_validates_the_name(capsys):
    assert main(["data", "fetch", "brain98"]) == 2
    assert "data set 'brain98': unknown; known: brain99" in capsys.readouterr().err
