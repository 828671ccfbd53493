"""Load, validate and override the packaged parameter files.

File format (``ngvu_torch/params/<submodel>.toml``): a ``[meta]`` table (``submodel``, ``units``,
``description``) and one table per parameter::

    [v_beta]
    value = 0.2
    unit = "uM/s"
    range = [0.0, 10.0]        # allowed closed interval (inf allowed as 1e308)
    source = "De Pitta et al. 2009, Table 1"
    meaning = "maximal PLCbeta rate"

A preset (``params/presets/<preset>.toml``) or a user file overrides values with tables named
``[<submodel>.<name>]`` holding ``value``, ``unit`` (must equal the packaged unit) and ``source``.
Command-line overrides are ``submodel.name=value`` strings. Every problem is a :class:`ConfigError`
naming the file, the field, the value and what is allowed, raised before any simulation work.
"""

from __future__ import annotations

import difflib
import math
import tomllib
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path
from typing import Iterable, Mapping

import torch

from ..errors import ConfigError

PACKAGE_DIR = resources.files("ngvu_torch.params")
_PARAM_KEYS = {"value", "unit", "range", "source", "meaning", "note"}
_OVERRIDE_KEYS = {"value", "unit", "source", "meaning", "note"}


@dataclass(frozen=True)
class Param:
    """One scalar parameter: value in ``unit``, allowed closed range, provenance."""

    name: str  # dotted: submodel.name
    value: float
    unit: str
    lo: float
    hi: float
    source: str
    meaning: str = ""

    def check(self, value: float, where: str) -> float:
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            raise ConfigError(f"{where}: {self.name} = {value!r} is not a number (unit {self.unit})")
        v = float(value)
        if not (math.isfinite(v) and self.lo <= v <= self.hi):
            raise ConfigError(
                f"{where}: {self.name} = {v!r} {self.unit} is outside the allowed range "
                f"[{self.lo:g}, {self.hi:g}] {self.unit}"
            )
        return v


def _read_toml(path) -> dict:
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML ({e})") from None


def _read_submodel(submodel: str) -> dict[str, Param]:
    path = PACKAGE_DIR / f"{submodel}.toml"
    if not path.is_file():
        known = sorted(p.name[:-5] for p in PACKAGE_DIR.iterdir() if p.name.endswith(".toml"))
        raise ConfigError(f"unknown sub-model {submodel!r}; packaged: {', '.join(known)}")
    doc = _read_toml(path)
    out = {}
    for key, entry in doc.items():
        if key == "meta":
            continue
        where = f"{path.name}: [{key}]"
        if not isinstance(entry, dict) or not {"value", "unit", "range", "source"} <= entry.keys():
            raise ConfigError(f"{where} needs value, unit, range and source")
        extra = entry.keys() - _PARAM_KEYS
        if extra:
            raise ConfigError(f"{where}: unknown key(s) {sorted(extra)}; allowed {sorted(_PARAM_KEYS)}")
        lo, hi = (float(x) for x in entry["range"])
        p = Param(f"{submodel}.{key}", 0.0, entry["unit"], lo, hi, entry["source"], entry.get("meaning", ""))
        out[key] = replace(p, value=p.check(entry["value"], where))
    return out


