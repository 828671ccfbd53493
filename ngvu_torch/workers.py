"""Every core: a run split across worker processes (``--workers`` of ``ngvu cell`` and ``ngvu run``; the ensemble
runner uses its dask path, :mod:`ngvu_torch.ensemble.distributed`).

A run with members for every worker is cut into contiguous parts of members; each part is a request of its own
(its global member ids, its rows of the per-member and per-unit parameters and inputs). A run with fewer members
than workers, of a driver whose units are independent of each other (``driver.independent_units``: the cell
models, not the coupled one), is cut into contiguous parts of units instead (each part: every member, its units'
columns, ``unit_offset`` its first global unit), where that makes every part's padded batch narrower than the
whole run's (:func:`unit_parts`; e.g. one member of 50 brain99 units: two parts of 25 units, 32 columns each
instead of 64). A spawned process records each part with :func:`ngvu_torch.simulation.run`, padded to a
multiple of :data:`~ngvu_torch.integrate.splitting.PAD` columns and stepping on one thread like any run, and the
parts are joined along ``member`` or the unit axis (the records, the statuses, the driver's extras and, through
``driver.join_run_attrs``, its run attributes; ``driver.part_options`` may change a part's options, e.g. so that
one part writes the VTK series). Random numbers depend on (seed, global member id, global unit, step, stream)
only, and a column's arithmetic does not depend on its batch position or width, so the joined result equals the
one-process run bitwise (same device and dtype, same compile choice, which the caller resolves once for the whole
run).

Each worker starts with glibc's per-thread cache of freed memory chunks widened (:func:`worker_environment`).

Default (:func:`default_workers`): every core this process may use, at most as many workers as parts
(:func:`max_parts`), and one process where the run is too short for the start of a worker (importing torch,
building the state: :data:`WORKER_START_S`) to pay.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace

import numpy as np
import torch

from .errors import ConfigError
from .integrate import status as st
from .integrate.splitting import padded_width
from .models import RunResult

# start of one spawned worker (import torch and ngvu_torch, build the state), measured on the project's
# 2-core CPU under load (load average ~2): 6-9 s; spreading pays only for runs expected to take longer
WORKER_START_S = 10.0


def available_cores() -> int:
    """The cores this process may run on (its affinity where the OS tells it, else ``os.cpu_count()``)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def check_workers(value, what: str = "--workers") -> int:
    """A requested number of workers: an integer in [1, cores]."""
    cores = available_cores()
    if not (isinstance(value, int) and not isinstance(value, bool) and 1 <= value <= cores):
        raise ConfigError(f"{what} {value!r}: allowed an integer from 1 to {cores} (the cores this process may use)")
    return value


def default_workers(parts: int, expected_s: float | None) -> int:
    """Every core, at most ``parts`` (:func:`max_parts`, or chunks); 1 where ``expected_s`` (the expected
    one-process run time, s; None: unknown) is below :data:`WORKER_START_S`."""
    if expected_s is None or expected_s < WORKER_START_S:
        return 1
    return max(1, min(available_cores(), parts))


def split(n: int, parts: int) -> list[slice]:
    """``parts`` contiguous slices of ``range(n)``, sizes differing by at most one (the larger first)."""
    q, r = divmod(n, parts)
    bounds = [0]
    for i in range(parts):
        bounds.append(bounds[-1] + q + (i < r))
    return [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:]) if b > a]


