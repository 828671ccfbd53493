"""Full-unit throughput: the synapse + vascular unit (multirate, 50-ms exchange windows) as unit-steps per
second (synapse steps) and simulated unit-seconds per wall second, next to a scipy per-unit loop and
torchdiffeq on the same equations, with the accuracy of each against a tight scipy reference.

Two tables:

* **throughput** of the engine as users run it (stochastic, ``--preset``), compiled, at each batch, with
  the fixed 0.02-ms step and event-paced (``paper``; unit-steps counted as the steps the columns took),
  with the projection for the paper's case (50 units for 60 s, target <= 5 min) and the ratio to the
  authors' code (6e6 RK4 steps of 0.01 ms per vessel for 60 s, 295 s of wall time per simulated
  second per vessel under Octave, notes 9.2);
* **baselines** on the deterministic unit (release events and IP3R noise off; the t = 0 stimulus
  pulse still fires), per window: the synapse integrated with its window means of astrocytic Ca and
  cleft Glu, then the vascular block over the window with them. Engine: splitting step + ROS2;
  torchdiffeq: rk4 at the engine's dt (batched) + the engine's ROS2; scipy: solve_ivp RK45 per unit
  + Radau per unit; the engine with both steppings. Reference: the scipy loop at rtol 1e-9 (RK45) and 1e-10 (Radau). Reported: cost
  per unit-second and the relative error of the radius and of the astrocytic Ca at the end.

    python benchmarks/unit_throughput.py [--batches 1 50 1024 16384] [--windows 2] [--preset paper]
        [--baseline-windows 2] [--baseline-batches 1 50] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from scipy.integrate import solve_ivp

from ngvu_torch.cell import synapse as syn_mod
from ngvu_torch.cell import vascular as vas_mod
from ngvu_torch.cell.unit import SLOW_DT_MS, SUBMODELS, UnitModel
from ngvu_torch.integrate import splitting
from ngvu_torch.integrate.torchdiffeq_adapter import odeint_rows
from ngvu_torch.models import RunRequest
from ngvu_torch.params import load_params
from _timing import checked, elapsed

AUTHORS_WALL_PER_SIM_S = 295.0  # s of wall time per simulated second per vessel (Octave, one core)
RADIUS_UM = 4.0
I_CA, I_GLU = syn_mod.SCHEMA.idx["astro_ca"], syn_mod.SCHEMA.idx["glu_cleft"]


def engine(batch, windows, compile_step, preset, **options):
    """Wall time of ``windows`` exchange windows from t = 0, the set-up time of that run, the warm-up time, the
    synapse steps the columns took and the radius (um) and astrocytic Ca (uM) after them.

    A warm-up state advances one window first (it compiles; the compiled step is shared by every state of the
    configuration); then a fresh state is built (the set-up, e.g. the paper's resting-state calibration, timed
    on its own) and only its ``windows`` windows are timed. No time is a difference of two runs."""
    ps = load_params(SUBMODELS, preset)
    model = UnitModel()

    def fresh():
        req = RunRequest(member_ids=torch.arange(1), n_units=batch, duration_s=SLOW_DT_MS * 1e-3 * windows,
                         record=("radius", "ca_astro"), record_dt_ms=SLOW_DT_MS, compile=compile_step,
                         options=model.parse_options(options))
        req.inputs = model.check_inputs({"radius_um": RADIUS_UM}, req.members, batch)
        return model.init(ps, req)

    with splitting.single_thread("cpu"):
        t0 = time.perf_counter()
        model.advance(fresh(), SLOW_DT_MS * 1e-3)
        warm = elapsed(t0, f"warm-up (batch {batch})")
        t0 = time.perf_counter()
        state = fresh()
        setup = elapsed(t0, f"set-up (batch {batch})")
        t0 = time.perf_counter()
        model.advance(state, SLOW_DT_MS * 1e-3 * windows)
        wall = elapsed(t0, f"{windows} windows at batch {batch}")
    obs = model.observe(state, ("radius", "ca_astro"))
    clock = state.synapse.clock
    steps = float(clock[1][:batch].sum()) if isinstance(clock, tuple) else float(clock) * batch
    return wall, setup, warm, steps, float(obs["radius"][0, 0]), float(obs["ca_astro"][0, 0])


class Deterministic:
    """The deterministic paper unit for the baselines: synapse rhs with window integrals, vascular rhs."""

    def __init__(self, batch):
        ps = load_params(SUBMODELS, "paper")
        self.syn = syn_mod.Synapse(ps, syn_mod.options_for("paper", events=False, noise=False))
        self.vas = vas_mod.Vascular(ps, "paper")
        self.ps = self.syn.param_table(1)
        self.pv = self.vas.param_table(batch)
        self.ys = self.syn.init_state(batch)
        self.yv = self.vas.init_state(self.pv, torch.full((batch,), RADIUS_UM, dtype=torch.float64))

    def rhs_aug(self, t, x):
        """Synapse rhs plus the running integrals of astrocytic Ca (nM ms) and cleft Glu (mM ms)."""
        y = x[:-2]
        return torch.cat([self.syn.rhs(t, y, self.ps), y[I_CA][None], y[I_GLU][None]])

    def vascular_inputs(self, integrals):
        return {"ca_astro": integrals[0] / SLOW_DT_MS * 1e-3, "glu_cleft": integrals[1] / SLOW_DT_MS}


def scipy_loop(batch, windows, rtol_syn=1e-6, rtol_vas=1e-6):
    """Per unit and window: solve_ivp RK45 (synapse + integrals), then Radau (vascular)."""
    m = Deterministic(1)
    x0 = torch.cat([m.ys, torch.zeros(2, 1, dtype=torch.float64)])[:, 0].numpy()
    t0 = time.perf_counter()
    for _ in range(batch):
        x, yv = x0.copy(), m.yv[:, 0].numpy().copy()
        for w in range(windows):
            ta, tb = w * SLOW_DT_MS, (w + 1) * SLOW_DT_MS
            x[-2:] = 0.0
            sol = solve_ivp(lambda t, z: m.rhs_aug(t, torch.from_numpy(z)[:, None])[:, 0].numpy(), (ta, tb), x,
                            method="RK45", rtol=rtol_syn, atol=1e-9, max_step=0.05)
            x = sol.y[:, -1].copy()
            u = {k: v.reshape(1) for k, v in m.vascular_inputs(torch.from_numpy(x[-2:])).items()}
            sol = solve_ivp(lambda t, z: m.vas.rhs(torch.from_numpy(z)[:, None], m.pv[:, :1], u)[:, 0].numpy(),
                            (0.0, SLOW_DT_MS * 1e-3), yv, method="Radau", rtol=rtol_vas, atol=1e-12)
            yv = sol.y[:, -1].copy()
    return elapsed(t0, "scipy loop"), float(yv[vas_mod.SCHEMA.idx["radius"]]), float(x[I_CA]) * 1e-3


def torchdiffeq_rk4(batch, windows, dt):
    """Batched rk4 at the engine's dt for the synapse (torchdiffeq) + the engine's vascular ROS2 step."""
    m = Deterministic(batch)
    x = torch.cat([m.ys, torch.zeros(2, batch, dtype=torch.float64)])
    yv = m.yv
    n = int(round(SLOW_DT_MS / dt))
    t0 = time.perf_counter()
    with splitting.single_thread("cpu"):
        for w in range(windows):
            x = x.clone()
            x[-2:] = 0.0
            t = w * SLOW_DT_MS + torch.arange(n + 1, dtype=torch.float64) * dt
            x = odeint_rows(m.rhs_aug, x, t, method="rk4", step_size=dt)[-1]
            yv = m.vas.step(yv, m.pv, m.vascular_inputs(x[-2:]), SLOW_DT_MS * 1e-3)
    return elapsed(t0, "torchdiffeq rk4"), float(yv[vas_mod.SCHEMA.idx["radius"], 0]), float(x[I_CA, 0]) * 1e-3


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 50, 1024, 16384])
    ap.add_argument("--windows", type=int, default=2, help="50-ms exchange windows timed per batch")
    ap.add_argument("--preset", default="paper", choices=("paper", "seed"))
    ap.add_argument("--baseline-windows", type=int, default=2)
    ap.add_argument("--baseline-batches", type=int, nargs="+", default=[1, 50])
    ap.add_argument("--scipy-max-batch", type=int, default=1, help="the scipy loop is linear in the batch")
    ap.add_argument("--out", default="benchmarks/results/unit_throughput.json")
    args = ap.parse_args()
    dt = syn_mod.PRESET_OPTIONS[args.preset].default_dt_ms
    steppings = ("fixed", "paced") if args.preset == "paper" else ("fixed",)
    rows = []
    print(f"throughput ({args.preset}, stochastic, compiled, {args.windows} windows of {SLOW_DT_MS:g} ms)")
    for b in args.batches:
        for stepping in steppings:
            wall, setup, warm, steps, _, _ = engine(b, args.windows, True, args.preset, stepping=stepping)
            sim_s = SLOW_DT_MS * 1e-3 * args.windows
            r = {"table": "throughput", "batch": b, "preset": args.preset, "stepping": stepping, "wall_s": wall,
                 "setup_s": setup, "warmup_s": warm, "unit_steps_per_s": steps / wall,
                 "unit_sim_s_per_wall_s": b * sim_s / wall}
            r["projected_50_units_60_s_wall_s"] = 60.0 * 50 / r["unit_sim_s_per_wall_s"]
            r["speedup_vs_authors"] = AUTHORS_WALL_PER_SIM_S * r["unit_sim_s_per_wall_s"]
            rows.append(r)
            print(f"{b:>6} {stepping:<6} {r['unit_steps_per_s']:>10.3e} unit-steps/s {r['unit_sim_s_per_wall_s']:>9.3e}"
                  f" unit-s/s  50 units x 60 s: {r['projected_50_units_60_s_wall_s']:>7.0f} s wall  "
                  f"x{r['speedup_vs_authors']:.0f} vs authors  (set-up {setup:.1f} s, warm-up {warm:.0f} s)",
                  flush=True)

    nw = args.baseline_windows
    sim_s = SLOW_DT_MS * 1e-3 * nw
    _, r_ref, ca_ref = scipy_loop(1, nw, rtol_syn=1e-9, rtol_vas=1e-10)
    print(f"\nbaselines (deterministic paper unit, {nw} windows; reference R = {r_ref:.6f} um, "
          f"astrocytic Ca = {ca_ref:.6f} uM)")
    pdt = syn_mod.PRESET_OPTIONS["paper"].default_dt_ms
    for b in args.baseline_batches:
        det = {"events": False, "noise": False}
        cases = [(f"engine {st} {how}", lambda st=st, c=c: engine(b, nw, c, "paper", stepping=st, **det))
                 for st in ("fixed", "paced") for how, c in (("eager", False), ("compiled", True))]
        cases.append(("torchdiffeq rk4", lambda: torchdiffeq_rk4(b, nw, pdt)))
        if b <= args.scipy_max_batch:
            cases.append(("scipy loop", lambda: scipy_loop(b, nw)))
        for name, fn in cases:
            out = fn()
            wall, radius, ca = checked(out[0], f"{name} at batch {b}"), out[-2], out[-1]
            r = {"table": "baselines", "batch": b, "method": name, "wall_s": wall,
                 "unit_sim_s_per_wall_s": b * sim_s / wall, "rel_err_radius": abs(radius - r_ref) / r_ref,
                 "rel_err_ca_astro": abs(ca - ca_ref) / ca_ref}
            rows.append(r)
            print(f"{b:>6} {name:<16} {r['unit_sim_s_per_wall_s']:>10.3e} unit-s/s   R rel err "
                  f"{r['rel_err_radius']:8.1e}   Ca_astro rel err {r['rel_err_ca_astro']:8.1e}", flush=True)
    scipy = [r for r in rows if r.get("method") == "scipy loop"]
    for r in rows:
        if r.get("table") == "baselines" and scipy:
            r["speedup_vs_scipy_loop"] = r["unit_sim_s_per_wall_s"] / scipy[0]["unit_sim_s_per_wall_s"]
    best = {b: max((r for r in rows if r.get("batch") == b and r.get("table") == "baselines"),
                   key=lambda r: r.get("speedup_vs_scipy_loop", 0.0)) for b in args.baseline_batches}
    if scipy:
        print("speed-up over the scipy loop per unit-second: "
              + ", ".join(f"batch {b}: x{r['speedup_vs_scipy_loop']:.0f} ({r['method']})" for b, r in best.items()))
        for r in rows:
            if r["table"] == "throughput":
                r["speedup_vs_scipy_loop"] = r["unit_sim_s_per_wall_s"] / scipy[0]["unit_sim_s_per_wall_s"]
        print("stochastic engine (throughput table) over the scipy loop: " + ", ".join(
            f"batch {r['batch']}: x{r['speedup_vs_scipy_loop']:.0f}" for r in rows if r["table"] == "throughput"))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"rows": rows, "torch": torch.__version__, "dt_ms": dt}, indent=1))


if __name__ == "__main__":
    main()
