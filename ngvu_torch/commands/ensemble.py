"""``ngvu ensemble SPEC.toml``: run (or resume) a Monte Carlo / QMC / Saltelli ensemble into a zarr store."""

from __future__ import annotations

from ..ensemble.runner import run_ensemble
from ..backend import DTYPES
from ..ensemble.spec import load_spec
from ..errors import ConfigError

HELP = "run or resume an ensemble spec (ensembles/*.toml) into a zarr store"


def add_arguments(p) -> None:
    p.add_argument("spec", help="ensemble spec TOML file")
    p.add_argument("--out", help="output store (.zarr); default: the spec's out")
    p.add_argument("--members", type=int, help="ensemble size (overrides the spec)")
    p.add_argument("--chunk-size", type=int, help="members per batch and per store chunk")
    group = p.add_mutually_exclusive_group()
    group.add_argument("--workers", type=int, help="run chunks on a local dask cluster of N worker processes")
    group.add_argument("--scheduler", metavar="ADDR", help="run chunks on the dask cluster at ADDR")
    p.add_argument("--device", help="cpu, cuda or cuda:N (overrides the spec)")
    p.add_argument("--dtype", choices=tuple(DTYPES), help="floating-point type (overrides the spec)")
    p.add_argument("--compile", choices=("auto", "yes", "no"),
                   help="torch.compile the model (overrides the spec; auto: the rule of ngvu cell/synapse)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing store made by another spec")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args) -> int:
    if args.workers is not None and args.workers < 1:
        raise ConfigError(f"--workers {args.workers!r} must be >= 1")
    spec = load_spec(args.spec, members=args.members, chunk_size=args.chunk_size, out=args.out,
                     device=args.device, dtype=args.dtype, compile=args.compile)
    summary = run_ensemble(spec, overwrite=args.overwrite, progress=not args.no_progress,
                           workers=args.workers, scheduler=args.scheduler)
    print(summary.text())
    return 0
