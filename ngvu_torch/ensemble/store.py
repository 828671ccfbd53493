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
* subgroup ``progress`` with ``chunk_complete`` [chunk] (int8, one zarr chunk per compute chunk) and
  ``chunk_sha256`` [chunk] (JSON ``{variable: sha256 hex}`` of the bytes each chunk wrote);
* root attributes ``ngvu_torch_store = "ensemble"`` (the marker of :mod:`ngvu_torch.outputs`: only a
  directory carrying it is ever removed, with ``--overwrite``) and ``chunk_variables`` (every array
  a chunk writes).

Crash safety: the arrays are created in full first (metadata, coordinates, the sample matrix) and the
root attribute ``ngvu_ensemble`` turns from ``initializing`` to ``ready`` last. A compute chunk writes
its member region of every array (each zarr chunk a whole, atomically replaced file), and only then
sets its ``chunk_complete`` flag (also one atomic file). A run killed at any point therefore leaves
no chunk marked complete that is not fully written; a resumed run recomputes every unmarked chunk.
The zarr member chunk divides the compute chunk, so regions never share a zarr chunk.

Integrity: before its complete flag, a chunk records the sha256 of the bytes it wrote to every
variable (and ``status``). :meth:`EnsembleStore.verify` reads every completed region back and
compares: a deleted or altered chunk file is reported by variable and chunk; resume recomputes such
chunks like chunks never run. A variable whose metadata (``zarr.json``) is gone cannot be refilled
chunk by chunk without re-creating the array with its attributes, so it is refused (named) and the
store must be rebuilt with ``--overwrite``. :func:`open_checked` is the reader that every consumer
(``ngvu summarize``, the surrogate dataset) uses: it refuses a store that fails the check unless
``allow_incomplete``, and then drops (and lists) the members of the chunks that are not intact.

Concurrency: a writer holds :meth:`EnsembleStore.lock`, an ``fcntl.flock`` on ``.<name>.lock`` next
to the store (next to it, so that ``--overwrite`` can remove the store while holding it); the OS
releases it when the process dies, so a killed run never blocks the next one.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import shutil
import socket
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import xarray as xr
import zarr

from .. import __version__
from ..errors import ConfigError
from ..integrate import status as st
from ..outputs import MARKER, is_own_store
from ..simulation import record_times

_CHUNK_BYTES = 16 * 2**20  # largest zarr chunk of a recorded variable (members divide the compute chunk)
STATUS_FLAGS = {-1: "not_run", **st.NAMES}


def _digest(a: np.ndarray) -> str:
    """sha256 (hex) of the C-order bytes of ``a``."""
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()


