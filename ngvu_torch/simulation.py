"""``simulate()``: one shared time loop with recording, for every registered model.

The loop (:func:`run`) creates the driver's state for a request, advances it one record interval at
a time and records the named observables after each interval, on the grid
``t_k = k dt_rec, k = 1 .. floor(T / dt_rec)`` (:func:`record_times`): record k holds the state at
the end of interval k, and interval sums (release events) the sums within it. The CLI commands, the
ensemble runner (per chunk) and Python users all take this path; :func:`simulate` wraps it with
parameter loading, input checks and the xarray Dataset of :mod:`ngvu_torch.outputs`.

CPU stepping uses one intra-op thread (:func:`ngvu_torch.integrate.splitting.single_thread`):
together with the 64-column batch padding this makes a member's trajectory independent of its batch
position, bitwise.
"""

from __future__ import annotations

import contextlib
import math

import numpy as np
import torch
from tqdm.auto import tqdm

from .compile_cache import collector_paused
from .errors import ConfigError
from .integrate.splitting import single_thread
from .models import RunRequest, RunResult, get_model


MAX_RECORDS = 10**8  # record points of one run: beyond, the record arrays alone outgrow any memory


def record_grid(duration_s: float, record_dt_ms: float, grain_ms: float, grain_name: str = "the step") -> int:
    """Number of record intervals of a run; validates the grid. ``record_dt_ms`` must be a positive
    multiple of the model's ``grain_ms`` (its step or exchange window, ``grain_name``)."""
    if not (isinstance(duration_s, (int, float)) and math.isfinite(duration_s) and duration_s > 0):
        raise ConfigError(f"duration_s = {duration_s!r}: must be a finite number > 0 s")
    if not (isinstance(record_dt_ms, (int, float)) and math.isfinite(record_dt_ms) and record_dt_ms > 0):
        raise ConfigError(f"record_dt_ms = {record_dt_ms!r}: must be a finite number > 0 ms")
    if duration_s / (record_dt_ms * 1e-3) > MAX_RECORDS:
        raise ConfigError(f"--duration {duration_s:g} s / --record-dt {record_dt_ms:g} ms: more than {MAX_RECORDS:.0e} "
                          "records; record less often or split the run")
    ratio = record_dt_ms / grain_ms
    if not math.isfinite(ratio) or abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio) or round(ratio) < 1:
        raise ConfigError(f"--record-dt {record_dt_ms:g} ms must be a positive multiple of {grain_name} "
                          f"{grain_ms:g} ms")
    n = record_times(duration_s, record_dt_ms).size
    if n < 1:
        raise ConfigError(f"--duration {duration_s:g} s is shorter than one record interval ({record_dt_ms:g} ms)")
    return n


def record_times(duration_s: float, record_dt_ms: float) -> np.ndarray:
    """Record grid (s), the one every model records on: t_k = k dt_rec, k = 1 .. floor(T / dt_rec)."""
    dt = record_dt_ms * 1e-3
    n = int(np.floor(duration_s / dt + 1e-9))
    return np.arange(1, n + 1) * dt


def run(driver, params, request: RunRequest) -> RunResult:
    """Record ``request`` with ``driver``: ``[members, *dims, time]`` tensors on the record grid."""
    driver.check_record(request.record)
    request.inputs = driver.check_inputs(request.inputs, request.members, request.n_units)
    grain = driver.grain_ms(params, request)
    n_rec = record_grid(request.duration_s, request.record_dt_ms, grain, getattr(driver, "grain_name", "the step"))
    dt_rec_s = round(request.record_dt_ms / grain) * grain * 1e-3
    rec: dict[str, torch.Tensor] = {}
    with single_thread(request.device), contextlib.ExitStack() as stack:  # init too: calibrations step the units
        tracing = stack.enter_context(contextlib.ExitStack())  # init and the first interval trace the graphs
        if request.compile:
            tracing.enter_context(collector_paused())
        state = driver.init(params, request)
        bar = stack.enter_context(tqdm(total=n_rec, desc=f"{driver.name} ({params.preset})", mininterval=0.5,
                                       unit=getattr(driver, "record_unit", "record"), disable=not request.progress,
                                       leave=False))
        for r in range(n_rec):
            if r == 0 and request.compile:  # the first interval traces and compiles (or loads the cache)
                bar.set_postfix_str("compiling (first interval)")
            state = driver.advance(state, dt_rec_s)
            if r == 0:
                tracing.close()
                if request.compile:
                    bar.set_postfix_str("", refresh=False)
            for name, v in driver.observe(state, request.record).items():
                if name not in rec:
                    rec[name] = torch.empty(*v.shape, n_rec, dtype=v.dtype, device=v.device)
                rec[name][..., r] = v
            bar.update(1)
    t = torch.arange(1, n_rec + 1, dtype=torch.float64) * dt_rec_s
    extra, extra_coords = driver.extras(state) if hasattr(driver, "extras") else ({}, {})
    return RunResult(time_s=t, variables={n: rec[n] for n in request.record}, status=driver.status(state),
                     extra=extra, extra_coords=extra_coords,
                     attrs=driver.run_attrs() if hasattr(driver, "run_attrs") else {})


