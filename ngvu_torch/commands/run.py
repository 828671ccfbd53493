"""``ngvu run``: the coupled 3D-1D-0D model (:mod:`ngvu_torch.coupled`), the project's main job.

Default scenario: the synthetic brain99-like network that the project ships, the ``paper`` preset,
one member, a short run; ``--network brain99`` (after ``ngvu data fetch brain99``) and
``--duration 60`` give the paper scenario. Writes a zarr store and, with ``--plot``, the figures of
``ngvu figures`` next to it.
"""

from __future__ import annotations

import json

import numpy as np

from ..backend import DTYPES, parse_device, parse_dtype
from ..coupled import COUPLING_INPUTS, COUPLINGS, INFLOWS, OPTIONS, UNIT_KINDS, VARIABLES, parse_stimulus
from ..errors import ConfigError, check_range
from ..integrate import status as st
from ..micro.driver import OPTIONS as MICRO_DEFAULTS
from ..outputs import prepare_output, write_dataset
from ..params.loader import parse_overrides
from ..simulation import simulate
from ..workers import check_workers
from .synapse import add_stepping, stepping_options

HELP = "coupled 3D-1D-0D model: arterial inflow, capillary flow and oxygen, one NGVU unit per segment (zarr)"
MAX_MEMBERS = 4096
DEFAULT_DURATION_S = 4.0  # the quick start: under 3 min on a fresh 2-core machine, compile included


