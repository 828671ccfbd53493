"""Ensemble engine overhead: members per second and the share of wall time outside the model step.

For each chunk size C (default 16 .. 4096) one ensemble of 2 C members (two chunks) runs through
``run_ensemble`` at the default record interval (unit: the 50-ms exchange window; synapse: 10 ms)
with four QoIs; the runner's phase timers
split each chunk into reading its design rows, the model run, QoIs + masking + device->host copy,
and the store write. ``outside`` = 1 - model time / wall time covers sampling, store creation,
QoIs, writes and bookkeeping (target < 10 %). Prints a table, writes
``benchmarks/results/ensemble_overhead.json``.

    OMP_NUM_THREADS=1 python benchmarks/ensemble_overhead.py [--model unit|synapse] [--duration S] [--dt MS]
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import torch

from ngvu_torch import __version__
from ngvu_torch.ensemble.runner import run_ensemble
from ngvu_torch.ensemble.spec import load_spec
from _timing import elapsed

# per model: record interval (ms), inputs, recorded variables, QoIs (name -> (kind, variable));
# the unit records once per 50-ms exchange window, the synapse at the engine's default 10 ms
MODELS = {
    "unit": (50.0, {"radius_um": 4.5}, ["radius", "ca_astro"],
             {"mean_radius": ("mean", "radius"), "peak_radius": ("max", "radius"),
              "time_to_peak": ("time_of_max", "radius"), "mean_ca_astro": ("mean", "ca_astro")}),
    "synapse": (10.0, {}, ["v_pre_glu", "ca_astro"],
                {"peak_v": ("max", "v_pre_glu"), "time_to_spike": ("time_of_max", "v_pre_glu"),
                 "mean_ca_astro": ("mean", "ca_astro"), "glu_release_rate": ("event_rate", "release_events_glu")}),
}


def spec_text(model: str, duration: float, dt_ms: float | None) -> str:
    """Spec of the benchmark: default record interval, one uniform parameter, four QoIs."""
    record_dt, inputs, record, qois = MODELS[model]
    lines = [f'model = "{model}"', f"duration_s = {duration}", "members = 1", "seed = 1"]
    lines += [f"dt_ms = {dt_ms}"] if dt_ms else []
    lines += ["[inputs]"]
    lines += [f"{k} = {v}" for k, v in inputs.items()]
    lines += ["[record]", f"variables = {json.dumps(record)}", f"dt_ms = {record_dt}",
              '[params."astrocyte.v_beta"]', 'dist = "uniform"', "low = 0.4", "high = 0.6"]
    for name, (kind, var) in qois.items():
        lines += [f"[qoi.{name}]", f'kind = "{kind}"', f'variable = "{var}"']
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", choices=tuple(MODELS), default="unit")
    ap.add_argument("--duration", type=float, default=None, help="simulated s (default: unit 0.05, synapse 0.02)")
    ap.add_argument("--dt", type=float, default=None, help="synapse step (ms); default: the model's")
    ap.add_argument("--chunk-sizes", default="16,64,256,1024,4096")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtype", default="float32")
    args = ap.parse_args()
    duration = args.duration or {"unit": 0.05, "synapse": 0.02}[args.model]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        spec_path = Path(tmp) / "bench.toml"
        spec_path.write_text(spec_text(args.model, duration, args.dt))
        print(f"{'chunk':>6s} {'members':>8s} {'wall s':>9s} {'members/s':>10s} {'model %':>8s} "
              f"{'read %':>7s} {'qoi %':>6s} {'write %':>8s} {'outside %':>9s}")
        for c in (int(x) for x in args.chunk_sizes.split(",")):
            spec = load_spec(spec_path, members=2 * c, chunk_size=c, out=str(Path(tmp) / f"c{c}.zarr"),
                             device=args.device, dtype=args.dtype)
            t0 = time.perf_counter()
            s = run_ensemble(spec, progress=False)
            wall = elapsed(t0)
            share = {k: 100 * v / wall for k, v in s.phases.items()}
            row = {"chunk_size": c, "members": spec.members, "wall_s": wall, "members_per_s": spec.members / wall,
                   "share_percent": share, "outside_model_percent": 100 - share["model"],
                   "status": s.status_counts}
            rows.append(row)
            print(f"{c:6d} {spec.members:8d} {wall:9.2f} {row['members_per_s']:10.2f} {share['model']:8.1f} "
                  f"{share['read']:7.2f} {share['qoi']:6.2f} {share['write']:8.2f} {row['outside_model_percent']:9.2f}")
    out = Path(__file__).parent / "results" / "ensemble_overhead.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps({
        "benchmark": "ensemble_overhead", "model": args.model, "duration_s": duration, "dt_ms": args.dt,
        "record_dt_ms": MODELS[args.model][0],
        "device": args.device, "dtype": args.dtype, "torch": torch.__version__, "ngvu_torch": __version__,
        "threads": torch.get_num_threads(), "cpu": platform.processor() or platform.machine(), "rows": rows,
    }, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
