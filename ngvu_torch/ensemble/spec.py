"""Ensemble specification: the TOML schema, its validation and the resolved (hashable) form.

A spec file (``ensembles/*.toml``) has top-level keys and five optional tables::

    model = "synapse"            # registered batched model (ngvu_torch.models)
    preset = "paper"             # parameter preset
    duration_s = 2.0             # simulated time per member (s)
    dt_ms = 0.01                 # integration step (ms); omit for the model's production step
    n_units = 1                  # 0D units per member
    members = 8                  # ensemble size (Saltelli: N (2D + 2), or give sampler.base_samples)
    seed = 1                     # sampling and noise seed
    chunk_size = 4               # members per batch = per store chunk
    device = "cpu"               # cpu, cuda, cuda:N
    dtype = "float64"            # float64 (reference) or float32
    out = "smoke.zarr"           # output store (relative to the working directory; stored absolute)
    compile = "auto"             # torch.compile the model: "auto" (the CLI's rule), true or false

    [options]                    # model options, e.g. noise = false (checked by the model)

    [set]                        # fixed overrides, dotted name = value
    "astrocyte.v_beta" = 0.3
    [inputs]                     # model inputs: one value, or one per unit (e.g. initial radius)
    radius_um = [4.5, 3.5]
    [record]                     # stored trajectories [member, unit, time]
    variables = ["ca_astro"]
    dt_ms = 10.0
    [sampler]                    # montecarlo | lhs | sobol | saltelli
    method = "lhs"
    replicates = 2               # noise seeds per parameter point (members = points x replicates)
    [params."astrocyte.v_beta"]  # uncertain parameters (see sampling.Distribution)
    dist = "uniform"
    low = 0.1
    high = 0.3
    per = "member"               # or "unit": one draw per unit
    [qoi.peak_ca]                # quantities of interest (see qoi.QoI)
    kind = "max"
    variable = "ca_astro"

Everything is checked before any work: an unknown key, parameter or variable, an impossible
distribution or one whose support leaves the parameter's allowed range is a
:class:`~ngvu_torch.errors.ConfigError` naming the file, the key and the value.
"""

from __future__ import annotations

import hashlib
import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import torch

from ..backend import DTYPES, parse_device, parse_dtype
from ..errors import ConfigError
from ..models import RunRequest, get_model
from ..outputs import check_out_path
from ..params import load_params
from ..params.loader import ParamSet
from .qoi import QoI, parse_qoi
from ..simulation import record_grid, record_times, resolve_compile
from .sampling import SAMPLERS, Distribution, parse_distribution

_TOP = {"model", "preset", "duration_s", "dt_ms", "n_units", "members", "seed", "chunk_size", "device",
        "dtype", "out", "compile", "options", "set", "inputs", "record", "sampler", "params", "qoi"}
_RECORD = {"variables", "dt_ms"}
_SAMPLER = {"method", "scramble", "second_order", "base_samples", "replicates"}
LAYOUT_KEYS = ("chunk_size", "out")  # how a run is laid out, not what it computes (not hashed)


@dataclass(frozen=True)
class ParamSpec:
    """One uncertain parameter: dotted name, distribution, per member or per unit, unit string."""

    name: str
    dist: Distribution
    per: str
    unit: str


