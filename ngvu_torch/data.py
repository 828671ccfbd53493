"""Public data sets fetched on demand with pooch, checked by SHA-256, and network specs.

Known data sets (:data:`DATASETS`):

* ``brain99``: the rat cortical capillary network of Secomb et al. (50 segments, 49 nodes, a
  150 x 160 x 140 um block; geometry in um), reconstructed from SEM corrosion casts, used by Hermann
  et al. (arXiv:2504.02540) as the microcirculation geometry. The file is Secomb's GreensV4 sample
  ``Brain/network.dat`` pinned at commit ``c5177527e5b3a5762cb9a3bb3afcf70a7a8d7a02`` of
  https://github.com/secomb/GreensV4 (free for non-commercial use with acknowledgement). Secomb's
  data page (https://sites.arizona.edu/secomb/3d-network-data-brain-1999/) gives the sources to cite:

  - Motti, E.D.F., Imhof, H.G., Yasargil, M.G. (1986). The terminal vascular bed in the superficial
    cortex of the rat. An SEM study of corrosion casts. J. Neurosurg. 65: 834-846.
  - Secomb, T.W., Hsu, R., Beamer, N.B., Coull, B.M. (2000). Theoretical simulation of oxygen
    transport to brain by networks of microvessels: effects of oxygen supply and demand on tissue
    hypoxia. Microcirculation 7: 237-247.

Where files go. The cache directory is ``pooch.os_cache("ngvu-torch")`` (``~/.cache/ngvu-torch``
on Linux), or ``$NGVU_DATA_DIR`` where set. ``$NGVU_DATA_URL`` replaces the pinned URLs by a
mirror: an http(s) base URL that serves each file under its cache name (a copy of the cache
directory on a web server), e.g. ``NGVU_DATA_URL=http://127.0.0.1:8000/``.

Only :func:`fetch` (``ngvu data fetch NAME``) downloads; :func:`resolve_network` and every run read
the cache and never download. A download lands in a temporary file beside its cache path and is
moved there only when its SHA-256 matches; on any failure nothing is left in the cache (a cache
directory created by the failed fetch is removed again if it is still empty). A file already at the
cache path with another SHA-256 is never overwritten or deleted: the user moves it away.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

from .errors import ConfigError

ENV_DIR = "NGVU_DATA_DIR"
ENV_URL = "NGVU_DATA_URL"
ENV_CACHE = "NGVU_CACHE_DIR"  # computed results (arterial beats), see user_cache_dir
TIMEOUT_S = 30.0  # connect/read timeout of one download


@dataclass(frozen=True)
class DataSet:
    """A public file: its cache ``filename``, pinned ``url``, ``sha256`` and the ``citation`` its
    source asks for."""

    name: str
    filename: str
    url: str
    sha256: str
    description: str
    citation: str


BRAIN99 = DataSet(
    name="brain99",
    filename="secomb_GreensV4_Brain_network.dat",
    url="https://raw.githubusercontent.com/secomb/GreensV4/c5177527e5b3a5762cb9a3bb3afcf70a7a8d7a02/Brain/network.dat",
    sha256="648b8f4a77c239b17b9abfa41f4c45c8b1ba83062144c1b5c736006c89b7ea65",
    description="rat cortical capillary network, 50 segments, 49 nodes, 150 x 160 x 140 um "
                "(Secomb's GreensV4 Brain/network.dat)",
    citation="Network data: T.W. Secomb, https://sites.arizona.edu/secomb/3d-network-data-brain-1999/ "
             "(file: github.com/secomb/GreensV4, Brain/network.dat). Please cite: Motti, Imhof, Yasargil (1986), "
             "The terminal vascular bed in the superficial cortex of the rat. An SEM study of corrosion casts, "
             "J. Neurosurg. 65:834-846; and Secomb, Hsu, Beamer, Coull (2000), Theoretical simulation of oxygen "
             "transport to brain by networks of microvessels: effects of oxygen supply and demand on tissue "
             "hypoxia, Microcirculation 7:237-247.",
)

DATASETS = {BRAIN99.name: BRAIN99}
_SYNTHETIC = "synthetic:"


def dataset(name: str) -> DataSet:
    """The registered data set ``name`` (ConfigError listing the known names otherwise)."""
    if name not in DATASETS:
        raise ConfigError(f"data set {name!r}: unknown; known: {', '.join(DATASETS)}")
    return DATASETS[name]


def data_dir() -> Path:
    """The cache directory: ``$NGVU_DATA_DIR`` where set (non-empty), else ``pooch.os_cache("ngvu-torch")``."""
    env = os.environ.get(ENV_DIR, "")
    if env:
        p = Path(env).expanduser()
        if p.exists() and not p.is_dir():
            raise ConfigError(f"{ENV_DIR}={env}: exists and is not a directory; allowed: a directory or a new path")
        return p
    import pooch

    return Path(pooch.os_cache("ngvu-torch"))


def user_cache_dir(kind: str) -> Path:
    """The cache directory for computed results of ``kind`` (e.g. ``arterial``: periodic beats):
    ``$NGVU_CACHE_DIR/kind`` where set (non-empty), else ``pooch.os_cache("ngvu-torch")/kind``. Created on
    first use; entries are recomputed when missing or unreadable."""
    env = os.environ.get(ENV_CACHE, "")
    if env:
        base = Path(env).expanduser()
    else:
        import pooch

        base = Path(pooch.os_cache("ngvu-torch"))
    path = base / kind
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConfigError(f"cache directory {path}: cannot be created ({e.strerror}); set {ENV_CACHE} to a "
                          "writable directory") from None
    return path


def cached_path(name: str) -> Path:
    """Where data set ``name`` lives in the cache (whether or not it was fetched)."""
    return data_dir() / dataset(name).filename


def source_url(name: str) -> str:
    """The download URL of ``name``: the pinned URL, or ``$NGVU_DATA_URL/<cache name>`` where set."""
    ds = dataset(name)
    base = os.environ.get(ENV_URL, "")
    if not base:
        return ds.url
    if not re.match(r"^https?://[^/\s]+", base):
        raise ConfigError(f"{ENV_URL}={base!r}: allowed: an http:// or https:// base URL that serves "
                          f"{ds.filename}")
    return base.rstrip("/") + "/" + ds.filename


def sha256_of(path) -> str:
    """SHA-256 (hex) of a file."""
    import pooch

    return pooch.file_hash(str(path), alg="sha256")


def cache_state(name: str) -> str:
    """``"cached"`` (file present with the pinned SHA-256), ``"missing"`` or ``"mismatch"`` (a file
    with another SHA-256 is at the cache path)."""
    path = cached_path(name)
    if not path.is_file():
        return "missing"
    return "cached" if sha256_of(path) == dataset(name).sha256 else "mismatch"


def _mismatch_error(name: str, path: Path) -> ConfigError:
    return ConfigError(f"data set {name}: the file at {path} has SHA-256 {sha256_of(path)}, expected "
                       f"{dataset(name).sha256}; it is not the pinned file and is left as it is: move it "
                       f"away, then run `ngvu data fetch {name}`")


def require_cached(name: str) -> Path:
    """The verified cache path of ``name``; ConfigError (never a download) when it is not fetched."""
    path = cached_path(name)
    state = cache_state(name)
    if state == "missing":
        raise ConfigError(f"data set {name}: not fetched yet (no file at {path}); run `ngvu data fetch {name}` "
                          f"once (online), or set {ENV_DIR} to the directory that holds {dataset(name).filename}")
    if state == "mismatch":
        raise _mismatch_error(name, path)
    return path


class _HashingDownloader:
    """pooch's HTTP downloader that also records the SHA-256 of what it received (for the error)."""

    def __init__(self):
        import pooch

        self._inner = pooch.HTTPDownloader(timeout=TIMEOUT_S, progressbar=False)
        self.received_sha256 = None

    def __call__(self, url, output_file, pooch_obj, check_only=False):
        self._inner(url, output_file, pooch_obj)
        self.received_sha256 = sha256_of(output_file)


