"""``ngvu cell``: the full 0D NGVU unit (synapse + vascular block) -> vessel radius R(t), zarr.

Presets ``paper``/``seed`` run the model ``unit``; ``dormanns2015``/``dormanns2016`` run the model
``vascular`` (the vascular block alone under the Dormanns protocols).
"""

from __future__ import annotations

from pathlib import Path

from ..errors import ConfigError
from ..outputs import write_dataset
from .synapse import add_common, check_common, command_config, simulate_args, summary_line

HELP = "full 0D NGVU unit (synapse, astrocyte, SMC/EC, NO, wall) -> radius R(t), zarr (member, unit, time)"
PRESET_MODELS = {"paper": "unit", "seed": "unit", "dormanns2015": "vascular", "dormanns2016": "vascular"}


def add_arguments(p) -> None:
    add_common(p, tuple(PRESET_MODELS), duration=1.0, record_dt_ms=50.0)
    src = p.add_mutually_exclusive_group()
    src.add_argument("--radius-um", type=float, help="initial (segment) radius of every unit in um (default 4.5)")
    src.add_argument("--network", metavar="PATH",
                     help="Secomb network.dat or DGF file: one unit per segment, radius from the file")
    p.add_argument("--plot", action="store_true", help="PNGs of the radius and Ca traces next to the store")


def plot(ds, out: Path) -> list[Path]:
    """Radius and Ca traces of member 0 (every unit), PNGs next to the store."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for names, stem in ((("radius",), "radius"), (("ca_astro", "ca_smc", "ca_ec"), "calcium")):
        names = [n for n in names if n in ds]
        fig, axes = plt.subplots(len(names), 1, figsize=(7, 2.4 * len(names)), sharex=True, squeeze=False)
        for ax, n in zip(axes[:, 0], names):
            ax.plot(ds.time, ds[n].isel(member=0).T, lw=0.8)
            ax.set_ylabel(f"{n} ({ds[n].attrs['units']})")
        axes[-1, 0].set_xlabel("time (s)")
        fig.tight_layout()
        path = out.with_name(f"{out.stem}_{stem}.png")
        fig.savefig(path, dpi=120)
        plt.close(fig)
        paths.append(path)
    return paths


def run(args) -> int:
    check_common(args, tuple(PRESET_MODELS))
    if args.network:
        layout = {"network": args.network}
    else:
        r = 4.5 if args.radius_um is None else args.radius_um
        if not r > 0:
            raise ConfigError(f"--radius-um {r}: must be > 0 um")
        layout = {"n_units": args.units, "inputs": {"radius_um": r}}
    ds = simulate_args(PRESET_MODELS[args.preset], args, **layout)
    out = write_dataset(ds, args.out, command_config("cell", args))
    msg = summary_line(out, ds, args)
    if args.plot:
        msg += "; plots " + ", ".join(str(p) for p in plot(ds, out))
    print(msg)
    return 0
