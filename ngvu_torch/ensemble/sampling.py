"""Parameter distributions and ensemble designs (Monte Carlo, Latin hypercube, Sobol', Saltelli).

Every design is drawn on the unit hypercube and mapped to parameter values through each
distribution's inverse CDF (``scipy.stats`` ``ppf``), so all samplers share the distributions:

* ``montecarlo``: i.i.d. uniforms (numpy ``Generator``);
* ``lhs``: ``scipy.stats.qmc.LatinHypercube`` (one point per stratum 1/n in every dimension);
* ``sobol``: scrambled ``scipy.stats.qmc.Sobol`` (n a power of two, balanced);
* ``saltelli``: ``SALib.sample.sobol.sample`` (Saltelli 2010 cross design, N (2D + 2) rows with
  second-order indices, N (D + 2) without), in the row order ``SALib.analyze.sobol`` expects.

The design depends only on the spec (seed, members, distributions), never on chunking: the whole
matrix is drawn once and stored with the outputs. Per-unit parameters take ``n_units`` design
dimensions each (member-major columns first, then unit-major blocks).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError

SAMPLERS = ("montecarlo", "lhs", "sobol", "saltelli")
SAMPLING_STREAM = 0x5A4D  # SeedSequence spawn key: keeps the design independent of the model's noise
_ARGS = {
    "uniform": ("low", "high"),
    "normal": ("mean", "std"),
    "lognormal": ("median", "sigma"),
    "truncnormal": ("mean", "std", "low", "high"),
    "choice": ("values", "weights"),
}


@dataclass(frozen=True)
class Distribution:
    """One parameter distribution; ``args`` are the spec keys of ``kind`` (see ``_ARGS``).

    uniform U(low, high); normal N(mean, std^2); lognormal exp(N(ln median, sigma^2));
    truncnormal N(mean, std^2) restricted to [low, high]; choice: ``values`` with ``weights``
    (default equal).
    """

    kind: str
    args: tuple[tuple[str, object], ...]

    def arg(self, key):
        return dict(self.args)[key]

    def _frozen(self):
        from scipy import stats  # here, not at import: scipy.stats takes ~1.5 s to import, and every command
        # imports this module

        a = dict(self.args)
        if self.kind == "uniform":
            return stats.uniform(loc=a["low"], scale=a["high"] - a["low"])
        if self.kind == "normal":
            return stats.norm(loc=a["mean"], scale=a["std"])
        if self.kind == "lognormal":
            return stats.lognorm(s=a["sigma"], scale=a["median"])
        if self.kind == "truncnormal":
            lo, hi = (a["low"] - a["mean"]) / a["std"], (a["high"] - a["mean"]) / a["std"]
            return stats.truncnorm(lo, hi, loc=a["mean"], scale=a["std"])
        return None

    def ppf(self, u: np.ndarray) -> np.ndarray:
        """Inverse CDF at ``u`` in [0, 1] (float64)."""
        u = np.clip(np.asarray(u, dtype=np.float64), 0.0, 1.0)
        if self.kind == "choice":
            values = np.asarray(self.arg("values"), dtype=np.float64)
            cdf = np.cumsum(self.arg("weights"))
            idx = np.searchsorted(cdf / cdf[-1], u, side="right")
            return values[np.minimum(idx, len(values) - 1)]
        # open interval: the normal tails would give +-inf at exactly 0 or 1
        tiny = np.finfo(np.float64).eps
        return self._frozen().ppf(np.clip(u, tiny, 1.0 - tiny) if self.kind != "uniform" else u)

    def cdf(self, x: np.ndarray) -> np.ndarray:
        """CDF at ``x`` of a continuous distribution (float64); ``choice`` has no density and is refused."""
        if self.kind == "choice":
            raise ConfigError("a choice distribution has no continuous CDF")
        return self._frozen().cdf(np.asarray(x, dtype=np.float64))

    def support(self) -> tuple[float, float]:
        """Closed hull of the values this distribution can produce."""
        if self.kind == "choice":
            v = self.arg("values")
            return float(min(v)), float(max(v))
        if self.kind in ("uniform", "truncnormal"):
            return float(self.arg("low")), float(self.arg("high"))
        return (0.0, math.inf) if self.kind == "lognormal" else (-math.inf, math.inf)

    def describe(self) -> str:
        return f"{self.kind}(" + ", ".join(f"{k}={v!r}" for k, v in self.args) + ")"

    def as_dict(self) -> dict:
        return {"dist": self.kind, **{k: (list(v) if isinstance(v, tuple) else v) for k, v in self.args}}


def _number(v, key: str, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigError(f"{where}: {key} = {v!r} must be a finite number")
    return float(v)


def parse_distribution(table: dict, where: str) -> Distribution:
    """Validate one ``[params."name"]`` table (without ``per``) into a :class:`Distribution`."""
    kind = table.get("dist")
    if kind not in _ARGS:
        raise ConfigError(f"{where}: dist = {kind!r}; allowed: {', '.join(_ARGS)}")
    allowed = set(_ARGS[kind]) | {"dist"}
    extra = sorted(set(table) - allowed)
    if extra:
        raise ConfigError(f"{where}: unknown key {extra[0]!r} for dist = {kind!r}; allowed: "
                          f"{', '.join(_ARGS[kind])}, per")
    if kind == "choice":
        values = table.get("values")
        if not isinstance(values, list) or not values:
            raise ConfigError(f"{where}: values = {values!r} must be a non-empty list of numbers")
        values = tuple(_number(v, "values", where) for v in values)
        weights = table.get("weights", [1.0] * len(values))
        if not isinstance(weights, list) or len(weights) != len(values):
            raise ConfigError(f"{where}: weights = {weights!r} must be a list of {len(values)} numbers")
        weights = tuple(_number(x, "weights", where) for x in weights)
        if min(weights) < 0 or sum(weights) <= 0:
            raise ConfigError(f"{where}: weights = {list(weights)!r} must be >= 0 with a positive sum")
        return Distribution(kind, (("values", values), ("weights", weights)))
    missing = [k for k in _ARGS[kind] if k not in table]
    if missing:
        raise ConfigError(f"{where}: dist = {kind!r} needs {', '.join(_ARGS[kind])} (missing {missing[0]})")
    a = {k: _number(table[k], k, where) for k in _ARGS[kind]}
    for k in ("std", "sigma", "median"):
        if k in a and a[k] <= 0:
            raise ConfigError(f"{where}: {k} = {a[k]!r} must be > 0 for dist = {kind!r}")
    if "low" in a and not a["low"] < a["high"]:
        raise ConfigError(f"{where}: low = {a['low']!r} must be below high = {a['high']!r}")
    return Distribution(kind, tuple((k, a[k]) for k in _ARGS[kind]))


def unit_design(method: str, n: int, d: int, seed: int, *, scramble: bool = True,
                second_order: bool = True) -> np.ndarray:
    """``[n, d]`` points in the unit hypercube for ``method`` (Saltelli: n = N (2D + 2) rows)."""
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(SAMPLING_STREAM,)))
    if d == 0:
        return np.zeros((n, 0))
    if method == "montecarlo":
        return rng.random((n, d))
    from scipy.stats import qmc

    if method == "lhs":
        return qmc.LatinHypercube(d, scramble=scramble, rng=rng).random(n)
    if method == "sobol":
        return qmc.Sobol(d, scramble=scramble, rng=rng).random_base2(int(math.log2(n)))
    if method == "saltelli":
        from SALib.sample import sobol as salib_sobol

        per_base = 2 * d + 2 if second_order else d + 2
        problem = {"num_vars": d, "names": [f"x{i}" for i in range(d)], "bounds": [[0.0, 1.0]] * d}
        return salib_sobol.sample(problem, n // per_base, calc_second_order=second_order,
                                  scramble=scramble, seed=rng)
    raise ConfigError(f"sampler method = {method!r}; allowed: {', '.join(SAMPLERS)}")


def sample(spec) -> tuple[np.ndarray, np.ndarray]:
    """Parameter values: ``[members, n_member_params]`` and ``[members, n_units, n_unit_params]``; with
    ``replicates = K`` each design point is given to K consecutive members (member // K is its point)."""
    pm, pu = spec.member_params(), spec.unit_params()
    d = len(pm) + len(pu) * spec.n_units
    points = unit_design(spec.sampler, spec.members // spec.replicates, d, spec.seed, scramble=spec.scramble,
                         second_order=spec.second_order)
    u = np.repeat(points, spec.replicates, axis=0)  # replicates: consecutive members, own random streams
    member = np.stack([p.dist.ppf(u[:, j]) for j, p in enumerate(pm)], axis=1) if pm else np.zeros((spec.members, 0))
    uu = u[:, len(pm):].reshape(spec.members, spec.n_units, len(pu))
    unit = np.stack([p.dist.ppf(uu[..., j]) for j, p in enumerate(pu)], axis=2) if pu else \
        np.zeros((spec.members, spec.n_units, 0))
    return member, unit