class ParamSet(Mapping[str, Param]):
    """Immutable, validated set of dotted parameters (``submodel.name`` -> :class:`Param`)."""

    def __init__(self, params: dict[str, Param], preset: str, origin: dict[str, str]):
        self._p = dict(params)
        self.preset = preset
        self.origin = dict(origin)  # name -> where its value came from (packaged/preset/file/cli)

    def __getitem__(self, name: str) -> Param:
        try:
            return self._p[name]
        except KeyError:
            raise ConfigError(self._unknown(name, "parameter")) from None

    def __contains__(self, name) -> bool:
        return name in self._p

    def __iter__(self):
        return iter(self._p)

    def __len__(self):
        return len(self._p)

    def _unknown(self, name: str, what: str) -> str:
        close = difflib.get_close_matches(name, self._p, n=3)
        hint = f"; did you mean {', '.join(close)}?" if close else ""
        return f"unknown {what} {name!r}{hint}"

    def value(self, name: str) -> float:
        return self[name].value

    def values(self, prefix: str) -> dict[str, float]:
        """Values of one sub-model, keyed by the short name."""
        n = len(prefix) + 1
        return {k[n:]: p.value for k, p in self._p.items() if k.startswith(prefix + ".")}

    def with_values(self, values: Mapping[str, float], where: str) -> "ParamSet":
        """A copy with ``values`` (dotted names) set; each is checked against its range."""
        new, origin = dict(self._p), dict(self.origin)
        for name, v in values.items():
            if name not in new:
                raise ConfigError(f"{where}: {self._unknown(name, 'parameter')}")
            new[name] = replace(new[name], value=new[name].check(v, where))
            origin[name] = where
        return ParamSet(new, self.preset, origin)

    def apply_file(self, path, where: str | None = None, only_loaded: bool = False) -> "ParamSet":
        """Apply an override file (preset or user) of ``[submodel.name]`` tables.

        ``only_loaded`` skips tables of sub-models that are not in this set (a preset covers the
        whole unit; a synapse-only run loads part of it).
        """
        where = where or str(path)
        doc = _read_toml(path)
        loaded = {k.split(".", 1)[0] for k in self._p}
        values, units = {}, {}
        for sub, table in doc.items():
            if sub == "meta" or (only_loaded and sub not in loaded):
                continue
            if not isinstance(table, dict):
                raise ConfigError(f"{where}: [{sub}] must be a table of parameters")
            for key, entry in table.items():
                name = f"{sub}.{key}"
                if name not in self._p:
                    raise ConfigError(f"{where}: {self._unknown(name, 'parameter')}")
                if not isinstance(entry, dict) or "value" not in entry or "unit" not in entry:
                    raise ConfigError(f"{where}: [{name}] needs value and unit")
                extra = entry.keys() - _OVERRIDE_KEYS
                if extra:
                    raise ConfigError(f"{where}: [{name}] unknown key(s) {sorted(extra)}")
                if entry["unit"] != self._p[name].unit:
                    raise ConfigError(
                        f"{where}: [{name}] unit {entry['unit']!r} is wrong; expected {self._p[name].unit!r}"
                    )
                values[name] = entry["value"]
                units[name] = entry.get("source", "")
        out = self.with_values(values, where)
        for name, src in units.items():
            if src:
                out._p[name] = replace(out._p[name], source=src)
        return out

    def table(self, names: Iterable[str], batch: int | None = None, per_member=None, *, dtype=torch.float64,
              device="cpu") -> torch.Tensor:
        """Parameter rows for the hot loop: ``[n_param, 1]`` shared or ``[n_param, batch]``.

        ``per_member`` maps dotted names to 1-D tensors/arrays of length ``batch`` that replace the
        shared value; each entry is range-checked.
        """
        names = list(names)
        rows = [torch.full((1,), self[n].value, dtype=dtype, device=device) for n in names]
        if per_member:
            if batch is None:
                raise ConfigError("per-member parameters need the batch size")
            for name, vals in per_member.items():
                p = self[name]
                t = torch.as_tensor(vals, dtype=dtype, device=device).reshape(-1)
                if t.numel() != batch:
                    raise ConfigError(f"per-member {name}: {t.numel()} values for a batch of {batch}")
                bad = ~torch.isfinite(t) | (t < p.lo) | (t > p.hi)
                if bool(bad.any()):
                    v = float(t[bad][0])
                    raise ConfigError(f"per-member {name} = {v!r} {p.unit} outside [{p.lo:g}, {p.hi:g}]")
                rows[names.index(name)] = t
            width = batch
            rows = [r.expand(width) if r.numel() == 1 else r for r in rows]
        return torch.stack(rows)

    def resolved(self) -> dict[str, dict]:
        """Plain-data description (value, unit, source, origin) for stored outputs."""
        return {k: {"value": p.value, "unit": p.unit, "source": p.source, "origin": self.origin[k]}
                for k, p in self._p.items()}


def parse_overrides(items: Iterable[str] | Mapping[str, float] | None) -> dict[str, float]:
    """``["astrocyte.v_beta=0.3", ...]`` -> ``{"astrocyte.v_beta": 0.3}`` (a mapping passes through); a
    name given twice is refused."""
    if not items:
        return {}
    if isinstance(items, Mapping):
        return dict(items)
    out = {}
    for item in items:
        name, sep, text = item.partition("=")
        name = name.strip()
        if not sep or "." not in name:
            raise ConfigError(f"--set {item!r}: expected SUBMODEL.NAME=VALUE, e.g. astrocyte.v_beta=0.3")
        if name in out:
            raise ConfigError(f"--set {item!r}: {name} is already set (to {out[name]!r}); give each name once")
        try:
            out[name] = float(text)
        except ValueError:
            raise ConfigError(f"--set {item!r}: value {text!r} is not a number") from None
    return out


def load_params(submodels: Iterable[str], preset: str = "paper", overrides=None, files=()) -> ParamSet:
    """Load the packaged sub-model files, apply a preset, user files and ``overrides`` in that order."""
    params, origin = {}, {}
    for sub in submodels:
        for key, p in _read_submodel(sub).items():
            params[p.name] = p
            origin[p.name] = "packaged"
    ps = ParamSet(params, preset, origin)
    preset_file = PACKAGE_DIR / "presets" / f"{preset}.toml"
    if preset != "paper":
        if not preset_file.is_file():
            known = ["paper"] + sorted(p.name[:-5] for p in (PACKAGE_DIR / "presets").iterdir()
                                       if p.name.endswith(".toml"))
            raise ConfigError(f"unknown preset {preset!r}; allowed: {', '.join(known)}")
        ps = ps.apply_file(preset_file, f"preset {preset}", only_loaded=True)
    for f in files:
        ps = ps.apply_file(Path(f))
    return ps.with_values(parse_overrides(overrides), "--set")
