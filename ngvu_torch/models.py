"""The protocol every batched model offers to the CLI and the ensemble layer, and the registry.

A *member* is one realisation (parameters, noise seed); a *unit* is one 0D NGVU (one capillary
segment). The batch index is ``member * n_units + unit``. Random numbers depend on
(seed, global member id, unit, step, stream) only, so a member's trajectory does not depend on which
chunk, batch position or worker computes it.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Protocol

import torch

from .errors import ConfigError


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


@dataclass
class RunResult:
    """Recorded variables ``[members, n_units, n_time]`` (float), times (s), statuses ``[members]`` (int8)."""

    time_s: torch.Tensor
    variables: dict[str, torch.Tensor]
    status: torch.Tensor


class BatchModel(Protocol):
    name: str
    submodels: tuple[str, ...]  # packaged parameter files it reads
    presets: tuple[str, ...]
    variables: dict[str, tuple[str, str]]  # recordable name -> (units, long name)

    def run(self, params, request: RunRequest) -> RunResult: ...


_REGISTRY = {"synapse": "ngvu_torch.cell.synapse:SynapseModel", "unit": "ngvu_torch.cell.unit:UnitModel"}


def get_model(name: str) -> BatchModel:
    """The registered model ``name`` (``synapse``, ``unit``)."""
    if name not in _REGISTRY:
        raise ConfigError(f"unknown model {name!r}; allowed: {', '.join(sorted(_REGISTRY))}")
    mod, cls = _REGISTRY[name].split(":")
    return getattr(importlib.import_module(mod), cls)()
