"""``ngvu figures STORE [--out DIR]``: the PNG figures of a coupled run store (:mod:`ngvu_torch.figures`)."""

from __future__ import annotations

from ..figures import default_out_dir, make_figures, open_store

HELP = "PNG figures of a coupled run store (ngvu run): synapse, astrocyte, SMC/EC, radius, beat, slices, hyperemia"


def add_arguments(p) -> None:
    p.add_argument("store", metavar="STORE", help="zarr store written by ngvu run")
    p.add_argument("--out", metavar="DIR", help="directory of the PNGs (default: <store stem>_figures next to "
                   "the store); only PNGs written by ngvu figures are ever overwritten")


def run(args) -> int:
    ds = open_store(args.store)
    for path in make_figures(ds, args.out or default_out_dir(args.store)):
        print(f"wrote {path}")
    return 0
