"""The driver protocol every model offers, and the registry of models.

A *member* is one realisation (parameters, noise seed); its second axis is the model's ``axis``:
``unit`` (0D NGVU units; one per capillary segment), ``segment`` (the capillary network) or
``vessel`` (the arterial network). For the cell models the batch index is
``member * n_units + unit``. Random numbers depend on (seed, global member id, unit, step, stream)
only, so a member's trajectory does not depend on which chunk, batch position or worker computes it.

A driver is stateful in the way a solver is: :meth:`Driver.init` builds the batched state for a
:class:`RunRequest`, :meth:`Driver.advance` moves it forward by a duration with the inputs of that
interval, :meth:`Driver.observe` reports named observables (units in :attr:`Driver.variables`) and
:meth:`Driver.status` gives the per-member status codes (:mod:`ngvu_torch.integrate.status`).
:func:`ngvu_torch.simulation.run` records any driver on a time grid; the coupled loop advances
several drivers once per heartbeat. Quantities that a step sums (release events) are named
observables of the last :meth:`Driver.advance`, never positions in a tuple.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Protocol

import torch

from .errors import ConfigError


CASES = ("stimulus", "control")  # the ``case`` dim of a run with its paired control (``control = true``)


def by_case(x: torch.Tensor, cases: int) -> torch.Tensor:
    """A batch of ``cases`` copies of the members, ``[cases * M, ...]`` -> ``[M, cases, ...]`` (unchanged for 1)."""
    return x if cases == 1 else x.reshape(cases, -1, *x.shape[1:]).transpose(0, 1)


def case_status(code: torch.Tensor, cases: int) -> torch.Tensor:
    """Per-member status ``[M]`` from ``[cases * M]``: the merge of its cases (:func:`~ngvu_torch.integrate.status.merge`)."""
    from .integrate import status as st

    m = code.shape[0] // cases
    out = code[:m]
    for c in range(1, cases):
        out = st.merge(out, code[c * m:(c + 1) * m])
    return out


def add_responses(out: dict, names, responses: dict) -> dict:
    """``out`` with each response of ``names`` (``responses``: name -> (observable, variable, formula)) computed from
    its variable ``[M, case, ...]``: the stimulus case (0) against the control (1)."""
    for n in names:
        if n in responses:
            _, var, how = responses[n]
            out[n] = how(out[var][:, 0], out[var][:, 1])
    return out


class Observable(NamedTuple):
    """A recordable quantity or input: its units and long name. Its dims after ``member`` are
    ``(driver.axis,)`` unless the driver's ``dims`` says otherwise (``time`` is appended by the recorder)."""

    units: str
    long_name: str


@dataclass
class RunRequest:
    """What to simulate for one batch of members."""

    member_ids: torch.Tensor  # int64 [members], global ids (RNG counters)
    n_units: int
    duration_s: float
    record: tuple[str, ...]  # variable names to record
    record_dt_ms: float
    seed: int = 0
    dt_ms: float | None = None  # None: the model's production step
    per_member: dict[str, torch.Tensor] = field(default_factory=dict)  # dotted name -> [members]
    per_unit: dict[str, torch.Tensor] = field(default_factory=dict)  # dotted name -> [members, n_units]
    inputs: dict[str, torch.Tensor] = field(default_factory=dict)  # model inputs (e.g. radius_um) [members, n_units]
    device: str = "cpu"
    dtype: torch.dtype = torch.float64
    progress: bool = False
    options: dict[str, Any] = field(default_factory=dict)  # model options (validated by the driver)
    compile: bool = False
    network: Any = None  # the resolved network of the drivers that take one (``layout``), else None
    unit_offset: int = 0  # global index of the first unit: a part of a run split by unit (ngvu_torch.workers)

    @property
    def members(self) -> int:
        return self.member_ids.numel()


@dataclass
class RunResult:
    """Recorded variables ``[members, *dims, n_time]``, times (s), statuses ``[members]`` (int8)."""

    time_s: torch.Tensor
    variables: dict[str, torch.Tensor]
    status: torch.Tensor
    extra: dict = field(default_factory=dict)  # driver.extras(state): name -> (dims, data, units, long_name)
    extra_coords: dict = field(default_factory=dict)  # coords of the extras' own dims
    attrs: dict = field(default_factory=dict)  # driver.run_attrs(): facts of the run for the dataset attributes


