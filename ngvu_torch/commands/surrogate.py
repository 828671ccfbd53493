"""``ngvu surrogate train|eval|predict``: neural surrogates of ensemble outputs (mean and variance)."""

from __future__ import annotations

import json
import math
from pathlib import Path

from ..errors import ConfigError

HELP = "train, check and query a neural surrogate (Gaussian MLP) of an ensemble store's outputs"


def _numbers(text: str, what: str, kind=int, example: str = "64,64") -> tuple:
    try:
        values = tuple(kind(x) for x in text.split(","))
    except ValueError:
        raise ConfigError(f"{what} {text!r}: allowed: comma-separated {kind.__name__}s, e.g. {example}") from None
    return values


def _model_path(path: str, must_exist: bool, overwrite: bool = False) -> Path:
    p = Path(path)
    if p.suffix != ".pt":
        raise ConfigError(f"MODEL {path}: a surrogate checkpoint ends in .pt")
    if must_exist and not p.is_file():
        raise ConfigError(f"MODEL {path}: no such checkpoint")
    if not must_exist:
        if p.exists() and not overwrite:
            raise ConfigError(f"--out {path} exists; use --overwrite")
        if p.exists():  # --overwrite replaces only a surrogate checkpoint that ngvu-torch wrote
            from ..checkpoint import load_checkpoint
            from ..uq.surrogate import FORMAT

            try:
                ours = p.is_file() and load_checkpoint(p)[1].get("format") == FORMAT
            except ConfigError:
                ours = False
            if not ours:
                raise ConfigError(f"--out {path} exists and is not a surrogate checkpoint written by ngvu-torch; "
                                  "it is never replaced, choose another path")
        if not p.resolve().parent.is_dir():
            raise ConfigError(f"--out {path}: directory {p.resolve().parent} does not exist")
    return p


def add_arguments(p) -> None:
    sub = p.add_subparsers(dest="action", required=True, parser_class=type(p))
    t = sub.add_parser("train", help="train on a store's train split, early stopping on its val split")
    t.add_argument("store", help="ensemble store (.zarr)")
    t.add_argument("--targets", required=True, help="comma-separated QoIs or recorded variables of the store")
    t.add_argument("--out", required=True, metavar="MODEL.pt", help="checkpoint to write")
    t.add_argument("--pca", type=int, help="reduce the targets to this many principal components (train split)")
    t.add_argument("--hidden", default="64,64", help="hidden layer widths (default 64,64)")
    t.add_argument("--fractions", metavar="TRAIN,VAL,TEST",
                   help="split of the design points (default 0.7,0.15,0.15; eval --split uses the checkpoint's)")
    t.add_argument("--ensemble", type=int, default=5, help="networks in the deep ensemble (default 5)")
    t.add_argument("--epochs", type=int, default=1000, help="largest number of epochs (default 1000)")
    t.add_argument("--patience", type=int, default=100, help="early-stopping patience in epochs (default 100)")
    t.add_argument("--lr", type=float, default=3e-3, help="Adam learning rate (default 3e-3)")
    t.add_argument("--batch-size", type=int, default=64, help="batch size (default 64)")
    t.add_argument("--seed", type=int, default=0, help="initialisation and shuffling seed (default 0)")
    t.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N (default cpu)")
    t.add_argument("--overwrite", action="store_true", help="replace an existing checkpoint")
    t.add_argument("--allow-incomplete", action="store_true", help="train on a store that fails its integrity "
                                                                   "check (its missing members left out)")
    t.add_argument("--no-progress", action="store_true", help="no progress bar")
    e = sub.add_parser("eval", help="R2, NRMSE, noise floor, interval coverage, parity and coverage PNGs")
    e.add_argument("model", metavar="MODEL.pt")
    e.add_argument("store", help="ensemble store of the same inputs (e.g. sampled with another seed)")
    e.add_argument("--split", choices=("all", "train", "val", "test"), default="all",
                   help="members to check (default all; a fresh store has no training members)")
    e.add_argument("--json", metavar="PATH", help="write the metrics as JSON")
    e.add_argument("--plots", metavar="PREFIX", help="PNG prefix (default: the store path without .zarr)")
    e.add_argument("--allow-incomplete", action="store_true", help="check on a store that fails its integrity "
                                                                   "check (its missing members left out)")
    q = sub.add_parser("predict", help="predicted mean and standard deviation at one parameter point")
    q.add_argument("model", metavar="MODEL.pt")
    q.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help="input value (repeatable)")


