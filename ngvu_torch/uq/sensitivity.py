"""Sobol' sensitivity indices of the QoIs of a Saltelli ensemble store (SALib).

For Y = f(X_1..X_D) with independent inputs, S_i = Var(E[Y|X_i]) / Var(Y) (first order),
S_T,i = E[Var(Y|X_~i)] / Var(Y) (total) and S_ij (second order), estimated by
``SALib.analyze.sobol.analyze`` (Saltelli 2010, Jansen estimators, bootstrap confidence intervals)
from the store's members in the Saltelli row order they were sampled in. The design was drawn on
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
    if bad:
        raise ConfigError(f"{qoi}: {bad} of {y.size} members failed or are missing; the Saltelli estimators "
                          "need every member")
    d = problem["num_vars"]
    problem = {"num_vars": d, "names": problem["names"], "bounds": [[0.0, 1.0]] * d}
    res = sobol.analyze(problem, y, calc_second_order=json.loads(ds.attrs["salib_problem"])["second_order"],
                        num_resamples=num_resamples, seed=seed)
    return {k: np.asarray(v) for k, v in res.items()}
