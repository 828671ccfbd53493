"""``ngvu micro``: coupled 3D-1D capillary flow and oxygen for a network, batched over members.

Members replicate the run with radii R0 x ``--radii-scale`` (the coupled loop and the ensemble
layer pass per-member radii through :class:`~ngvu_torch.micro.flow.CoupledFlow` directly).

``--oxygen-preset paper|seed|secomb`` chooses the O2 physics (:mod:`ngvu_torch.micro.transport`;
default ``paper``, or ``seed`` when ``--hill`` is given: ``--hill`` is the seed preset's haemoglobin
switch). ``--flows solve`` (default) solves the 3D-1D flow; ``--flows network`` takes the segment
flows and haematocrit of a Secomb ``network.dat`` (:mod:`ngvu_torch.micro.prescribed`) and puts the
tissue grid on the file's box. The summary line gives tissue pO2 statistics over the network's box,
the O2 budget, the mean vessel pO2 and the pO2 at every outflow node (member 0).
"""

from __future__ import annotations

import numpy as np
import torch
import xarray as xr

from ..backend import parse_device
from ..errors import ConfigError, check_range
from ..integrate import status
from ..micro.flow import CoupledFlow, FlowParams
from ..micro.grid import Grid3D
from ..micro.network import read_network
from ..micro.synthetic import synthetic_network
from ..micro.prescribed import read_prescribed_flow
from ..micro.transport import (PRESET_SUBMODELS, PRESETS, STATISTICS, OxygenParams, OxygenTransport,
                               resolve_preset, tissue_statistics, vessel_mean)
from ..outputs import add_out, dataset, prepare_output, write_dataset
from ..params.loader import load_params, parse_overrides
from ..units import M_TO_UM, PA_TO_MMHG, m3s_to_cm3s

MAX_GRID = 256  # tissue cells per side: 256^3 unknowns already take GiBs per member
MAX_MEMBERS = 1024  # members of one run (each holds its tissue fields)
HELP = "3D-1D capillary network + tissue: pressures, flows, wall shear stress, pO2 (zarr)"


def add_arguments(p) -> None:
    src = p.add_mutually_exclusive_group()
    src.add_argument("--network", metavar="PATH", help="Secomb network.dat or DGF file (default: --synthetic 0)")
    src.add_argument("--synthetic", metavar="SEED", type=int, help="brain99-like synthetic network from SEED")
    p.add_argument("--q0", type=float, metavar="CM3_PER_S", help="root flow of the Murray tree (default 0.46)")
    p.add_argument("--gamma", type=float, help="Murray exponent in [2, 3.5] (default 3)")
    p.add_argument("--mean-pressure-mmhg", type=float, help="mean capillary pressure per component (default 30)")
    p.add_argument("--grid", type=int, default=32, help=f"tissue cells per side, 2 ... {MAX_GRID} (default 32)")
    p.add_argument("--oxygen", choices=("steady", "transient"), default="steady")
    p.add_argument("--duration", type=float, default=10.0, help="transient oxygen duration in s (default 10)")
    p.add_argument("--dt", type=float, default=0.1, help="oxygen time step in s (default 0.1)")
    p.add_argument("--record-dt", type=float, default=1.0, help="transient output interval in s (default 1)")
    p.add_argument("--hill", action="store_true",
                   help="haemoglobin binding of the seed preset (Hill curve, Secomb's values; implies --oxygen-preset seed)")
    p.add_argument("--oxygen-preset", choices=PRESETS,
                   help="O2 physics: paper (physiological, default), seed (the released code), secomb (GreensV4 set)")
    p.add_argument("--flows", choices=("solve", "network"), default="solve",
                   help="solve: 3D-1D flow solve (default); network: the flows of a Secomb network.dat (--network)")
    p.add_argument("--radii-scale", type=float, default=1.0, help="factor on all radii (default 1)")
    p.add_argument("--members", type=int, default=1, help="batch members (default 1)")
    p.add_argument("--set", action="append", default=[], metavar="micro.NAME=VALUE", help="parameter override")
    add_out(p)
    p.add_argument("--plot", action="store_true", help="PNGs of the central horizontal slice next to the store")
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (default cpu)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _params(args):
    """The micro parameters: ``--set`` first, then ``--q0``/``--gamma``/``--mean-pressure-mmhg`` (each
    range-checked under its own flag)."""
    ps = load_params(["micro", *PRESET_SUBMODELS], overrides=parse_overrides(args.set))
    for flag, name in (("q0", "q0"), ("gamma", "gamma"), ("mean_pressure_mmhg", "mean_pressure")):
        if getattr(args, flag) is not None:
            ps = ps.with_values({f"micro.{name}": getattr(args, flag)}, "--" + flag.replace("_", "-"))
    return ps


