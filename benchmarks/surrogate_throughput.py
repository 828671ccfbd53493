"""Surrogate against simulator on one CPU: the unit ensemble of ``ensembles/surrogate_unit.toml`` (members/s
through ``run_ensemble``, compiled), the surrogate's training time on it, its evaluation throughput
(samples/s, one batch of ``--samples`` parameter points) and its held-out accuracy (test split: R2,
achievable R2 given the replicate noise floor, 90 % interval coverage). Prints a table, writes
``benchmarks/results/surrogate_throughput.json``.

    OMP_NUM_THREADS=1 python benchmarks/surrogate_throughput.py [--members 256] [--duration 8] [--store PATH]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
import torch

from ngvu_torch import __version__, load_spec, run_ensemble
from ngvu_torch.uq.evaluation import evaluate
from ngvu_torch.uq.surrogate import Surrogate, TrainConfig
from _timing import elapsed

SPEC = Path(__file__).resolve().parents[1] / "ensembles" / "surrogate_unit.toml"
TARGETS = ["mean_radius", "dilation", "peak_dilation", "std_radius"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--members", type=int, default=256)
    ap.add_argument("--duration", type=float, default=None, help="s per member (default: the spec's 8 s; at least 8)")
    ap.add_argument("--store", default="benchmarks/results/surrogate_unit.zarr",
                    help="store to (re)use; an existing one of the same spec is resumed, not rerun")
    ap.add_argument("--samples", type=int, default=100_000, help="surrogate evaluations in one batch")
    args = ap.parse_args()
    import tomllib

    doc = tomllib.loads(SPEC.read_text())
    doc["members"], doc["out"] = args.members, args.store
    if args.duration:  # the QoI windows end at the run's end (the stimulus keeps its times)
        doc["duration_s"] = args.duration
        for q in doc["qoi"].values():
            q["window_s"] = [q["window_s"][0], args.duration]
    Path(args.store).parent.mkdir(parents=True, exist_ok=True)
    spec = load_spec(doc)
    t0 = time.perf_counter()
    summary = run_ensemble(spec, progress=True)
    sim_s = elapsed(t0)
    sur, report = Surrogate.train(spec.out, TARGETS, config=TrainConfig(hidden=(32, 32), patience=60))
    results, _ = evaluate(sur, spec.out, "test")
    rng = np.random.default_rng(0)
    lo, hi = np.asarray(sur.inputs.low), np.asarray(sur.inputs.high)
    theta = lo + (hi - lo) * rng.random((args.samples, len(lo)))
    sur.predict(theta[:100])
    t1 = time.perf_counter()
    sur.predict(theta)
    pred_s = elapsed(t1)
    row = {"members": spec.members, "duration_s": spec.duration_s, "simulate_s": sim_s,
           "chunks_run": summary.chunks_run, "simulator_members_per_s": spec.members / sim_s if summary.chunks_run
           else None, "train_s": report["train_s"], "train_members": report["members"],
           "surrogate_samples_per_s": args.samples / pred_s, "test": results}
    sim = row["simulator_members_per_s"]
    print(f"simulator: {spec.members} unit members x {spec.duration_s:g} s in {sim_s:.1f} s"
          + (f" = {sim:.3g} members/s" if sim else " (store resumed: no chunk run)"))
    print(f"surrogate: training {report['train_s']:.1f} s on {report['members']['train']} members; "
          f"{row['surrogate_samples_per_s']:.3g} samples/s"
          + (f" ({row['surrogate_samples_per_s'] / sim:.2g}x the simulator)" if sim else ""))
    print(f"{'test output':14s} {'n':>4s} {'R2':>7s} {'achievable':>10s} {'ratio':>6s} {'cov90':>6s} {'linear R2':>9s}")
    for k, r in results.items():
        ratio = r["r2"] / r["achievable_r2"] if r["achievable_r2"] > 0 else float("nan")
        print(f"{k:14s} {r['n']:4d} {r['r2']:7.3f} {r['achievable_r2']:10.3f} {ratio:6.3f} {r['coverage90']:6.3f} "
              f"{r['linear_r2']:9.3f}")
    out = Path(__file__).parent / "results" / "surrogate_throughput.json"
    out.parent.mkdir(parents=True, exist_ok=True)  # the store may live elsewhere (--store)
    out.write_text(json.dumps({"benchmark": "surrogate_throughput", **row, "torch": torch.__version__,
                               "ngvu_torch": __version__, "threads": torch.get_num_threads(),
                               "cpu": platform.processor() or platform.machine()}, indent=2, default=str))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