@dataclass(frozen=True)
class EnsembleSpec:
    """A validated ensemble: everything the runner, the store and the workers need."""

    path: str
    model: str
    preset: str
    duration_s: float
    dt_ms: float | None
    n_units: int
    members: int
    seed: int
    chunk_size: int
    device: str
    dtype: str
    out: str
    fixed: dict[str, float]
    inputs: dict[str, tuple[float, ...]]  # name -> one value per unit
    record: tuple[str, ...]
    record_dt_ms: float
    sampler: str
    scramble: bool
    second_order: bool
    params: tuple[ParamSpec, ...]
    qois: tuple[QoI, ...]
    replicates: int = 1  # members per parameter point (consecutive members, own noise each)
    compile: bool = False  # resolved from "auto" | true | false
    options: dict = field(default_factory=dict)  # model options, validated by the model
    resolved_params: dict = field(repr=False, default_factory=dict)

    @property
    def torch_dtype(self) -> torch.dtype:
        return DTYPES[self.dtype]

    @property
    def n_chunks(self) -> int:
        return -(-self.members // self.chunk_size)

    def chunk(self, i: int) -> slice:
        """Member range of chunk ``i`` (global ids)."""
        return slice(i * self.chunk_size, min(self.members, (i + 1) * self.chunk_size))

    def member_params(self) -> tuple[ParamSpec, ...]:
        return tuple(p for p in self.params if p.per == "member")

    def unit_params(self) -> tuple[ParamSpec, ...]:
        return tuple(p for p in self.params if p.per == "unit")

    def model_variables(self) -> tuple[str, ...]:
        """Variables the model must record: the stored ones and those the QoIs read."""
        return tuple(dict.fromkeys(list(self.record) + [q.variable for q in self.qois if q.variable]))

    def resolved(self) -> dict:
        """Plain-data spec with every default filled in (stored in the output's attributes)."""
        return {
            "model": self.model, "preset": self.preset, "duration_s": self.duration_s, "dt_ms": self.dt_ms,
            "n_units": self.n_units, "members": self.members, "seed": self.seed, "device": self.device,
            "dtype": self.dtype, "chunk_size": self.chunk_size, "out": self.out, "compile": self.compile,
            "options": dict(self.options), "set": dict(self.fixed),
            "inputs": {k: list(v) for k, v in self.inputs.items()},
            "record": {"variables": list(self.record), "dt_ms": self.record_dt_ms},
            "sampler": {"method": self.sampler, "scramble": self.scramble, "second_order": self.second_order,
                        "replicates": self.replicates},
            "params": {p.name: {**p.dist.as_dict(), "per": p.per, "unit": p.unit} for p in self.params},
            "qoi": {q.name: q.as_dict() for q in self.qois},
            "parameter_values": self.resolved_params,
        }

    def science(self) -> dict:
        """The resolved spec without layout keys: what determines the results bitwise."""
        return {k: v for k, v in self.resolved().items() if k not in LAYOUT_KEYS}

    def hash(self) -> str:
        """sha256 of :meth:`science`: a store made by another spec is refused on resume."""
        text = json.dumps(self.science(), sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()

    def load(self) -> tuple[object, ParamSet]:
        """The model object and the fixed-value parameter set."""
        model = get_model(self.model)
        return model, load_params(model.submodels, self.preset, self.fixed)


def _check_keys(table: dict, allowed: set, where: str) -> None:
    extra = sorted(set(table) - allowed)
    if extra:
        raise ConfigError(f"{where}: unknown key {extra[0]!r} (= {table[extra[0]]!r}); allowed: "
                          f"{', '.join(sorted(allowed))}")


def _get(table: dict, key: str, kind, where: str, default=None, required: bool = False):
    if key not in table:
        if required:
            raise ConfigError(f"{where}: missing required key {key!r}")
        return default
    v = table[key]
    kinds = kind if isinstance(kind, tuple) else (kind,)
    ok = isinstance(v, kinds) and not (isinstance(v, bool) and bool not in kinds)
    if not ok:
        names = kind.__name__ if isinstance(kind, type) else " or ".join(k.__name__ for k in kind)
        raise ConfigError(f"{where}: {key} = {v!r} must be {names}")
    return v


def _positive(v, key: str, where: str, integer: bool = False):
    if v is None:
        return None
    if not (math.isfinite(v) and v > 0):
        raise ConfigError(f"{where}: {key} = {v!r} must be positive")
    return int(v) if integer else float(v)


def load_spec(source, *, members: int | None = None, chunk_size: int | None = None, out: str | None = None,
              device: str | None = None, dtype: str | None = None, compile=None) -> EnsembleSpec:
    """Read and validate a spec: a TOML file path or a dict of the same keys; keyword arguments are
    command-line overrides (None: from the spec)."""
    if isinstance(source, dict):
        doc, path = source, Path(str(source.get("out", "ensemble.zarr"))).with_suffix(".toml")
        w = "spec"
    else:
        path = Path(source)
        try:
            with open(path, "rb") as f:
                doc = tomllib.load(f)
        except FileNotFoundError:
            raise ConfigError(f"{path}: spec file not found") from None
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{path}: not valid TOML ({e})") from None
        w = str(path)
    _check_keys(doc, _TOP, w)

    model_name = _get(doc, "model", str, w, required=True)
    try:
        model = get_model(model_name)
    except ConfigError as e:
        raise ConfigError(f"{w}: model: {e}") from None
    preset = _get(doc, "preset", str, w, "paper")
    if preset not in model.presets:
        raise ConfigError(f"{w}: preset = {preset!r}; model {model_name} allows {', '.join(model.presets)}")
    fixed = _get(doc, "set", dict, w, {})
    try:
        params = load_params(model.submodels, preset, fixed)
    except ConfigError as e:
        raise ConfigError(f"{w}: [set]: {e}") from None

    duration = _positive(_get(doc, "duration_s", (int, float), w, required=True), "duration_s", w)
    dt_ms = _positive(_get(doc, "dt_ms", (int, float), w), "dt_ms", w)
    n_units = _positive(_get(doc, "n_units", int, w, 1), "n_units", w, integer=True)
    seed = _get(doc, "seed", int, w, 0)
    if seed < 0:
        raise ConfigError(f"{w}: seed = {seed!r} must be >= 0")
    dtype = dtype if dtype is not None else _get(doc, "dtype", str, w, "float64")
    try:
        parse_dtype(dtype)
        device = parse_device(device if device is not None else _get(doc, "device", str, w, "cpu"))
    except ConfigError as e:
        raise ConfigError(f"{w}: {e}") from None
    try:
        options = model.parse_options(dict(_get(doc, "options", dict, w, {})))
    except ConfigError as e:
        raise ConfigError(f"{w}: [options]: {e}") from None

    inputs = _inputs(_get(doc, "inputs", dict, w, {}), model, n_units, f"{w}: [inputs]")

    rec = _get(doc, "record", dict, w, {})
    _check_keys(rec, _RECORD, f"{w}: [record]")
    record = _get(rec, "variables", list, f"{w}: [record]", [])
    record_dt = _positive(_get(rec, "dt_ms", (int, float), f"{w}: [record]", 10.0), "dt_ms", f"{w}: [record]")
    for v in record:
        if v not in model.variables:
            raise ConfigError(f"{w}: [record] variables: unknown variable {v!r} of model {model_name}; "
                              f"allowed: {', '.join(model.variables)}")
        _per_axis(model, v, options, f"{w}: [record] variables")
    if len(set(record)) != len(record):
        raise ConfigError(f"{w}: [record] variables = {record!r} lists a variable twice")
    if dt_ms is not None and record_dt < dt_ms:
        raise ConfigError(f"{w}: [record] dt_ms = {record_dt!r} is below the step dt_ms = {dt_ms!r}")

    samp = _get(doc, "sampler", dict, w, {})
    sw = f"{w}: [sampler]"
    _check_keys(samp, _SAMPLER, sw)
    method = _get(samp, "method", str, sw, "montecarlo")
    if method not in SAMPLERS:
        raise ConfigError(f"{sw}: method = {method!r}; allowed: {', '.join(SAMPLERS)}")
    scramble = _get(samp, "scramble", bool, sw, True)
    second_order = _get(samp, "second_order", bool, sw, True)
    base = _get(samp, "base_samples", int, sw)
    if base is not None and method != "saltelli":
        raise ConfigError(f"{sw}: base_samples = {base!r} applies to method = 'saltelli' only")
    replicates = _positive(_get(samp, "replicates", int, sw, 1), "replicates", sw, integer=True)

    pspecs = []
    known = set(params)  # (ParamSet's ``in`` raises ConfigError for an unknown name)
    ptab = _get(doc, "params", dict, w, {})
    for name, table in ptab.items():
        pw = f"{w}: [params.{name!r}]"
        if name not in known:
            raise ConfigError(f"{pw}: {params._unknown(name, 'parameter')}")
        if name in fixed:
            raise ConfigError(f"{pw}: {name} is also fixed in [set]; give it one or the other")
        if not isinstance(table, dict):
            raise ConfigError(f"{pw}: must be a table with dist = ... ")
        per = table.get("per", "member")
        if per not in ("member", "unit"):
            raise ConfigError(f"{pw}: per = {per!r}; allowed: member, unit")
        dist = parse_distribution({k: v for k, v in table.items() if k != "per"}, pw)
        p = params[name]
        lo, hi = dist.support()
        if (lo < p.lo and p.lo > -1e308) or (hi > p.hi and p.hi < 1e308):  # 1e308 stands for inf
            raise ConfigError(f"{pw}: {dist.describe()} has support [{lo:g}, {hi:g}] {p.unit}, outside the "
                              f"allowed range of {name}: [{p.lo:g}, {p.hi:g}] {p.unit}"
                              + ("; use truncnormal" if dist.kind in ("normal", "lognormal") else ""))
        pspecs.append(ParamSpec(name, dist, per, p.unit))
    if method == "saltelli":
        if not pspecs:
            raise ConfigError(f"{sw}: method = 'saltelli' needs at least one entry in [params]")
        if any(p.per == "unit" for p in pspecs):
            raise ConfigError(f"{sw}: method = 'saltelli' takes per-member parameters only (per = 'unit' found)")

    if members is not None:  # --members replaces both members and sampler.base_samples
        base = None
    else:
        members = _get(doc, "members", int, w)
    if members is not None and replicates > 1:
        if not (isinstance(members, int) and members > 0 and members % replicates == 0):
            raise ConfigError(f"{w}: members = {members!r} is not a positive multiple of sampler.replicates = "
                              f"{replicates}")
        members //= replicates  # the parameter points
    members = _members(method, members, base, len(pspecs), second_order, w) * replicates
    chunk_size = chunk_size if chunk_size is not None else _get(doc, "chunk_size", int, w, min(members, 256))
    chunk_size = _positive(chunk_size, "chunk_size", w, integer=True)

    qois = []
    qtab = _get(doc, "qoi", dict, w, {})
    taken = set(record) | {"status", "sample", "unit_sample", "chunk_complete"}
    for name, table in qtab.items():
        qw = f"{w}: [qoi.{name}]"
        if name in taken:
            raise ConfigError(f"{qw}: name {name!r} is already used by a stored variable")
        if not isinstance(table, dict):
            raise ConfigError(f"{qw}: must be a table with kind = ...")
        qois.append(parse_qoi(name, table, model, duration, qw, n_units))
        _per_axis(model, qois[-1].variable, options, f"{qw} variable", qois[-1].case)

    times = record_times(duration, record_dt)
    if not times.size:
        raise ConfigError(f"{w}: [record] dt_ms = {record_dt!r} is longer than duration_s = {duration!r}")
    for q in qois:
        for key, win in (("window_s", q.window_s), ("baseline_s", q.baseline_s)):
            if win is not None and not ((times >= win[0] - 1e-12) & (times <= win[1] + 1e-12)).any():
                raise ConfigError(f"{w}: [qoi.{q.name}] {key} = {list(win)!r} holds no record time "
                                  f"(every {record_dt:g} ms)")
    out = out if out is not None else _get(doc, "out", str, w, f"{path.stem}.zarr")
    out = str(check_out_path(out).resolve())  # absolute: dask workers may run elsewhere
    compile = compile if compile is not None else _get(doc, "compile", (str, bool), w, "auto")
    read = tuple(dict.fromkeys(list(record) + [q.variable for q in qois]))  # what the model records
    per: dict[str, dict] = {"member": {}, "unit": {}}
    for p in pspecs:  # the sampled parameters at their nominal values: their names for the model's checks
        v = params.value(p.name)
        per[p.per][p.name] = torch.full((1,) if p.per == "member" else (1, n_units), v, dtype=torch.float64)
    probe = RunRequest(member_ids=torch.arange(1), n_units=n_units, duration_s=duration, record=read,
                       record_dt_ms=record_dt, seed=seed, dt_ms=dt_ms, options=options, per_member=per["member"],
                       per_unit=per["unit"])
    if hasattr(model, "grain_ms"):  # the record grid against its step or coupling interval (a model with only
        try:                         # its own ``run`` keeps its grid to itself)
            record_grid(duration, record_dt, model.grain_ms(params, probe), getattr(model, "grain_name", "the step"))
        except ConfigError as e:
            raise ConfigError(f"{w}: [record] dt_ms = {record_dt!r}: {e}") from None
    try:
        model.check(params, probe)
    except ConfigError as e:
        raise ConfigError(f"{w}: {e}") from None
    try:
        compile = resolve_compile(compile, model, params, probe)
    except ConfigError as e:
        raise ConfigError(f"{w}: {e}") from None
    return EnsembleSpec(
        path=w, model=model_name, preset=preset, duration_s=duration, dt_ms=dt_ms, n_units=n_units,
        members=members, seed=seed, chunk_size=chunk_size, device=device, dtype=dtype, out=out,
        fixed={k: float(v) for k, v in fixed.items()}, inputs=inputs, record=tuple(record), record_dt_ms=record_dt,
        sampler=method, scramble=scramble, second_order=second_order, params=tuple(pspecs), qois=tuple(qois),
        replicates=replicates, compile=compile, options=options, resolved_params={k: v["value"] for k, v in params.resolved().items()},
    )


def _per_axis(model, name: str, options: dict, where: str, case: str | None = None) -> None:
    """An ensemble store and its QoIs keep (member, axis, time) variables only (with the parsed ``options``); a QoI
    with ``case`` reads one case of a (member, case, axis, time) variable."""
    if getattr(model, "axis", None) is None:
        return
    dims = model.variable_dims(name, options)
    if case is not None:
        if dims[:1] != ("case",):
            raise ConfigError(f"{where}: {name!r} has dims {dims} without a case (the run has no paired control); "
                              "case applies to a run with control = true")
        dims = dims[1:]
    if dims != (model.axis,):
        per_axis = [n for n in model.variables if model.variable_dims(n, options) == (model.axis,)]
        hint = "; or give the QoI case = 'stimulus' or 'control'" if dims[:1] == ("case",) else ""
        raise ConfigError(f"{where}: {name!r} has dims {dims}; an ensemble store keeps (member, {model.axis}, time) "
                          f"variables: {', '.join(per_axis)}{hint}")


def _inputs(table: dict, model, n_units: int, where: str) -> dict[str, tuple[float, ...]]:
    """Model inputs: a number (all units) or a list of ``n_units`` numbers, names checked if the model
    declares ``inputs``."""
    allowed = getattr(model, "inputs", None)
    out = {}
    for name, v in table.items():
        if allowed is not None and name not in allowed:
            raise ConfigError(f"{where}: unknown input {name!r} of model {model.name}; allowed: "
                              f"{', '.join(allowed) or 'none'}")
        values = v if isinstance(v, list) else [v] * n_units
        ok = len(values) == n_units and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                            and math.isfinite(x) for x in values)
        if not ok:
            raise ConfigError(f"{where}: {name} = {v!r} must be a number or a list of n_units = {n_units} numbers")
        out[name] = tuple(float(x) for x in values)
    return out


def _members(method: str, members, base, d: int, second_order: bool, where: str) -> int:
    """Ensemble size; Sobol designs need powers of two, Saltelli designs N (2D + 2) rows (N (D + 2))."""
    if method == "saltelli":
        per_base = 2 * d + 2 if second_order else d + 2
        if members is None and base is None:
            raise ConfigError(f"{where}: method = 'saltelli' needs members or sampler.base_samples")
        if members is not None:
            if members % per_base:
                raise ConfigError(f"{where}: members = {members!r} is not a multiple of "
                                  f"{'2D + 2' if second_order else 'D + 2'} = {per_base} (D = {d})")
            if base is not None and base * per_base != members:
                raise ConfigError(f"{where}: members = {members} does not equal base_samples x {per_base} = "
                                  f"{base * per_base}")
            base = members // per_base
        if base < 1 or base & (base - 1):
            raise ConfigError(f"{where}: Saltelli base sample count N = {base!r} must be a power of two")
        return base * per_base
    if members is None:
        raise ConfigError(f"{where}: missing required key 'members'")
    members = _positive(members, "members", where, integer=True)
    if method == "sobol" and members & (members - 1):
        raise ConfigError(f"{where}: members = {members} must be a power of two for method = 'sobol' "
                          "(balance of Sobol' points)")
    return members


__all__ = ["EnsembleSpec", "ParamSpec", "load_spec"]
