"""Oxygen benchmarks on brain99: Green's-function reference comparison, grid convergence, steady-solve speed.

* ``reference``: Secomb's parameter set (``--oxygen-preset secomb``), the flows of
  ``secomb_GreensV4_Brain_network.dat`` (``--flows network``), the tissue grid on the file's box;
  the finite-volume steady solve at ``--grid`` against :func:`ngvu_torch.micro.greens.solve_greens`
  (``--points`` tissue points per side, mirror images for the closed box unless ``--no-images``).
* ``convergence``: tissue pO2 statistics and the O2 budget of one preset at 16^3, 32^3, 64^3.
* ``speed``: one steady O2 solve (paper preset, solved flows, radii +-15 % per member) for
  ``--batches`` members, batched torch vs scipy's sparse direct solve (``splu``) of the same Newton
  systems per member (same Newton iteration count, scipy timed on one member), with the largest
  pO2 difference between the torch and the scipy-Newton solution beside it.

    OMP_NUM_THREADS=1 python benchmarks/oxygen_solve.py reference --grid 32 --points 16
    OMP_NUM_THREADS=1 python benchmarks/oxygen_solve.py convergence --preset paper
    OMP_NUM_THREADS=1 python benchmarks/oxygen_solve.py speed --grid 32 --batches 1 64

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
    for n in args.grids:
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


def speed(args) -> dict:
    net = read_network(SHARED / "brain99_network.dgf")
    ps = load_params(["micro", *PRESET_SUBMODELS])
    flow = CoupledFlow(net, Grid3D.around(net.nodes, args.grid), FlowParams.from_params(ps), device=args.device)
    ox = OxygenTransport(flow, OxygenParams.from_params(ps, "paper"))
    rows = []
    for b in args.batches:
        rng = np.random.default_rng(1)
        radii = torch.as_tensor(net.radii * rng.uniform(0.85, 1.15, (b, net.n_segments)), device=args.device)
        sol = flow.solve(radii)
        t = time.perf_counter()
        st = ox.steady(sol, radii)
        t_torch = elapsed(t)
        # scipy: the same Newton path for member 0, every system by splu
        ops = ox.operators(sol, radii[:1])
        c = radii.new_zeros(1, ox.n)
        t = time.perf_counter()
        steps = [float(dt) for dt in 0.1 * 2.0 ** np.arange(24)] + [None]
        for dt in steps:
            step = None if dt is None else ox.time_terms(c, ops, dt)
            for _ in range(60):
                jac, _ = ox.jacobian(c, ops, step)
                res = ox.residual(c, ops, step)
                dc = spla.splu(jac.scipy(0).tocsc(), permc_spec="MMD_AT_PLUS_A").solve(-res[0].cpu().numpy())
                new = (c + torch.as_tensor(dc, device=c.device)[None]).clamp(0, ox.p.po2_inlet)
                change = float((new - c).abs().max() / new.abs().max())
                c = new
                if change < (1e-6 if dt is not None else 1e-11):
                    break
        t_scipy = elapsed(t)
        ref = torch.cat([st.po2_vessel[:1], st.po2_tissue[:1]], dim=1)
        rows.append({"grid": args.grid, "batch": b, "unknowns": ox.n, "torch_s": t_torch,
                     "torch_per_member_s": t_torch / b, "scipy_per_member_s": t_scipy,
                     "speedup_per_member": t_scipy / (t_torch / b), "newton": st.newton_iterations,
                     "krylov": st.krylov_iterations,
                     "max_abs_diff_mmhg": float((ref - c).abs().max()) * PA_TO_MMHG,
                     "device": args.device, "threads": torch.get_num_threads()})
        print(json.dumps(rows[-1]), flush=True)
    return {"rows": rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mode", choices=("reference", "convergence", "speed"))
    ap.add_argument("--grid", type=int, default=32)
    ap.add_argument("--grids", type=int, nargs="+", default=[16, 32, 64])
    ap.add_argument("--points", type=int, default=16, help="Green's tissue points per side")
    ap.add_argument("--no-images", action="store_true", help="Green's: infinite medium (GreensV4) instead of images")
    ap.add_argument("--preset", default="paper", choices=("paper", "seed", "secomb"))
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 64])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    out = {"reference": reference, "convergence": convergence, "speed": speed}[args.mode](args)
    print(json.dumps(out, indent=1))
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / f"oxygen_{args.mode}.json").write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