def run(args) -> int:
    return {"train": _train, "eval": _eval, "predict": _predict}[args.action](args)


def _train(args) -> int:
    from ..uq.surrogate import Surrogate, TrainConfig

    out = _model_path(args.out, must_exist=False, overwrite=args.overwrite)
    cfg = TrainConfig(hidden=_numbers(args.hidden, "--hidden"), ensemble=args.ensemble, lr=args.lr,
                      batch_size=args.batch_size, max_epochs=args.epochs, patience=args.patience, seed=args.seed,
                      device=args.device).check()
    targets = [t for t in args.targets.split(",") if t]
    fractions = None if args.fractions is None else _numbers(args.fractions, "--fractions", float, "0.5,0.15,0.35")
    sur, report = Surrogate.train(args.store, targets, config=cfg, pca=args.pca, fractions=fractions,
                                  progress=not args.no_progress, allow_incomplete=args.allow_incomplete)
    sur.save(out)
    ex = report["excluded"]["train"]
    print(f"wrote {out}: {len(sur.labels)} output(s) from {report['members']['train']} training and "
          f"{report['members']['val']} validation members (excluded: {ex['failed']} failed, {ex['nonfinite']} "
          f"non-finite); best validation NLL {min(report['best_val_nll']):.4g} at epoch "
          f"{report['best_epoch']}; {report['train_s']:.1f} s")
    return 0


def _eval(args) -> int:
    from ..uq.evaluation import evaluate, plot
    from ..uq.surrogate import Surrogate

    sur = Surrogate.load(_model_path(args.model, must_exist=True))
    results, data = evaluate(sur, args.store, None if args.split == "all" else args.split, args.allow_incomplete)
    print(f"{'output':24s} {'n':>5s} {'R2':>8s} {'NRMSE':>8s} {'noise sd':>10s} {'achiev. R2':>10s} "
          f"{'cov50':>6s} {'cov90':>6s} {'linear R2':>9s}")
    for lab, r in results.items():
        print(f"{lab:24s} {r['n']:5d} {r['r2']:8.4f} {r['nrmse']:8.4f} {r['noise_sd']:10.4g} "
              f"{r['achievable_r2']:10.4f} {r['coverage50']:6.3f} {r['coverage90']:6.3f} {r['linear_r2']:9.4f}")
    if args.json:
        Path(args.json).write_text(json.dumps(
            {k: {m: (None if isinstance(v, float) and not math.isfinite(v) else v) for m, v in r.items()}
             for k, r in results.items()}, indent=2))
        print(f"wrote {args.json}")
    prefix = args.plots or str(Path(args.store)).removesuffix(".zarr")
    for f in plot(results, data, sur.labels, prefix):
        print(f"wrote {f}")
    return 0


def _predict(args) -> int:
    import numpy as np

    from ..params import parse_overrides
    from ..uq.surrogate import Surrogate

    sur = Surrogate.load(_model_path(args.model, must_exist=True))
    try:
        values = parse_overrides(args.set)
    except ConfigError as e:
        raise ConfigError(str(e).replace("--set", "--set (surrogate input)")) from None
    mean, sd = sur.predict({k: np.asarray([v]) for k, v in values.items()})
    for j, lab in enumerate(sur.labels):
        unit = sur.meta["target_units"].get(lab.split("[")[0], "")
        print(f"{lab}: {mean[0, j]:.6g} +- {sd[0, j]:.3g} {unit}")
    return 0
