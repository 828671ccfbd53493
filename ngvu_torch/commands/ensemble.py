"""``ngvu ensemble SPEC.toml``: run (or resume) a Monte Carlo / QMC / Saltelli ensemble into a zarr store."""

from __future__ import annotations

import torch

from ..ensemble.runner import run_ensemble
from ..backend import DTYPES
from ..ensemble.spec import load_spec
from ..errors import check_range
from ..models import RunRequest
from ..workers import check_workers, default_workers, expected_run_s

MAX_MEMBERS = 10**8  # --members: the design [members, params] is sampled in memory at once
HELP = "run or resume an ensemble spec (ensembles/*.toml) into a zarr store"


def add_arguments(p) -> None:
    p.add_argument("spec", help="ensemble spec TOML file")
    p.add_argument("--out", help="output store (.zarr); default: the spec's out")
    p.add_argument("--members", type=int, help="ensemble size (overrides the spec)")
    p.add_argument("--chunk-size", type=int, help="members per batch and per store chunk")
    group = p.add_mutually_exclusive_group()
    group.add_argument("--workers", type=int,
                       help="run chunks on a local dask cluster of N worker processes, 1 ... the cores; 1: in this "
                            "process (default: every core, at most one per chunk, where the run is long enough to pay "
                            "for starting them and dask.distributed is installed)")
    group.add_argument("--scheduler", metavar="ADDR", help="run chunks on the dask cluster at ADDR")
    p.add_argument("--device", help="cpu, cuda or cuda:N (overrides the spec)")
    p.add_argument("--dtype", choices=tuple(DTYPES), help="floating-point type (overrides the spec)")
    p.add_argument("--compile", choices=("auto", "yes", "no"),
                   help="torch.compile the model (overrides the spec; auto: the rule of ngvu cell/synapse)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing store written by ngvu-torch (e.g. of another spec; nothing else is "
                        "ever removed)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def default_ensemble_workers(spec) -> int:
    """Every core, at most one per chunk, where the whole run is expected to outlast starting the workers
    (:func:`ngvu_torch.workers.default_workers`, the model's measured costs) and dask.distributed is installed;
    else 1 (this process)."""
    try:
        import distributed  # noqa: F401
    except ModuleNotFoundError:
        return 1
    model, params = spec.load()
    chunk = spec.chunk(0)
    probe = RunRequest(member_ids=torch.arange(chunk.start, chunk.stop), n_units=spec.n_units,
                       duration_s=spec.duration_s, record=(), record_dt_ms=spec.record_dt_ms, seed=spec.seed,
                       dt_ms=spec.dt_ms, options=dict(spec.options), compile=spec.compile)
    per_chunk = expected_run_s(model, params, probe)
    return default_workers(spec.n_chunks, None if per_chunk is None else per_chunk * spec.n_chunks)


def run(args) -> int:
    if args.members is not None:
        check_range("--members", args.members, 1, MAX_MEMBERS, "(the sampled design is made in memory at once)")
    if args.chunk_size is not None:
        check_range("--chunk-size", args.chunk_size, 1, MAX_MEMBERS)
    if args.workers is not None:
        check_workers(args.workers)
    spec = load_spec(args.spec, members=args.members, chunk_size=args.chunk_size, out=args.out,
                     device=args.device, dtype=args.dtype, compile=args.compile)
    workers = args.workers if args.workers is not None or args.scheduler else default_ensemble_workers(spec)
    summary = run_ensemble(spec, overwrite=args.overwrite, progress=not args.no_progress,
                           workers=workers if workers != 1 else None, scheduler=args.scheduler)
    print(summary.text())
    return 0