def resolve_compile(value, driver, params, request: RunRequest) -> bool:
    """``compile = "auto" | True | False`` (also ``"yes"``/``"no"``); ``auto`` asks the driver."""
    value = {"yes": True, "no": False}.get(value, value) if isinstance(value, str) else value
    if isinstance(value, bool):
        return value
    if value == "auto":
        return driver.auto_compile(params, request)
    raise ConfigError(f"compile = {value!r}; allowed: auto, true, false (the command line: auto, yes, no)")


def simulate(model: str, *, preset: str = "paper", members=1, n_units: int | None = None, network=None,
             duration_s: float, record=None, record_dt_ms: float | None = None, overrides=None, per_member=None,
             per_unit=None, inputs=None, seed: int = 0, dtype="float64", device: str = "cpu", compile="auto",
             progress: bool = False, options=None, dt_ms: float | None = None, workers=1):
    """Run ``model`` and return an :class:`xarray.Dataset` (coords ``member``, the model's axis, ``time``).

    ``members``: a count (ids 0 .. M-1) or the global member ids (their random streams);
    ``n_units``: units per member of the cell models; ``network``: a network file or
    :class:`~ngvu_torch.micro.network.Network` (one unit per segment with its radius, or the capillary
    network itself); ``record``: observable names (default all); ``record_dt_ms``: record interval
    (default the model's); ``overrides``: ``{"astrocyte.v_beta": 0.3}``; ``per_member``/``per_unit``:
    parameter values ``[members]``/``[members, n_units]``; ``inputs``: model inputs (scalar,
    ``[n_units]`` or ``[members, n_units]``); ``options``: model options (e.g. ``{"noise": False}``);
    ``compile``: ``"auto"`` (the CLI's rule), True or False; ``workers``: processes the run is split across
    (by member, or by unit for the cell models with fewer members), or ``"auto"`` (every core where it pays;
    :mod:`ngvu_torch.workers`; the same results bitwise). Bad input raises
    :class:`~ngvu_torch.errors.ConfigError` before any work.
    """
    from .outputs import run_dataset
    from .params import load_params
    from .backend import parse_device, parse_dtype

    driver = get_model(model)
    if preset not in driver.presets:
        raise ConfigError(f"preset = {preset!r}; model {model} allows {', '.join(driver.presets)}")
    torch_dtype, device = parse_dtype(dtype), parse_device(device)
    member_ids = _member_ids(members)
    params = load_params(driver.submodels, preset, overrides or {})
    request = driver.request(params, member_ids=member_ids, n_units=n_units, network=network,
                             duration_s=duration_s, record=tuple(record or driver.default_record(params)),
                             record_dt_ms=record_dt_ms, per_member=per_member or {}, per_unit=per_unit or {},
                             inputs=inputs or {}, seed=seed, dtype=torch_dtype, device=device, progress=progress,
                             options=options or {}, dt_ms=dt_ms)
    request.compile = resolve_compile(compile, driver, params, request)
    if workers == 1:
        result = run(driver, params, request)
    else:
        from .workers import resolve_workers, run_split

        result = run_split(driver, params, request, resolve_workers(workers, driver, params, request))
    return run_dataset(driver, params, request, result)


def _member_ids(members) -> torch.Tensor:
    if isinstance(members, (int, np.integer)) and not isinstance(members, bool):
        if members < 1:
            raise ConfigError(f"members = {members!r}: need at least 1")
        return torch.arange(int(members), dtype=torch.int64)
    ids = torch.as_tensor(np.array(members), dtype=torch.int64).reshape(-1)  # a copy: read-only arrays too
    if ids.numel() < 1 or bool((ids < 0).any()):
        raise ConfigError(f"members = {members!r}: a count >= 1 or a list of global member ids >= 0")
    return ids
