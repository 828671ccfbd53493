"""``ngvu micro``: coupled 3D-1D capillary flow and oxygen for a network, batched over members.

Members replicate the run with radii R0 x ``--radii-scale`` (the coupled loop and the ensemble
layer pass per-member radii through :class:`~ngvu_torch.micro.flow.CoupledFlow` directly).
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
from ..micro.transport import OxygenParams, OxygenTransport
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
    p.add_argument("--hill", action="store_true", help="haemoglobin binding (Hill curve, Secomb's parameters)")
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
    ps = load_params(["micro"], overrides=parse_overrides(args.set))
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
    if args.oxygen == "transient" and not (np.isfinite(args.duration) and args.dt > 0
                                           and args.duration >= args.dt and args.record_dt >= args.dt):
        raise ConfigError(f"--duration {args.duration} / --dt {args.dt} / --record-dt {args.record_dt}: "
                          f"need 0 < dt <= record-dt and dt <= duration (finite)")


def run(args) -> int:
    out = prepare_output(args.out, args.overwrite)
    _validate(args)
    ps = _params(args)
    net = read_network(args.network) if args.network else synthetic_network(args.synthetic or 0)
    grid = Grid3D.around(net.nodes, args.grid)
    flow = CoupledFlow(net, grid, FlowParams.from_params(ps), device=args.device)
    radii = flow.check_radii(torch.as_tensor(net.radii * args.radii_scale)[None].repeat(args.members, 1))
    sol = flow.solve(radii)
    ox = OxygenTransport(flow, OxygenParams.from_params(ps, hill=args.hill))
    if args.oxygen == "steady":
        state = ox.steady(sol, radii)
        po2_v, po2_t, times = state.po2_vessel, state.po2_tissue, None
    else:
        every = max(1, int(round(args.record_dt / args.dt)))
        times, states = ox.transient(sol, radii, args.duration, args.dt, every, progress=not args.no_progress)
        po2_v, po2_t = states[:, :, : flow.n1].transpose(0, 1), states[:, :, flow.n1:].transpose(0, 1)
    ds = _dataset(net, grid, flow, sol, radii, po2_v, po2_t, times)
    config = {"network": args.network or f"synthetic:{args.synthetic or 0}", "grid": args.grid,
              "oxygen": args.oxygen, "hill": args.hill, "radii_scale": args.radii_scale, "members": args.members,
              "duration": args.duration, "dt": args.dt, "device": args.device, "params": ps.resolved(),
              "network_stats": net.stats(),
              "flow_krylov_iterations": sol.iterations, "flow_relative_residual": sol.relative_residual}
    write_dataset(ds, out, config, overwrite=args.overwrite)
    if args.plot:
        _plot(ds, out)
    print(f"wrote {out}: {net.n_segments} segments, grid {args.grid}^3, {args.members} member(s); "
          f"inflows {', '.join(f'{q:.3e}' for q in ds['inflow'].values[0])} cm^3/s" + status.summary(ds.status.values))
    return 0


def _dataset(net, grid, flow, sol, radii, po2_v, po2_t, times) -> xr.Dataset:
    """The run as an xarray Dataset with units on every variable (:func:`ngvu_torch.outputs.dataset`)."""
    zyx = ("z", "y", "x")
    b = radii.shape[0]
    tdims, tshape = ((), ()) if times is None else (("time",), (len(times),))
    finite = torch.isfinite(sol.p_vessel).all(1) & torch.isfinite(po2_t.reshape(b, -1)).all(1)
    v = {
        "pressure_vessel": (("member", "node"), sol.p_vessel * PA_TO_MMHG, "mmHg", "vessel pressure p1"),
        "flow": (("member", "segment"), m3s_to_cm3s(sol.flow), "cm^3/s", "segment flow (from node0 to node1)"),
        "velocity": (("member", "segment"), sol.velocity * 1e3, "mm/s", "mean blood velocity Q / (pi R^2)"),
        "wall_shear_stress": (("member", "segment"), sol.wall_shear_stress, "Pa",
                              "wall shear stress 4 mu |Q| / (pi R^3)"),
        "transmural_pressure": (("member", "segment"), sol.transmural * PA_TO_MMHG, "mmHg",
                                "segment mean p1 minus surface-averaged tissue pressure"),
        "radius": (("member", "segment"), radii * M_TO_UM, "um", "segment radius"),
        "leakage": (("member", "node"), m3s_to_cm3s(sol.leakage), "cm^3/s", "wall leakage vessel -> tissue"),
        "inflow": (("member", "component"), m3s_to_cm3s(sol.inflow), "cm^3/s", "Murray inflow of each component"),
        "pressure_tissue": (("member",) + zyx, sol.p_tissue.cpu().numpy().reshape(b, *grid.zyx) * PA_TO_MMHG, "mmHg",
                            "tissue (interstitial) pressure p3"),
        "darcy_velocity": (("member", "axis") + zyx, flow.darcy_velocity(sol.p_tissue) * 1e3, "mm/s",
                           "tissue Darcy velocity -K3 grad p3 (axis 0, 1, 2 = x, y, z)"),
        "po2_vessel": (("member",) + tdims + ("node",), po2_v * PA_TO_MMHG, "mmHg", "vessel pO2"),
        "po2_tissue": (("member",) + tdims + zyx, po2_t.reshape(b, *tshape, *grid.zyx) * PA_TO_MMHG, "mmHg",
                       "tissue pO2"),
    }
    coords = {
        "x": ("x", grid.axis_centres(0) * M_TO_UM, {"units": "um"}),
        "y": ("y", grid.axis_centres(1) * M_TO_UM, {"units": "um"}),
        "z": ("z", grid.axis_centres(2) * M_TO_UM, {"units": "um"}),
        "node_position": (("node", "xyz"), net.nodes * M_TO_UM, {"units": "um"}),
        "segment_nodes": (("segment", "end"), net.edges),
        "node_component": ("node", flow.bc.components),
        "node_role": ("node", _roles(net, flow.bc), {"long_name": "0 interior, 1 inflow, 2 outflow"}),
    }
    if times is not None:
        coords["time"] = ("time", times, {"units": "s"})
    return dataset(v, status=torch.where(finite, status.OK, status.NONFINITE), coords=coords)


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
    """PNGs of the central z-slice: tissue Darcy speed with the vessels coloured by |velocity|, tissue
    pO2 with the vessels coloured by their pO2; only the segments within two grid cells of the slice."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    k = ds.sizes["z"] // 2
    z0 = float(ds["z"][k])
    dz = float(ds["z"][1] - ds["z"][0]) if ds.sizes["z"] > 1 else np.inf
    base = str(out)[: -len(".zarr")]
    speed = np.sqrt((ds["darcy_velocity"].isel(member=0, z=k) ** 2).sum("axis"))
    po2 = ds["po2_tissue"].isel(member=0, z=k)
    po2_node = ds["po2_vessel"].isel(member=0)
    if "time" in po2.dims:
        po2, po2_node = po2.isel(time=-1), po2_node.isel(time=-1)
    pos, seg = ds["node_position"].values, ds["segment_nodes"].values
    near = near_slice(pos, seg, z0, 2 * dz)
    vessel = {"velocity": (np.abs(ds["velocity"].isel(member=0).values), "vessel |velocity| (mm/s)"),
              "po2": (po2_node.values[seg].mean(axis=1), "vessel pO2 (mmHg)")}
    for name, img, label in (("velocity", speed, f"tissue Darcy speed ({ds['darcy_velocity'].attrs['units']})"),
                             ("po2", po2, "tissue pO2 (mmHg)")):
        fig, ax = plt.subplots(figsize=(6.5, 5))
        m = ax.pcolormesh(ds["x"], ds["y"], np.asarray(img), shading="auto", cmap="viridis")
        fig.colorbar(m, ax=ax, label=label)
        values, vlabel = vessel[name]
        lines = LineCollection(pos[seg[near]][:, :, :2], array=values[near], cmap="magma", linewidths=2.0)
        ax.add_collection(lines)
        fig.colorbar(lines, ax=ax, label=vlabel)
        ax.set(xlabel="x (um)", ylabel="y (um)", aspect="equal")
        ax.set_title(f"slice z = {z0:.1f} um; {int(near.sum())} of {len(seg)} segments within {2 * dz:.1f} um",
                     fontsize=9)
        fig.savefig(f"{base}_{name}.png", dpi=120, bbox_inches="tight")
        plt.close(fig)