def _validate(args) -> None:
    check_range("--members", args.members, 1, MAX_MEMBERS)
    if args.synthetic is not None and args.synthetic < 0:
        raise ConfigError(f"--synthetic {args.synthetic}: the seed must be an integer >= 0")
    check_range("--grid", args.grid, 2, MAX_GRID, "tissue cells per side")
    if not (np.isfinite(args.radii_scale) and args.radii_scale > 0):
        raise ConfigError(f"--radii-scale {args.radii_scale}: must be a positive number")
    parse_device(args.device, "--device")
    try:
        resolve_preset(args.oxygen_preset, args.hill)
    except ConfigError as e:
        raise ConfigError(f"--oxygen-preset {args.oxygen_preset} --hill: {e}") from None
    if args.flows == "network" and not args.network:
        raise ConfigError("--flows network: needs --network PATH, a Secomb network.dat with segment flows")
    if args.oxygen == "transient" and not (np.isfinite(args.duration) and args.dt > 0
                                           and args.duration >= args.dt and args.record_dt >= args.dt):
        raise ConfigError(f"--duration {args.duration} / --dt {args.dt} / --record-dt {args.record_dt}: "
                          f"need 0 < dt <= record-dt and dt <= duration (finite)")


def run(args) -> int:
    out = prepare_output(args.out, args.overwrite)
    _validate(args)
    ps = _params(args)
    net = read_network(args.network) if args.network else synthetic_network(args.synthetic or 0)
    preset = resolve_preset(args.oxygen_preset, args.hill)
    if args.flows == "network":
        grid = Grid3D(net.box_lo, net.box_hi, (args.grid,) * 3)
    else:
        grid = Grid3D.around(net.nodes, args.grid)
    flow = CoupledFlow(net, grid, FlowParams.from_params(ps), device=args.device)
    radii = flow.check_radii(torch.as_tensor(net.radii * args.radii_scale)[None].repeat(args.members, 1))
    if args.flows == "network":
        sol = read_prescribed_flow(args.network, net, args.members, device=args.device)
        hd = sol.haematocrit
    else:
        sol, hd = flow.solve(radii), None
    ox = OxygenTransport(flow, OxygenParams.from_params(ps, preset, args.hill), haematocrit=hd)
    ops = ox.operators(sol, radii)
    if args.oxygen == "steady":
        state = ox.steady(sol, radii)
        c, times, converged = torch.cat([state.po2_vessel, state.po2_tissue], dim=1)[None], None, state.converged
    else:
        every = max(1, int(round(args.record_dt / args.dt)))
        times, c, converged = ox.transient(sol, radii, args.duration, args.dt, every, progress=not args.no_progress)
    budgets = [ox.budget(ck, ops) for ck in c]
    po2_v, po2_t = c[:, :, : flow.n1].transpose(0, 1), c[:, :, flow.n1:].transpose(0, 1)
    if times is None:
        po2_v, po2_t = po2_v[:, 0], po2_t[:, 0]
    inside = torch.as_tensor(((grid.centres() >= net.box_lo) & (grid.centres() <= net.box_hi)).all(axis=1))
    ds = _dataset(net, grid, flow, sol, radii, po2_v, po2_t, times, budgets, inside, args.flows, converged)
    config = {"network": args.network or f"synthetic:{args.synthetic or 0}", "grid": args.grid,
              "oxygen": args.oxygen, "oxygen_preset": preset, "hill": args.hill, "flows": args.flows,
              "radii_scale": args.radii_scale, "members": args.members,
              "duration": args.duration, "dt": args.dt, "device": args.device, "params": ps.resolved(),
              "network_stats": net.stats(), "tissue_box_cells": int(inside.sum())}
    if args.flows == "solve":
        config |= {"flow_krylov_iterations": sol.iterations, "flow_relative_residual": sol.relative_residual}
    write_dataset(ds, out, config, overwrite=args.overwrite)
    if args.plot:
        _plot(ds, out)
    print(f"wrote {out}: {net.n_segments} segments, grid {args.grid}^3, {args.members} member(s), oxygen {preset}, "
          f"flows {args.flows}; inflows {', '.join(f'{q:.3e}' for q in ds['inflow'].values[0])} cm^3/s; "
          + _o2_summary(ds) + status.summary(ds.status.values))
    return 0


