"""The ensemble store: one zarr v3 group, readable by ``xarray.open_zarr``, written chunk by chunk.

Layout (dims in brackets; ``units``/``long_name`` on every variable):

* coordinates ``member`` [member] (global ids, ``standard_name = realization``), ``unit`` [unit],
  ``time`` [time] (s), ``param`` [param] and ``unit_param`` [unit_param] (dotted names);
* ``sample`` [member, param] and ``unit_sample`` [member, unit, unit_param]: the sampled parameter
  matrix, with ``param_units``/``param_distribution`` [param] (and the ``unit_`` variants);
* ``status`` [member] (int8; -1 = not run yet, then the codes of ``integrate.status``);
* every recorded variable [member, unit, time] and every QoI [member, unit] or [member];
* attributes: ``spec`` (resolved spec, JSON), ``spec_hash``, ``ngvu_torch_version``, ``seed``,
  ``salib_problem`` (JSON), ``chunk_size``;
* subgroup ``progress`` with ``chunk_complete`` [chunk] (int8, one zarr chunk per compute chunk).

Crash safety: the arrays are created in full first (metadata, coordinates, the sample matrix) and the
root attribute ``ngvu_ensemble`` turns from ``initializing`` to ``ready`` last. A compute chunk writes
its member region of every array (each zarr chunk a whole, atomically replaced file), and only then
sets its ``chunk_complete`` flag (also one atomic file). A run killed at any point therefore leaves
no chunk marked complete that is not fully written; a resumed run recomputes every unmarked chunk.
The zarr member chunk divides the compute chunk, so regions never share a zarr chunk.
"""

from __future__ import annotations

import json
import shutil
import warnings
from pathlib import Path

import numpy as np
import zarr

from .. import __version__
from ..errors import ConfigError
from ..integrate import status as st
from ..simulation import record_times

_CHUNK_BYTES = 16 * 2**20  # largest zarr chunk of a recorded variable (members divide the compute chunk)
STATUS_FLAGS = {-1: "not_run", **st.NAMES}


def _zarr_member_chunk(chunk_size: int, bytes_per_member: int) -> int:
    """Largest divisor of ``chunk_size`` whose zarr chunk stays under ``_CHUNK_BYTES``."""
    best = 1
    for c in range(1, chunk_size + 1):
        if chunk_size % c == 0 and c * bytes_per_member <= _CHUNK_BYTES:
            best = c
    return best


