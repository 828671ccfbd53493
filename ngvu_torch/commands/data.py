"""``ngvu data [list] | fetch NAME``: the public data sets (brain99) and their cache (:mod:`ngvu_torch.data`).

``fetch`` downloads once into the cache (``$NGVU_DATA_DIR``, default ``pooch.os_cache("ngvu-torch")``),
checks the SHA-256 and prints the path and the citation the source asks for; ``list`` (also plain
``ngvu data``) prints every known data set and whether it is cached.
"""

from __future__ import annotations

from .. import data

HELP = "public data sets (brain99): list them and their cache state, fetch one (SHA-256 checked)"

_STATE = {"cached": "cached", "missing": "not fetched", "mismatch": "a different file is at the cache path"}


def add_arguments(p) -> None:
    sub = p.add_subparsers(dest="action", parser_class=type(p))
    sub.add_parser("list", help="known data sets and whether each is cached (the default action)")
    f = sub.add_parser("fetch", help="download a data set into the cache and check its SHA-256")
    f.add_argument("name", help=f"data set name ({', '.join(data.DATASETS)})")


def run(args) -> int:
    if args.action == "fetch":
        ds = data.dataset(args.name)
        path = data.fetch(args.name)
        print(f"{ds.name}: {path}")
        print(ds.citation)
        return 0
    print(f"data directory: {data.data_dir()}")
    for name, ds in data.DATASETS.items():
        print(f"{name}: {_STATE[data.cache_state(name)]} ({data.cached_path(name)}); {ds.description}")
    return 0
