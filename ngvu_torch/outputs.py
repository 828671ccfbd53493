"""Writing result datasets as zarr v3 stores readable by ``xarray.open_zarr``."""

from __future__ import annotations

import json
import shutil
import warnings
from pathlib import Path

import xarray as xr

from .errors import ConfigError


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

    ``config`` (the resolved configuration) is stored as JSON in the ``config`` attribute.
    An existing store at ``path`` is replaced.
    """
    p = Path(path)
    for name, var in ds.data_vars.items():
        if "units" not in var.attrs:
            raise ValueError(f"output variable {name} has no units attribute")
    if config is not None:
        ds.attrs["config"] = json.dumps(config, sort_keys=True, default=str)
    if p.exists():
        shutil.rmtree(p)
    with warnings.catch_warnings():  # consolidated metadata: a zarr-python extension that xarray reads fast
        warnings.filterwarnings("ignore", message="Consolidated metadata is currently not part")
        ds.to_zarr(p, mode="w", zarr_format=3, consolidated=True)
    return p
