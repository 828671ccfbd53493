"""``EnsembleDataset``: a :class:`torch.utils.data.Dataset` of (sampled parameters, outputs) over an
ensemble store, read chunk by chunk.

Inputs are the store's sampled per-member parameters (``sample`` [member, param]), mapped to
[-1, 1] through each parameter's own distribution (the store's ``param_distribution``):
``x = 2 F(theta) - 1`` with F its CDF, the inverse of how the design was drawn, so every sampler and
distribution gives inputs on the same scale. Targets are per-member or per-unit QoIs, or recorded
trajectories [member, unit, time] flattened (optionally reduced to the first ``pca`` principal
components, fitted on the training split). Targets are standardised with the training split's mean
and standard deviation only.

Members are split deterministically by their *design point* (``member // replicates``): a hash of
the point id gives each point a number u in [0, 1) and the split is ``train`` for u < f_train,
``val`` below f_train + f_val, else ``test``. So no parameter point (and no member) is in two parts,
and the split does not change when the store is re-chunked or extended. Failed members (fatal
status, or non-finite targets) are excluded and counted in :attr:`EnsembleDataset.excluded`.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from ..ensemble.sampling import parse_distribution
from ..errors import ConfigError
from ..integrate import status as st

SPLITS = ("train", "val", "test")
FRACTIONS = (0.7, 0.15, 0.15)


def point_fraction(point_ids: np.ndarray, salt: str = "ngvu-split") -> np.ndarray:
    """A fixed number in [0, 1) per design point id (sha256 of salt and id)."""
    out = np.empty(len(point_ids))
    for i, p in enumerate(np.asarray(point_ids, dtype=np.int64)):
        h = hashlib.sha256(f"{salt}:{int(p)}".encode()).digest()
        out[i] = int.from_bytes(h[:8], "big") / 2.0**64
    return out


def split_of(member_ids: np.ndarray, replicates: int, fractions=FRACTIONS) -> np.ndarray:
    """The split name of every member (by its design point ``member // replicates``)."""
    f = np.asarray(fractions, dtype=np.float64)
    if f.shape != (3,) or (f < 0).any() or abs(f.sum() - 1.0) > 1e-9:
        raise ConfigError(f"fractions = {list(fractions)!r}; allowed: three numbers >= 0 that sum to 1 "
                          "(train, val, test)")
    u = point_fraction(np.asarray(member_ids) // replicates)
    return np.where(u < f[0], "train", np.where(u < f[0] + f[1], "val", "test"))


def _distribution(name: str, record: dict):
    """A stored ``param_distribution`` record (its ``per`` key aside) as a Distribution."""
    return parse_distribution({k: v for k, v in record.items() if k != "per"}, name)


@dataclass(frozen=True)
class InputSpace:
    """The surrogate's inputs: parameter names, units, distributions (JSON dicts) and ranges."""

    names: tuple[str, ...]
    units: tuple[str, ...]
    distributions: tuple[dict, ...]
    low: tuple[float, ...]
    high: tuple[float, ...]

    @classmethod
    def from_store(cls, ds) -> "InputSpace":
        if "sample" not in ds or "param" not in ds:
            raise ConfigError("STORE: no sampled parameters (variable 'sample'); a surrogate needs an ensemble "
                              "with a [params] table")
        names = tuple(str(n) for n in ds["param"].values)
        if not names:
            raise ConfigError("STORE: the ensemble sampled no parameters; a surrogate needs a [params] table")
        if "unit_sample" in ds and ds["unit_sample"].sizes.get("unit_param", 0):
            raise ConfigError("STORE: per-unit sampled parameters are not surrogate inputs; sample per member")
        dists = tuple(json.loads(str(d)) for d in ds["param_distribution"].values)
        support = [_distribution(n, d).support() for n, d in zip(names, dists)]
        return cls(names, tuple(str(u) for u in ds["param_units"].values), dists,
                   tuple(s[0] for s in support), tuple(s[1] for s in support))

    def distribution(self, j: int):
        """The :class:`~ngvu_torch.ensemble.sampling.Distribution` of input ``j``."""
        return _distribution(self.names[j], self.distributions[j])

    def encode(self, theta: np.ndarray) -> np.ndarray:
        """``[n, d]`` parameter values -> ``2 F(theta) - 1`` in [-1, 1]."""
        theta = np.asarray(theta, dtype=np.float64)
        cols = []
        for j in range(len(self.names)):
            dist = self.distribution(j)
            if dist.kind == "choice":
                values = np.asarray(dist.arg("values"), dtype=np.float64)
                order = np.argsort(values)
                rank = np.searchsorted(values[order], theta[:, j])
                cols.append(rank / max(1, len(values) - 1))
            else:
                cols.append(dist.cdf(theta[:, j]))
        return 2.0 * np.stack(cols, axis=1) - 1.0

    def check(self, theta: np.ndarray, where: str) -> None:
        """ConfigError for a value outside the trained range (the support of its distribution)."""
        theta = np.asarray(theta, dtype=np.float64)
        for j, n in enumerate(self.names):
            bad = ~np.isfinite(theta[:, j]) | (theta[:, j] < self.low[j] - 1e-12 * abs(self.low[j]))
            bad |= theta[:, j] > self.high[j] + 1e-12 * abs(self.high[j])
            if bad.any():
                v = float(theta[np.flatnonzero(bad)[0], j])
                raise ConfigError(f"{where}: {n} = {v:g} {self.units[j]} is outside the trained range "
                                  f"[{self.low[j]:g}, {self.high[j]:g}] {self.units[j]}")


class TargetLayout:
    """Which store variables are targets and how they flatten into one output vector per member."""

    def __init__(self, ds, targets):
        if not targets:
            raise ConfigError("targets: give at least one QoI or recorded variable of the store")
        self.names = tuple(targets)
        self.shapes, self.labels, self.units = {}, [], {}
        for t in self.names:
            if t not in ds.data_vars or t in ("sample", "unit_sample", "status") or ds[t].dims[0] != "member":
                allowed = [v for v in ds.data_vars if ds[v].dims[:1] == ("member",)
                           and v not in ("sample", "unit_sample", "status")]
                raise ConfigError(f"targets: {t!r} is not a per-member variable of the store; allowed: "
                                  f"{', '.join(allowed)}")
            shape = tuple(ds[t].shape[1:])
            self.shapes[t] = shape
            self.units[t] = ds[t].attrs.get("units", "1")
            n = int(np.prod(shape)) if shape else 1
            self.labels += [t] if n == 1 else [f"{t}[{k}]" for k in range(n)]
        self.size = len(self.labels)

    def block(self, ds, members: slice) -> np.ndarray:
        """``[m, size]`` raw target values of the members in ``members`` (one zarr read per variable)."""
        cols = []
        for t in self.shapes:
            a = np.asarray(ds[t].isel(member=members).values, dtype=np.float64)
            cols.append(a.reshape(a.shape[0], -1))
        return np.concatenate(cols, axis=1)


class EnsembleDataset(Dataset):
    """(x, y) float32 pairs of one split of an ensemble store, read chunk by chunk (see the module
    docstring). ``normalisation`` (from the training dataset's :attr:`normalisation`) must be given for
    ``val``/``test`` so that they use the training statistics; ``pca`` reduces the targets to that many
    components (fitted on the training split). A store that fails its integrity check is refused
    (:func:`ngvu_torch.ensemble.store.open_checked`) unless ``allow_incomplete``."""

    def __init__(self, store, targets, split: str = "train", *, fractions=FRACTIONS, pca: int | None = None,
                 normalisation: dict | None = None, allow_incomplete: bool = False):
        from ..ensemble.store import open_checked

        if split not in SPLITS:
            raise ConfigError(f"split = {split!r}; allowed: {', '.join(SPLITS)}")
        if split != "train" and normalisation is None:
            raise ConfigError(f"split = {split!r} needs the training split's normalisation (dataset.normalisation)")
        self.ds = ds = store if hasattr(store, "data_vars") else open_checked(store, allow_incomplete)
        self.inputs = InputSpace.from_store(ds)
        self.layout = TargetLayout(ds, targets)
        self.replicates = int(ds.attrs.get("replicates", 1))
        self.spec = json.loads(ds.attrs.get("spec", "{}"))
        members = np.asarray(ds["member"].values, dtype=np.int64)
        status = np.asarray(ds["status"].values)
        in_split = split_of(members, self.replicates, fractions) == split
        chunk = int(ds.attrs.get("chunk_size", len(members)))
        self.chunk = max(1, chunk)
        self._cache: tuple[int, np.ndarray, np.ndarray] | None = None
        ok = ~st.fatal(torch.as_tensor(status)).numpy() & (status >= 0)
        finite = np.ones(len(members), dtype=bool)
        for c0 in range(0, len(members), self.chunk):  # non-finite targets, chunk by chunk
            sl = slice(c0, min(len(members), c0 + self.chunk))
            finite[sl] = np.isfinite(self.layout.block(ds, sl)).all(axis=1)
        keep = in_split & ok & finite
        self.excluded = {"failed": int((in_split & ~ok).sum()), "nonfinite": int((in_split & ok & ~finite).sum())}
        self.index = np.flatnonzero(keep)  # store positions of this split's members
        self.member_ids = members[self.index]
        if len(self.index) == 0:
            raise ConfigError(f"split {split!r} of the store holds no usable member "
                              f"({self.excluded['failed']} failed, {self.excluded['nonfinite']} non-finite)")
        self.normalisation = normalisation or self._fit(pca)
        self.n_inputs, self.n_outputs = len(self.inputs.names), len(self.normalisation["mean"])

    # ---- statistics of the training split -------------------------------------------------------
    def _raw_blocks(self):
        """(positions, x encoded, y raw) of this split, one store chunk at a time."""
        for c0 in range(0, int(self.ds.sizes["member"]), self.chunk):
            pos = self.index[(self.index >= c0) & (self.index < c0 + self.chunk)]
            if not len(pos):
                continue
            sl = slice(c0, min(int(self.ds.sizes["member"]), c0 + self.chunk))
            theta = np.asarray(self.ds["sample"].isel(member=sl).values)[pos - c0]
            yield pos, self.inputs.encode(theta), self.layout.block(self.ds, sl)[pos - c0]

    def _fit(self, pca: int | None) -> dict:
        n, s1, s2 = 0, 0.0, 0.0
        for _, _, y in self._raw_blocks():
            n, s1, s2 = n + len(y), s1 + y.sum(0), s2 + (y * y).sum(0)
        mean = s1 / n
        std = np.sqrt(np.maximum(s2 / n - mean**2, 0.0))
        std = np.where(std > 1e-12 * np.maximum(1.0, np.abs(mean)), std, 1.0)
        norm = {"raw_mean": mean.tolist(), "raw_std": std.tolist(), "basis": None}
        if pca is not None:
            if not (isinstance(pca, int) and 1 <= pca <= self.layout.size):
                raise ConfigError(f"pca = {pca!r}; allowed: an integer in [1, {self.layout.size}]")
            cov = 0.0
            for _, _, y in self._raw_blocks():
                z = (y - mean) / std
                cov = cov + z.T @ z
            w, v = np.linalg.eigh(cov / n)
            basis = v[:, ::-1][:, :pca] * np.sign(v[:, ::-1][:1, :pca] + 1e-300)  # fixed sign
            norm["basis"] = basis.tolist()
            norm["explained_variance"] = float(w[::-1][:pca].sum() / max(w.sum(), 1e-300))
        # statistics of the (projected) targets
        n, s1, s2 = 0, 0.0, 0.0
        for _, _, y in self._raw_blocks():
            t = self._project(y, norm)
            n, s1, s2 = n + len(t), s1 + t.sum(0), s2 + (t * t).sum(0)
        m = s1 / n
        sd = np.sqrt(np.maximum(s2 / n - m**2, 0.0))
        norm["mean"], norm["std"] = m.tolist(), np.where(sd > 1e-12, sd, 1.0).tolist()
        return norm

    @staticmethod
    def _project(y: np.ndarray, norm: dict) -> np.ndarray:
        z = (y - np.asarray(norm["raw_mean"])) / np.asarray(norm["raw_std"])
        return z @ np.asarray(norm["basis"]) if norm["basis"] is not None else y

    def targets_of(self, y: np.ndarray) -> np.ndarray:
        """Raw target rows -> the standardised training targets."""
        norm = self.normalisation
        return (self._project(y, norm) - np.asarray(norm["mean"])) / np.asarray(norm["std"])

    # ---- Dataset -----------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int):
        pos = int(self.index[i])
        c0 = pos // self.chunk * self.chunk
        if self._cache is None or self._cache[0] != c0:
            sl = slice(c0, min(int(self.ds.sizes["member"]), c0 + self.chunk))
            theta = np.asarray(self.ds["sample"].isel(member=sl).values)
            self._cache = (c0, self.inputs.encode(theta), self.targets_of(self.layout.block(self.ds, sl)))
        _, x, y = self._cache
        return torch.as_tensor(x[pos - c0], dtype=torch.float32), torch.as_tensor(y[pos - c0], dtype=torch.float32)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(encoded inputs, raw targets, member ids) of the whole split, read chunk by chunk."""
        xs, ys = [], []
        for _, x, y in self._raw_blocks():
            xs.append(x)
            ys.append(y)
        return np.concatenate(xs), np.concatenate(ys), self.member_ids


class ChunkShuffleSampler(Sampler):
    """Random order that visits the store chunk by chunk: the chunks in a random order, and the members
    of each chunk in a random order (so an epoch reads every chunk once)."""

    def __init__(self, dataset: EnsembleDataset, generator: torch.Generator | None = None):
        self.ds, self.generator = dataset, generator

    def __len__(self) -> int:
        return len(self.ds)

    def __iter__(self):
        chunk_of = self.ds.index // self.ds.chunk
        chunks = np.unique(chunk_of)
        for c in chunks[torch.randperm(len(chunks), generator=self.generator).numpy()]:
            rows = np.flatnonzero(chunk_of == c)
            yield from rows[torch.randperm(len(rows), generator=self.generator).numpy()].tolist()
