"""``ngvu synapse``: the batched quadripartite synapse (one member, N units) into a zarr store."""

from __future__ import annotations

import json

import numpy as np
import torch
import xarray as xr

from ..cell.synapse import SUBMODELS, VARIABLES, SynapseModel, options_for
from ..errors import ConfigError
from ..integrate import status
from ..models import RunRequest
from ..outputs import check_out_path, write_dataset
from ..params import load_params

HELP = "quadripartite synapse (HH boutons, release, spine, astrocyte) -> zarr (member, unit, time)"
DTYPES = {"float64": torch.float64, "float32": torch.float32}


def add_common(p, presets, duration: float) -> None:
    """Options shared by ``ngvu synapse`` and ``ngvu cell``."""
    p.add_argument("--units", type=int, default=1, help="units (default 1)")
    p.add_argument("--duration", type=float, default=duration, help=f"simulated seconds (default {duration})")
    p.add_argument("--preset", default="paper", help=f"{' | '.join(presets)} (default paper)")
    p.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    p.add_argument("--dt", type=float, help="synapse step in ms (default: paper 0.02, seed 0.01)")
    p.add_argument("--record-dt", type=float, default=1.0, help="record interval in ms (default 1)")
    p.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N (default cpu)")
    p.add_argument("--dtype", default="float64", help="float64 | float32 (default float64)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="parameter override by dotted name, e.g. astrocyte.v_beta=0.3 (repeatable)")
    p.add_argument("--compile", choices=("auto", "yes", "no"), default="auto",
                   help="torch.compile the step (auto: for runs of more than 1e5 steps)")
    p.add_argument("--out", required=True, help="output store PATH.zarr")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def check_common(args, presets) -> tuple[torch.dtype, str]:
    """Validate the shared options before any work; returns ``(dtype, device)``."""
    if args.preset not in presets:
        raise ConfigError(f"--preset {args.preset!r}: allowed {', '.join(presets)}")
    if args.units < 1:
        raise ConfigError(f"--units {args.units}: must be >= 1")
    if not args.duration > 0:
        raise ConfigError(f"--duration {args.duration}: must be > 0 s")
    if args.dtype not in DTYPES:
        raise ConfigError(f"--dtype {args.dtype!r}: allowed float64, float32")
    if not (args.device == "cpu" or args.device.startswith("cuda")):
        raise ConfigError(f"--device {args.device!r}: allowed cpu, cuda, cuda:N")
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"--device {args.device}: CUDA is not available on this machine")
    check_out_path(args.out)
    return DTYPES[args.dtype], args.device


def use_compile(args, n_steps: int) -> bool:
    return args.compile == "yes" or (args.compile == "auto" and n_steps > 100_000)


def to_dataset(result, variables: dict, params, extra_attrs: dict) -> xr.Dataset:
    """Result tensors -> xarray Dataset with dims (member, unit, time) and units attributes."""
    data = {}
    for name, v in result.variables.items():
        units, long_name = variables[name]
        data[name] = (("member", "unit", "time"), v.detach().cpu().double().numpy(),
                      {"units": units, "long_name": long_name})
    data["status"] = (("member",), result.status.cpu().numpy().astype(np.int8),
                      {"units": "1", "long_name": "status code", "flag_values": list(status.NAMES),
                       "flag_meanings": " ".join(status.NAMES.values())})
    coords = {"time": ("time", result.time_s.numpy(), {"units": "s", "long_name": "time"})}
    ds = xr.Dataset(data, coords=coords)
    ds.attrs.update({"preset": params.preset, "parameters": json.dumps(params.resolved(), sort_keys=True),
                     **extra_attrs})
    return ds


def run(args) -> int:
    model = SynapseModel()
    dtype, device = check_common(args, model.presets)
    params = load_params(SUBMODELS, args.preset, args.set)
    syn = model.build(params)
    dt = args.dt or syn.options.default_dt_ms
    syn.check_dt(dt)
    n_steps = int(round(args.duration * 1e3 / dt))
    request = RunRequest(member_ids=torch.arange(1), n_units=args.units, duration_s=args.duration,
                         record=tuple(VARIABLES), record_dt_ms=args.record_dt, seed=args.seed, dt_ms=dt,
                         device=device, dtype=dtype, progress=not args.no_progress)
    result = model.run(params, request, compile=use_compile(args, n_steps))
    config = {"command": "synapse", **{k: v for k, v in vars(args).items() if not k.startswith("_")},
              "dt_ms": dt, "options": vars(options_for(args.preset))}
    ds = to_dataset(result, VARIABLES, params, {"model": "synapse"})
    write_dataset(ds, args.out, config)
    n_bad = int((result.status != 0).sum())
    print(f"wrote {args.out}: {args.units} units, {args.duration} s, preset {args.preset}"
          + (f", {n_bad} member(s) failed" if n_bad else ""))
    return 0


def add_arguments(p) -> None:
    add_common(p, SynapseModel.presets, duration=1.0)
