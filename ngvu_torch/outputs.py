"""The one Dataset builder of the project, and writing datasets as zarr v3 stores (``xarray.open_zarr``).

:func:`dataset` turns named ``(dims, data, units, long_name)`` variables into an
:class:`xarray.Dataset` with ``units``/``long_name`` on every variable and the CF status flags;
:func:`run_dataset` is the Dataset of a recorded run (coords ``member`` = global ids, the model's
axis, ``time`` in s; the resolved parameters and configuration as attributes).

Output safety, shared by every command: :func:`prepare_output` checks before any work that the
parent of ``--out`` is writable (a probe directory) and refuses an existing path unless
``--overwrite``, and even then removes only a store that carries the root attribute
:data:`MARKER` (written by :func:`write_dataset` and by the ensemble store), never anything else.
:func:`write_dataset` writes to the sibling ``PATH.tmp-<pid>`` and renames it when complete.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import warnings
from pathlib import Path

import numpy as np
import torch
import xarray as xr

from .errors import ConfigError
from .integrate import status as st


def _numpy(x) -> np.ndarray:
    if torch.is_tensor(x):
        x = x.detach().cpu()
        return (x.double() if x.is_floating_point() else x).numpy()
    return np.asarray(x)


def status_attrs() -> dict:
    """CF flag attributes of a ``status`` variable (:mod:`ngvu_torch.integrate.status`)."""
    return {"units": "1", "long_name": "member status code", "flag_values": list(st.NAMES),
            "flag_meanings": " ".join(st.NAMES.values())}


def dataset(variables: dict, *, status=None, coords: dict | None = None, attrs: dict | None = None) -> xr.Dataset:
    """``variables``: name -> ``(dims, data, units, long_name)`` (tensors or arrays; floats stored as
    float64); ``status``: per-member codes (dim ``member``), stored with CF ``flag_values``/``flag_meanings``."""
    data = {name: xr.Variable(dims, _numpy(a), {"units": u, "long_name": long})
            for name, (dims, a, u, long) in variables.items()}
    if status is not None:
        data["status"] = xr.Variable(("member",), _numpy(status).astype(np.int8), status_attrs())
    return xr.Dataset(data, coords=coords or {}, attrs=attrs or {})


def run_dataset(driver, params, request, result, extra_attrs: dict | None = None) -> xr.Dataset:
    """The Dataset of a recorded run: every variable ``(member, *dims, time)``."""
    variables = {}
    for name, v in result.variables.items():
        units, long_name = driver.variables[name]
        dims = ("member", *driver.variable_dims(name, request.options), "time")
        if dims[-3:] == ("y", "x", "time"):  # a field on a plane: CF order (..., time, y, x)
            dims, v = dims[:-3] + ("time", "y", "x"), v.movedim(-1, -3)
        variables[name] = (dims, v, units, long_name)
    coords = {"member": ("member", _numpy(request.member_ids), {"long_name": "global member id",
                                                                 "standard_name": "realization"}),
              "time": ("time", _numpy(result.time_s), {"units": "s", "long_name": "time"})}
    coords[driver.axis] = (driver.axis, np.arange(request.n_units), {"long_name": f"{driver.axis} index"})
    coords |= driver.coords(request) if hasattr(driver, "coords") else {}
    variables |= result.extra
    coords |= result.extra_coords
    config = {"model": driver.name, "preset": params.preset, "members": request.members,
              "n_units": request.n_units, "duration_s": request.duration_s, "record_dt_ms": request.record_dt_ms,
              "dt_ms": request.dt_ms, "seed": request.seed, "device": request.device,
              "dtype": str(request.dtype).removeprefix("torch."), "compile": request.compile,
              "options": (driver.resolved_options(params, request) if hasattr(driver, "resolved_options")
                          else dict(request.options))}
    if hasattr(driver, "dt_ms"):
        config["dt_ms"] = driver.dt_ms(params, request)
    attrs = {**result.attrs, "model": driver.name, "preset": params.preset,
             "parameters": json.dumps(params.resolved(), sort_keys=True),
             "config": json.dumps(config, sort_keys=True, default=str), **(extra_attrs or {})}
    return dataset(variables, status=result.status, coords=coords, attrs=attrs)


MARKER = "ngvu_torch_store"  # root attribute of every store this project writes: "run" or "ensemble"


def is_own_store(path) -> bool:
    """Whether ``path`` is a zarr directory whose root carries :data:`MARKER` (read as JSON, no code run)."""
    meta = Path(path) / "zarr.json"
    try:
        attrs = json.loads(meta.read_text()).get("attributes", {})
    except (OSError, ValueError, AttributeError):
        return False
    return isinstance(attrs, dict) and attrs.get(MARKER) in ("run", "ensemble")


def check_out_path(path) -> Path:
    """Validate an output path before any work: a ``.zarr`` name whose parent is a writable directory.

    Writability is proven by creating and removing a probe directory in the parent, so a path under
    a regular file, in a missing or read-only directory, is refused here and not after the run.
    """
    p = Path(path)
    if p.suffix != ".zarr":
        raise ConfigError(f"--out {path!s}: the output must be a directory ending in .zarr")
    parent = p.absolute().parent
    if not parent.is_dir():
        raise ConfigError(f"--out {path!s}: {parent} is not an existing directory")
    try:
        os.rmdir(tempfile.mkdtemp(prefix=f".{p.name}.probe-", dir=parent))
    except OSError as e:
        raise ConfigError(f"--out {path!s}: cannot write in {parent} ({e.strerror})") from None
    return p


def add_out(p, what: str = "output store PATH.zarr") -> None:
    """The ``--out`` and ``--overwrite`` options of a command that writes one store."""
    p.add_argument("--out", required=True, help=what)
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing store written by ngvu-torch (nothing else is ever removed)")


def prepare_output(path, overwrite: bool = False) -> Path:
    """:func:`check_out_path`, and an existing ``path`` refused unless ``overwrite``; even then only
    a store written by this project (root attribute :data:`MARKER`) may be replaced, never anything else."""
    p = check_out_path(path)
    if p.exists() or p.is_symlink():
        if not overwrite:
            raise ConfigError(f"--out {path!s} exists; use --overwrite to replace a store written by ngvu-torch")
        if p.is_symlink() or not is_own_store(p):
            raise ConfigError(f"--out {path!s} exists and is not a store written by ngvu-torch (no {MARKER} "
                              "attribute); it is never removed, choose another path")
    return p


def write_dataset(ds: xr.Dataset, path, config: dict | None = None, overwrite: bool = False) -> Path:
    """Write ``ds`` (with ``units`` attributes on every variable) to ``path`` as zarr v3.

    ``config`` (e.g. the command line) is merged into the JSON ``config`` attribute of the run; the
    root gets ``ngvu_torch_store = "run"`` (:data:`MARKER`). The store is written to the sibling
    ``PATH.tmp-<pid>`` and renamed to ``path`` when complete, so a killed run leaves no store at
    ``path``. An existing ``path`` follows :func:`prepare_output` (replaced only with ``overwrite``
    and only if ngvu-torch wrote it).
    """
    p = prepare_output(path, overwrite)
    for name, var in ds.data_vars.items():
        if "units" not in var.attrs:
            raise ValueError(f"output variable {name} has no units attribute")
    if config is not None:
        ds.attrs["config"] = json.dumps(json.loads(ds.attrs.get("config", "{}")) | config, sort_keys=True, default=str)
    ds.attrs[MARKER] = "run"
    tmp = p.with_name(f"{p.name}.tmp-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    try:
        with warnings.catch_warnings():  # consolidated metadata: a zarr-python extension that xarray reads fast
            warnings.filterwarnings("ignore", message="Consolidated metadata is currently not part")
            ds.to_zarr(tmp, mode="w-", zarr_format=3, consolidated=True)
        if p.exists():  # an own store (prepare_output): moved aside, then removed once the new one is in place
            old = p.with_name(f"{p.name}.old-{os.getpid()}")
            os.replace(p, old)
            os.replace(tmp, p)
            shutil.rmtree(old)
        else:
            os.replace(tmp, p)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return p
