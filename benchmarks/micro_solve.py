"""Benchmark: batched coupled pressure solve and oxygen step vs sequential scipy direct solves.

For batches of 1, 8 and 64 members (brain99-like network, radii randomly +-15 %, grid 32^3 by
default) it times, in float64 on the CPU:

* ``pressure``: one coupled 3D-1D pressure solve (batched PCG, all members together) and the
  same systems solved one after another by scipy's sparse LU (the bordered reference system);
* ``oxygen``: one implicit-Euler O2 step (dt = 0.1 s, Newton + batched BiCGSTAB), and the
  Newton linear systems of that step solved one member after another by scipy's sparse LU.

scipy is timed on ``--scipy-members`` members (default 2) and reported per member; the speed-up
is scipy time per member / torch time per member. Each batch size runs in a fresh process so the
peak resident memory (ru_maxrss) belongs to it; it is read after the torch solves and again after
scipy's factorisations. Prints a table, writes benchmarks/results/micro_solve.json.

    OMP_NUM_THREADS=1 python benchmarks/micro_solve.py [--grid 32] [--batches 1 8 64] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import scipy.sparse.linalg as spla
import torch
from _timing import elapsed

RESULTS = Path(__file__).resolve().parent / "results"


def measure(batch: int, grid_n: int, scipy_members: int, network: str | None, device: str = "cpu") -> dict:
    from ngvu_torch.micro.flow import CoupledFlow, FlowParams
    from ngvu_torch.micro.grid import Grid3D
    from ngvu_torch.micro.network import read_network
    from ngvu_torch.micro.synthetic import synthetic_network
    from ngvu_torch.micro.transport import OxygenParams, OxygenTransport
    from ngvu_torch.params.loader import load_params

    net = read_network(network) if network else synthetic_network(0)
    ps = load_params(["micro"])
    flow = CoupledFlow(net, Grid3D.around(net.nodes, grid_n), FlowParams.from_params(ps), device=device)
    rng = np.random.default_rng(1)
    radii = torch.as_tensor(net.radii * rng.uniform(0.85, 1.15, (batch, net.n_segments)), device=device)
    flow.solve(radii[:1])  # warm-up
    t = time.perf_counter()
    sol = flow.solve(radii)
    t_torch = elapsed(t)
    ox = OxygenTransport(flow, OxygenParams.from_params(ps, "seed"))  # the table below: seed O2
    ops = ox.operators(sol, radii)
    c = radii.new_zeros(batch, ox.n)
    t = time.perf_counter()
    _, newton, krylov, _ = ox.step(c, ops, 0.1)
    t_ox = elapsed(t)
    rss_torch = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # before any scipy factorisation
    k = min(scipy_members, batch)
    t = time.perf_counter()
    ref = flow.solve(radii[:k], method="direct")
    t_scipy = elapsed(t) / k
    err = float(((sol.flow[:k] - ref.flow).abs().max() / ref.flow.abs().max()))
    # scipy: the same number of Newton linear solves, sequentially, with the first Jacobian
    jac, _ = ox.jacobian(c, ops, ox.time_terms(c, ops, 0.1))
    t = time.perf_counter()
    for m in range(k):
        a = jac.scipy(m).tocsc()
        for _ in range(newton):
            spla.splu(a, permc_spec="MMD_AT_PLUS_A").solve(np.ones(ox.n))
    t_ox_scipy = elapsed(t) / k
    return {"batch": batch, "grid": grid_n, "device": device, "unknowns": flow.n, "nnz": flow.pattern.nnz,
            "pressure_torch_s": t_torch, "pressure_torch_per_member_s": t_torch / batch,
            "pressure_pcg_iterations": sol.iterations, "pressure_relative_residual": sol.relative_residual,
            "pressure_scipy_per_member_s": t_scipy, "pressure_speedup": t_scipy / (t_torch / batch),
            "pressure_flow_rel_diff_vs_scipy": err,
            "oxygen_step_torch_s": t_ox, "oxygen_step_torch_per_member_s": t_ox / batch,
            "oxygen_newton_iterations": newton, "oxygen_bicgstab_iterations": krylov,
            "oxygen_step_scipy_per_member_s": t_ox_scipy, "oxygen_speedup": t_ox_scipy / (t_ox / batch),
            "peak_rss_torch_mb": rss_torch,
            "peak_rss_with_scipy_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "torch_threads": torch.get_num_threads()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grid", type=int, default=32)
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 8, 64])
    ap.add_argument("--scipy-members", type=int, default=2)
    ap.add_argument("--network", help="network file (default: synthetic seed 0)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu", help="torch device of the batched solves (scipy stays on the CPU)")
    ap.add_argument("--one", type=int, help=argparse.SUPPRESS)  # internal: measure one batch size
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.one is not None:
        print(json.dumps(measure(args.one, args.grid, args.scipy_members, args.network, args.device)))
        return
    rows = []
    for b in args.batches:
        cmd = [sys.executable, __file__, "--one", str(b), "--grid", str(args.grid), "--threads", str(args.threads),
               "--scipy-members", str(args.scipy_members), "--device", args.device]
        cmd += ["--network", args.network] if args.network else []
        rows.append(json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout))
    head = (f"{'batch':>5} {'p torch/m [s]':>13} {'p scipy/m [s]':>13} {'p x':>7} {'PCG it':>6} "
            f"{'O2 torch/m [s]':>14} {'O2 scipy/m [s]':>14} {'O2 x':>6} {'RSS torch [MB]':>14} {'+scipy [MB]':>11}")
    print(f"grid {args.grid}^3, {rows[0]['unknowns']} unknowns, nnz {rows[0]['nnz']}, {args.threads} thread(s), "
          f"torch on {args.device}")
    print(head)
    for r in rows:
        print(f"{r['batch']:>5} {r['pressure_torch_per_member_s']:>13.4f} {r['pressure_scipy_per_member_s']:>13.3f} "
              f"{r['pressure_speedup']:>7.1f} {r['pressure_pcg_iterations']:>6} "
              f"{r['oxygen_step_torch_per_member_s']:>14.4f} {r['oxygen_step_scipy_per_member_s']:>14.3f} "
              f"{r['oxygen_speedup']:>6.1f} {r['peak_rss_torch_mb']:>14.0f} {r['peak_rss_with_scipy_mb']:>11.0f}")
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "micro_solve.json").write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