@dataclass
class StoreReport:
    """What :meth:`EnsembleStore.verify` found: chunks never run, completed chunks whose bytes differ
    from their checksums (chunk -> variable names), variables (or progress arrays) without metadata."""

    path: str
    members: int
    chunk_size: int
    not_run: list[int] = field(default_factory=list)
    damaged: dict[int, list[str]] = field(default_factory=dict)
    missing_variables: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not (self.not_run or self.damaged or self.missing_variables)

    @property
    def n_chunks(self) -> int:
        return -(-self.members // self.chunk_size)

    def bad_chunks(self) -> list[int]:
        return sorted(set(self.not_run) | set(self.damaged))

    def missing_members(self) -> list[int]:
        """Global ids of the members in chunks that are not run or damaged."""
        return [m for c in self.bad_chunks()
                for m in range(c * self.chunk_size, min((c + 1) * self.chunk_size, self.members))]

    def problems(self) -> list[str]:
        out = [f"variable {v}: metadata (zarr.json) missing" for v in self.missing_variables]
        out += [f"chunk {c}: {', '.join(v)} damaged (chunk file missing or altered)" for c, v in self.damaged.items()]
        if self.not_run:
            out.append(f"chunk(s) {', '.join(map(str, self.not_run))} not run")
        return out

    def text(self) -> str:
        if self.ok:
            return f"{self.path}: ok: {self.n_chunks} chunks, {self.members} members verified (sha256 per variable)"
        members = self.missing_members()
        return (f"{self.path}: {'; '.join(self.problems())}"
                + (f"; missing members {_ranges(members)}" if members else ""))


def _ranges(ids: list[int]) -> str:
    """``[0, 1, 2, 5]`` -> ``"0-2, 5"``."""
    out, start = [], None
    for i, m in enumerate(ids):
        if start is None:
            start = m
        if i + 1 == len(ids) or ids[i + 1] != m + 1:
            out.append(f"{start}" if start == m else f"{start}-{m}")
            start = None
    return ", ".join(out)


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
        if store.path.exists() or store.path.is_symlink():
            if overwrite:
                if store.path.is_symlink() or not is_own_store(store.path):
                    raise ConfigError(f"--out {store.path} exists and is not a store written by ngvu-torch (no "
                                      f"{MARKER} attribute); it is never removed, not even with --overwrite")
            else:
                state, attrs = store._state("--out")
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
            shutil.rmtree(store.path)  # an own store: replaced (--overwrite) or left initializing by a killed run
        store._create(spec, model, *design())
        store.created = True
        return store

    @classmethod
    def open(cls, path, flag: str = "STORE") -> "EnsembleStore":
        """An existing, ready ensemble store (ConfigError naming ``flag`` otherwise)."""
        store = cls(path)
        if not store.path.is_dir():
            raise ConfigError(f"{flag} {path}: no such store")
        if store._state(flag)[0] != "ready":
            raise ConfigError(f"{flag} {path}: the store is still initializing (its run was killed while creating "
                              "it); run ngvu ensemble again")
        return store

    def _state(self, flag: str) -> tuple[str, dict]:
        if not is_own_store(self.path):
            raise ConfigError(f"{flag} {self.path} exists and is not a store written by ngvu-torch (no {MARKER} "
                              "attribute); it is never removed, choose another path")
        attrs = dict(self._root("r").attrs)
        state = attrs.get("ngvu_ensemble")
        if state not in ("initializing", "ready"):
            raise ConfigError(f"{flag} {self.path} is an ngvu-torch store but no ensemble store (ngvu ensemble "
                              "--overwrite replaces it)")
        return state, attrs

    @contextlib.contextmanager
    def lock(self):
        """Hold the exclusive writer lock of the store (``.<name>.lock`` next to it, holding pid and host);
        a second writer gets a ConfigError naming the holder. Released by the OS if the process dies."""
        path = self.path.with_name(f".{self.path.name}.lock")
        f = open(path, "a+")
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            holder = f.read().strip() or "another process"
            f.close()
            raise ConfigError(f"--out {self.path} is being written by {holder} (lock {path}); wait for it to end "
                              "or choose another --out") from None
        try:
            f.seek(0)
            f.truncate()
            f.write(f"pid {os.getpid()} on {socket.gethostname()}\n")
            f.flush()
            yield self
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)
            f.close()

    def _create(self, spec, model, member_sample: np.ndarray, unit_sample: np.ndarray) -> None:
        times = record_times(spec.duration_s, spec.record_dt_ms)
        root = zarr.open_group(self.path, mode="w", zarr_format=3)
        root.attrs.update({MARKER: "ensemble", "ngvu_ensemble": "initializing"})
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
        progress.create_array("chunk_sha256", shape=(spec.n_chunks,), chunks=(1,), dtype=str, fill_value=None,
                              dimension_names=["chunk"],
                              attributes={"long_name": "sha256 of the bytes each chunk wrote, per variable (JSON)"})
        names = [p.name for p in spec.member_params()]
        root.attrs.update({
            "title": f"ngvu-torch ensemble of model {spec.model}", "Conventions": "CF-1.11",
            "spec": json.dumps(spec.science(), sort_keys=True, default=str), "spec_hash": spec.hash(),
            "ngvu_torch_version": __version__, "seed": spec.seed, "model": spec.model,
            "chunk_size": spec.chunk_size,
            "chunk_variables": [*spec.record, *(q.name for q in spec.qois), "status"],
            "salib_problem": json.dumps({"num_vars": len(names), "names": names,
                                         "second_order": spec.second_order, "sampler": spec.sampler}),
            "replicates": spec.replicates,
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
        """Write members ``sl`` of every output and the statuses, record their sha256 (of the bytes in the
        store's dtype), then mark chunk ``index`` complete."""
        root = self._root()
        sums = {}
        for name, values in (outputs | {"status": status}).items():
            data = np.ascontiguousarray(values, dtype=root[name].dtype)
            root[name][sl] = data
            sums[name] = _digest(data)
        root["progress/chunk_sha256"][index] = json.dumps(sums, sort_keys=True)
        root["progress/chunk_complete"][index] = 1

    def mark_incomplete(self, chunks) -> None:
        """Clear the complete flag of ``chunks`` (damaged ones: recomputed on resume)."""
        done = self._root()["progress/chunk_complete"]
        for c in chunks:
            done[c] = 0

    def verify(self) -> StoreReport:
        """Read every completed chunk back and compare it with its checksums (see :class:`StoreReport`)."""
        root = self._root("r")
        attrs = dict(root.attrs)
        report = StoreReport(str(self.path), int(root["member"].shape[0]) if "member" in root else 0,
                             int(attrs["chunk_size"]))
        arrays = {}
        for name in [*attrs.get("chunk_variables", []), "progress/chunk_complete", "progress/chunk_sha256"]:
            try:
                arrays[name] = root[name]
            except KeyError:
                report.missing_variables.append(name)
        if "progress/chunk_complete" not in arrays or "progress/chunk_sha256" not in arrays:
            return report
        done, sha = arrays.pop("progress/chunk_complete")[...], arrays.pop("progress/chunk_sha256")[...]
        for c in range(report.n_chunks):
            if done[c] != 1:
                report.not_run.append(c)
                continue
            try:
                sums = json.loads(str(sha[c]))
            except ValueError:
                sums = {}
            sl = slice(c * report.chunk_size, min((c + 1) * report.chunk_size, report.members))
            bad = [name for name, a in arrays.items() if sums.get(name) != _digest(a[sl])]
            if bad:
                report.damaged[c] = bad
        return report


def open_checked(path, allow_incomplete: bool = False) -> xr.Dataset:
    """The ensemble store at ``path`` as an :class:`xarray.Dataset`, after :meth:`EnsembleStore.verify`.

    A store that fails the check raises ConfigError naming every problem, unless ``allow_incomplete``:
    then the members of chunks not run or damaged are dropped, and the attributes
    ``ngvu_missing_members`` (their global ids) and ``ngvu_store_problems`` (the report) list them; a
    variable whose metadata is gone is absent from the Dataset.
    """
    store = EnsembleStore.open(path)
    report = store.verify()
    if not report.ok and not allow_incomplete:
        raise ConfigError(f"STORE {report.text()}; resume with ngvu ensemble to recompute, or pass --allow-incomplete")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = xr.open_zarr(store.path, consolidated=False)  # the consolidated copy may list lost variables
    missing = set(report.missing_members())
    if missing:
        ds = ds.isel(member=[i for i, m in enumerate(ds["member"].values.tolist()) if m not in missing])
    ds.attrs["ngvu_missing_members"] = sorted(missing)
    ds.attrs["ngvu_store_problems"] = report.problems()
    return ds
