"""Checking a surrogate against the members of a store: accuracy of the mean, the noise floor,
calibration of the predictive intervals, parity and coverage plots.

Per output j, with members' values y_i, predicted means mu_i and standard deviations s_i:

  * R^2 = 1 - sum (y_i - mu_i)^2 / sum (y_i - ybar)^2, and NRMSE = RMSE / (max y - min y);
  * the noise floor sigma_n^2: the pooled within-point variance of the replicates
    (sum over points of sum_r (y_pr - ybar_p)^2 / sum over points of (K_p - 1)); even the exact
    conditional mean E[y | theta] leaves it, so the achievable R^2 is 1 - sigma_n^2 / Var(y);
  * the coverage of the central 50 % and 90 % predictive intervals, mu +- z s with z the standard
    normal quantiles 0.674 and 1.645: the fraction of members inside (calibrated: 0.5 and 0.9);
  * ``linear_r2``: the R^2 of the surrogate's least-squares baseline (:meth:`Surrogate.predict_linear
    <ngvu_torch.uq.surrogate.Surrogate.predict_linear>`, the plane fitted on the same training members), the
    figure the network has to beat to be worth it (NaN for a checkpoint without it).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy import stats

from ..errors import ConfigError
from .dataset import EnsembleDataset

LEVELS = np.round(np.arange(0.1, 1.0, 0.1), 2)  # nominal levels of the coverage curve


def noise_floor(y: np.ndarray, point: np.ndarray) -> np.ndarray:
    """Pooled within-point variance of ``y`` [n, k] grouped by design ``point`` [n]; NaN without replicates."""
    out = np.zeros(y.shape[1])
    dof = 0
    for p in np.unique(point):
        rows = y[point == p]
        if len(rows) > 1:
            out += ((rows - rows.mean(0)) ** 2).sum(0)
            dof += len(rows) - 1
    return out / dof if dof else np.full(y.shape[1], np.nan)


def coverage(y, mu, sd, level: float) -> np.ndarray:
    z = stats.norm.ppf(0.5 + level / 2)
    return (np.abs(y - mu) <= z * sd).mean(axis=0)


def metrics(y: np.ndarray, mu: np.ndarray, sd: np.ndarray, point: np.ndarray, labels,
            mu_linear: np.ndarray | None = None) -> dict:
    """The contract of ``--json``: per label ``r2``, ``nrmse``, ``achievable_r2``, ``coverage50``,
    ``coverage90`` (and ``noise_sd``, ``n``, ``linear_r2``: the R2 of the baseline's means ``mu_linear``)."""
    var = y.var(axis=0)
    floor = noise_floor(y, point)
    r2 = 1.0 - ((y - mu) ** 2).mean(0) / np.where(var > 0, var, np.nan)
    r2_linear = (np.full(y.shape[1], np.nan) if mu_linear is None
                 else 1.0 - ((y - mu_linear) ** 2).mean(0) / np.where(var > 0, var, np.nan))
    span = y.max(0) - y.min(0)
    nrmse = np.sqrt(((y - mu) ** 2).mean(0)) / np.where(span > 0, span, np.nan)
    achievable = 1.0 - floor / np.where(var > 0, var, np.nan)
    c50, c90 = coverage(y, mu, sd, 0.5), coverage(y, mu, sd, 0.9)
    return {lab: {"r2": float(r2[j]), "nrmse": float(nrmse[j]), "achievable_r2": float(achievable[j]),
                  "coverage50": float(c50[j]), "coverage90": float(c90[j]), "noise_sd": float(np.sqrt(floor[j])),
                  "n": int(len(y)), "linear_r2": float(r2_linear[j])} for j, lab in enumerate(labels)}


def evaluate(surrogate, store, split: str | None = None, allow_incomplete: bool = False) -> tuple[dict, dict]:
    """Metrics of ``surrogate`` on the members of ``store`` (all splits, or one ``split``): refuses a store
    of other inputs or another model configuration, inputs outside the trained range, and a store that
    fails its integrity check unless ``allow_incomplete``."""
    from ..ensemble.store import open_checked

    ds = store if hasattr(store, "data_vars") else open_checked(store, allow_incomplete)
    check_compatible(surrogate.meta, ds, str(store))
    fr, part = (surrogate.meta["fractions"], split) if split else ((1.0, 0.0, 0.0), "train")  # all members
    d = EnsembleDataset(ds, surrogate.meta["targets"], part, fractions=fr,
                        normalisation=surrogate.meta["normalisation"])
    _, y, ids = d.arrays()
    theta = np.asarray(ds["sample"].values)[d.index]
    surrogate.inputs.check(theta, f"STORE {store}")
    mu, sd = surrogate.predict(theta)
    point = ids // int(ds.attrs.get("replicates", 1))
    data = {"y": y, "mu": mu, "sd": sd, "theta": theta, "units": surrogate.meta["target_units"],
            "excluded": d.excluded}
    return metrics(y, mu, sd, point, surrogate.labels, surrogate.predict_linear(theta)), data


def check_compatible(meta: dict, ds, where: str) -> None:
    """The store must share the surrogate's inputs (names and distributions) and the model setup (model,
    preset, fixed parameters, inputs, duration, record grid); the sampler, its seed and size may differ."""
    names = tuple(str(n) for n in ds["param"].values) if "param" in ds else ()
    if names != tuple(meta["inputs"]["names"]):
        raise ConfigError(f"STORE {where}: sampled parameters {list(names)} differ from the surrogate's inputs "
                          f"{meta['inputs']['names']} (a checkpoint from another spec)")
    spec = json.loads(ds.attrs.get("spec", "{}"))
    for key in ("model", "preset", "duration_s", "dt_ms", "n_units", "set", "inputs", "options"):
        if spec.get(key) != meta["spec"].get(key):
            raise ConfigError(f"STORE {where}: {key} = {spec.get(key)!r} but the surrogate was trained with "
                              f"{key} = {meta['spec'].get(key)!r} (a checkpoint from another spec)")
    missing = [t for t in meta["targets"] if t not in ds.data_vars]
    if missing:
        raise ConfigError(f"STORE {where}: target(s) {missing} of the surrogate are not in the store")


def plot(results: dict, data: dict, labels, out_prefix) -> list[Path]:
    """Parity (predicted mean +- 1 sd against members' values) and coverage (empirical against nominal)
    PNGs, one panel per output (up to 6)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = list(labels)[:6]
    units = data.get("units", {})
    files = []
    fig, axes = plt.subplots(1, len(labels), figsize=(3.6 * len(labels), 3.4), squeeze=False)
    for ax, lab in zip(axes[0], labels):
        j = list(results).index(lab)
        y, mu, sd = data["y"][:, j], data["mu"][:, j], data["sd"][:, j]
        ax.errorbar(y, mu, yerr=sd, fmt="o", ms=3, alpha=0.6, lw=0.6, label="members (mean +- 1 sd)")
        lim = [min(y.min(), mu.min()), max(y.max(), mu.max())]
        ax.plot(lim, lim, "k--", lw=0.8, label="y = x")
        u = units.get(lab.split("[")[0], "")
        ax.set(xlabel=f"member value ({u})", ylabel=f"surrogate mean ({u})",
               title=f"{lab}\nR2 {results[lab]['r2']:.3f} (achievable {results[lab]['achievable_r2']:.3f})")
        ax.legend(fontsize=7)
    fig.tight_layout()
    files.append(Path(f"{out_prefix}.parity.png"))
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(4.2, 4.0))
    for lab in labels:
        j = list(results).index(lab)
        cov = [coverage(data["y"][:, j:j + 1], data["mu"][:, j:j + 1], data["sd"][:, j:j + 1], lv)[0] for lv in LEVELS]
        ax.plot(LEVELS, cov, "o-", ms=3, label=lab)
    ax.plot([0, 1], [0, 1], "k--", lw=0.8, label="calibrated")
    ax.set(xlabel="nominal central interval level", ylabel="fraction of members inside",
           title="predictive interval coverage", xlim=(0, 1), ylim=(0, 1))
    ax.legend(fontsize=7)
    fig.tight_layout()
    files.append(Path(f"{out_prefix}.coverage.png"))
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)
    return files