def fetch(name: str) -> Path:
    """Download data set ``name`` into the cache (once) and return its verified path.

    A file already cached with the pinned SHA-256 is returned without touching the network.
    ConfigError when the server cannot be reached or answers with an error (the message names the
    URL and the exact path where a file downloaded by hand goes), when the received file has
    another SHA-256 (expected and received named; nothing kept), or when a different file already
    sits at the cache path (kept as it is).
    """
    import pooch
    import requests

    ds = dataset(name)
    url = source_url(name)
    directory = data_dir()
    path = directory / ds.filename
    state = cache_state(name)
    if state == "cached":
        return path
    if state == "mismatch":
        raise _mismatch_error(name, path)
    created = _missing_ancestors(directory)
    downloader = _HashingDownloader()
    by_hand = (f"retry online, or download {ds.url} by hand (SHA-256 {ds.sha256}) and put it at exactly "
               f"{path}")
    try:
        pooch.retrieve(url, known_hash=f"sha256:{ds.sha256}", fname=ds.filename, path=directory,
                       downloader=downloader)
    except (requests.exceptions.ConnectionError, requests.exceptions.Timeout) as e:
        _remove_if_empty(created)
        raise ConfigError(f"data set {name}: the URL {url} could not be reached ({type(e).__name__}); "
                          f"{by_hand}") from None
    except requests.exceptions.RequestException as e:
        _remove_if_empty(created)
        raise ConfigError(f"data set {name}: downloading {url} failed ({e}); {by_hand}") from None
    except ValueError:
        _remove_if_empty(created)
        if downloader.received_sha256 is None or downloader.received_sha256 == ds.sha256:
            raise
        raise ConfigError(f"data set {name}: the file from {url} has SHA-256 {downloader.received_sha256}, "
                          f"expected {ds.sha256}; it was not kept (nothing written to {directory}). Check "
                          f"{ENV_URL} or the mirror, or {by_hand}") from None
    except OSError as e:
        _remove_if_empty(created)
        raise ConfigError(f"data set {name}: cannot write the cache directory {directory} ({e}); "
                          f"set {ENV_DIR} to a writable directory") from None
    return path


