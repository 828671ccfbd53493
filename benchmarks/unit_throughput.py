"""Full-unit throughput: the synapse + vascular unit (paper preset, multirate) at several batch sizes,
eager and compiled, as unit-steps per second (synapse steps) and simulated unit-seconds per wall second,
with the projection for the paper's case (50 units for 60 s) and the ratio to the authors' code
(6e6 RK4 steps of 0.01 ms per vessel for 60 s, about 295 s of wall time per simulated second per
vessel under Octave, notes 9.2).

    python benchmarks/unit_throughput.py [--batches 1 50 1024] [--windows 4] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from ngvu_torch.cell.unit import SUBMODELS, UnitModel
from ngvu_torch.models import RunRequest
from ngvu_torch.params import load_params

AUTHORS_WALL_PER_SIM_S = 295.0  # s of wall time per simulated second per vessel (Octave, one core)


def timed(batch, windows, compile_step, preset):
    ps = load_params(SUBMODELS, preset)
    model = UnitModel()
    dt = 0.01 if preset == "seed" else 0.02

    def go(n):
        req = RunRequest(member_ids=torch.arange(1), n_units=batch, duration_s=0.05 * n, record=("radius",),
                         record_dt_ms=50.0, dt_ms=dt, inputs={"radius_um": 4.0})
        t0 = time.perf_counter()
        model.run(ps, req, compile=compile_step)
        return time.perf_counter() - t0

    warm = go(1)  # initial state (paper: resting calibration) and compilation
    wall = go(windows)
    sim_s = 0.05 * windows
    steps = sim_s * 1e3 / dt
    return {"batch": batch, "compiled": compile_step, "preset": preset, "wall_s": wall, "warmup_s": warm,
            "unit_steps_per_s": batch * steps / wall, "unit_sim_s_per_wall_s": batch * sim_s / wall,
            "projected_50_units_60_s_wall_s": 60.0 * 50 / (batch * sim_s / wall),
            "speedup_vs_authors": AUTHORS_WALL_PER_SIM_S * batch * sim_s / wall}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 50, 1024])
    ap.add_argument("--windows", type=int, default=4, help="50-ms exchange windows timed")
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--no-compile", action="store_true")
    ap.add_argument("--out", default="benchmarks/results/unit_throughput.json")
    args = ap.parse_args()
    rows = []
    for b in args.batches:
        for comp in (False,) if args.no_compile else (False, True):
            r = timed(b, args.windows, comp, args.preset)
            rows.append(r)
            print(f"{b:>6} {'compiled' if comp else 'eager':<9} {r['unit_steps_per_s']:>10.3e} unit-steps/s "
                  f"{r['unit_sim_s_per_wall_s']:>9.3e} unit-s/s  50 units x 60 s: "
                  f"{r['projected_50_units_60_s_wall_s']:>8.0f} s wall  x{r['speedup_vs_authors']:.0f} vs authors "
                  f"(warm-up {r['warmup_s']:.0f} s)", flush=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"rows": rows, "torch": torch.__version__}, indent=1))


if __name__ == "__main__":
    main()