class Driver(Protocol):
    name: str
    axis: str  # the dim after member: unit | segment | vessel
    submodels: tuple[str, ...]  # packaged parameter files it reads
    presets: tuple[str, ...]
    variables: dict[str, Observable]  # recordable name -> (units, long name)
    inputs: dict[str, Observable]  # accepted inputs, each [members, n_axis] (a scalar or [n_axis] broadcasts)
    dims: dict[str, tuple[str, ...]]  # dims after member of the observables that are not (axis,)

    def grain_ms(self, params, request: RunRequest) -> float:
        """The interval (ms) that every advance and record interval must be a multiple of."""

    def auto_compile(self, params, request: RunRequest) -> bool:
        """Whether ``compile="auto"`` compiles this run (``request.duration_s`` long)."""

    def init(self, params, request: RunRequest) -> Any:
        """The batched state at t = 0 (inputs of the request are the initial/default inputs)."""

    def advance(self, state, duration_s: float, inputs: dict[str, torch.Tensor] | None = None) -> Any:
        """The state ``duration_s`` later, with ``inputs`` (``[members, n_axis]``) held over the interval."""

    def observe(self, state, names) -> dict[str, torch.Tensor]:
        """Observables ``[members, *dims]`` (output units) of the current state."""

    def status(self, state) -> torch.Tensor:
        """Per-member status codes ``[members]`` (int8)."""


