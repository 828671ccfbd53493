"""The paper's case as users type it: ``ngvu cell`` on 50 brain99 units x 60 s, on 1 worker and on every core.

Each row is the whole command in a fresh process (``/usr/bin/time`` style: import, worker starts, dynamo's
tracing of the cached graphs, the run, the store), with the inductor cache warm (a short compiled run of each
configuration first; issue 15's targets count the compile only once the cache is warm). With one member the
run splits by unit (:mod:`ngvu_torch.workers`: two parts of 25 units, 32 columns each instead of 64); the
stores of 1 and N workers are compared bitwise. Targets of issue 15: paper <= 30 s, seed <= 120 s.

``--baseline DIR`` times an earlier source tree (e.g. ``git worktree add /tmp/base <rev>``) in the same run, each
of its rows right before the same row of this one, with the largest relative radius difference of the two stores.
This CPU's speed drifts by up to 2x within an hour, so every row also carries ``probe_s``, the seconds of a fixed
pure-Python loop measured just before it (0.28-1.6 s seen on this 2-core CPU).

    python benchmarks/unit_workers.py [--presets paper seed] [--duration 60] [--workers 1 2]
        [--network PATH] [--baseline DIR] [--repeat N] [--out benchmarks/results/unit_workers.json]
"""

from __future__ import annotations

import argparse
import json
import os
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


def ngvu_cell(network: Path, preset: str, duration: float, workers: int, out: Path, compile_: str = "auto",
              source: Path | None = None) -> float:
    """Wall seconds of one ``ngvu cell`` command in a fresh process (of the tree ``source``: None, this one)."""
    cmd = [sys.executable, "-m", "ngvu_torch.cli", "cell", "--network", str(network), "--preset", preset,
           "--duration", f"{duration:g}", "--workers", str(workers), "--compile", compile_, "--no-progress",
           "--out", str(out)]
    env = None if source is None else os.environ | {"PYTHONPATH": str(source)}
    t0 = time.perf_counter()  # run from inside ``source``: ``python -m`` puts the working directory first on the path
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, env=env, cwd=source)
    return elapsed(t0, f"ngvu cell --preset {preset} --workers {workers}" + ("" if source is None else " (baseline)"))


def probe() -> float:
    """Seconds of a fixed pure-Python loop: the machine's speed at the moment."""
    t0, acc = time.perf_counter(), 0
    for i in range(10_000_000):
        acc += i * i
    return elapsed(t0, "CPU probe")


def radius_apart(a: Path, b: Path) -> float:
    """The largest relative difference of the two stores' radii."""
    x, y = xr.open_zarr(a).radius.values, xr.open_zarr(b).radius.values
    return float(np.abs(x / y - 1.0).max())


def same_bits(a: Path, b: Path) -> bool:
    x, y = xr.open_zarr(a), xr.open_zarr(b)
    return all(np.array_equal(x[n].values, y[n].values, equal_nan=True) for n in x.data_vars)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--presets", nargs="+", default=["paper", "seed"], choices=sorted(TARGET_S))
    ap.add_argument("--duration", type=float, default=60.0, help="simulated seconds")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="the first is the bitwise reference")
    ap.add_argument("--network", type=Path, default=SHARED_NETWORK, help="brain99's Secomb network.dat")
    ap.add_argument("--baseline", type=Path, help="an earlier source tree, timed beside this one")
    ap.add_argument("--repeat", type=int, default=1, help="rounds of every row (the same command varies by 20 %%)")
    ap.add_argument("--out", default="benchmarks/results/unit_workers.json")
    args = ap.parse_args()
    if not args.network.is_file():
        sys.exit(f"--network {args.network}: not found (brain99's network.dat, ../shared/data/brain99/)")
    if args.baseline is not None and not (args.baseline / "ngvu_torch/__init__.py").is_file():
        sys.exit(f"--baseline {args.baseline}: no ngvu_torch source tree there (make one with git worktree add)")
    trees = ([("baseline", args.baseline)] if args.baseline else []) + [("this", None)]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for preset in args.presets:
            for w in args.workers:  # warm the cache of each width (the parts' and the whole run's)
                for name, src in trees:
                    ngvu_cell(args.network, preset, 0.05, w, tmp / f"warm_{preset}_{w}_{name}.zarr", "yes", src)
            ref = {}
            for rnd, w in ((r, w) for r in range(args.repeat) for w in args.workers):
                for name, src in trees:
                    out = tmp / f"{preset}_{w}_{name}_{rnd}.zarr"
                    speed = probe()
                    wall = ngvu_cell(args.network, preset, args.duration, w, out, source=src)
                    ref.setdefault(name, out)
                    rows.append({"preset": preset, "workers": w, "code": name, "round": rnd, "wall_s": wall,
                                 "units": 50, "unit_s_per_wall_s": 50 * args.duration / wall, "target_s": TARGET_S[preset],
                                 "bitwise_vs_first": same_bits(ref[name], out), "probe_s": speed,
                                 "radius_vs_baseline": (radius_apart(out, tmp / f"{preset}_{w}_baseline_{rnd}.zarr")
                                                        if args.baseline and name == "this" else None)})
    print(f"\nngvu cell --network brain99 (50 units) --duration {args.duration:g}, default options, warm cache")
    print("| preset | workers | code | round | wall (s) | simulated unit-s per wall s | target (s) | bitwise = first "
          "| probe (s) | radius vs baseline |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        apart = "" if r["radius_vs_baseline"] is None else f"{r['radius_vs_baseline']:.1e}"
        print(f"| {r['preset']} | {r['workers']} | {r['code']} | {r['round']} | {r['wall_s']:.1f} | "
              f"{r['unit_s_per_wall_s']:.1f} | {r['target_s']:g} | {r['bitwise_vs_first']} | {r['probe_s']:.2f} | "
              f"{apart} |")
    for key in dict.fromkeys((r["preset"], r["workers"], r["code"]) for r in rows):
        walls = [r["wall_s"] for r in rows if (r["preset"], r["workers"], r["code"]) == key]
        print(f"{key[0]}, {key[1]} worker(s), {key[2]}: best {min(walls):.1f} s, median {np.median(walls):.1f} s "
              f"of {len(walls)}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"duration_s": args.duration, "rows": rows}, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