def _missing_ancestors(directory: Path) -> list[Path]:
    """``directory`` and those of its parents that do not exist yet, deepest first."""
    missing = []
    p = directory.absolute()
    while not p.exists() and p != p.parent:
        missing.append(p)
        p = p.parent
    return missing


def _remove_if_empty(created: list[Path]) -> None:
    """Remove the directories a failed fetch created, deepest first, as long as they are empty."""
    for d in created:
        try:
            d.rmdir()
        except OSError:  # not empty (someone else wrote there) or already gone: leave it
            return


def resolve_network(spec):
    """The capillary :class:`~ngvu_torch.micro.network.Network` named by ``spec``.

    * a data-set name (``"brain99"``): the cached file, read with
      :func:`~ngvu_torch.micro.network.read_network`; not fetched yet -> ConfigError telling to run
      ``ngvu data fetch brain99`` (a run never downloads);
    * ``"synthetic:SEED"``, SEED an integer >= 0: :func:`~ngvu_torch.micro.synthetic.synthetic_network`;
    * anything else: a path to a Secomb ``network.dat`` or DGF file (write ``./brain99`` for a file
      of that name in the working directory).

    Errors name the value as ``--network`` (the option that takes a spec).
    """
    from .micro.network import read_network
    from .micro.synthetic import synthetic_network

    text = str(spec)
    if text in DATASETS:
        return read_network(require_cached(text))
    if text.startswith(_SYNTHETIC):
        seed = text[len(_SYNTHETIC):]
        if not re.fullmatch(r"[0-9]+", seed.strip()):
            raise ConfigError(f"--network {text!r}: SEED must be an integer >= 0, e.g. synthetic:3")
        return synthetic_network(int(seed))
    return read_network(spec)
