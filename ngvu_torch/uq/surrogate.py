"""Neural surrogates of stochastic ensemble outputs: an MLP with a Gaussian head, trained by the
Gaussian negative log-likelihood, so that it predicts a mean and a variance per output.

Members with the same parameters differ through their noise (IP3R, release), so the target of a
surrogate is the distribution p(y | theta), here N(mu(theta), sigma^2(theta)) per (standardised)
output. The network maps the encoded inputs x = 2 F(theta) - 1 (:mod:`.dataset`) through ``hidden``
SiLU layers to (mu, log(1 + exp(s)) + 1e-6 = sigma^2). Training (Nix & Weigend 1994; Lakshminarayanan
et al. 2017 for the ensemble): ``warmup`` epochs of mean-squared error on mu, then
``torch.nn.GaussianNLLLoss``; Adam (``torch.optim``); early stopping on the validation NLL with
``patience`` epochs; the best state is kept. ``ensemble = M`` (default 5) trains M networks from different
initialisations and predicts their Gaussian mixture (mean of the means; mean of the variances plus
the variance of the means): on the small, noisy unit designs one network fits part of the noise, and the
ensemble's mean is closer to the conditional mean (docs/uq.md).

Beside the networks, training fits the ordinary least-squares plane of the standardised targets in the
encoded inputs on the same training members (``linear``: coefficients ``[1 + d, k]``, from the accumulated normal
equations, so a store read by chunk fits it too); :meth:`Surrogate.predict_linear` evaluates it, and the evaluation
reports its R2 beside the network's as the baseline that a surrogate of a small, noisy design should beat.

A checkpoint (:func:`Surrogate.save`, read with ``torch.load(weights_only=True)``) carries the
architecture, the weights, the linear baseline, the normalisation, the input names, units, distributions and
ranges, the targets, the store's spec and spec hash, and the package versions.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm

from ..errors import ConfigError
from .dataset import ChunkShuffleSampler, EnsembleDataset, InputSpace

FORMAT = "ngvu-surrogate/1"
IN_MEMORY_MEMBERS = 1_000_000  # a training split up to this size is batched from tensors, else read by chunk


@dataclass(frozen=True)
class TrainConfig:
    """Architecture and optimiser settings (every field checked by :meth:`check`)."""

    hidden: tuple[int, ...] = (64, 64)
    ensemble: int = 5  # deep ensemble (docs/uq.md: 5 networks against 1 on two unit stores)
    lr: float = 3e-3
    weight_decay: float = 1e-6
    batch_size: int = 64
    max_epochs: int = 1000
    patience: int = 100
    warmup: int = 30
    seed: int = 0
    device: str = "cpu"

    def check(self) -> "TrainConfig":
        if not (self.hidden and all(isinstance(h, int) and h >= 1 for h in self.hidden)):
            raise ConfigError(f"hidden = {self.hidden!r}; allowed: one or more layer widths >= 1")
        for name, lo in (("ensemble", 1), ("batch_size", 1), ("max_epochs", 1), ("patience", 1), ("warmup", 0),
                         ("seed", 0)):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= lo):
                raise ConfigError(f"{name} = {v!r}; allowed: an integer >= {lo}")
        for name in ("lr", "weight_decay"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0 and (v > 0 or name != "lr")):
                raise ConfigError(f"{name} = {v!r}; allowed: a finite number {'> 0' if name == 'lr' else '>= 0'}")
        from ..backend import parse_device

        parse_device(self.device)
        return self


class GaussianMLP(nn.Module):
    """x [n, d] -> (mu [n, k], sigma^2 [n, k])."""

    def __init__(self, n_in: int, n_out: int, hidden=(64, 64)):
        super().__init__()
        layers, width = [], n_in
        for h in hidden:
            layers += [nn.Linear(width, h), nn.SiLU()]
            width = h
        self.body = nn.Sequential(*layers)
        self.head = nn.Linear(width, 2 * n_out)

    def forward(self, x):
        mu, s = self.head(self.body(x)).chunk(2, dim=-1)
        return mu, nn.functional.softplus(s) + 1e-6


def _batches(x: torch.Tensor, y: torch.Tensor, size: int, gen: torch.Generator):
    order = torch.randperm(len(x), generator=gen)
    for i in range(0, len(x), size):
        j = order[i:i + size]
        yield x[j], y[j]


def _least_squares(batches) -> torch.Tensor:
    """Coefficients ``[1 + d, k]`` (float64) of the least-squares plane y = [1, x] c over the ``(x, y)`` batches
    (normal equations accumulated batch by batch, solved by ``lstsq`` so that a rank-deficient design still has
    its minimum-norm solution)."""
    gram = rhs = None
    for xb, yb in batches:
        a = torch.cat([torch.ones(len(xb), 1, dtype=torch.float64), xb.double().cpu()], dim=1)
        g, r = a.T @ a, a.T @ yb.double().cpu()
        gram, rhs = (g, r) if gram is None else (gram + g, rhs + r)
    return torch.linalg.lstsq(gram, rhs, driver="gelsd").solution


def _fit_one(net, train, val, cfg: TrainConfig, gen, bar=None) -> tuple[float, int]:
    """Train ``net`` in place; ``train()`` yields batches per epoch, ``val`` is (x, y). Returns the best
    validation NLL and its epoch."""
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    nll = nn.GaussianNLLLoss(full=True)
    best, best_epoch, best_state = math.inf, -1, None
    for epoch in range(cfg.max_epochs):
        net.train()
        total, count = 0.0, 0  # the loss sum stays on the device: no host sync per batch
        for xb, yb in train():
            mu, var = net(xb)
            loss = nn.functional.mse_loss(mu, yb) if epoch < cfg.warmup else nll(mu, yb, var)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total, count = total + loss.detach() * len(xb), count + len(xb)
        net.eval()
        with torch.no_grad():
            mu, var = net(val[0])
            v = float(nll(mu, val[1], var))
        if epoch >= cfg.warmup and v < best:
            best, best_epoch = v, epoch
            best_state = {k: t.detach().clone() for k, t in net.state_dict().items()}
        if bar is not None:
            bar.update(1)
            bar.set_postfix(train=f"{float(total) / max(count, 1):.3f}", val=f"{v:.3f}", best=f"{best:.3f}")
        if epoch >= cfg.warmup and epoch - best_epoch >= cfg.patience:
            break
    if best_state is not None:
        net.load_state_dict(best_state)
    return best, best_epoch


class Surrogate:
    """A trained surrogate: ``predict(theta) -> (mean, std)`` in the targets' own units."""

    def __init__(self, nets: list[GaussianMLP], meta: dict):
        self.nets, self.meta = nets, meta
        self.inputs = InputSpace(**{k: tuple(v) if isinstance(v, list) else v for k, v in meta["inputs"].items()})
        self.labels = tuple(meta["labels"])
        n = meta["normalisation"]
        self._mean, self._std = np.asarray(n["mean"]), np.asarray(n["std"])
        self._raw_mean, self._raw_std = np.asarray(n["raw_mean"]), np.asarray(n["raw_std"])
        self._basis = None if n["basis"] is None else np.asarray(n["basis"])
        self._linear = None if meta.get("linear") is None else np.asarray(meta["linear"])  # older checkpoints: none

    # ---- training ------------------------------------------------------------------------------
    @classmethod
    def train(cls, store, targets, *, config: TrainConfig = TrainConfig(), pca: int | None = None,
              fractions=None, progress: bool = False, allow_incomplete: bool = False) -> tuple["Surrogate", dict]:
        """Train on the ``train`` split of ``store`` with early stopping on its ``val`` split; returns the
        surrogate and a report (members used and excluded per split, epochs, best validation NLL, time)."""
        import time

        from .dataset import FRACTIONS

        cfg = config.check()
        fr = FRACTIONS if fractions is None else fractions
        tr = EnsembleDataset(store, targets, "train", fractions=fr, pca=pca, allow_incomplete=allow_incomplete)
        va = EnsembleDataset(tr.ds, targets, "val", fractions=fr, normalisation=tr.normalisation)
        t0 = time.perf_counter()
        dev = torch.device(cfg.device)
        gen = torch.Generator().manual_seed(cfg.seed)
        xv, yv = (torch.stack(t).to(dev) for t in zip(*(va[i] for i in range(len(va)))))
        if len(tr) <= IN_MEMORY_MEMBERS:  # batches from tensors (the same law as the chunk sampler, faster)
            xt, yt = (torch.stack(t).to(dev) for t in zip(*(tr[i] for i in range(len(tr)))))

            def train_batches():
                return _batches(xt, yt, cfg.batch_size, gen)
        else:  # one store chunk in memory at a time
            loader = torch.utils.data.DataLoader(tr, batch_size=cfg.batch_size, sampler=ChunkShuffleSampler(tr, gen))

            def train_batches():
                return ((xb.to(dev), yb.to(dev)) for xb, yb in loader)
        # the baseline from the training members in store order (on the host; the shuffling generator is not used)
        linear = _least_squares([(xt, yt)] if len(tr) <= IN_MEMORY_MEMBERS
                                else torch.utils.data.DataLoader(tr, batch_size=cfg.batch_size))
        nets, fits = [], []
        with tqdm(total=cfg.max_epochs * cfg.ensemble, desc="surrogate epochs", unit="epoch",
                  disable=not progress, leave=False) as bar:
            for k in range(cfg.ensemble):
                torch.manual_seed(cfg.seed * 1000 + k)
                net = GaussianMLP(tr.n_inputs, tr.n_outputs, cfg.hidden).to(dev)
                fits.append(_fit_one(net, train_batches, (xv, yv), cfg, gen, bar))
                nets.append(net.cpu().eval())
        meta = {
            "format": FORMAT, "config": {**asdict(cfg), "hidden": list(cfg.hidden)}, "targets": list(tr.layout.names),
            "labels": list(tr.layout.labels), "target_units": dict(tr.layout.units),
            "normalisation": tr.normalisation, "pca": pca, "fractions": list(fr), "linear": linear.tolist(),
            "inputs": {k: list(v) for k, v in asdict(tr.inputs).items()},
            "spec": tr.spec, "spec_hash": tr.ds.attrs.get("spec_hash"), "versions": _versions(),
            "n_inputs": tr.n_inputs, "n_outputs": tr.n_outputs,
        }
        report = {"members": {"train": len(tr), "val": len(va)}, "excluded": {"train": tr.excluded, "val": va.excluded},
                  "best_val_nll": [f[0] for f in fits], "best_epoch": [f[1] for f in fits],
                  "train_s": time.perf_counter() - t0}
        return cls(nets, meta), report

    # ---- prediction ----------------------------------------------------------------------------
    def _theta(self, theta) -> np.ndarray:
        if isinstance(theta, dict):
            missing = [n for n in self.inputs.names if n not in theta]
            extra = [n for n in theta if n not in self.inputs.names]
            if missing or extra:
                raise ConfigError(f"inputs: {'missing ' + ', '.join(missing) if missing else ''}"
                                  f"{'; ' if missing and extra else ''}{'unknown ' + ', '.join(extra) if extra else ''}"
                                  f"; the surrogate takes {', '.join(self.inputs.names)}")
            cols = [np.atleast_1d(np.asarray(theta[n], dtype=np.float64)) for n in self.inputs.names]
            n = max(len(c) for c in cols)
            theta = np.stack([np.broadcast_to(c, (n,)) for c in cols], axis=1)
        theta = np.atleast_2d(np.asarray(theta, dtype=np.float64))
        if theta.shape[1] != len(self.inputs.names):
            raise ConfigError(f"inputs: {theta.shape[1]} columns; the surrogate takes {len(self.inputs.names)} "
                              f"({', '.join(self.inputs.names)})")
        self.inputs.check(theta, "inputs")
        return theta

    @torch.no_grad()
    def predict_standardised(self, theta) -> tuple[np.ndarray, np.ndarray]:
        """Mixture mean and variance of the standardised (projected) targets, float64."""
        x = torch.as_tensor(self.inputs.encode(self._theta(theta)), dtype=torch.float32)
        outs = [net(x) for net in self.nets]
        mus = torch.stack([o[0] for o in outs]).double()
        var = torch.stack([o[1] for o in outs]).double().mean(0) + mus.var(0, unbiased=False)
        return mus.mean(0).numpy(), var.numpy()

    def predict(self, theta) -> tuple[np.ndarray, np.ndarray]:
        """``theta``: ``[n, d]`` values or ``{name: values}`` -> (mean, std) ``[n, n_labels]``, target units."""
        return self._in_target_units(*self.predict_standardised(theta))

    def predict_linear(self, theta) -> np.ndarray | None:
        """The least-squares baseline's mean ``[n, n_labels]`` (target units) at ``theta``; None for a checkpoint
        without it."""
        if self._linear is None:
            return None
        x = self.inputs.encode(self._theta(theta))
        m = np.concatenate([np.ones((len(x), 1)), x], axis=1) @ self._linear
        return self._in_target_units(m, np.zeros_like(m))[0]

    def _in_target_units(self, m: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean and standard deviation in the targets' units from the standardised (projected) mean and variance."""
        c, vc = m * self._std + self._mean, v * self._std**2
        if self._basis is None:
            return c, np.sqrt(vc)
        z, vz = c @ self._basis.T, vc @ (self._basis.T ** 2)
        return self._raw_mean + self._raw_std * z, np.sqrt(vz) * self._raw_std

    # ---- checkpoints ---------------------------------------------------------------------------
    def save(self, path) -> None:
        from ..checkpoint import save_checkpoint

        tensors = {f"net{k}.{name}": t for k, net in enumerate(self.nets) for name, t in net.state_dict().items()}
        save_checkpoint(path, tensors, self.meta)

    @classmethod
    def load(cls, path) -> "Surrogate":
        from ..checkpoint import load_checkpoint

        tensors, meta = load_checkpoint(path)
        if meta.get("format") != FORMAT:
            raise ConfigError(f"{path}: not an ngvu surrogate checkpoint (format {meta.get('format')!r}; "
                              f"allowed: {FORMAT})")
        cfg = meta["config"]
        nets = []
        for k in range(cfg["ensemble"]):
            net = GaussianMLP(meta["n_inputs"], meta["n_outputs"], tuple(cfg["hidden"]))
            net.load_state_dict({n.split(".", 1)[1]: t for n, t in tensors.items() if n.startswith(f"net{k}.")})
            nets.append(net.eval())
        return cls(nets, meta)


def _versions() -> dict:
    import platform

    from .. import __version__

    return {"ngvu_torch": __version__, "torch": torch.__version__, "numpy": np.__version__,
            "python": platform.python_version()}