def add_arguments(p) -> None:
    p.add_argument("--network", default=OPTIONS["network"], metavar="PATH | brain99 | synthetic:SEED",
                   help="capillary network (default synthetic:0, shipped; brain99 after `ngvu data fetch brain99`)")
    p.add_argument("--duration", type=float, default=DEFAULT_DURATION_S,
                   help=f"simulated seconds (default {DEFAULT_DURATION_S:g}; the paper scenario: 60)")
    p.add_argument("--preset", default="paper", choices=("paper", "seed"), help="parameter preset (default paper)")
    p.add_argument("--members", type=int, default=1, help=f"stochastic members, 1 ... {MAX_MEMBERS} (default 1)")
    p.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    p.add_argument("--coupling", default="two-way", choices=COUPLINGS, help="two-way (default) or one-way (the "
                   "authors' pipeline: units on their default inputs, radii drive the flow)")
    p.add_argument("--coupling-dt", type=float, metavar="S", help="coupling interval in s (default the heart "
                   "period, 1 s; a multiple of 0.05 s and of the oxygen step)")
    p.add_argument("--coupling-inputs", choices=COUPLING_INPUTS, help="two-way: the units' pressure and shear "
                   "stress between the flow solves, linearized in the radii every 50-ms window (default) or held "
                   "over the interval (first order in it); docs/coupled.md")
    p.add_argument("--pulsatile", action="store_true", help="resolve the beat: the arterial waveform at the PICA "
                   "outlet in --substeps parts per beat")
    p.add_argument("--substeps", type=int, default=OPTIONS["substeps"], help="flow solves per beat with "
                   f"--pulsatile (default {OPTIONS['substeps']})")
    p.add_argument("--record", metavar="NAME,...", help="variables to store (default: the network variables); "
                   "unit variables (ca_astro, ca_smc, ...) are stored per segment")
    p.add_argument("--stimulus", metavar="SPEC", help="e.g. 'segments=0,3,7;rate_hz=20;start_s=1;duration_s=2' or "
                   "'sphere=75,80,70,30;neuron=glu;burst_n=3;burst_isi_ms=10' (um, s, Hz)")
    p.add_argument("--control", action="store_true", help="run the paired control (same random streams, no "
                   "stimulus) in the same batch: a case dimension in the store")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="parameter override by dotted name, e.g. astrocyte.v_beta=0.3 (repeatable)")
    p.add_argument("--units", default="full", choices=UNIT_KINDS, help="full NGVU units (default), the vascular "
                   "block alone (no synapse), or frozen radii")
    p.add_argument("--inflow", default="arterial", choices=INFLOWS, help="arterial (default: the periodic beat, "
                   "cached) or fixed (micro.q0)")
    p.add_argument("--no-calibrate", action="store_true", help="paper: skip the baseline calibration (the units "
                   "then rest at their segment radius at the baseline inputs and a fixed astrocytic Ca)")
    p.add_argument("--calibration", type=float, default=OPTIONS["calibration_s"], metavar="S",
                   help="calibration window in s (default: min(duration, 60))")
    p.add_argument("--calibration-feedback", type=int, default=OPTIONS["calibration_feedback"], metavar="N",
                   help="two-way: calibration replays with the flow fed back after the one at the baseline inputs "
                   f"(default {OPTIONS['calibration_feedback']}; 0: none; docs/coupled.md)")
    p.add_argument("--grid", type=int, default=32, help="tissue cells per side (default 32)")
    p.add_argument("--oxygen-dt", type=float, metavar="S", help="implicit-Euler oxygen step in s (default "
                   f"{MICRO_DEFAULTS['oxygen_dt_s']:g}; the coupling interval must be a multiple; docs/micro.md)")
    p.add_argument("--oxygen-preset", choices=("paper", "seed", "secomb"),
                   help="oxygen transport (default: the run's --preset; docs/micro.md)")
    p.add_argument("--dt", type=float, help="synapse step in ms (default: paper 0.02, seed 0.01)")
    add_stepping(p)
    p.add_argument("--compile", choices=("auto", "yes", "no"), default="auto", help="torch.compile the unit step")
    p.add_argument("--workers", type=int, help="processes the members are split across, 1 ... the cores (default: "
                   "every core, at most one per member, where the run is long enough to pay for starting them)")
    p.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N (default cpu)")
    p.add_argument("--dtype", default="float64", help=f"{' | '.join(DTYPES)} (default float64)")
    p.add_argument("--out", default="ngvu_run.zarr", help="output store PATH.zarr (default ngvu_run.zarr)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing store (and VTK series) written by ngvu-torch; nothing else is removed")
    p.add_argument("--plot", action="store_true", help="the figures of `ngvu figures` next to the store")
    p.add_argument("--vtk", metavar="DIR", help="ParaView series of member 0 (network and tissue) in DIR")
    p.add_argument("--vtk-every", type=float, default=OPTIONS["vtk_every_s"], metavar="S",
                   help="VTK interval in s (default 1)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def options(args) -> dict:
    """The coupled model's options from the command line."""
    opts = {"network": args.network, "coupling": args.coupling, "pulsatile": args.pulsatile, "substeps": args.substeps,
            "units": args.units, "inflow": args.inflow, "calibrate": not args.no_calibrate,
            "calibration_s": args.calibration, "calibration_feedback": args.calibration_feedback, "grid": args.grid,
            "control": args.control,
            "stimulus": parse_stimulus(args.stimulus)} | stepping_options(args)
    if args.oxygen_preset is not None:
        opts["oxygen_preset"] = args.oxygen_preset
    if args.oxygen_dt is not None:
        opts["oxygen_dt_s"] = args.oxygen_dt
    if args.coupling_dt is not None:
        opts["coupling_dt_s"] = args.coupling_dt
    if args.coupling_inputs is not None:
        opts["coupling_inputs"] = args.coupling_inputs
    if args.vtk:
        opts |= {"vtk_dir": args.vtk, "vtk_every_s": args.vtk_every, "vtk_overwrite": args.overwrite}
    return opts


def record(args) -> list[str] | None:
    if not args.record:
        return None
    names = [n.strip() for n in args.record.split(",") if n.strip()]
    bad = [n for n in names if n not in VARIABLES]
    if bad:
        raise ConfigError(f"--record {', '.join(bad)}: unknown; allowed: {', '.join(VARIABLES)}")
    return names


def run(args) -> int:
    check_range("--members", args.members, 1, MAX_MEMBERS)
    if not args.duration > 0:
        raise ConfigError(f"--duration {args.duration}: must be > 0 s")
    parse_dtype(args.dtype, "--dtype")
    parse_device(args.device, "--device")
    workers = "auto" if args.workers is None else check_workers(args.workers)
    out = prepare_output(args.out, args.overwrite)
    ds = simulate("coupled", preset=args.preset, members=args.members, duration_s=args.duration,
                  record=record(args), overrides=parse_overrides(args.set), seed=args.seed, dtype=args.dtype,
                  device=args.device, compile=args.compile, progress=not args.no_progress, options=options(args),
                  dt_ms=args.dt, workers=workers)
    config = {"command": "run", **{k: v for k, v in vars(args).items() if not k.startswith("_")}}
    write_dataset(ds, out, config, overwrite=args.overwrite)
    print(summary_line(out, ds, args))
    if args.plot:
        from ..figures import default_out_dir, make_figures, open_store

        for path in make_figures(open_store(out), default_out_dir(out)):
            print(f"wrote {path}")
    return 0


def summary_line(out, ds, args) -> str:
    """``wrote PATH: M members x N segments, T s, preset, coupling; radius / flow / pO2 figures; status``."""
    first = {"case": "stimulus"} if "case" in ds.dims else {}
    parts = [f"wrote {out}: {ds.sizes['member']} member(s) x {ds.sizes['segment']} segments, {args.duration:g} s, "
             f"preset {args.preset}, {args.coupling}"]
    radius = ds.radius_mean if "radius_mean" in ds else ds.radius if "radius" in ds else None
    if radius is not None:  # radius_mean: the time mean over every 50-ms window; radius: the records
        rel = (radius.sel(first) / ds.segment_radius).mean(("segment", "time")).values
        parts.append(f"time-mean radius / segment radius {np.nanmean(rel):.4f}")
    if "q0" in ds:
        parts.append(f"Q0 {float(ds.q0.sel(first).mean()):.4g} cm^3/s")
    if "po2_tissue_mean" in ds:
        parts.append(f"tissue pO2 {float(ds.po2_tissue_mean.sel(first).isel(time=-1).mean()):.1f} mmHg")
    info = json.loads(ds.attrs.get("coupled", "{}"))
    if "calibration_factor_range" in info:
        lo, hi = info["calibration_factor_range"]
        parts.append(f"calibration R0_pas factor {lo:.4f}-{hi:.4f}")
    return "; ".join(parts) + st.summary(ds.status.values)