def _o2_summary(ds: xr.Dataset) -> str:
    """Member 0's oxygen numbers (the last record of a transient run) for the summary line."""
    last = {"member": 0} | ({"time": -1} if "time" in ds.dims else {})
    s = {k: float(ds[f"po2_tissue_{k}"].isel(last)) for k in STATISTICS}
    outlets = np.flatnonzero(ds["node_role"].values == 2)
    pv = ds["po2_vessel"].isel(last).values
    return (f"tissue pO2 mean {s['mean']:.2f} SD {s['sd']:.2f} min {s['min']:.2f} max {s['max']:.2f} "
            f"p5/10/50/90/95 {s['p5']:.1f}/{s['p10']:.1f}/{s['p50']:.1f}/{s['p90']:.1f}/{s['p95']:.1f} mmHg, "
            f"below 1/5/10 mmHg {100 * s['below_1']:.1f}/{100 * s['below_5']:.1f}/{100 * s['below_10']:.1f} %; "
            f"O2 delivery {float(ds['o2_delivery'].isel(last)):.4e}, consumption "
            f"{float(ds['o2_consumption'].isel(last)):.4e}, outflow {float(ds['o2_outflow'].isel(last)):.4e} "
            f"cm^3 O2/s, extraction {float(ds['o2_extraction'].isel(last)):.3f}; mean vessel pO2 "
            f"{float(ds['po2_vessel_mean'].isel(last)):.2f} mmHg; outflow nodes "
            + ", ".join(f"{int(k)}: {pv[k]:.1f}" for k in outlets) + " mmHg")


