"""Ensemble summaries from a store: statistics over the members that finished OK (xarray), plots.

For every recorded variable x [member, unit, time]: the ensemble mean, standard deviation
(population) and the 5/50/95 % quantiles across members, per unit and time; the printed table gives
them at the last time (pooled over units). For every QoI: mean, std and quantiles, and a histogram; for a Saltelli store, the first-order and
total Sobol' indices of every per-member QoI (:mod:`ngvu_torch.uq.sensitivity`).
Failed members (fatal status) are excluded and counted. The store is read by
:func:`.store.open_checked`: one that fails its integrity check is refused unless ``allow_incomplete``,
and then its missing members are listed. PNGs go next to the store:
``<store>.<variable>.png`` (mean line, +-std band, 5-95 % band, one panel per unit up to 4) and
``<store>.qoi.png`` (one histogram per QoI).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import xarray as xr

from ..errors import ConfigError
from ..integrate import status as st
from .store import open_checked


QUANTILES = (0.05, 0.5, 0.95)
MAX_PANELS = 4


def _stats(x: xr.DataArray, dim) -> dict[str, xr.DataArray]:
    q = x.quantile(list(QUANTILES), dim=dim)
    out = {"mean": x.mean(dim), "std": x.std(dim)}
    out.update({f"q{round(100 * p):02d}": q.sel(quantile=p, drop=True) for p in QUANTILES})
    return out


def summarize(path, plot: bool = False, allow_incomplete: bool = False) -> tuple[str, list[Path]]:
    """Text summary of the store at ``path`` and, with ``plot``, the PNG files written."""
    ds = open_checked(path, allow_incomplete)
    status = ds["status"].load()
    ok = ~st.fatal(torch.as_tensor(status.values))  # NO_POLE, NOT_PERIODIC: valid outputs (status.py)
    lines = [f"{path}: model {ds.attrs.get('model')}, {ds.sizes['member']} members (ok {int((status == st.OK).sum())}"
             + st.summary(status.values) + ")"]
    if ds.attrs["ngvu_missing_members"]:
        lines.append(f"incomplete store, {len(ds.attrs['ngvu_missing_members'])} member(s) missing and left out: "
                     + "; ".join(ds.attrs["ngvu_store_problems"]))
    good = ds.isel(member=np.flatnonzero(ok.numpy())) if int(ok.sum()) else None
    recorded = [v for v in ds.data_vars if ds[v].dims == ("member", "unit", "time")]
    qois = [v for v in ds.data_vars if "qoi" in ds[v].attrs]
    rows = [(f"{v} (t end)", good[v].isel(time=-1), ("member", "unit")) for v in recorded] + \
        [(v, good[v], good[v].dims) for v in qois] if good is not None else []
    w = max([24] + [len(label) for label, _, _ in rows])  # the label column fits the longest name
    lines.append(f"{'':{w}s} {'units':>8s} {'mean':>11s} {'std':>11s} " + " ".join(f"{f'q{round(100*p):02d}':>11s}"
                                                                              for p in QUANTILES))
    for label, x, dims in rows:
        s = {k: float(a) for k, a in _stats(x.load(), dims).items()}
        lines.append(f"{label:{w}s} {x.attrs.get('units', ''):>8s} " + " ".join(f"{s[k]:11.5g}" for k in s))
    lines += _sobol_lines(ds, qois)
    files = _plot(Path(path), good, recorded, qois) if plot and good is not None else []
    return "\n".join(lines), files


def _sobol_lines(ds: xr.Dataset, qois) -> list[str]:
    """First-order and total Sobol' indices of every per-member QoI of a Saltelli store."""
    if '"saltelli"' not in ds.attrs.get("salib_problem", ""):
        return []
    from ..uq.sensitivity import sobol_indices

    names = [str(n) for n in ds["param"].values]
    lines = ["Sobol' indices (S1 / ST, +- 95 % bootstrap half-width)", f"{'':24s} " + " ".join(f"{n:>24s}" for n in names)]
    for q in (q for q in qois if ds[q].dims == ("member",)):
        try:
            s = sobol_indices(ds, q)
        except ConfigError as e:
            lines.append(f"{q:24s} {e}")
            continue
        cells = [f"{s['S1'][i]:6.3f}+-{s['S1_conf'][i]:.3f} / {s['ST'][i]:6.3f}" for i in range(len(names))]
        lines.append(f"{q:24s} " + " ".join(f"{c:>24s}" for c in cells))
    return lines


def _plot(path: Path, ds: xr.Dataset, recorded, qois) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    stem = path.parent / path.name.removesuffix(".zarr")
    for v in recorded:
        s = {k: a.load() for k, a in _stats(ds[v], "member").items()}
        n = min(ds.sizes["unit"], MAX_PANELS)
        fig, axes = plt.subplots(n, 1, figsize=(7, 2.2 * n + 0.6), sharex=True, squeeze=False)
        t = ds["time"].values
        for u, ax in enumerate(axes[:, 0]):
            ax.fill_between(t, s["q05"][u], s["q95"][u], alpha=0.25, label="5-95 %")
            ax.fill_between(t, s["mean"][u] - s["std"][u], s["mean"][u] + s["std"][u], alpha=0.4, label="mean +- std")
            ax.plot(t, s["mean"][u], lw=1.2, label="mean")
            ax.set_ylabel(f"unit {u}\n[{ds[v].attrs.get('units', '')}]")
        axes[0, 0].set_title(f"{ds[v].attrs.get('long_name', v)} ({ds.sizes['member']} members"
                             f"{st.summary(ds['status'].values)})", fontsize=9)
        axes[0, 0].legend(fontsize=7, loc="best")
        axes[-1, 0].set_xlabel("time [s]")
        files.append(_save(fig, stem.with_name(f"{stem.name}.{v}.png")))
    if qois:
        fig, axes = plt.subplots(1, len(qois), figsize=(3.2 * len(qois), 2.8), squeeze=False)
        for ax, v in zip(axes[0], qois):
            x = ds[v].values.ravel()
            _histogram(ax, x[np.isfinite(x)])
            ax.set_xlabel(f"{v} [{ds[v].attrs.get('units', '')}]")
        axes[0, 0].set_ylabel("count")
        files.append(_save(fig, stem.with_name(f"{stem.name}.qoi.png")))
    return files


def _histogram(ax, x: np.ndarray) -> None:
    """Histogram of ``x``; a constant ``x`` (where ``bins="auto"`` gives a meaningless axis) is one bar
    at its value, with that value as the only tick and in the panel title."""
    if x.size and np.ptp(x) == 0:
        half = max(abs(float(x[0])) * 0.05, 1e-12)
        ax.bar([x[0]], [x.size], width=half)
        ax.set_xlim(x[0] - 2 * half, x[0] + 2 * half)
        ax.set_xticks([x[0]], [f"{x[0]:.6g}"])
        ax.set_title(f"constant: all {x.size} = {x[0]:.6g}", fontsize=8)
    else:
        ax.hist(x, bins="auto")


def _save(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
