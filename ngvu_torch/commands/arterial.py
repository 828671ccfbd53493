"""``ngvu arterial``: the 1D-0D arterial network run to a periodic beat, written as zarr.

Stores ``flow`` (cm^3/s) and ``pressure`` (mmHg) over the last beat at the inlet, midpoint and
outlet of every vessel, dims (member, vessel, site, time); the mean outlet flows, ``q0_vessel37``
(periodic beat mean) and ``q0_vessel37_from_start`` (mean from t = 0), beats, convergence and
statuses. ``--plot`` draws pressure and flow along aorta -> left vertebral -> vessel 37.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import xarray as xr

from ..arterial.inflow import TabulatedInflow
from ..arterial.network import load_network, path_to
from ..arterial.solver import SITES, simulate
from ..backend import DTYPES, parse_dtype
from ..errors import check_range
from ..integrate import status as st
from ..outputs import add_out, dataset, prepare_output, write_dataset
from ..params import load_params, parse_overrides

# allowed ranges of the options: beats and members as far as a run stays feasible, tol a relative change,
# cells per cm up to 100 (0.1 mm cells: the CFL step then takes ~10^5 steps per beat), samples per beat
LIMITS = {"beats": (1, 10_000), "tol": (1e-15, 1.0), "cells_per_cm": (1e-3, 100.0), "members": (1, 10_000),
          "samples": (4, 100_000)}
HELP = "1D-0D arterial network (37 vessels, RCR outlets) run to a periodic beat; Q0 at vessel 37"


def add_arguments(p) -> None:
    p.add_argument("--beats", type=int, default=30, metavar="MAX", help="largest number of beats (default 30)")
    p.add_argument("--tol", type=float, default=1e-3, help="beat-to-beat relative change of p and Q at all outlets "
                                                          "that counts as periodic (default 1e-3)")
    p.add_argument("--cells-per-cm", type=float, default=1.0, metavar="N", help="cells per cm (default 1; at least "
                                                                                 "one cell per vessel)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="parameter override, e.g. arterial.qmax=400 (see params/arterial.toml)")
    p.add_argument("--members", type=int, default=1, metavar="M", help="identical members run as one batch")
    add_out(p, "output zarr store PATH.zarr")
    p.add_argument("--plot", action="store_true", help="also write PNGs of pressure and flow along the path to "
                                                       "vessel 37 next to the store")
    p.add_argument("--network", metavar="CSV", help="network table (default: the packaged 37-vessel network)")
    p.add_argument("--windkessel", default="calibrated", help="Windkessel set of the table: calibrated (default) "
                                                               "or alastruey")
    p.add_argument("--inflow", metavar="CSV", help="inflow waveform over one period (t_s, Q_cm3_per_s); default the "
                                                    "half sine of the parameters")
    p.add_argument("--init", choices=("steady", "rest"), default="steady", help="initial state (default steady)")
    p.add_argument("--samples", type=int, default=100, help="samples per beat (default 100)")
    p.add_argument("--dtype", choices=tuple(DTYPES), default="float64")
    p.add_argument("--compile", action="store_true", help="torch.compile the step (about a minute to compile)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args) -> int:
    out = prepare_output(args.out, args.overwrite)
    dtype = parse_dtype(args.dtype, "--dtype")
    for flag, value, (lo, hi) in (("--beats", args.beats, LIMITS["beats"]), ("--tol", args.tol, LIMITS["tol"]),
                                  ("--cells-per-cm", args.cells_per_cm, LIMITS["cells_per_cm"]),
                                  ("--members", args.members, LIMITS["members"]),
                                  ("--samples", args.samples, LIMITS["samples"])):
        check_range(flag, value, lo, hi)
    overrides = parse_overrides(args.set)
    load_params(["arterial"], overrides=overrides)  # validates --set before any work
    net = load_network(args.network, args.windkessel)
    inflow = TabulatedInflow.from_csv(args.inflow) if args.inflow else None
    r = simulate(net, members=args.members, overrides=overrides, beats=args.beats, tol=args.tol,
                 cells_per_cm=args.cells_per_cm, init=args.init, inflow=inflow, samples_per_beat=args.samples,
                 compile=args.compile, dtype=dtype, progress=not args.no_progress)
    ds = to_dataset(r, net)
    config = {"command": "arterial", "beats": args.beats, "tol": args.tol, "cells_per_cm": args.cells_per_cm,
              "members": args.members, "network": net.source, "windkessel": args.windkessel,
              "inflow": args.inflow or "half sine", "init": args.init, "dtype": args.dtype,
              "parameters": load_params(["arterial"], overrides=overrides).resolved()}
    write_dataset(ds, out, config, overwrite=args.overwrite)
    q0 = r.q0_vessel37.cpu().numpy()
    print(f"ngvu arterial: {out}: Q0 vessel 37 = {q0.mean():.4f} cm^3/s (last-beat mean), "
          f"beats {r.beats.tolist()}, converged {r.converged.tolist()}, "
          f"last change {float(r.rel_change.max()):.2e}" + st.summary(r.status))
    if not bool(r.converged.all()):
        print(f"ngvu arterial: warning: not periodic to tol {args.tol} within {args.beats} beats")
    if args.plot:
        for f in plot_path(ds, net, out):
            print(f"ngvu arterial: wrote {f}")
    return 0


def to_dataset(r, net) -> xr.Dataset:
    """The result as an xarray Dataset with units on every variable (:func:`ngvu_torch.outputs.dataset`)."""
    m = r.flow.shape[0]
    dims4 = ("member", "vessel", "site", "time")
    coords = {"member": np.arange(m), "vessel": np.arange(1, net.n_vessels + 1), "site": list(SITES),
              "time": ("time", r.time, {"units": "s", "long_name": "time from the start of the last beat"}),
              "outlet": ("outlet", r.outlet_vessels, {"long_name": "terminal vessel number"}),
              "vessel_name": ("vessel", list(net.names))}
    one = ("member",)
    return dataset({
        "flow": (dims4, r.flow, "cm^3/s", "volume flow over the last beat"),
        "pressure": (dims4, r.pressure, "mmHg", "transmural pressure over the last beat"),
        "mean_outlet_flow": (("member", "outlet"), r.mean_outlet_flow, "cm^3/s", "beat-mean outlet flow"),
        "q0_vessel37": (one, r.q0_vessel37, "cm^3/s", "periodic beat mean of Q at the outlet of vessel 37"),
        "q0_vessel37_from_start": (one, r.q0_vessel37_from_start, "cm^3/s",
                                   "mean of Q at the outlet of vessel 37 from t = 0"),
        "beats": (one, r.beats, "1", "beats simulated"),
        "converged": (one, r.converged, "1", "beat-to-beat change below tol"),
        "rel_change": (one, r.rel_change, "1", "last beat-to-beat relative change at the outlets"),
        "steps_per_beat": (one, r.steps_per_beat, "1", "time steps of the last beat"),
        "cfl_max": (one, r.cfl_max, "1", "largest sampled Courant number"),
    }, status=r.status, coords=coords)


def plot_path(ds: xr.Dataset, net, out: Path) -> list[Path]:
    """PNGs of pressure and flow (member 0) at the sites along aorta -> vertebral -> vessel 37; the title
    names the non-zero statuses (e.g. not_periodic)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    target = 37 if net.n_vessels >= 37 else net.n_vessels
    path = path_to(net, target)
    files = []
    for name, label in (("pressure", "pressure (mmHg)"), ("flow", "flow (cm$^3$/s)")):
        fig, axes = plt.subplots(1, len(path), figsize=(2.6 * len(path), 3.0), sharey=name == "pressure")
        for ax, v in zip(np.atleast_1d(axes), path):
            for site in SITES:
                ax.plot(ds.time, ds[name].sel(member=0, vessel=v, site=site), label=site)
            ax.set_title(f"{v}: {net.names[v - 1]}", fontsize=8)
            ax.set_xlabel("t (s)")
        np.atleast_1d(axes)[0].set_ylabel(label)
        np.atleast_1d(axes)[0].legend(fontsize=7)
        fig.suptitle(f"member 0 of {ds.sizes['member']}{st.summary(ds.status.values)}", fontsize=8)
        fig.tight_layout()
        f = out.parent / f"{out.stem}_{name}.png"
        fig.savefig(f, dpi=110)
        plt.close(fig)
        files.append(f)
    return files
