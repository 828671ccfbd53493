"""Benchmark: batched 1D-0D arterial network (37 vessels) throughput on this CPU.

For batches of 1, 8 and 64 members, float64 and float32, eager and ``torch.compile``, it times
``--steps`` MUSCL-Hancock steps (after warm-up) at the production grid (1 cell/cm, at least one per
vessel) and the production step of a periodic beat (CFL 0.9: the steps per beat that the solver's
CFL control chooses from the second beat on), then reports wall seconds per simulated beat and member-beats per second,
and checks that the compiled step gives the eager result (batch 8, 200 steps).
The baseline is the authors' C++ solver (DG p = 2, SSP-RK3, dt 1.6e-5 s): about 82 s of CPU per
beat for one network on this machine (shared/reference/seed_macro_outputs/README.md), i.e.
1/82 member-beats/s. ``--accuracy`` also runs the float32 model to periodicity and prints Q0 and
the beat counts next to float64 (the accuracy the timings stand for).

Prints a table, writes benchmarks/results/arterial_throughput.json.

    OMP_NUM_THREADS=1 python benchmarks/arterial_throughput.py [--batches 1 8 64] [--steps 300]
        [--no-compile] [--accuracy]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from ngvu_torch.arterial import simulate
from ngvu_torch.arterial.network import load_network
from ngvu_torch.arterial.solver import ArterialModel
from ngvu_torch.params import load_params
from _timing import elapsed

RESULTS = Path(__file__).resolve().parent / "results"
BASELINE_S_PER_BEAT = 82.0  # authors' solver, CPU seconds per beat (one member)


def steps_per_beat(model: ArterialModel) -> int:
    """Steps of the first beat under the solver's CFL control (from the steady initial state)."""
    s = model.initial_state()
    lam = float(model.max_speed(s).max()) * 1.1
    samples = 100
    return samples * int(-(-model.period * lam // (model.cfl * samples)))


def production_steps_per_beat(cells_per_cm: float) -> int:
    """Steps per beat of a periodic run (the second beat's CFL control, as every later beat)."""
    return int(simulate(beats=2, tol=1e-12, cells_per_cm=cells_per_cm).steps_per_beat[0])


def time_steps(batch, dtype, compiled, n_steps, cells_per_cm, n_beat):
    arterial = load_params(["arterial"]).values("arterial")
    model = ArterialModel(load_network(), arterial, batch, cells_per_cm=cells_per_cm, compile=compiled, dtype=dtype)
    s = model.initial_state()
    dt = torch.full((batch, 1), model.period / n_beat, dtype=dtype)
    t0 = time.perf_counter()
    for j in range(20):  # warm-up (and compilation)
        s, _ = model.step(s, (j + 0.5) * dt[:, 0], dt)
    warm = elapsed(t0)
    t0 = time.perf_counter()
    for j in range(n_steps):
        s, _ = model.step(s, (j + 0.5) * dt[:, 0], dt)
    per_step = elapsed(t0) / n_steps
    assert bool(torch.isfinite(s.u).all())
    s_per_beat = per_step * n_beat
    return {"batch": batch, "dtype": str(dtype).replace("torch.", ""), "compiled": compiled,
            "steps_per_beat": n_beat, "ms_per_step": per_step * 1e3, "s_per_beat": s_per_beat,
            "member_beats_per_s": batch / s_per_beat, "warmup_s": warm,
            "speedup_vs_baseline": batch / s_per_beat * BASELINE_S_PER_BEAT}


def compiled_vs_eager(batch=8, n_steps=200, dtype=torch.float64) -> float:
    """Largest relative difference of the state after ``n_steps`` between compiled and eager steps."""
    arterial = load_params(["arterial"]).values("arterial")
    out = []
    for compiled in (False, True):
        model = ArterialModel(load_network(), arterial, batch, factors={"young_modulus": torch.linspace(0.8, 1.2, batch)},
                              compile=compiled, dtype=dtype)
        s = model.initial_state()
        dt = torch.full((batch, 1), model.period / steps_per_beat(model), dtype=dtype)
        for j in range(n_steps):
            s, _ = model.step(s, (j + 0.5) * dt[:, 0], dt)
        out.append(s.u[:, :, model.grid.real])
    return float(((out[1] - out[0]).abs() / out[0].abs().clamp_min(1e-3)).max())


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 8, 64])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--cells-per-cm", type=float, default=1.0)
    ap.add_argument("--no-compile", action="store_true")
    ap.add_argument("--accuracy", action="store_true")
    args = ap.parse_args()
    rows = []
    n_beat = production_steps_per_beat(args.cells_per_cm)
    print(f"{'batch':>5} {'dtype':>8} {'mode':>8} {'steps/beat':>10} {'ms/step':>8} {'s/beat':>8} "
          f"{'member-beats/s':>14} {'x baseline':>10}")
    for compiled in ([False] if args.no_compile else [False, True]):
        for dtype in (torch.float64, torch.float32):
            for b in args.batches:
                r = time_steps(b, dtype, compiled, args.steps, args.cells_per_cm, n_beat)
                rows.append(r)
                print(f"{b:>5} {r['dtype']:>8} {'compiled' if compiled else 'eager':>8} {r['steps_per_beat']:>10} "
                      f"{r['ms_per_step']:>8.3f} {r['s_per_beat']:>8.2f} {r['member_beats_per_s']:>14.3f} "
                      f"{r['speedup_vs_baseline']:>10.1f}", flush=True)
    out = {"baseline_s_per_beat": BASELINE_S_PER_BEAT, "threads": torch.get_num_threads(), "rows": rows}
    if not args.no_compile:
        out["compiled_vs_eager_max_rel_diff"] = compiled_vs_eager()
        print(f"compiled vs eager (batch 8, float64, 200 steps): max relative difference "
              f"{out['compiled_vs_eager_max_rel_diff']:.2e}")
    if args.accuracy:
        acc = {}
        for dtype in (torch.float64, torch.float32):
            t0 = time.perf_counter()
            r = simulate(beats=20, tol=1e-3, cells_per_cm=args.cells_per_cm, dtype=dtype)
            acc[str(dtype)] = {"q0": float(r.q0_vessel37[0]), "beats": int(r.beats[0]),
                               "root_p_min": float(r.pressure[0, 0, 0].min()),
                               "root_p_max": float(r.pressure[0, 0, 0].max()), "wall_s": elapsed(t0)}
            print(f"accuracy {dtype}: {acc[str(dtype)]}")
        out["accuracy"] = acc
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "arterial_throughput.json").write_text(json.dumps(out, indent=2))
    print(f"wrote {RESULTS / 'arterial_throughput.json'}")


if __name__ == "__main__":
    main()