class DriverBase:
    """Shared parts of the drivers: building and checking a request (:meth:`request`), ``run`` (record a
    request on its grid), record checks and dims. A driver sets ``name``, ``axis``, ``submodels``,
    ``presets``, ``variables``, ``inputs``, ``record_dt_ms`` (default record interval) and implements
    ``grain_ms``, ``init``, ``advance``, ``observe``, ``status``; ``layout`` and ``parse_options`` where
    it takes a network or options."""

    dims: dict[str, tuple[str, ...]] = {}
    inputs: dict[str, Observable] = {}
    input_dims: dict[str, tuple[()]] = {}  # inputs given per member (dims ()) instead of per axis entry
    grain_name = "the step"

    def variable_dims(self, name: str, options: dict | None = None) -> tuple[str, ...]:
        """Dims of observable ``name`` after ``member`` (without ``time``), for the parsed ``options``."""
        return self.dims.get(name, (self.axis,))

    def check(self, params, request: RunRequest) -> None:
        """Checks of ``request`` that need the model's options (a recorded variable against them, ...), made
        before any work; none by default."""

    def default_record(self, params) -> tuple[str, ...]:
        return tuple(self.variables)

    def auto_compile(self, params, request: RunRequest) -> bool:
        return False

    def layout(self, n_units: int | None, network, inputs: dict) -> tuple[int, dict, Any]:
        """``(entries along the axis, inputs, resolved network)`` from ``n_units``/``network`` (this driver:
        ``n_units`` only, no network)."""
        if network is not None:
            raise ConfigError(f"network: model {self.name} takes no network")
        n = 1 if n_units is None else n_units
        if not (isinstance(n, int) and not isinstance(n, bool) and n >= 1):
            raise ConfigError(f"n_units = {n!r}: must be an integer >= 1")
        return n, inputs, None

    def parse_options(self, options: dict) -> dict:
        """Validated model options (this driver: none)."""
        if options:
            raise ConfigError(f"options: model {self.name} takes no options (got {', '.join(options)})")
        return {}

    def check_option_names(self, options: dict, allowed) -> None:
        unknown = sorted(set(options) - set(allowed))
        if unknown:
            raise ConfigError(f"options: unknown option(s) {', '.join(unknown)} of model {self.name}; allowed: "
                              f"{', '.join(allowed)}")

    def request(self, params, *, member_ids: torch.Tensor, duration_s: float, record, n_units=None, network=None,
                record_dt_ms=None, per_member=None, per_unit=None, inputs=None, seed: int = 0,
                dtype=torch.float64, device="cpu", progress=False, options=None, dt_ms=None) -> RunRequest:
        """A checked :class:`RunRequest`: record names, parameter names and shapes, input names and shapes,
        options; each error names the field, the value and what is allowed."""
        n, inputs, network = self.layout(n_units, network, dict(inputs or {}))
        m = member_ids.numel()
        self.check_record(record)
        if not (isinstance(seed, int) and not isinstance(seed, bool) and seed >= 0):
            raise ConfigError(f"seed = {seed!r}: must be an integer >= 0")
        known = set(params)
        cols = {}
        for what, table, shape in (("per_member", per_member or {}, (m,)), ("per_unit", per_unit or {}, (m, n))):
            for name, v in table.items():
                if name not in known:
                    raise ConfigError(f"{what}: {params._unknown(name, 'parameter')}")
                t = torch.as_tensor(v, dtype=torch.float64)
                if tuple(t.shape) != shape:
                    raise ConfigError(f"{what}[{name!r}]: shape {tuple(t.shape)}; allowed: {shape} "
                                      f"({m} members{'' if what == 'per_member' else f' x {n} {self.axis}s'})")
                for x in t.reshape(-1).unique().tolist():
                    params[name].check(x, f"{what}[{name!r}]")
                cols.setdefault(what, {})[name] = t
        return RunRequest(
            member_ids=member_ids, n_units=n, duration_s=duration_s, record=tuple(record),
            record_dt_ms=self.record_dt_ms if record_dt_ms is None else record_dt_ms, seed=seed, dt_ms=dt_ms,
            per_member=cols.get("per_member", {}), per_unit=cols.get("per_unit", {}),
            inputs=self.check_inputs(inputs, m, n), device=device, dtype=dtype, progress=progress,
            options=self.parse_options(dict(options or {})), network=network)

    def check_inputs(self, inputs: dict, members: int, n: int) -> dict[str, torch.Tensor]:
        """Inputs as float64 ``[members, n]`` tensors (a scalar or ``[n]`` broadcasts), or ``[members]`` for the
        per-member inputs of :attr:`input_dims`; names from :attr:`inputs`."""
        out = {}
        for name, v in (inputs or {}).items():
            if name not in self.inputs:
                raise ConfigError(f"inputs: unknown input {name!r} of model {self.name}; allowed: "
                                  f"{', '.join(self.inputs) or 'none'}")
            t = torch.as_tensor(v, dtype=torch.float64)
            if self.input_dims.get(name) == ():
                t = t.expand(members) if t.dim() == 0 else t
                if tuple(t.shape) != (members,):
                    raise ConfigError(f"inputs[{name!r}]: shape {tuple(t.shape)}; allowed: a scalar or ({members},), "
                                      "one value per member")
            else:
                if t.dim() == 0 or (t.dim() == 1 and t.numel() == n):
                    t = t.expand(members, n)
                if tuple(t.shape) != (members, n):
                    raise ConfigError(f"inputs[{name!r}]: shape {tuple(t.shape)}; allowed: a scalar, ({n},) or "
                                      f"({members}, {n}) for {members} members x {n} {self.axis}s")
            if not bool(torch.isfinite(t).all()):
                raise ConfigError(f"inputs[{name!r}]: non-finite value; allowed: finite {self.inputs[name].units}")
            out[name] = t
        return out

    def run(self, params, request: RunRequest, compile: bool | None = None, **options) -> RunResult:
        """Record ``request`` (``compile``/``options`` override the request's); see :func:`ngvu_torch.simulation.run`."""
        from .simulation import run

        if compile is not None:
            request.compile = compile
        if options:
            request.options = self.parse_options({**request.options, **options})
        return run(self, params, request)

    def check_record(self, names) -> None:
        unknown = [n for n in names if n not in self.variables]
        if unknown:
            raise ConfigError(f"record: unknown variable(s) {unknown} of model {self.name}; allowed: "
                              f"{', '.join(self.variables)}")
        if len(set(names)) != len(names):
            raise ConfigError(f"record = {list(names)!r} lists a variable twice")


_REGISTRY = {
    "synapse": "ngvu_torch.cell.synapse:SynapseModel",
    "unit": "ngvu_torch.cell.unit:UnitModel",
    "vascular": "ngvu_torch.cell.unit:VascularModel",
    "arterial": "ngvu_torch.arterial.driver:ArterialDriver",
    "capillary": "ngvu_torch.micro.driver:CapillaryDriver",
    "coupled": "ngvu_torch.coupled:CoupledModel",
}


def get_model(name: str):
    """The registered model ``name`` (``synapse``, ``unit``, ``vascular``, ``arterial``, ``capillary``, ``coupled``)."""
    if name not in _REGISTRY:
        raise ConfigError(f"unknown model {name!r}; allowed: {', '.join(sorted(_REGISTRY))}")
    mod, cls = _REGISTRY[name].split(":")
    return getattr(importlib.import_module(mod), cls)()
