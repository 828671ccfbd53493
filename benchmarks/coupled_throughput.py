"""The coupled model's throughput: the paper scenario (50 units x 60 s, two-way per heartbeat) for 1 and
16 members, with the table of where the time goes (arterial, units and their calibration, flow, oxygen,
I/O) and the seed authors' pipeline beside it (295 s of Octave per vessel-second for the 0D part alone,
../shared/reference/notes). Prints a table and writes benchmarks/results/coupled_throughput.json.

    python benchmarks/coupled_throughput.py                       # paper scenario (brain99 if fetched)
    python benchmarks/coupled_throughput.py --duration 4 --members 1 4    # a quick look
    python benchmarks/coupled_throughput.py --duration 10 --members 1 --baseline   # with the synapse stepped twice
    python benchmarks/coupled_throughput.py --duration 3 --network synthetic:0 --warm-up   # 16 members against 1
    python benchmarks/coupled_throughput.py --duration 3 --members 1 --inputs linearized held   # their cost

``--baseline`` also runs each member count the way the model ran before the calibration's synapse was
replayed (``CoupledModel.replay = False``: the run steps the synapse again over the calibration window).
It implies ``--warm-up``: a run of one beat per member count first, so that no row pays the process's
one-time tracing of the compiled steps (its time is printed).

Accuracy beside the speed: every segment's time-mean radius / network radius (baseline calibration), from
``radius_mean`` (every 50-ms window), and the mean of the 1-s ``radius`` records beside it.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _timing import checked, elapsed  # noqa: E402

AUTHORS_S_PER_UNIT_S = 295.0  # Octave, 0D part of the seed pipeline, per simulated vessel-second


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--members", type=int, nargs="+", default=[1, 16])
    ap.add_argument("--network", default=None, help="default: brain99 if fetched, else synthetic:0")
    ap.add_argument("--baseline", action="store_true", help="also run with the synapse stepped again (no replay); "
                    "implies --warm-up")
    ap.add_argument("--warm-up", action="store_true", help="first one beat per member count in this process, so "
                    "that no row pays the process's one-time tracing of the compiled steps")
    ap.add_argument("--inputs", nargs="+", default=["linearized"], choices=("linearized", "held"),
                    help="coupling_inputs of the rows (default linearized; held: the inputs held over each beat)")
    ap.add_argument("--json", default=str(Path(__file__).parent / "results" / "coupled_throughput.json"))
    args = ap.parse_args(argv)

    import ngvu_torch as ngvu
    from ngvu_torch.coupled import CoupledModel
    from ngvu_torch.data import cache_state
    from ngvu_torch.outputs import write_dataset

    network = args.network or ("brain99" if cache_state("brain99") == "cached" else "synthetic:0")
    rows = []
    if args.baseline or args.warm_up:
        for m in args.members:
            t0 = time.perf_counter()
            ngvu.simulate("coupled", members=m, duration_s=1.0, options={"network": network}, compile=True)
            print(f"warm-up, {m} member(s), one beat (tracing of the compiled steps): {elapsed(t0):.1f} s", flush=True)
    for m, replay, inputs in [(m, r, i) for m in args.members for r in ((True, False) if args.baseline else (True,))
                              for i in args.inputs]:
        CoupledModel.replay = replay
        t0 = time.perf_counter()
        ds = ngvu.simulate("coupled", members=m, duration_s=args.duration, compile=True, progress=True,
                           options={"network": network, "coupling_inputs": inputs})
        wall = elapsed(t0, f"{m} members, replay {replay}, inputs {inputs}")
        t1 = time.perf_counter()
        with tempfile.TemporaryDirectory() as d:
            write_dataset(ds, Path(d) / "run.zarr")
        io = elapsed(t1, "write")
        timing = json.loads(ds.attrs["coupled"]).get("timing_s", {})
        rel = (ds.radius_mean.mean("time") / ds.segment_radius).values  # the time mean over every 50-ms window
        sampled = (ds.radius.mean("time") / ds.segment_radius).values  # the mean of the 1-s records
        unit_s = m * ds.sizes["segment"] * args.duration
        rows.append({"members": m, "replay": replay, "inputs": inputs, "wall_s": wall, "io_s": io, **{f"{k}_s": checked(v, k) for k, v in timing.items()
                                                                   if v > 0},
                     "unit_s_per_wall_s": unit_s / wall, "x_authors_0d": unit_s * AUTHORS_S_PER_UNIT_S / wall,
                     "mean_radius_rel_err_max": float(np.abs(rel - 1).max()),
                     "sampled_radius_rel_err_max": float(np.abs(sampled - 1).max()),
                     "status": [int(s) for s in ds.status.values]})
    keys = sorted({k for r in rows for k in r if k.endswith("_s") and k not in ("wall_s", "unit_s_per_wall_s")})
    head = ["members", "replay", "inputs", "wall_s", *keys, "unit_s_per_wall_s", "x_authors_0d", "mean_radius_rel_err_max",
            "sampled_radius_rel_err_max"]
    print(f"coupled model, network {network}, {args.duration:g} s, paper preset, two-way, compiled units")
    print(" | ".join(head))
    for r in rows:
        print(" | ".join(f"{r.get(k, 0):.4g}" if isinstance(r.get(k, 0), float) else str(r.get(k)) for k in head))
    runs = [r for r in rows if r["replay"] and r["inputs"] == args.inputs[0]]
    if len(runs) > 1:
        print(f"{runs[-1]['members']} members / {runs[0]['members']} member(s) wall time: "
              f"{runs[-1]['wall_s'] / runs[0]['wall_s']:.2f}")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps({"network": network, "duration_s": args.duration, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
