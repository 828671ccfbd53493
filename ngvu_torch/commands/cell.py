"""``ngvu cell``: the full 0D NGVU unit (synapse + vascular block) -> vessel radius R(t), zarr.

Presets ``paper``/``seed`` run the model ``unit``; ``dormanns2015``/``dormanns2016`` run the model
``vascular`` (the vascular block alone under the Dormanns protocols). ``--members M`` runs M stochastic
members of ``--units`` units each, split across ``--workers`` processes (:mod:`ngvu_torch.workers`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import ConfigError, check_range
from ..integrate import status as st
from ..micro.network import read_network
from ..outputs import write_dataset
from ..workers import check_workers
from .synapse import MAX_UNITS, add_common, check_common, command_config, simulate_args, summary_line

HELP = "full 0D NGVU unit (synapse, astrocyte, SMC/EC, NO, wall) -> radius R(t), zarr (member, unit, time)"
PRESET_MODELS = {"paper": "unit", "seed": "unit", "dormanns2015": "vascular", "dormanns2016": "vascular"}
# --radius-um: (0, 50] um spans the vessels of a unit, capillaries (2-5 um, the paper's 4.5 um) up to the
# penetrating arterioles of the Dormanns models (R0_pas 20 um); larger radii are pial arteries, which the 0D
# unit does not describe, and made the stiff wall integrate for minutes.
RADIUS_MAX_UM = 50.0


def add_arguments(p) -> None:
    add_common(p, tuple(PRESET_MODELS), duration=1.0, record_dt_ms=50.0)
    src = p.add_mutually_exclusive_group()
    src.add_argument("--radius-um", type=float, help=f"initial (segment) radius of every unit in um, in "
                     f"(0, {RADIUS_MAX_UM:g}] (default 4.5)")
    src.add_argument("--network", metavar="PATH",
                     help="Secomb network.dat or DGF file: one unit per segment, radius from the file")
    p.add_argument("--members", type=int, default=1,
                   help=f"stochastic members (global ids 0 .. M-1, each --units units), 1 ... {MAX_UNITS:.0e} "
                        "members x units (default 1)")
    p.add_argument("--workers", type=int, help="processes the run is split across, 1 ... the cores: its members, or "
                   "with fewer members than workers its units (default: every core, where the run is long enough to "
                   "pay for starting them; the same results bitwise)")
    p.add_argument("--plot", action="store_true", help="PNGs of the radius and Ca traces next to the store")


PLOT_UNITS = 10  # units drawn one line each (beyond: median and 5-95 % band)


def plot(ds, out: Path, radii_um, title: str) -> list[Path]:
    """Radius and Ca traces of member 0, PNGs next to the store: one line per unit up to :data:`PLOT_UNITS` units,
    beyond that the median over the units and their 5-95 % band; the radius panel has a dashed line at each
    segment (initial) radius ``radii_um`` [units]."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for names, stem in ((("radius",), "radius"), (("ca_astro", "ca_smc", "ca_ec"), "calcium")):
        names = [n for n in names if n in ds]
        fig, axes = plt.subplots(len(names), 1, figsize=(7, 2.4 * len(names) + 0.5), sharex=True, squeeze=False)
        for ax, n in zip(axes[:, 0], names):
            x = np.asarray(ds[n].isel(member=0).transpose("unit", "time"))
            if len(x) <= PLOT_UNITS:
                for u, trace in enumerate(x):
                    ax.plot(ds.time, trace, lw=0.8, label=f"unit {u}")
            else:
                lo, med, hi = np.nanquantile(x, [0.05, 0.5, 0.95], axis=0)
                ax.fill_between(ds.time, lo, hi, alpha=0.3, label=f"5-95 % of {len(x)} units")
                ax.plot(ds.time, med, lw=1.0, label="median over the units")
            if n == "radius":
                for i, r in enumerate(np.unique(np.asarray(radii_um, dtype=float))):
                    ax.axhline(r, ls="--", lw=0.8, color="0.4", label="segment radius" if i == 0 else None)
            ax.set_ylabel(f"{ds[n].attrs.get('long_name', n)}\n({ds[n].attrs['units']})", fontsize=8)
            ax.legend(fontsize=7, loc="best", ncol=2)
        axes[0, 0].set_title(title, fontsize=9)
        axes[-1, 0].set_xlabel("time (s)")
        fig.tight_layout()
        path = out.with_name(f"{out.stem}_{stem}.png")
        fig.savefig(path, dpi=120)
        plt.close(fig)
        paths.append(path)
    return paths


def run(args) -> int:
    check_common(args, tuple(PRESET_MODELS))
    check_range("--members", args.members, 1, MAX_UNITS)
    if args.members * args.units > MAX_UNITS:
        raise ConfigError(f"--members {args.members} x --units {args.units}: more than {MAX_UNITS:.0e} units in all")
    workers = "auto" if args.workers is None else check_workers(args.workers)
    if args.network:
        net = read_network(args.network)
        layout, radii = {"network": net}, net.radii_um
    else:
        r = 4.5 if args.radius_um is None else args.radius_um
        if not 0 < r <= RADIUS_MAX_UM:
            raise ConfigError(f"--radius-um {r!r}: must be > 0 um and <= {RADIUS_MAX_UM:g} um (capillary to arteriole)")
        layout, radii = {"n_units": args.units, "inputs": {"radius_um": r}}, [r]
    ds = simulate_args(PRESET_MODELS[args.preset], args, members=args.members, workers=workers, **layout)
    out = write_dataset(ds, args.out, command_config("cell", args), overwrite=args.overwrite)
    msg = summary_line(out, ds, args)
    if args.plot:
        title = f"ngvu cell, preset {args.preset}, member 0" + st.summary(ds.status.values)
        msg += "; plots " + ", ".join(str(p) for p in plot(ds, out, radii, title))
    print(msg)
    return 0
