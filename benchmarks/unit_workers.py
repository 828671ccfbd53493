"""The paper's case as users type it: ``ngvu cell`` on 50 brain99 units x 60 s, on 1 worker and on every core.

Each row is the whole command in a fresh process (``/usr/bin/time`` style: import, worker starts, dynamo's
tracing of the cached graphs, the run, the store), with the inductor cache warm (a short compiled run of each
configuration first; issue 15's targets count the compile only once the cache is warm). With one member the
run splits by unit (:mod:`ngvu_torch.workers`: two parts of 25 units, 32 columns each instead of 64); the
stores of 1 and N workers are compared bitwise. Targets of issue 15: paper <= 30 s, seed <= 120 s.

    python benchmarks/unit_workers.py [--presets paper seed] [--duration 60] [--workers 1 2]
        [--network PATH] [--out benchmarks/results/unit_workers.json]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import xarray as xr

from _timing import elapsed

SHARED_NETWORK = Path(__file__).resolve().parents[2] / "shared/data/brain99/secomb_GreensV4_Brain_network.dat"
TARGET_S = {"paper": 30.0, "seed": 120.0}  # issue 15, 50 units x 60 s, default options, warm cache


def ngvu_cell(network: Path, preset: str, duration: float, workers: int, out: Path, compile_: str = "auto") -> float:
    """Wall seconds of one ``ngvu cell`` command in a fresh process."""
    cmd = [sys.executable, "-m", "ngvu_torch.cli", "cell", "--network", str(network), "--preset", preset,
           "--duration", f"{duration:g}", "--workers", str(workers), "--compile", compile_, "--no-progress",
           "--out", str(out)]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return elapsed(t0, f"ngvu cell --preset {preset} --workers {workers}")


def same_bits(a: Path, b: Path) -> bool:
    x, y = xr.open_zarr(a), xr.open_zarr(b)
    return all(np.array_equal(x[n].values, y[n].values, equal_nan=True) for n in x.data_vars)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--presets", nargs="+", default=["paper", "seed"], choices=sorted(TARGET_S))
    ap.add_argument("--duration", type=float, default=60.0, help="simulated seconds")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="the first is the bitwise reference")
    ap.add_argument("--network", type=Path, default=SHARED_NETWORK, help="brain99's Secomb network.dat")
    ap.add_argument("--out", default="benchmarks/results/unit_workers.json")
    args = ap.parse_args()
    if not args.network.is_file():
        sys.exit(f"--network {args.network}: not found (brain99's network.dat, ../shared/data/brain99/)")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for preset in args.presets:
            for w in args.workers:  # warm the cache of each width (the parts' and the whole run's)
                ngvu_cell(args.network, preset, 0.05, w, tmp / f"warm_{preset}_{w}.zarr", compile_="yes")
            ref = None
            for w in args.workers:
                out = tmp / f"{preset}_{w}.zarr"
                wall = ngvu_cell(args.network, preset, args.duration, w, out)
                ref = ref or out
                rows.append({"preset": preset, "workers": w, "wall_s": wall, "units": 50,
                             "unit_s_per_wall_s": 50 * args.duration / wall, "target_s": TARGET_S[preset],
                             "bitwise_vs_first": same_bits(ref, out)})
    print(f"\nngvu cell --network brain99 (50 units) --duration {args.duration:g}, default options, warm cache")
    print("| preset | workers | wall (s) | simulated unit-s per wall s | target (s) | bitwise = first row |")
    print("| --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['preset']} | {r['workers']} | {r['wall_s']:.1f} | {r['unit_s_per_wall_s']:.1f} | "
              f"{r['target_s']:g} | {r['bitwise_vs_first']} |")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"duration_s": args.duration, "rows": rows}, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
