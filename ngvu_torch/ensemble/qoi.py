"""Quantities of interest: reductions of recorded trajectories, computed on the run's device.

A QoI reads one recorded variable x(t_k) ``[members, n_units, n_time]`` over the records whose time
lies in a window [t0, t1] (default: the whole run) and gives one value per unit ``(member, unit)``;
``per = "member"`` averages that over the member's units ``(member,)``, or over the units listed in
``select`` (indices on the model's unit axis, e.g. the activated segments of a coupled run: a region's
response). With a paired control (model option ``control``) a variable has a ``case`` dim; ``case = "stimulus"``
or ``"control"`` reads that case (the responses against the control have none). Kinds:

==================  =====================================================  =============
kind                value                                                  units
==================  =====================================================  =============
max / min           max_t x, min_t x (peak radius, ...)                    units of x
mean                (1/n) sum_t x (mean radius, mean astrocyte Ca, ...)    units of x
std                 population standard deviation over t                   units of x
final               x at the last record time in the window                units of x
time_of_max         time of the first maximum (time to peak)               s
dilation_percent    100 (max_window x - mean_baseline x) / mean_baseline x  %
change              mean_window x - mean_baseline x (flow or pO2 change)   units of x
event_rate          sum_t x / (n dt_rec) for x = events per record interval  1/s
                    (release rate from ``release_events_glu``, ...)
==================  =====================================================  =============
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..errors import ConfigError
from ..models import CASES

KINDS = ("max", "min", "mean", "std", "final", "time_of_max", "dilation_percent", "change", "event_rate")
BASELINE_KINDS = ("dilation_percent", "change")  # kinds that compare the window with a baseline window
_KEYS = {"kind", "variable", "per", "select", "case", "window_s", "baseline_s", "long_name"}


@dataclass(frozen=True)
class QoI:
    name: str
    kind: str
    variable: str  # recorded variable read
    per: str  # "unit" -> (member, unit); "member" -> (member,), mean over units
    window_s: tuple[float, float] | None
    baseline_s: tuple[float, float] | None
    units: str
    long_name: str
    select: tuple[int, ...] | None = None  # the units a per-member QoI averages over (None: all)
    case: str | None = None  # the case read of a variable with a case dim (a run with its paired control)

    def as_dict(self) -> dict:
        out = {"kind": self.kind, "variable": self.variable, "per": self.per,
               "window_s": self.window_s, "baseline_s": self.baseline_s, "units": self.units}
        return (out | ({"select": list(self.select)} if self.select is not None else {})
                | ({"case": self.case} if self.case is not None else {}))

    def dims(self) -> tuple[str, ...]:
        return ("member", "unit") if self.per == "unit" else ("member",)

    def compute(self, time_s: torch.Tensor, variables: dict[str, torch.Tensor], record_dt_s: float) -> torch.Tensor:
        """The QoI of one chunk: ``[members, n_units]`` or ``[members]``."""
        full = variables[self.variable]
        if self.case is not None:  # [members, case, units, time]
            full = full[:, CASES.index(self.case)]
        if self.select is not None:
            full = full[:, list(self.select)]
        x, t = _window(full, time_s, self.window_s)
        if self.kind == "max":
            q = x.amax(dim=-1)
        elif self.kind == "min":
            q = x.amin(dim=-1)
        elif self.kind == "mean":
            q = x.mean(dim=-1)
        elif self.kind == "std":
            q = x.std(dim=-1, correction=0)
        elif self.kind == "final":
            q = x[..., -1]
        elif self.kind == "time_of_max":
            q = t[x.argmax(dim=-1)]
        elif self.kind == "event_rate":
            q = x.sum(dim=-1) / (x.shape[-1] * record_dt_s)
        else:  # dilation_percent, change
            base = _window(full, time_s, self.baseline_s)[0].mean(dim=-1)
            q = 100.0 * (x.amax(dim=-1) - base) / base if self.kind == "dilation_percent" else x.mean(dim=-1) - base
        return q.mean(dim=1) if self.per == "member" else q


def _window(x: torch.Tensor, t: torch.Tensor, window) -> tuple[torch.Tensor, torch.Tensor]:
    if window is None:
        return x, t
    keep = (t >= window[0] - 1e-12) & (t <= window[1] + 1e-12)
    return x[..., keep], t[keep]


def _interval(table: dict, key: str, duration_s: float, where: str):
    if key not in table:
        return None
    v = table[key]
    ok = isinstance(v, list) and len(v) == 2 and all(isinstance(a, (int, float)) and not isinstance(a, bool)
                                                      for a in v)
    if not ok or not (0.0 <= v[0] < v[1] <= duration_s):
        raise ConfigError(f"{where}: {key} = {v!r} must be [t0, t1] with 0 <= t0 < t1 <= duration_s = "
                          f"{duration_s:g}")
    return float(v[0]), float(v[1])


def parse_qoi(name: str, table: dict, model, duration_s: float, where: str, n_units: int) -> QoI:
    """Validate one ``[qoi.<name>]`` table against the model's variables and its ``n_units`` units."""
    extra = sorted(set(table) - _KEYS)
    if extra:
        raise ConfigError(f"{where}: unknown key {extra[0]!r}; allowed: {', '.join(sorted(_KEYS))}")
    kind = table.get("kind")
    if kind not in KINDS:
        raise ConfigError(f"{where}: kind = {kind!r}; allowed: {', '.join(KINDS)}")
    per = table.get("per", "unit")
    if per not in ("unit", "member"):
        raise ConfigError(f"{where}: per = {per!r}; allowed: unit, member")
    select = table.get("select")
    if select is not None:
        ok = (isinstance(select, list) and select and all(isinstance(i, int) and not isinstance(i, bool) for i in select)
              and len(set(select)) == len(select) and all(0 <= i < n_units for i in select))
        if not ok:
            raise ConfigError(f"{where}: select = {select!r}; allowed: a non-empty list of distinct unit indices in "
                              f"0 .. {n_units - 1} (n_units = {n_units})")
        if per != "member":
            raise ConfigError(f"{where}: select = {select!r} needs per = 'member' (the mean over the selected units)")
        select = tuple(select)
    case = table.get("case")
    if case is not None and case not in CASES:
        raise ConfigError(f"{where}: case = {case!r}; allowed: {', '.join(CASES)}")
    window = _interval(table, "window_s", duration_s, where)
    baseline = _interval(table, "baseline_s", duration_s, where)
    variable = table.get("variable")
    if variable not in model.variables:
        raise ConfigError(f"{where}: variable = {variable!r} is not a variable of model {model.name}; "
                          f"allowed: {', '.join(model.variables)}")
    if (kind in BASELINE_KINDS) != (baseline is not None):
        raise ConfigError(f"{where}: baseline_s = {table.get('baseline_s')!r}: kinds {', '.join(BASELINE_KINDS)} "
                          "need baseline_s, other kinds take none")
    vunits, vlong = model.variables[variable]
    units = {"time_of_max": "s", "dilation_percent": "%", "event_rate": "1/s"}.get(kind, vunits)
    long = f"{kind} of {vlong}" + (f" ({case} case)" if case else "")
    if per == "member":
        long += f" (mean over units {', '.join(map(str, select))})" if select else " (mean over units)"
    return QoI(name, kind, variable, per, window, baseline, units, table.get("long_name", long), select, case)
