"""``ngvu cell``: the full 0D NGVU unit (synapse + vascular block) -> vessel radius R(t), zarr."""

from __future__ import annotations

from pathlib import Path

import torch

from ..cell.synapse import options_for
from ..cell.unit import SUBMODELS, VARIABLES, UnitModel
from ..cell.vascular import OBSERVABLES
from ..errors import ConfigError
from ..models import RunRequest
from ..outputs import write_dataset
from ..params import load_params
from .synapse import add_common, check_common, to_dataset, use_compile

HELP = "full 0D NGVU unit (synapse, astrocyte, SMC/EC, NO, wall) -> radius R(t), zarr (member, unit, time)"


def add_arguments(p) -> None:
    add_common(p, UnitModel.presets, duration=1.0)
    src = p.add_mutually_exclusive_group()
    src.add_argument("--radius-um", type=float, help="initial (segment) radius of every unit in um (default 4.5)")
    src.add_argument("--network", metavar="PATH",
                     help="Secomb network.dat or DGF file: one unit per segment, radius from the file")
    p.add_argument("--plot", action="store_true", help="PNGs of the radius and Ca traces next to the store")
    p.set_defaults(record_dt=50.0)


def _radii(args) -> torch.Tensor:
    if args.network:
        from ..micro.network import read_network

        radii = torch.as_tensor(read_network(args.network).radii_um, dtype=torch.float64)
        args.units = radii.numel()
        return radii
    r = 4.5 if args.radius_um is None else args.radius_um
    if not r > 0:
        raise ConfigError(f"--radius-um {r}: must be > 0 um")
    return torch.full((args.units,), r, dtype=torch.float64)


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
    model = UnitModel()
    dtype, device = check_common(args, model.presets)
    radii = _radii(args)
    params = load_params(SUBMODELS, args.preset, args.set)
    record = tuple(OBSERVABLES) if args.preset.startswith("dormanns") else tuple(VARIABLES)
    dt = args.dt or options_for(args.preset).default_dt_ms
    request = RunRequest(member_ids=torch.arange(1), n_units=args.units, duration_s=args.duration, record=record,
                         record_dt_ms=args.record_dt, seed=args.seed, dt_ms=dt, device=device, dtype=dtype,
                         progress=not args.no_progress, inputs={"radius_um": radii})
    result = model.run(params, request, compile=use_compile(args, int(args.duration * 1e3 / dt)))
    config = {"command": "cell", **{k: v for k, v in vars(args).items() if not k.startswith("_")}, "dt_ms": dt}
    ds = to_dataset(result, VARIABLES, params, {"model": "unit"})
    out = write_dataset(ds, args.out, config)
    msg = f"wrote {out}: {args.units} units, {args.duration} s, preset {args.preset}"
    if args.plot:
        msg += "; plots " + ", ".join(str(p) for p in plot(ds, out))
    print(msg)
    return 0