def _dataset(net, grid, flow, sol, radii, po2_v, po2_t, times, budgets, inside, flows, converged) -> xr.Dataset:
    """The run as an xarray Dataset with units on every variable (:func:`ngvu_torch.outputs.dataset`);
    ``budgets``: one :meth:`~ngvu_torch.micro.transport.OxygenTransport.budget` per record; ``converged`` [B]:
    the member's oxygen solves converged (else status ``solver_failure``)."""
    zyx = ("z", "y", "x")
    b = radii.shape[0]
    tdims, tshape = ((), ()) if times is None else (("time",), (len(times),))
    finite = torch.isfinite(po2_v.reshape(b, -1)).all(1) & torch.isfinite(po2_t.reshape(b, -1)).all(1)
    mu = flow.viscosity(radii)
    bflux = sol.boundary_flux
    comp = torch.as_tensor(flow.bc.components)
    inflow = bflux.clamp_min(0).new_zeros(b, flow.bc.n_components).index_add_(1, comp, bflux.clamp_min(0))

    def per_record(key):
        v = torch.stack([m3s_to_cm3s(bd[key]) for bd in budgets], dim=1)  # [B, T]
        return v[:, 0] if times is None else v

    stats = tissue_statistics((po2_t if times is None else po2_t.reshape(b * len(times), -1)) * PA_TO_MMHG, inside)
    delivery, consumption, outflow = per_record("delivered"), per_record("consumed"), per_record("outflow")
    v = {
        "flow": (("member", "segment"), m3s_to_cm3s(sol.flow), "cm^3/s", "segment flow (from node0 to node1)"),
        "velocity": (("member", "segment"), sol.flow / (torch.pi * radii**2) * 1e3, "mm/s",
                     "mean blood velocity Q / (pi R^2)"),
        "wall_shear_stress": (("member", "segment"), 4 * mu * sol.flow.abs() / (torch.pi * radii**3), "Pa",
                              "wall shear stress 4 mu |Q| / (pi R^3)"),
        "radius": (("member", "segment"), radii * M_TO_UM, "um", "segment radius"),
        "inflow": (("member", "component"), m3s_to_cm3s(inflow), "cm^3/s", "inflow of each component"),
        "po2_vessel": (("member",) + tdims + ("node",), po2_v * PA_TO_MMHG, "mmHg", "vessel pO2"),
        "po2_tissue": (("member",) + tdims + zyx, po2_t.reshape(b, *tshape, *grid.zyx) * PA_TO_MMHG, "mmHg",
                       "tissue pO2"),
        "po2_vessel_mean": (("member",) + tdims, vessel_mean(po2_v, net) * PA_TO_MMHG, "mmHg",
                            "length-weighted mean vessel pO2"),
        "o2_delivery": (("member",) + tdims, delivery, "cm^3/s", "O2 delivered by the inflow (cm^3 O2/s)"),
        "o2_consumption": (("member",) + tdims, consumption, "cm^3/s", "O2 consumed by the tissue (cm^3 O2/s)"),
        "o2_outflow": (("member",) + tdims, outflow, "cm^3/s", "O2 leaving through the outflows (cm^3 O2/s)"),
        "o2_extraction": (("member",) + tdims, consumption / delivery, "1", "extraction fraction consumed / delivered"),
    }
    for key in STATISTICS:
        frac = key.startswith("below")
        v[f"po2_tissue_{key}"] = (("member",) + tdims, stats[key].reshape(b, *tshape), "1" if frac else "mmHg",
                                  (f"fraction of the tissue below {key[6:]} mmHg" if frac else f"tissue pO2 {key}")
                                  + " over the cells in the network's box")
    if flows == "solve":
        v |= {
            "pressure_vessel": (("member", "node"), sol.p_vessel * PA_TO_MMHG, "mmHg", "vessel pressure p1"),
            "transmural_pressure": (("member", "segment"), sol.transmural * PA_TO_MMHG, "mmHg",
                                    "segment mean p1 minus surface-averaged tissue pressure"),
            "leakage": (("member", "node"), m3s_to_cm3s(sol.leakage), "cm^3/s", "wall leakage vessel -> tissue"),
            "pressure_tissue": (("member",) + zyx, sol.p_tissue.cpu().numpy().reshape(b, *grid.zyx) * PA_TO_MMHG,
                                "mmHg", "tissue (interstitial) pressure p3"),
            "darcy_velocity": (("member", "axis") + zyx, flow.darcy_velocity(sol.p_tissue) * 1e3, "mm/s",
                               "tissue Darcy velocity -K3 grad p3 (axis 0, 1, 2 = x, y, z)"),
        }
        finite &= torch.isfinite(sol.p_vessel).all(1)
        role = _roles(net, flow.bc)
    else:
        bf = bflux[0].cpu().numpy()
        role = np.where(bf > 0, 1, np.where(bf < 0, 2, 0)).astype(np.int8)
    coords = {
        "x": ("x", grid.axis_centres(0) * M_TO_UM, {"units": "um"}),
        "y": ("y", grid.axis_centres(1) * M_TO_UM, {"units": "um"}),
        "z": ("z", grid.axis_centres(2) * M_TO_UM, {"units": "um"}),
        "node_position": (("node", "xyz"), net.nodes * M_TO_UM, {"units": "um"}),
        "segment_nodes": (("segment", "end"), net.edges),
        "node_component": ("node", flow.bc.components),
        "node_role": ("node", role, {"long_name": "0 interior, 1 inflow, 2 outflow"}),
    }
    if times is not None:
        coords["time"] = ("time", times, {"units": "s"})
    code = torch.where(converged.cpu(), status.OK, status.SOLVER_FAILURE)
    return dataset(v, status=torch.where(finite.cpu(), code, status.NONFINITE), coords=coords)


def _roles(net, bc) -> np.ndarray:
    role = np.zeros(net.n_nodes, dtype=np.int8)
    role[bc.inlet], role[bc.outlets] = 1, 2
    return role


