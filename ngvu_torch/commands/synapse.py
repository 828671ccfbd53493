"""``ngvu synapse``: the batched quadripartite synapse (one member, N units) into a zarr store."""

from __future__ import annotations

from ..backend import DTYPES, parse_device, parse_dtype
from ..cell.synapse import SynapseModel, Stepping
from ..errors import ConfigError, check_range
from ..integrate import status as st
from ..outputs import add_out, prepare_output, write_dataset
from ..simulation import simulate

STEPPINGS = tuple(m.value for m in Stepping)
MAX_UNITS = 10**7  # units of one run: about 1 GiB of float64 state per 10^6 synapse units
HELP = "quadripartite synapse (HH boutons, release, spine, astrocyte) -> zarr (member, unit, time)"


def add_common(p, presets, duration: float, record_dt_ms: float) -> None:
    """Options shared by ``ngvu synapse`` and ``ngvu cell``."""
    p.add_argument("--units", type=int, default=1, help=f"units, 1 ... {MAX_UNITS:.0e} (default 1)")
    p.add_argument("--duration", type=float, default=duration, help=f"simulated seconds (default {duration})")
    p.add_argument("--preset", default="paper", help=f"{' | '.join(presets)} (default paper)")
    p.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    p.add_argument("--dt", type=float, help="synapse step in ms (default: paper 0.02, seed 0.01; paced: the finest)")
    add_stepping(p)
    p.add_argument("--record-dt", type=float, default=record_dt_ms,
                   help=f"record interval in ms (default {record_dt_ms:g})")
    p.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N (default cpu)")
    p.add_argument("--dtype", default="float64", help=f"{' | '.join(DTYPES)} (default float64)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="parameter override by dotted name, e.g. astrocyte.v_beta=0.3 (repeatable)")
    p.add_argument("--compile", choices=("auto", "yes", "no"), default="auto",
                   help="torch.compile the step (auto: where the expected eager time exceeds the compile time, "
                        "e.g. the unit from about 0.5 s; a persistent compile cache speeds up later runs)")
    add_out(p)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def add_stepping(p) -> None:
    """``--stepping paced|fixed`` (``ngvu synapse``, ``ngvu cell``, ``ngvu run``)."""
    p.add_argument("--stepping", choices=STEPPINGS, help="synapse stepping: paced (per unit as long as its state "
                   "allows, default of paper) or fixed (every step --dt, default of seed and the only one there)")


def stepping_options(args) -> dict:
    """The synapse option of ``--stepping`` (none where not given); ConfigError for ``paced`` with ``seed``."""
    if args.stepping is None:
        return {}
    if args.stepping == "paced" and args.preset == "seed":
        raise ConfigError("--stepping paced with --preset seed: the authors' per-step release law depends on the "
                          "step by design; allowed there: fixed")
    return {"stepping": args.stepping}


def check_common(args, presets) -> None:
    """Validate the shared options before any work."""
    if args.preset not in presets:
        raise ConfigError(f"--preset {args.preset!r}: allowed {', '.join(presets)}")
    if args.stepping is not None and args.preset not in SynapseModel.presets:
        raise ConfigError(f"--stepping with --preset {args.preset}: the stepping is the synapse's; allowed with "
                          f"the presets {', '.join(SynapseModel.presets)}")
    stepping_options(args)
    check_range("--units", args.units, 1, MAX_UNITS)
    if not args.duration > 0:
        raise ConfigError(f"--duration {args.duration}: must be > 0 s")
    parse_dtype(args.dtype, "--dtype")
    parse_device(args.device, "--device")
    prepare_output(args.out, args.overwrite)


def simulate_args(model: str, args, **kw):
    """:func:`ngvu_torch.simulation.simulate` with the shared options."""
    return simulate(model, preset=args.preset, duration_s=args.duration, record_dt_ms=args.record_dt,
                    overrides=args.set, seed=args.seed, dtype=args.dtype, device=args.device, compile=args.compile,
                    progress=not args.no_progress, dt_ms=args.dt, options=stepping_options(args) or None, **kw)


def command_config(command: str, args) -> dict:
    return {"command": command, **{k: v for k, v in vars(args).items() if not k.startswith("_")}}


def summary_line(out, ds, args) -> str:
    """``wrote PATH: N units, T s, preset P`` and every non-zero status with its count and meaning."""
    return (f"wrote {out}: {ds.sizes['unit']} units, {args.duration} s, preset {args.preset}"
            + st.summary(ds.status.values))


def run(args) -> int:
    check_common(args, SynapseModel.presets)
    ds = simulate_args("synapse", args, n_units=args.units)
    write_dataset(ds, args.out, command_config("synapse", args), overwrite=args.overwrite)
    print(summary_line(args.out, ds, args))
    return 0


def add_arguments(p) -> None:
    add_common(p, SynapseModel.presets, duration=1.0, record_dt_ms=1.0)