def unit_parts(driver, request, workers: int) -> int:
    """The parts (at most ``workers``) that ``request``'s units split into: 1 unless the driver's units are
    independent (``driver.independent_units``) and the request has fewer members than ``workers``; else the most
    parts for which each part's padded batch (members x its units) is narrower than the whole run's."""
    if request.members >= workers or not getattr(driver, "independent_units", False):
        return 1
    whole = padded_width(request.members * request.n_units)
    return max((w for w in range(2, min(workers, request.n_units) + 1)
                if padded_width(request.members * -(-request.n_units // w)) < whole), default=1)


def max_parts(driver, request) -> int:
    """The most parts ``request`` can usefully split into on this machine: its members, or for a compiled run
    its units' parts (:func:`unit_parts`) where those are more. An eager step is dispatch-bound, its cost about
    the same at 32 and 64 columns (docs/unit.md), so an eager run split by unit would only add worker starts."""
    return max(request.members, unit_parts(driver, request, available_cores()) if request.compile else 1)


def part_request(request, sl: slice, progress: bool):
    """The request of members ``sl`` of ``request``: their ids and their rows of every per-member table."""
    def rows(table):
        return {k: v[sl] for k, v in table.items()}

    return replace(request, member_ids=request.member_ids[sl], per_member=rows(request.per_member),
                   per_unit=rows(request.per_unit), inputs=rows(request.inputs), progress=progress)


def unit_part_request(request, sl: slice, progress: bool):
    """The request of units ``sl`` of every member of ``request``: their columns of every per-unit table, their
    global index (``unit_offset``, the random streams)."""
    def cols(table):  # per-unit tables [members, n_units]; per-member inputs [members] as they are
        return {k: v[:, sl] if v.dim() == 2 else v for k, v in table.items()}

    return replace(request, n_units=sl.stop - sl.start, unit_offset=request.unit_offset + sl.start,
                   per_unit=cols(request.per_unit), inputs=cols(request.inputs), progress=progress)


def _run_part(model: str, params, request) -> RunResult:
    from .models import get_model
    from .simulation import run

    torch.set_num_threads(1)
    return run(get_model(model), params, request)


# glibc's tcache keeps 7 freed chunks of each size per thread by default; a compiled step allocates and frees ~80
# buffers of a few sizes every iteration, so most of them took malloc's slow path (perf: _int_malloc, _int_free and
# malloc_consolidate above the step's own kernel). With 1000 per size the compiled synapse stepped 16 % (paper) and
# 22 % (seed) faster, with the same bits (docs/unit.md). Read by the dynamic loader at a process start, so it can
# only be given to processes this one starts; elsewhere than glibc it is ignored.
MALLOC_TUNABLES = {"glibc.malloc.tcache_count": "1000"}


@contextlib.contextmanager
def worker_environment():
    """``GLIBC_TUNABLES`` with :data:`MALLOC_TUNABLES` while worker processes are started (they take the environment
    of that moment), the user's own tunables kept and a tunable the user set left at the user's value; restored
    on exit."""
    old = os.environ.get("GLIBC_TUNABLES")
    own = [t for t in (old or "").split(":") if t]
    named = {t.split("=", 1)[0] for t in own}
    os.environ["GLIBC_TUNABLES"] = ":".join(own + [f"{k}={v}" for k, v in MALLOC_TUNABLES.items() if k not in named])
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("GLIBC_TUNABLES", None)
        else:
            os.environ["GLIBC_TUNABLES"] = old


def run_split(driver, params, request, workers: int) -> RunResult:
    """:func:`ngvu_torch.simulation.run` of ``request`` split over ``workers`` spawned processes
    (the progress bar is the first part's), split by member or by unit (module docstring); the parts' records
    joined along ``member`` or the unit axis, a member's status the worst of its parts'."""
    from .simulation import run

    n_unit_parts = unit_parts(driver, request, workers)
    by_unit = n_unit_parts > 1
    parts = split(request.n_units, n_unit_parts) if by_unit else split(request.members, workers)
    if len(parts) < 2:
        return run(driver, params, request)
    part_options = getattr(driver, "part_options", lambda options, first: options)  # e.g. one VTK writer
    cut = unit_part_request if by_unit else part_request
    requests = [replace(cut(request, sl, request.progress and i == 0), options=part_options(request.options, i == 0))
                for i, sl in enumerate(parts)]
    with worker_environment(), ProcessPoolExecutor(len(parts), mp_context=multiprocessing.get_context("spawn")) as pool:
        results = list(pool.map(_run_part, [driver.name] * len(parts), [params] * len(parts), requests))
    join_attrs = getattr(driver, "join_run_attrs", lambda attrs: attrs[0])
    if by_unit:
        variables = {n: torch.cat([r.variables[n] for r in results],
                                  dim=1 + driver.variable_dims(n, request.options).index(driver.axis))
                     for n in results[0].variables}
        if any(r.extra for r in results):
            raise ValueError(f"model {driver.name} split by unit has extras: they cannot be joined by unit")
        status = st.per_member(torch.stack([r.status for r in results], dim=1).reshape(-1), len(results))
        extra = {}
    else:
        variables = {n: torch.cat([r.variables[n] for r in results]) for n in results[0].variables}
        status, extra = torch.cat([r.status for r in results]), join_extras([r.extra for r in results])
    return RunResult(time_s=results[0].time_s, variables=variables, status=status, extra=extra,
                     extra_coords=results[0].extra_coords, attrs=join_attrs([r.attrs for r in results]))


def join_extras(parts: list[dict]) -> dict:
    """The parts' extras (``name -> (dims, data, units, long_name)``, dims starting with ``member``) joined along
    ``member``; their own coordinates (``unit_time``, ``vessel``, ...) are the same in every part."""
    out = {}
    for name, (dims, data, units, long_name) in parts[0].items():
        if dims[0] != "member":
            raise ValueError(f"extra {name!r} has dims {dims}: cannot be joined by member")
        values = [p[name][1] for p in parts]
        joined = torch.cat(values) if isinstance(data, torch.Tensor) else np.concatenate(values)
        out[name] = (dims, joined, units, long_name)
    return out


def expected_run_s(driver, params, request) -> float | None:
    """Expected one-process run time (s) of ``request`` on the path it takes (compiled or eager), from the
    driver's measured costs (``run_costs``); None for a driver without them (or that returns None)."""
    costs = getattr(driver, "run_costs", None)
    if costs is None:
        return None
    expected = costs(params, request)
    if expected is None:
        return None
    eager, compiled, compile_s = expected
    return compile_s + compiled if request.compile else eager


def resolve_workers(value, driver, params, request) -> int:
    """``workers = "auto" | N``: ``auto`` is :func:`default_workers` over the request's parts (:func:`max_parts`)."""
    if value == "auto":
        return default_workers(max_parts(driver, request), expected_run_s(driver, params, request))
    return check_workers(value, "workers =")
