"""``ngvu summarize STORE``: ensemble statistics of an ensemble store, optionally plotted."""

from __future__ import annotations

from ..ensemble.summary import summarize

HELP = "print (and plot) ensemble mean, std, quantiles and QoI histograms of an ensemble store"


def add_arguments(p) -> None:
    p.add_argument("store", help="ensemble store (.zarr) written by ngvu ensemble")
    p.add_argument("--plot", action="store_true", help="write PNGs next to the store")
    p.add_argument("--allow-incomplete", action="store_true",
                   help="summarize a store that fails ngvu check, leaving out (and listing) its missing members")


def run(args) -> int:
    text, files = summarize(args.store, plot=args.plot, allow_incomplete=args.allow_incomplete)
    print(text)
    for f in files:
        print(f"wrote {f}")
    return 0
