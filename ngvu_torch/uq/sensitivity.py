"""Sobol' sensitivity indices (SALib): of the QoIs of a Saltelli ensemble store, and of a surrogate's outputs.

For Y = f(X_1..X_D) with independent inputs, S_i = Var(E[Y|X_i]) / Var(Y) (first order),
S_T,i = E[Var(Y|X_~i)] / Var(Y) (total) and S_ij (second order), estimated by
``SALib.analyze.sobol.analyze`` (Saltelli 2010, Jansen estimators, bootstrap confidence intervals)
from the store's members in the Saltelli row order they were sampled in (with ``replicates``, the
mean of each design point's replicates). The design was drawn on
the unit hypercube and mapped through each parameter's inverse CDF, so the indices refer to the
parameters' own distributions.
"""

from __future__ import annotations

import json

import numpy as np

from ..errors import ConfigError


def sobol_indices(ds, qoi: str, *, num_resamples: int = 200, seed: int = 0) -> dict[str, np.ndarray]:
    """S1, S1_conf, ST, ST_conf (and S2, S2_conf) of the per-member QoI ``qoi`` of store ``ds``."""
    from SALib.analyze import sobol

    problem = json.loads(ds.attrs.get("salib_problem", "{}"))
    if problem.get("sampler") != "saltelli":
        raise ConfigError(f"{qoi}: Sobol indices need a store sampled with method = 'saltelli' "
                          f"(this one: {problem.get('sampler')!r})")
    if qoi not in ds or ds[qoi].dims != ("member",):
        raise ConfigError(f"{qoi}: not a per-member QoI of the store (use per = 'member')")
    y = np.asarray(ds[qoi].values, dtype=np.float64)
    bad = int((~np.isfinite(y)).sum())
    y = y.reshape(-1, int(ds.attrs.get("replicates", 1))).mean(axis=1)  # the mean over each point's replicates
    if bad:
        raise ConfigError(f"{qoi}: {bad} of {y.size} members failed or are missing; the Saltelli estimators "
                          "need every member")
    d = problem["num_vars"]
    problem = {"num_vars": d, "names": problem["names"], "bounds": [[0.0, 1.0]] * d}
    res = sobol.analyze(problem, y, calc_second_order=json.loads(ds.attrs["salib_problem"])["second_order"],
                        num_resamples=num_resamples, seed=seed)
    return {k: np.asarray(v) for k, v in res.items()}


def surrogate_sobol(surrogate, samples: int, *, second_order: bool = False, num_resamples: int = 200,
                    seed: int = 0) -> dict[str, dict[str, np.ndarray]]:
    """Sobol' indices of every output of the surrogate's mean, from a Saltelli design of ``samples``
    base points (a power of two; ``samples (D + 2)`` rows, ``(2D + 2)`` with second order) drawn on the
    unit hypercube, mapped through each input's distribution and evaluated in one batch."""
    from SALib.analyze import sobol
    from SALib.sample import sobol as salib_sobol

    if not (isinstance(samples, int) and samples >= 2 and samples & (samples - 1) == 0):
        raise ConfigError(f"--samples {samples!r}: must be a power of two >= 2 (Saltelli base points)")
    names = list(surrogate.inputs.names)
    problem = {"num_vars": len(names), "names": names, "bounds": [[0.0, 1.0]] * len(names)}
    u = salib_sobol.sample(problem, samples, calc_second_order=second_order, scramble=True, seed=seed)
    theta = np.stack([surrogate.inputs.distribution(j).ppf(u[:, j]) for j in range(len(names))], axis=1)
    mean, _ = surrogate.predict(theta)
    out = {}
    for j, label in enumerate(surrogate.labels):
        res = sobol.analyze(problem, mean[:, j], calc_second_order=second_order, num_resamples=num_resamples,
                            seed=seed)
        out[label] = {k: np.asarray(v) for k, v in res.items()}
    return out


def plot_indices(indices: dict[str, dict], names, path, title: str):
    """Bar chart of S1 and ST with their bootstrap 95 % confidence intervals, one panel per output."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = list(indices)[:6]
    fig, axes = plt.subplots(1, len(labels), figsize=(max(4.0, 0.7 * len(names) + 1.5) * len(labels), 3.6),
                             squeeze=False)
    x = np.arange(len(names))
    for ax, lab in zip(axes[0], labels):
        r = indices[lab]
        ax.bar(x - 0.2, r["S1"], 0.4, yerr=r["S1_conf"], capsize=3, label="first order S1")
        ax.bar(x + 0.2, r["ST"], 0.4, yerr=r["ST_conf"], capsize=3, label="total ST")
        ax.set_xticks(x, names, rotation=30, ha="right", fontsize=7)
        ax.set(ylabel="Sobol' index (-)", title=f"{lab}", ylim=(min(0.0, float(np.min(r["S1"])) - 0.05), 1.05))
        ax.axhline(0.0, color="k", lw=0.5)
        ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
