"""``ngvu sobol STORE | MODEL.pt``: Sobol' indices from a Saltelli store or from a surrogate, with
bootstrap confidence intervals, printed and plotted as bar charts."""

from __future__ import annotations

from pathlib import Path

HELP = "Sobol' sensitivity indices (S1, ST with 95 %% CIs) from a Saltelli store or a surrogate (MODEL.pt)"


def add_arguments(p) -> None:
    p.add_argument("source", help="Saltelli ensemble store (.zarr) or surrogate checkpoint (.pt)")
    p.add_argument("--samples", type=int, default=4096,
                   help="surrogate only: Saltelli base points, a power of two (default 4096)")
    p.add_argument("--second-order", action="store_true", help="surrogate only: also S2 (2D + 2 rows per point)")
    p.add_argument("--resamples", type=int, default=200, help="bootstrap resamples (default 200)")
    p.add_argument("--plot", metavar="PNG", help="bar chart path (default next to the source)")
    p.add_argument("--allow-incomplete", action="store_true", help="store only: analyse a store that fails its "
                                                                   "integrity check (Saltelli needs every member)")


def run(args) -> int:
    from ..errors import ConfigError
    from ..uq.sensitivity import plot_indices, sobol_indices, surrogate_sobol

    if args.resamples < 10:
        raise ConfigError(f"--resamples {args.resamples}: must be >= 10")
    src = Path(args.source)
    if src.suffix == ".pt":
        from ..uq.surrogate import Surrogate

        if not src.is_file():
            raise ConfigError(f"MODEL {src}: no such checkpoint")
        sur = Surrogate.load(src)
        names = list(sur.inputs.names)
        indices = surrogate_sobol(sur, args.samples, second_order=args.second_order, num_resamples=args.resamples)
        what = f"surrogate {src.name}, {args.samples} Saltelli base points"
    else:
        from ..ensemble.store import open_checked

        ds = open_checked(src, args.allow_incomplete)
        names = [str(n) for n in ds["param"].values] if "param" in ds else []
        qois = [v for v in ds.data_vars if "qoi" in ds[v].attrs and ds[v].dims == ("member",)]
        if not qois:
            raise ConfigError(f"STORE {src}: no per-member QoI (per = 'member') to analyse")
        indices = {q: sobol_indices(ds, q, num_resamples=args.resamples) for q in qois}
        what = f"store {src.name}, {ds.sizes['member']} members"
    print(f"Sobol' indices ({what}); 95 % bootstrap confidence half-widths in brackets")
    for lab, r in indices.items():
        print(f"{lab}:")
        for j, n in enumerate(names):
            print(f"  {n:32s} S1 {r['S1'][j]:7.3f} [{r['S1_conf'][j]:.3f}]   ST {r['ST'][j]:7.3f} [{r['ST_conf'][j]:.3f}]")
    path = Path(args.plot) if args.plot else src.with_name(f"{src.name.removesuffix(src.suffix)}.sobol.png")
    print(f"wrote {plot_indices(indices, names, path, what)}")
    return 0
