"""Long-run check of the full unit: every state stays in its physical range (paper preset, 600 s).

The engine checks every synapse state against its schema range after each step and every vascular
state (plus the nNOS pole) after each exchange window; a member that leaves a range is frozen with a
status code. This script runs ``--units`` units (brain99-like radii 2-4.5 um) for ``--duration``
seconds with the default stimulus (50 units cost about the same wall time as 4: the step is
overhead-bound at small batch), prints the final status per unit, the min/max of every recorded
variable over the run, the time and the throughput, and writes them as JSON, with the radius and Ca
traces as PNGs next to it (``ngvu cell --plot``).

    python benchmarks/unit_long_run.py [--duration 600] [--units 50] [--preset paper] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from ngvu_torch import simulate
from ngvu_torch.cell.unit import VARIABLES
from ngvu_torch.commands.cell import plot
from ngvu_torch.integrate import status as st
from _timing import elapsed


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=600.0, help="simulated seconds")
    ap.add_argument("--units", type=int, default=50)
    ap.add_argument("--preset", default="paper", choices=("paper", "seed"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="benchmarks/results/unit_long_run.json")
    args = ap.parse_args()
    radii = torch.linspace(2.0, 4.5, args.units, dtype=torch.float64)
    t0 = time.perf_counter()
    ds = simulate("unit", preset=args.preset, n_units=args.units, duration_s=args.duration, record_dt_ms=1000.0,
                  seed=args.seed, inputs={"radius_um": radii}, compile=True, progress=True)
    wall = elapsed(t0)
    status = [st.NAMES[int(c)] for c in ds.status.values]
    print(f"{args.preset}: {args.units} units x {args.duration:g} s in {wall:.0f} s wall "
          f"({args.units * args.duration / wall:.3g} unit-s/s); member status: {', '.join(status)}")
    ranges = {}
    for name in VARIABLES:
        a = ds[name].values
        ranges[name] = {"min": float(np.nanmin(a)), "max": float(np.nanmax(a)), "unit": VARIABLES[name][0],
                        "finite": bool(np.isfinite(a).all())}
        print(f"  {name:<20} {ranges[name]['min']:>12.5g} .. {ranges[name]['max']:<12.5g} {VARIABLES[name][0]}")
    for name in ("release_events_glu", "release_events_gaba"):
        ranges[name]["total"] = float(ds[name].sum())
        print(f"  {name} over the run: {ranges[name]['total']:.0f} (all units)")
    radius = ds.radius.values[0]
    rel = radius / radii.numpy()[:, None]
    print(f"radius / segment radius over the run: {rel.min():.3f} .. {rel.max():.3f}, mean {rel.mean():.4f}")
    ranges["radius_relative"] = {"min": float(rel.min()), "max": float(rel.max()), "mean": float(rel.mean())}
    print("radius per unit: first/last/min/max (um): "
          + "; ".join(f"{x[0]:.3f}/{x[-1]:.3f}/{x.min():.3f}/{x.max():.3f}" for x in radius))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    pngs = plot(ds, Path(args.out))
    print("plots: " + ", ".join(str(p) for p in pngs))
    Path(args.out).write_text(json.dumps({"preset": args.preset, "duration_s": args.duration, "units": args.units,
                                          "wall_s": wall, "status": status, "ranges": ranges,
                                          "torch": torch.__version__}, indent=1))


if __name__ == "__main__":
    main()
