"""Compiled ensembles against a direct compiled ``simulate()`` on the same members (target: >= 90 %).

For each batch B (default 50 and 1024 members of one unit): a unit ensemble of B members in one chunk
(paper preset, ``astrocyte.v_beta`` uniform in [0.4, 0.6], radius 4.5 um, ``--duration`` s, radius and
astrocytic Ca recorded every 50 ms, four QoIs) through ``run_ensemble`` with ``compile = true``, and
``simulate("unit", members=B, per_member=<the same sampled values>, compile=True)``. Each batch first
runs once to compile (reported as the first-compile time: that run minus a compiled run); then the
ensemble and the direct run take turns, twice each, and the faster of each pair counts. Throughput in
unit-seconds per wall second; ``ratio`` = ensemble / direct; ``max |dR|`` between the two paths
(0 = bitwise identical). Prints a table, writes ``benchmarks/results/ensemble_compiled.json``.

    OMP_NUM_THREADS=1 python benchmarks/ensemble_compiled.py [--batches 50,1024] [--duration 1.0] [--dtype float64]
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import xarray as xr

from ngvu_torch import __version__, load_spec, run_ensemble, simulate
from _timing import elapsed

QOIS = {"mean_radius": "mean", "peak_radius": "max", "time_to_peak": "time_of_max"}


def spec(batch: int, duration: float, dtype: str, out: str) -> dict:
    return {"model": "unit", "duration_s": duration, "members": batch, "chunk_size": batch, "seed": 3,
            "dtype": dtype, "compile": True, "out": out, "inputs": {"radius_um": 4.5},
            "record": {"variables": ["radius", "ca_astro"], "dt_ms": 50.0},
            "params": {"astrocyte.v_beta": {"dist": "uniform", "low": 0.4, "high": 0.6}},
            "qoi": {n: {"kind": k, "variable": "radius"} for n, k in QOIS.items()}
            | {"mean_ca_astro": {"kind": "mean", "variable": "ca_astro"}}}


def direct(batch: int, duration: float, dtype: str, v_beta: np.ndarray):
    t0 = time.perf_counter()
    ds = simulate("unit", members=batch, duration_s=duration, record=["radius", "ca_astro"], record_dt_ms=50.0,
                  inputs={"radius_um": 4.5}, seed=3, dtype=dtype, compile=True,
                  per_member={"astrocyte.v_beta": v_beta})
    return elapsed(t0), ds


def ensemble(batch: int, duration: float, dtype: str, out: Path):
    s = load_spec(spec(batch, duration, dtype, str(out)))
    t0 = time.perf_counter()
    summary = run_ensemble(s, overwrite=True, progress=False)
    return elapsed(t0), summary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", default="50,1024")
    ap.add_argument("--duration", type=float, default=1.0, help="simulated s per member (default 1)")
    ap.add_argument("--dtype", default="float64")
    args = ap.parse_args()
    rows = []
    print(f"{'batch':>6s} {'first compile s':>15s} {'ensemble s':>10s} {'direct s':>9s} {'ens unit-s/s':>12s} "
          f"{'direct unit-s/s':>15s} {'ratio':>6s} {'max |dR| um':>11s}")
    with tempfile.TemporaryDirectory() as tmp:
        for b in (int(x) for x in args.batches.split(",")):
            out = Path(tmp) / f"b{b}.zarr"
            t_ens0, _ = ensemble(b, args.duration, args.dtype, out)  # compiles (and makes the sample)
            v_beta = xr.open_zarr(out)["sample"].sel(param="astrocyte.v_beta").values
            t_dir0, _ = direct(b, args.duration, args.dtype, v_beta)
            t_ens = [t_ens0]
            t_dir = [t_dir0]
            for _ in range(2):
                t_ens.append(ensemble(b, args.duration, args.dtype, out)[0])
                t, ds = direct(b, args.duration, args.dtype, v_beta)
                t_dir.append(t)
            ens = xr.open_zarr(out)
            d_r = float(np.nanmax(np.abs(ens.radius.values - ds.radius.values)))
            first_compile = t_ens0 - min(t_ens[1:])
            e, d = min(t_ens[1:]), min(t_dir[1:])
            row = {"batch": b, "first_compile_s": first_compile, "ensemble_s": e, "direct_s": d,
                   "ensemble_unit_s_per_s": b * args.duration / e, "direct_unit_s_per_s": b * args.duration / d,
                   "ratio": d / e, "max_abs_radius_diff_um": d_r, "all_ensemble_s": t_ens, "all_direct_s": t_dir,
                   "status_ok": int((ens.status.values == 0).sum())}
            rows.append(row)
            print(f"{b:6d} {first_compile:15.1f} {e:10.2f} {d:9.2f} {row['ensemble_unit_s_per_s']:12.3g} "
                  f"{row['direct_unit_s_per_s']:15.3g} {row['ratio']:6.3f} {d_r:11.3g}")
    path = Path(__file__).parent / "results" / "ensemble_compiled.json"
    path.parent.mkdir(exist_ok=True)
    path.write_text(json.dumps({
        "benchmark": "ensemble_compiled", "duration_s": args.duration, "dtype": args.dtype, "torch": torch.__version__,
        "ngvu_torch": __version__, "threads": torch.get_num_threads(),
        "cpu": platform.processor() or platform.machine(), "rows": rows}, indent=2))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