class EnsembleStore:
    """A prepared store at ``path`` (see module docstring); chunks are written by :meth:`write_chunk`."""

    def __init__(self, path):
        self.path = Path(path)
        self.created = False  # made by this process (prepare), not resumed

    # ----------------------------------------------------------------- creation / resume
    @classmethod
    def prepare(cls, spec, model, design, overwrite: bool = False) -> "EnsembleStore":
        """Create the store for ``spec`` or reopen a matching one; ``design()`` gives the samples.

        An existing ready store must have the same spec hash and chunk size, else ConfigError
        (unless ``overwrite``). A store left ``initializing`` by a killed run is rebuilt.
        """
        store = cls(spec.out)
        if store.path.exists() and not overwrite:
            state, attrs = store._state()
            if state == "ready":
                if attrs.get("spec_hash") != spec.hash():
                    raise ConfigError(
                        f"--out {store.path}: the store was made by a different spec (hash "
                        f"{attrs.get('spec_hash', '')[:12]}, this spec {spec.hash()[:12]}); use --overwrite "
                        "or another --out")
                if attrs.get("chunk_size") != spec.chunk_size:
                    raise ConfigError(f"--out {store.path}: the store was written with chunk_size = "
                                      f"{attrs.get('chunk_size')}, not {spec.chunk_size}; resume with "
                                      f"--chunk-size {attrs.get('chunk_size')} or use --overwrite")
                return store
        if store.path.exists():
            shutil.rmtree(store.path)
        store._create(spec, model, *design())
        store.created = True
        return store

    def _state(self) -> tuple[str, dict]:
        try:
            attrs = dict(self._root("r").attrs)
        except Exception:  # zarr raises several types for a directory that is no zarr group
            raise ConfigError(f"--out {self.path} exists and is not a zarr store; use --overwrite") from None
        state = attrs.get("ngvu_ensemble")
        if state not in ("initializing", "ready"):
            raise ConfigError(f"--out {self.path} is a zarr store but no ngvu ensemble store; use --overwrite")
        return state, attrs

    def _create(self, spec, model, member_sample: np.ndarray, unit_sample: np.ndarray) -> None:
        times = record_times(spec.duration_s, spec.record_dt_ms)
        root = zarr.open_group(self.path, mode="w", zarr_format=3)
        root.attrs["ngvu_ensemble"] = "initializing"
        fdt = np.dtype(spec.dtype)
        m, u, c = spec.members, spec.n_units, spec.chunk_size

        def arr(name, data_or_shape, dims, attrs, chunks=None, dtype=None, fill=np.nan):
            data = None if isinstance(data_or_shape, tuple) else np.asarray(data_or_shape)
            shape = data_or_shape if data is None else data.shape
            dtype = dtype or (data.dtype if data is not None else fdt)
            a = root.create_array(name, shape=shape, chunks=tuple(max(1, n) for n in (chunks or shape)), dtype=dtype,
                                  fill_value=None if dtype == str else fill, dimension_names=list(dims),
                                  attributes=attrs)
            if data is not None and data.size:
                a[...] = data
            return a

        arr("member", np.arange(m, dtype=np.int64), ("member",),
            {"long_name": "ensemble member (global id)", "standard_name": "realization", "units": "1"},
            dtype=np.int64, fill=0)
        arr("unit", np.arange(u, dtype=np.int64), ("unit",), {"long_name": "NGVU unit", "units": "1"},
            dtype=np.int64, fill=0)
        arr("time", times, ("time",), {"long_name": "simulation time", "units": "s"})
        zc = _zarr_member_chunk(c, 8 * u)
        for prefix, ps, sample, dims in (("", spec.member_params(), member_sample, ("member", "param")),
                                         ("unit_", spec.unit_params(), unit_sample,
                                          ("member", "unit", "unit_param"))):
            if not ps and prefix:
                continue
            label = dims[-1]
            arr(label, np.array([p.name for p in ps], dtype=object), (label,),
                {"long_name": "sampled parameter (dotted name)"}, dtype=str)
            arr(f"{prefix}param_units", np.array([p.unit for p in ps], dtype=object), (label,),
                {"long_name": "unit of each sampled parameter"}, dtype=str)
            arr(f"{prefix}param_distribution",
                np.array([json.dumps({**p.dist.as_dict(), "per": p.per}) for p in ps], dtype=object),
                (label,), {"long_name": "distribution of each sampled parameter (JSON)"}, dtype=str)
            arr(f"{prefix}sample", sample.astype(np.float64), dims,
                {"long_name": "sampled parameter values", "units": "see param_units",
                 "sampler": spec.sampler}, chunks=(zc,) + sample.shape[1:])
        arr("status", (m,), ("member",),
            {"long_name": "member status", "units": "1", "flag_values": list(STATUS_FLAGS),
             "flag_meanings": " ".join(STATUS_FLAGS.values())}, chunks=(zc,), dtype=np.int8, fill=-1)
        zt = _zarr_member_chunk(c, fdt.itemsize * u * len(times))
        for name in spec.record:
            units, long = model.variables[name]
            arr(name, (m, u, len(times)), ("member", "unit", "time"), {"units": units, "long_name": long},
                chunks=(zt, u, len(times)))
        for q in spec.qois:
            shape = (m, u) if q.per == "unit" else (m,)
            arr(q.name, shape, q.dims(), {"units": q.units, "long_name": q.long_name, "qoi": json.dumps(q.as_dict())},
                chunks=(zc,) + shape[1:])
        progress = root.create_group("progress")
        progress.create_array("chunk_complete", shape=(spec.n_chunks,), chunks=(1,), dtype=np.int8, fill_value=0,
                              dimension_names=["chunk"], attributes={"units": "1"})
        names = [p.name for p in spec.member_params()]
        root.attrs.update({
            "title": f"ngvu-torch ensemble of model {spec.model}", "Conventions": "CF-1.11",
            "spec": json.dumps(spec.science(), sort_keys=True, default=str), "spec_hash": spec.hash(),
            "ngvu_torch_version": __version__, "seed": spec.seed, "model": spec.model,
            "chunk_size": spec.chunk_size,
            "salib_problem": json.dumps({"num_vars": len(names), "names": names,
                                         "second_order": spec.second_order, "sampler": spec.sampler}),
            "ngvu_ensemble": "ready",
        })
        self.consolidate()

    def consolidate(self) -> None:
        """(Re)write consolidated metadata (an extension of zarr v3 that ``xarray.open_zarr`` reads)."""
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            zarr.consolidate_metadata(self.path)

    # ----------------------------------------------------------------- chunks
    def _root(self, mode="r+"):
        return zarr.open_group(self.path, mode=mode, zarr_format=3, use_consolidated=False)

    def incomplete_chunks(self) -> list[int]:
        done = self._root("r")["progress/chunk_complete"][...]
        return [int(i) for i in np.flatnonzero(done == 0)]

    def read_sample(self, sl: slice) -> tuple[np.ndarray, np.ndarray | None]:
        """Sampled values of members ``sl``: ``[m, n_param]`` and ``[m, n_units, n_unit_param]`` (or None)."""
        root = self._root("r")
        unit = root["unit_sample"][sl] if "unit_sample" in root else None
        return root["sample"][sl], unit

    def statuses(self) -> np.ndarray:
        return self._root("r")["status"][...]

    def time(self) -> np.ndarray:
        return self._root("r")["time"][...]

    def write_chunk(self, index: int, sl: slice, outputs: dict[str, np.ndarray], status: np.ndarray) -> None:
        """Write members ``sl`` of every output and the statuses, then mark chunk ``index`` complete."""
        root = self._root()
        for name, values in outputs.items():
            root[name][sl] = values
        root["status"][sl] = status
        root["progress/chunk_complete"][index] = 1
