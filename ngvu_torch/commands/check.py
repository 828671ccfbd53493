"""``ngvu check STORE``: verify an ensemble store chunk by chunk against its recorded checksums."""

from __future__ import annotations

from ..ensemble.store import EnsembleStore
from ..errors import ConfigError

HELP = "verify an ensemble store: every completed chunk against its sha256, every variable's metadata"


def add_arguments(p) -> None:
    p.add_argument("store", help="ensemble store (.zarr) written by ngvu ensemble")
    p.add_argument("--allow-incomplete", action="store_true",
                   help="report chunks not run or damaged and their members, and exit 0")


def run(args) -> int:
    report = EnsembleStore.open(args.store).verify()
    if not report.ok and not args.allow_incomplete:
        raise ConfigError(f"{report.text()}; resume with ngvu ensemble to recompute (or --allow-incomplete)")
    print(report.text())
    return 0
