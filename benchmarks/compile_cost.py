"""The constants of ``compile="auto"`` (:func:`ngvu_torch.compile_cache.pays`): per-step cost of the synapse
(eager and compiled) at padded batch widths, the per-window cost of the vascular block, and the compile time
(the first interval minus a steady one). Run each mode in a fresh process; ``--cold`` points inductor at an
empty cache first (the cold compile time that ``auto`` assumes), without it the persistent cache is used.

    python benchmarks/compile_cost.py [--widths 64 1024] [--steps 500] [--compiled] [--cold] [--preset paper]

Prints one line per width and writes benchmarks/results/compile_cost_{eager,compiled}.json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

from _timing import elapsed

if "--cold" in sys.argv:
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = tempfile.mkdtemp(prefix="ngvu-cold-inductor-")

import torch  # noqa: E402

from ngvu_torch.cell import synapse as syn_mod  # noqa: E402
from ngvu_torch.cell.unit import SLOW_DT_MS, SUBMODELS, UnitModel  # noqa: E402
from ngvu_torch.integrate.splitting import single_thread  # noqa: E402
from ngvu_torch.models import RunRequest  # noqa: E402
from ngvu_torch.params import load_params  # noqa: E402


def measure(width: int, steps: int, compiled: bool, preset: str) -> dict:
    ps = load_params(SUBMODELS, preset)
    model = UnitModel()
    req = RunRequest(member_ids=torch.arange(width), n_units=1, duration_s=SLOW_DT_MS * 1e-3,
                     record=("radius",), record_dt_ms=SLOW_DT_MS, compile=compiled,
                     options={"stepping": "fixed"})  # the fixed step's constants (the paced ones: docs/synapse.md)
    req.inputs = model.check_inputs({"radius_um": 4.5}, width, 1)
    with single_thread("cpu"):
        state = model.init(ps, req)
        s = state.synapse
        dt = s.stepper.dt
        t0 = time.perf_counter()
        model.synapse.advance(s, steps * dt * 1e-3)
        first = elapsed(t0, "first synapse interval")
        t0 = time.perf_counter()
        model.synapse.advance(s, steps * dt * 1e-3)
        step_s = elapsed(t0, "synapse interval") / steps
        u = {"ca_astro": s.y[syn_mod.SCHEMA.idx["astro_ca"], :width] * 1e-3,
             "glu_cleft": s.y[syn_mod.SCHEMA.idx["glu_cleft"], :width]}
        t0 = time.perf_counter()
        model.vascular_window(state.vascular, u)
        vas_first = elapsed(t0, "first vascular window")
        t0 = time.perf_counter()
        model.vascular_window(state.vascular, u)
        vas_s = elapsed(t0, "vascular window")
    return {"width": width, "compiled": compiled, "preset": preset, "synapse_step_s": step_s,
            "synapse_compile_s": first - steps * step_s, "vascular_window_s": vas_s,
            "vascular_compile_s": vas_first - vas_s}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--widths", type=int, nargs="+", default=[64, 1024])
    ap.add_argument("--steps", type=int, default=500, help="synapse steps timed per width")
    ap.add_argument("--compiled", action="store_true")
    ap.add_argument("--cold", action="store_true", help="an empty inductor cache (set before torch is imported)")
    ap.add_argument("--preset", default="paper", choices=("paper", "seed"))
    args = ap.parse_args()
    rows = []
    for w in args.widths:
        r = measure(w, args.steps, args.compiled, args.preset)
        r["load_average"] = os.getloadavg()[0]
        rows.append(r)
        print(f"width {w:>6} {'compiled' if args.compiled else 'eager':>8}: synapse step {r['synapse_step_s'] * 1e6:9.1f} us"
              f" (first interval +{r['synapse_compile_s']:.1f} s), vascular window {r['vascular_window_s'] * 1e3:8.1f} ms"
              f" (first +{r['vascular_compile_s']:.1f} s), load {r['load_average']:.1f}", flush=True)
    out = Path(__file__).resolve().parent / "results" / f"compile_cost_{'compiled' if args.compiled else 'eager'}.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps({"rows": rows, "torch": torch.__version__, "cold": args.cold}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
