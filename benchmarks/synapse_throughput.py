"""Synapse throughput: unit-steps per second of this engine (eager and compiled splitting step),
torchdiffeq rk4 on the same equations in a [batch, n_state] layout, and a scipy solve_ivp loop over
units, each with its accuracy against a float64 reference (the deterministic synapse, events and
noise off, one 4-ms stimulus pulse, 10 ms simulated). The engine is timed over the window as one
record interval (how the unit runs it: one interval per 50-ms exchange window).

    python benchmarks/synapse_throughput.py [--batches 1 64 1024 16384] [--dt 0.02] [--t-end 10] [--out FILE.json]

Accuracy: max |V - V_ref| (mV) of the Glu bouton over the window and the relative error of the
bouton Ca at its end, against torchdiffeq dopri5 (rtol 1e-10) on the same right-hand side.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from scipy.integrate import solve_ivp

from ngvu_torch.cell.synapse import N_STREAMS, SCHEMA, SUBMODELS, Synapse, options_for
from ngvu_torch.integrate import rng, splitting
from ngvu_torch.integrate.torchdiffeq_adapter import odeint_rows
from ngvu_torch.params import load_params
from _timing import elapsed

IV, IC = SCHEMA.idx["glu_v"], SCHEMA.idx["glu_c"]


def setup(batch, dtype=torch.float64):
    ps = load_params(SUBMODELS, "paper")
    syn = Synapse(ps, options_for("paper", events=False, noise=False, stepping="fixed"))  # the fixed splitting step
    p = splitting.pad_columns(syn.param_table(batch, dtype=dtype), batch)
    y = splitting.pad_columns(syn.init_state(batch, dtype=dtype), batch)
    return syn, p, y


def reference(t_end):
    syn, p, y = setup(1)
    jumps = torch.tensor([0.0, 4.0], dtype=torch.float64)
    t = torch.linspace(0, t_end, 201, dtype=torch.float64)
    sol = odeint_rows(lambda tt, yy: syn.rhs(tt, yy, p[:, :1]), y[:, :1], t, rtol=1e-10, atol=1e-12, jump_t=jumps)
    return t.numpy(), sol[:, IV, 0].numpy(), float(sol[-1, IC, 0])


def engine(batch, dt, n_steps, compile_step):
    syn, p, y = setup(batch)
    keys = splitting.pad_columns(rng.stream_keys(0, torch.arange(batch), 1, N_STREAMS), batch)
    lo, hi = SCHEMA.bounds()
    stepper = syn.stepper(dt, compile_step)
    t_c = time.perf_counter()
    splitting.run(stepper, y, p, keys, n_steps=2, record_every=1, observe=lambda y, p: {}, lo=lo, hi=hi,
                  n_counts=4)
    warm = elapsed(t_c)
    # accuracy from a run that records every step; throughput from the same steps as one interval
    y_end, _, rec, _ = splitting.run(stepper, y, p, keys, n_steps=n_steps, record_every=1,
                                     observe=lambda y, p: {"v": y[IV, :1]}, lo=lo, hi=hi, n_counts=4)
    t0 = time.perf_counter()
    splitting.run(stepper, y, p, keys, n_steps=n_steps, record_every=n_steps, observe=lambda y, p: {},
                  lo=lo, hi=hi, n_counts=4)
    wall = elapsed(t0)
    return batch * n_steps / wall, rec["v"][0].numpy(), float(y_end[IC, 0]), warm


def torchdiffeq_rk4(batch, dt, n_steps):
    syn, p, y = setup(batch)
    t = torch.arange(n_steps + 1, dtype=torch.float64) * dt
    t0 = time.perf_counter()
    with splitting.single_thread("cpu"):
        sol = odeint_rows(lambda tt, yy: syn.rhs(tt, yy, p), y, t, method="rk4", step_size=dt)
    wall = elapsed(t0)
    return batch * n_steps / wall, sol[1:, IV, 0].numpy(), float(sol[-1, IC, 0])


def scipy_loop(batch, t_end):
    syn, p, y = setup(1)

    def f(t, x):
        return syn.rhs(t, torch.from_numpy(x)[:, None], p[:, :1])[:, 0].numpy()

    n_eval, wall, sol = 0, 0.0, None
    for _ in range(batch):
        t0 = time.perf_counter()
        sol = solve_ivp(f, (0.0, t_end), y[:, 0].numpy(), method="RK45", rtol=1e-6, atol=1e-8, max_step=0.05)
        wall += elapsed(t0)
        n_eval += sol.t.size - 1
    return n_eval / wall, sol, float(sol.y[IC, -1])


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 64, 1024, 16384])
    ap.add_argument("--dt", type=float, default=0.02)
    ap.add_argument("--t-end", type=float, default=10.0, help="simulated ms")
    ap.add_argument("--scipy-max-batch", type=int, default=64)
    ap.add_argument("--no-compile", action="store_true")
    ap.add_argument("--out", default="benchmarks/results/synapse_throughput.json")
    args = ap.parse_args()
    n_steps = int(round(args.t_end / args.dt))
    t_ref, v_ref, c_ref = reference(args.t_end)
    grid = np.arange(1, n_steps + 1) * args.dt

    def accuracy(v, c):
        return float(np.abs(np.interp(t_ref[1:], grid, v) - v_ref[1:]).max()), abs(c - c_ref) / c_ref

    rows = []
    for b in args.batches:
        cases = [("engine eager", lambda: engine(b, args.dt, n_steps, False))]
        if not args.no_compile:
            cases.append(("engine compiled", lambda: engine(b, args.dt, n_steps, True)))
        cases.append(("torchdiffeq rk4", lambda: torchdiffeq_rk4(b, args.dt, n_steps)))
        if b <= args.scipy_max_batch:
            cases.append(("scipy RK45 loop", lambda: scipy_loop(b, args.t_end)))
        for name, fn in cases:
            out = fn()
            if name.startswith("scipy"):
                rate, sol, c_end = out
                v_err = float(np.abs(np.interp(t_ref[1:], sol.t, sol.y[IV]) - v_ref[1:]).max())
                c_err = abs(c_end - c_ref) / c_ref
                warm = 0.0
            elif name.startswith("engine"):
                rate, v, c_end, warm = out
                v_err, c_err = accuracy(v, c_end)
            else:
                rate, v, c_end = out
                v_err, c_err = accuracy(v, c_end)
                warm = 0.0
            rows.append({"batch": b, "method": name, "unit_steps_per_s": rate, "max_abs_err_v_mV": v_err,
                         "rel_err_ca_end": c_err, "warmup_s": warm})
            print(f"{b:>6} {name:<17} {rate:>12.3e} unit-steps/s   |dV|max {v_err:7.3f} mV   "
                  f"Ca rel err {c_err:8.1e}   warm-up {warm:6.1f} s", flush=True)
    n_state = len(SCHEMA)
    syn, p, _ = setup(1)
    bytes_per_unit = 4 * (n_state + p.shape[0]) + 8 * N_STREAMS
    print(f"state + parameters + RNG keys per unit: {bytes_per_unit} bytes in float32 "
          f"({n_state} states, {p.shape[0]} parameters per member if all are per-member)")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"rows": rows, "dt_ms": args.dt, "t_end_ms": args.t_end,
                                          "bytes_per_unit_float32": bytes_per_unit,
                                          "torch": torch.__version__}, indent=1))


if __name__ == "__main__":
    main()