def near_slice(pos: np.ndarray, seg: np.ndarray, z0: float, half_width: float) -> np.ndarray:
    """Segments (rows of ``seg``, node indices into ``pos`` [n, 3]) that come within ``half_width`` of
    the plane ``z = z0`` (same length unit)."""
    za, zb = pos[seg[:, 0], 2], pos[seg[:, 1], 2]
    lo, hi = np.minimum(za, zb), np.maximum(za, zb)
    return (lo <= z0 + half_width) & (hi >= z0 - half_width)


def _plot(ds: xr.Dataset, out) -> None:
    """PNGs (member 0, last record): the central z-slice of the tissue pO2 (and of the Darcy speed
    with solved flows) with the vessels within two grid cells coloured by pO2 (|velocity|); a pO2
    histogram of tissue cells and vessel nodes; the whole network (x-y projection) coloured by pO2."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    k = ds.sizes["z"] // 2
    z0 = float(ds["z"][k])
    dz = float(ds["z"][1] - ds["z"][0]) if ds.sizes["z"] > 1 else np.inf
    base = str(out)[: -len(".zarr")]
    last = {"member": 0} | ({"time": -1} if "time" in ds.dims else {})
    po2_all = ds["po2_tissue"].isel(last)
    po2_node = ds["po2_vessel"].isel(last).values
    pos, seg = ds["node_position"].values, ds["segment_nodes"].values
    seg_po2 = po2_node[seg].mean(axis=1)
    near = near_slice(pos, seg, z0, 2 * dz)
    panels = [("po2", po2_all.isel(z=k), "tissue pO2 (mmHg)", seg_po2, "vessel pO2 (mmHg)")]
    if "darcy_velocity" in ds:
        speed = np.sqrt((ds["darcy_velocity"].isel(member=0, z=k) ** 2).sum("axis"))
        panels.insert(0, ("velocity", speed, f"tissue Darcy speed ({ds['darcy_velocity'].attrs['units']})",
                          np.abs(ds["velocity"].isel(member=0).values), "vessel |velocity| (mm/s)"))
    for name, img, label, values, vlabel in panels:
        fig, ax = plt.subplots(figsize=(6.5, 5))
        m = ax.pcolormesh(ds["x"], ds["y"], np.asarray(img), shading="auto", cmap="viridis")
        fig.colorbar(m, ax=ax, label=label)
        lines = LineCollection(pos[seg[near]][:, :, :2], array=values[near], cmap="magma", linewidths=2.0)
        ax.add_collection(lines)
        fig.colorbar(lines, ax=ax, label=vlabel)
        ax.set(xlabel="x (um)", ylabel="y (um)", aspect="equal")
        ax.set_title(f"slice z = {z0:.1f} um; {int(near.sum())} of {len(seg)} segments within {2 * dz:.1f} um",
                     fontsize=9)
        fig.savefig(f"{base}_{name}.png", dpi=120, bbox_inches="tight")
        plt.close(fig)
    fig, ax = plt.subplots(figsize=(6.5, 4))
    bins = np.linspace(0, max(float(po2_all.max()), float(po2_node.max())) * 1.02 + 1e-9, 41)
    ax.hist(po2_all.values.ravel(), bins=bins, density=True, alpha=0.6, label=f"tissue ({po2_all.size} cells)")
    ax.hist(po2_node, bins=bins, density=True, alpha=0.6, label=f"vessel ({po2_node.size} nodes)")
    ax.set(xlabel="pO2 (mmHg)", ylabel="probability density (1/mmHg)", title="pO2 distribution (member 0)")
    ax.legend()
    fig.savefig(f"{base}_po2_histogram.png", dpi=120, bbox_inches="tight")
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(6.5, 5))
    lines = LineCollection(pos[seg][:, :, :2], array=seg_po2, cmap="plasma",
                           linewidths=1.0 + ds["radius"].isel(member=0).values / 2)
    ax.add_collection(lines)
    ax.autoscale()
    fig.colorbar(lines, ax=ax, label="vessel pO2, segment mean of its nodes (mmHg)")
    ax.set(xlabel="x (um)", ylabel="y (um)", aspect="equal", title="network coloured by pO2 (x-y projection)")
    fig.savefig(f"{base}_po2_network.png", dpi=120, bbox_inches="tight")
    plt.close(fig)
