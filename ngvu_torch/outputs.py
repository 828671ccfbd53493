"""The one Dataset builder of the project, and writing datasets as zarr v3 stores (``xarray.open_zarr``).

:func:`dataset` turns named ``(dims, data, units, long_name)`` variables into an
:class:`xarray.Dataset` with ``units``/``long_name`` on every variable and the CF status flags;
:func:`run_dataset` is the Dataset of a recorded run (coords ``member`` = global ids, the model's
axis, ``time`` in s; the resolved parameters and configuration as attributes).
"""

from __future__ import annotations

import json
import shutil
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
        variables[name] = (("member", *driver.variable_dims(name), "time"), v, units, long_name)
    coords = {"member": ("member", _numpy(request.member_ids), {"long_name": "global member id",
                                                                 "standard_name": "realization"}),
              "time": ("time", _numpy(result.time_s), {"units": "s", "long_name": "time"})}
    coords[driver.axis] = (driver.axis, np.arange(request.n_units), {"long_name": f"{driver.axis} index"})
    coords |= driver.coords(request) if hasattr(driver, "coords") else {}
    config = {"model": driver.name, "preset": params.preset, "members": request.members,
              "n_units": request.n_units, "duration_s": request.duration_s, "record_dt_ms": request.record_dt_ms,
              "dt_ms": request.dt_ms, "seed": request.seed, "device": request.device,
              "dtype": str(request.dtype).removeprefix("torch."), "compile": request.compile,
              "options": (driver.resolved_options(params, request) if hasattr(driver, "resolved_options")
                          else dict(request.options))}
    if hasattr(driver, "dt_ms"):
        config["dt_ms"] = driver.dt_ms(params, request)
    attrs = {"model": driver.name, "preset": params.preset,
             "parameters": json.dumps(params.resolved(), sort_keys=True),
             "config": json.dumps(config, sort_keys=True, default=str), **(extra_attrs or {})}
    return dataset(variables, status=result.status, coords=coords, attrs=attrs)


def check_out_path(path, overwrite: bool = True) -> Path:
    """Validate an output store path before any work (``.zarr`` suffix, writable parent)."""
    p = Path(path)
    if p.suffix != ".zarr":
        raise ConfigError(f"--out {path!s}: the output must be a directory ending in .zarr")
    if p.exists() and not overwrite:
        raise ConfigError(f"--out {path!s} exists; use --overwrite")
    if p.exists() and not p.is_dir():
        raise ConfigError(f"--out {path!s} exists and is not a zarr directory")
    parent = p.resolve().parent
    if not parent.exists():
        raise ConfigError(f"--out {path!s}: directory {parent} does not exist")
    return p


def write_dataset(ds: xr.Dataset, path, config: dict | None = None) -> Path:
    """Write ``ds`` (with ``units`` attributes on every variable) to ``path`` as zarr v3.

    ``config`` (e.g. the command line) is merged into the JSON ``config`` attribute of the run.
    An existing store at ``path`` is replaced.
    """
    p = Path(path)
    for name, var in ds.data_vars.items():
        if "units" not in var.attrs:
            raise ValueError(f"output variable {name} has no units attribute")
    if config is not None:
        ds.attrs["config"] = json.dumps(json.loads(ds.attrs.get("config", "{}")) | config, sort_keys=True, default=str)
    if p.exists():
        shutil.rmtree(p)
    with warnings.catch_warnings():  # consolidated metadata: a zarr-python extension that xarray reads fast
        warnings.filterwarnings("ignore", message="Consolidated metadata is currently not part")
        ds.to_zarr(p, mode="w", zarr_format=3, consolidated=True)
    return p
