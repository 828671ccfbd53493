"""Oxygen benchmarks on brain99: Green's-function reference comparison, grid convergence, steady-solve speed.

* ``reference``: Secomb's parameter set (``--oxygen-preset secomb``), the flows of
  ``secomb_GreensV4_Brain_network.dat`` (``--flows network``), the tissue grid on the file's box;
  the finite-volume steady solve at ``--grid`` against :func:`ngvu_torch.micro.greens.solve_greens`
  (``--points`` tissue points per side, mirror images for the closed box unless ``--no-images``).
* ``convergence``: tissue pO2 statistics and the O2 budget of one preset at 16^3, 32^3, 64^3.
* ``speed``: one steady O2 solve (paper preset, solved flows, radii +-15 % per member) for
  ``--batches`` members on each of ``--grids`` (default ``--grid``), batched torch against scipy's sparse
  direct solve (``splu``) per member: member 0's Newton iteration count times one measured scipy
  factor-and-solve of its system (:func:`speed`), with the largest pO2 difference between the torch and
  the scipy-Newton solution beside it (scipy only on ``--scipy-grids``).
* ``timestep``: the implicit-Euler oxygen step of the coupled loop (``oxygen_dt_s``). From the steady
  state at the network radii the radii change once by a factor U(1 - ``--change``, 1 + ``--change``) per
  segment (default 3 %: the size of the units' spontaneous and evoked swings) and the pO2 follows over
  ``--duration`` s with each of ``--dts`` against a reference step ``--dt-ref``: the largest pO2 error
  (every vessel node and tissue cell, each whole second), the pO2 change itself for scale, Newton and Krylov
  iterations per step and seconds per simulated second.

    OMP_NUM_THREADS=1 python benchmarks/oxygen_solve.py reference --grid 32 --points 16
    OMP_NUM_THREADS=1 python benchmarks/oxygen_solve.py convergence --preset paper
    OMP_NUM_THREADS=1 python benchmarks/oxygen_solve.py speed --grids 32 --batches 1 8 64   # ~20 min
    OMP_NUM_THREADS=1 python benchmarks/oxygen_solve.py speed --grids 64 --batches 1   # torch only, ~2 min
    OMP_NUM_THREADS=1 python benchmarks/oxygen_solve.py timestep   # ~4 min

Prints JSON lines and writes benchmarks/results/oxygen_<mode>.json.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import scipy.sparse.linalg as spla
import torch

from ngvu_torch.micro.flow import CoupledFlow, FlowParams
from ngvu_torch.micro.grid import Grid3D
from ngvu_torch.micro.greens import solve_greens
from ngvu_torch.micro.network import read_network
from ngvu_torch.micro.prescribed import read_prescribed_flow
from ngvu_torch.micro.transport import (PRESET_SUBMODELS, OxygenParams, OxygenTransport, tissue_statistics,
                                        vessel_mean)
from ngvu_torch.params.loader import load_params
from ngvu_torch.units import PA_TO_MMHG
from _timing import elapsed

RESULTS = Path(__file__).resolve().parent / "results"
SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "brain99"
SECOMB = SHARED / "secomb_GreensV4_Brain_network.dat"


def _stats(po2_pa: torch.Tensor) -> dict:
    return {k: float(v[0]) for k, v in tissue_statistics(po2_pa * PA_TO_MMHG).items()}


def fv_secomb(grid_n: int, net, ps, pf) -> dict:
    """Finite-volume steady solve, Secomb's set and flows, grid on the file's box."""
    t = time.perf_counter()
    flow = CoupledFlow(net, Grid3D(net.box_lo, net.box_hi, (grid_n,) * 3), FlowParams.from_params(ps))
    radii = torch.as_tensor(net.radii)[None]
    ox = OxygenTransport(flow, OxygenParams.from_params(ps, "secomb"), haematocrit=pf.haematocrit)
    st = ox.steady(pf, radii)
    b = {k: float(v[0]) * 1e6 for k, v in ox.balance(st, pf, radii).items()}
    return {"grid": grid_n, "seconds": elapsed(t), "tissue": _stats(st.po2_tissue),
            "o2_cm3_per_s": b, "vessel_mean": float(vessel_mean(st.po2_vessel, net)[0]) * PA_TO_MMHG,
            "outflow_nodes": (st.po2_vessel[0, pf.outflow_nodes] * PA_TO_MMHG).tolist()}


def reference(args) -> dict:
    net = read_network(SECOMB)
    ps = load_params(["micro", *PRESET_SUBMODELS])
    pf = read_prescribed_flow(SECOMB, net)
    t = time.perf_counter()
    g = solve_greens(net, pf.flow[0].numpy(), pf.haematocrit, OxygenParams.from_params(ps, "secomb"),
                     m=args.points, images=not args.no_images)
    gref = {"points": args.points, "images": not args.no_images, "seconds": elapsed(t),
            "newton": g.newton_iterations, "tissue": _stats(torch.as_tensor(g.po2_tissue)[None]),
            "o2_cm3_per_s": {"delivered": g.delivered * 1e6, "consumed": g.consumed * 1e6, "outflow": g.outflow * 1e6},
            "vessel_mean": float((g.po2_blood * g.sub_length).sum() / g.sub_length.sum()) * PA_TO_MMHG,
            "outflow_nodes": (g.po2_node[pf.outflow_nodes] * PA_TO_MMHG).tolist()}
    fv = fv_secomb(args.grid, net, ps, pf)
    diff = {"mean": fv["tissue"]["mean"] - gref["tissue"]["mean"],
            **{k: fv["tissue"][k] - gref["tissue"][k] for k in ("p10", "p50", "p90")},
            "consumption_rel": fv["o2_cm3_per_s"]["consumed"] / gref["o2_cm3_per_s"]["consumed"] - 1,
            "vessel_mean": fv["vessel_mean"] - gref["vessel_mean"],
            "outflow_nodes_max": float(np.abs(np.subtract(fv["outflow_nodes"], gref["outflow_nodes"])).max())}
    return {"greens": gref, "finite_volume": fv, "difference": diff}


def convergence(args) -> dict:
    ps = load_params(["micro", *PRESET_SUBMODELS])
    rows = []
    for n in args.grids or [16, 32, 64]:
        if args.preset == "secomb":
            net = read_network(SECOMB)
            rows.append(fv_secomb(n, net, ps, read_prescribed_flow(SECOMB, net)))
            continue
        net = read_network(SHARED / "brain99_network.dgf")
        t = time.perf_counter()
        flow = CoupledFlow(net, Grid3D.around(net.nodes, n), FlowParams.from_params(ps))
        radii = torch.as_tensor(net.radii)[None]
        sol = flow.solve(radii)
        ox = OxygenTransport(flow, OxygenParams.from_params(ps, args.preset))
        st = ox.steady(sol, radii)
        inside = torch.as_tensor(((flow.grid.centres() >= net.box_lo) & (flow.grid.centres() <= net.box_hi)).all(1))
        rows.append({"grid": n, "seconds": elapsed(t),
                     "tissue": {k: float(v[0]) for k, v in
                                tissue_statistics(st.po2_tissue * PA_TO_MMHG, inside).items()},
                     "o2_cm3_per_s": {k: float(v[0]) * 1e6 for k, v in ox.balance(st, sol, radii).items()},
                     "vessel_mean": float(vessel_mean(st.po2_vessel, net)[0]) * PA_TO_MMHG})
    return {"preset": args.preset, "rows": rows}


def scipy_newton_step(ox: OxygenTransport, ops, c: torch.Tensor) -> tuple[float, np.ndarray]:
    """One Newton step of the steady problem at ``c`` [1, n] by scipy's sparse direct solve (SuperLU, its default
    COLAMD ordering): its seconds (factor and solve of the assembled Jacobian) and the correction ``dc`` (Pa)."""
    jac, _ = ox.jacobian(c, ops, None)
    a = jac.scipy(0).tocsc()
    res = ox.residual(c, ops, None)[0].cpu().numpy()
    t = time.perf_counter()
    dc = spla.splu(a).solve(-res)
    return elapsed(t, "scipy Newton step"), dc


def speed(args) -> dict:
    """Per grid: the batched torch steady solve at each of ``--batches`` (radii +-15 % per member, member 0 the
    same in every batch) against scipy per member. scipy's time is the Newton iteration count of member 0's solve
    (the pseudo-transient steps and the final Newton; every iteration is one sparse system of the same pattern)
    times one measured factor-and-solve of that system: a full scipy path is that many factorisations (about
    17 min at 32^3 on this CPU), beyond a benchmark run. The same step, taken from member 0's torch solution,
    is the scipy-Newton solution that the accuracy column compares against (``max_abs_diff_mmhg``, every
    vessel node and tissue cell)."""
    net = read_network(SHARED / "brain99_network.dgf")
    ps = load_params(["micro", *PRESET_SUBMODELS])
    rows = []
    for grid in args.grids or [args.grid]:
        flow = CoupledFlow(net, Grid3D.around(net.nodes, grid), FlowParams.from_params(ps), device=args.device)
        ox = OxygenTransport(flow, OxygenParams.from_params(ps, "paper"))

        def solve(b: int):
            rng = np.random.default_rng(1)  # row 0 (member 0) is the same for every batch size
            radii = torch.as_tensor(net.radii * rng.uniform(0.85, 1.15, (b, net.n_segments)), device=args.device)
            sol = flow.solve(radii)
            t = time.perf_counter()
            st = ox.steady(sol, radii)
            return st, elapsed(t, f"torch steady solve, {b} members"), sol, radii

        alone, alone_s, sol1, radii1 = solve(1)  # member 0 alone: its Newton count, the scipy step from its solution
        scipy = dict.fromkeys(("scipy_step_s", "scipy_per_member_s", "speedup_per_member", "max_abs_diff_mmhg"))
        if grid in args.scipy_grids:
            c1 = torch.cat([alone.po2_vessel, alone.po2_tissue], dim=1)
            step_s, dc = scipy_newton_step(ox, ox.operators(sol1, radii1), c1)
            scipy_solution = (c1 + torch.as_tensor(dc, device=c1.device)[None]).clamp(0, ox.p.po2_inlet)
            scipy |= {"scipy_step_s": step_s, "scipy_per_member_s": alone.newton_iterations * step_s}
        for b in args.batches:
            st, t_torch = (alone, alone_s) if b == 1 else solve(b)[:2]
            if scipy["scipy_step_s"] is not None:
                c0 = torch.cat([st.po2_vessel[:1], st.po2_tissue[:1]], dim=1)
                scipy |= {"speedup_per_member": scipy["scipy_per_member_s"] / (t_torch / b),
                          "max_abs_diff_mmhg": float((c0 - scipy_solution).abs().max()) * PA_TO_MMHG}
            rows.append({"grid": grid, "batch": b, "unknowns": ox.n, "torch_s": t_torch,
                         "torch_per_member_s": t_torch / b, "newton": st.newton_iterations,
                         "krylov": st.krylov_iterations, "scipy_newton_member0": alone.newton_iterations, **scipy,
                         "device": args.device, "threads": torch.get_num_threads()})
            print(json.dumps(rows[-1]), flush=True)
    head = ("grid", "batch", "unknowns", "torch_s", "torch_per_member_s", "newton", "scipy_step_s",
            "scipy_per_member_s", "speedup_per_member", "max_abs_diff_mmhg")
    print(" | ".join(head))
    for r in rows:
        print(" | ".join(f"{r[k]:.4g}" if isinstance(r[k], float) else "-" if r[k] is None else str(r[k])
                         for k in head))
    return {"rows": rows}


def timestep(args) -> dict:
    net = read_network(SHARED / "brain99_network.dgf")
    ps = load_params(["micro", *PRESET_SUBMODELS])
    flow = CoupledFlow(net, Grid3D.around(net.nodes, args.grid), FlowParams.from_params(ps), device=args.device)
    ox = OxygenTransport(flow, OxygenParams.from_params(ps, args.preset))
    r0 = torch.as_tensor(net.radii, device=args.device)[None]
    st = ox.steady(flow.solve(r0), r0)
    c0 = torch.cat([st.po2_vessel, st.po2_tissue], dim=1)
    rng = np.random.default_rng(2)
    radii = r0 * torch.as_tensor(rng.uniform(1 - args.change, 1 + args.change, net.n_segments), device=args.device)
    ops = ox.operators(flow.solve(radii), radii)
    marks = np.arange(1, int(round(args.duration)) + 1, dtype=float)

    def run(dt: float) -> dict:
        steps = round(args.duration / dt)
        if abs(steps * dt - args.duration) > 1e-9 or abs(1.0 / dt - round(1.0 / dt)) > 1e-9:
            raise SystemExit(f"--dts/--dt-ref {dt}: must divide 1 s and the duration")
        c, its, kr, at = c0, 0, 0, []
        t = time.perf_counter()
        for k in range(1, steps + 1):
            c, it, kk, _ = ox.step(c, ops, dt)
            its, kr = its + it, kr + kk
            if abs(k * dt - round(k * dt)) < 1e-9:
                at.append(c)
        return {"dt_s": dt, "states": torch.stack(at), "s_per_sim_s": elapsed(t, f"oxygen dt {dt}") / args.duration,
                "newton_per_step": its / steps, "krylov_per_newton": kr / max(its, 1)}

    ref = run(args.dt_ref)
    change = float((ref["states"] - c0[None]).abs().amax()) * PA_TO_MMHG
    rows = []
    for dt in args.dts:
        r = run(dt)
        err = (r.pop("states") - ref["states"]).abs().amax(dim=(1, 2)) * PA_TO_MMHG
        rows.append(r | {"max_err_mmhg": dict(zip(marks.tolist(), err.tolist())),
                         "max_change_mmhg": change, "dt_ref_s": args.dt_ref})
        print(json.dumps(rows[-1]), flush=True)
    ref.pop("states")
    head = ("dt_s", "s_per_sim_s", "newton_per_step", "krylov_per_newton")
    print(" | ".join(head + tuple(f"err_t{m:g}_mmhg" for m in marks)))
    for r in rows:
        print(" | ".join(f"{r[k]:.4g}" for k in head) + " | " +
              " | ".join(f"{e:.3g}" for e in r["max_err_mmhg"].values()))
    print(f"reference dt {args.dt_ref:g} s: {ref['s_per_sim_s']:.4g} s per simulated s; "
          f"largest pO2 change after the radius step {change:.3g} mmHg")
    return {"grid": args.grid, "preset": args.preset, "change": args.change, "duration_s": args.duration,
            "reference": ref, "rows": rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mode", choices=("reference", "convergence", "speed", "timestep"))
    ap.add_argument("--grid", type=int, default=32)
    ap.add_argument("--grids", type=int, nargs="+", help="convergence: default 16 32 64; speed: default --grid")
    ap.add_argument("--points", type=int, default=16, help="Green's tissue points per side")
    ap.add_argument("--no-images", action="store_true", help="Green's: infinite medium (GreensV4) instead of images")
    ap.add_argument("--preset", default="paper", choices=("paper", "seed", "secomb"))
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 64])
    ap.add_argument("--scipy-grids", type=int, nargs="*", default=[32],
                    help="speed: the grids where scipy is timed (one SuperLU factorisation of the 64^3 system took "
                         "about 29 min of this CPU)")
    ap.add_argument("--dts", type=float, nargs="+", default=[1.0, 0.5, 0.25, 0.1], help="timestep: steps in s")
    ap.add_argument("--dt-ref", type=float, default=0.02, help="timestep: the reference step in s")
    ap.add_argument("--change", type=float, default=0.03, help="timestep: relative radius change per segment")
    ap.add_argument("--duration", type=float, default=2.0, help="timestep: simulated s")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    out = {"reference": reference, "convergence": convergence, "speed": speed, "timestep": timestep}[args.mode](args)
    print(json.dumps(out, indent=1))
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / f"oxygen_{args.mode}.json").write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
