"""A tiny batched model for the ensemble tests: Euler-Maruyama Ornstein-Uhlenbeck units.

dx = [k (mu - x) + growth x^2] dt + sigma dW per unit; a member whose |x| exceeds x_max is frozen
with OUT_OF_RANGE, a non-finite one with NONFINITE. Its noise is keyed by (seed, global member id)
only, like the real models, so chunking cannot change a trajectory. ``install_toy`` registers it
as model ``toy`` with its parameter file ``toy.toml``; store comparison helpers. No tests live here.
"""

import torch

from ngvu_torch import models
from ngvu_torch.integrate import status as st
from ngvu_torch.models import RunResult
from ngvu_torch.params import loader

PARAMS = [  # name, value, unit, allowed range
    ("k", 2.0, "1/s", [0.0, 100.0]), ("mu", 1.0, "uM", [-10.0, 10.0]), ("sigma", 0.3, "uM/s^0.5", [0.0, 10.0]),
    ("x0", 0.0, "uM", [-10.0, 10.0]), ("growth", 0.0, "1/(uM s)", [0.0, 1e308]), ("x_max", 50.0, "uM", [0.0, 1e308]),
]
TOY_TOML = '[meta]\nsubmodel = "toy"\nunits = "uM, s"\ndescription = "test model"\n' + "".join(
    f'[{n}]\nvalue = {v}\nunit = "{u}"\nrange = {r}\nsource = "test"\n' for n, v, u, r in PARAMS)
NAMES = tuple(f"toy.{p[0]}" for p in PARAMS)


class ToyModel(models.DriverBase):
    """A model with its own ``run`` (the ensemble layer needs no more); inputs are accepted and unused."""

    name = "toy"
    submodels = ("toy",)
    presets = ("paper",)
    variables = {"x": ("uM", "toy state"), "x2": ("uM^2", "square of the toy state"),
                 "up": ("1", "upward crossings of mu per record interval")}
    inputs = {"radius_um": models.Observable("um", "unused")}

    def grain_ms(self, params, request):
        return request.dt_ms or 1.0  # its Euler step (ms)

    def run(self, params, request):
        m, u = request.member_ids.numel(), request.n_units
        kw = {"dtype": request.dtype, "device": request.device}
        per = {k: v.repeat_interleave(u) for k, v in request.per_member.items()}
        per.update({k: v.reshape(-1) for k, v in request.per_unit.items()})
        k, mu, sigma, x0, growth, x_max = params.table(NAMES, m * u, per, **kw).view(6, m, u)
        dt = (request.dt_ms or 1.0) * 1e-3
        every = round(request.record_dt_ms * 1e-3 / dt)
        n_rec = int(request.duration_s / (request.record_dt_ms * 1e-3) + 1e-9)
        noise = torch.stack([
            torch.randn(u, n_rec * every, generator=torch.Generator().manual_seed(request.seed * 1_000_003 + int(i)),
                        dtype=torch.float64) for i in request.member_ids]).to(**kw)
        x = x0.clone()
        status = torch.zeros(m, dtype=torch.int8, device=request.device)
        up = torch.zeros(m, u, dtype=torch.int64, device=request.device)
        rec, ups = [], []
        for n in range(n_rec * every):
            new = x + dt * (k * (mu - x) + growth * x * x) + sigma * dt**0.5 * noise[:, :, n]
            bad = torch.where(~torch.isfinite(new).all(1), st.NONFINITE,
                              torch.where((new.abs() > x_max).any(1), st.OUT_OF_RANGE, st.OK)).to(torch.int8)
            status = torch.where(status == st.OK, bad, status)
            live = (status == st.OK)[:, None]
            up += (live & (x < mu) & (new >= mu)).long()
            x = torch.where(live, new, x)
            if (n + 1) % every == 0:
                rec.append(x)
                ups.append(up)
                up = torch.zeros_like(up)
        xs = torch.stack(rec, dim=-1)
        t = torch.arange(1, n_rec + 1, **kw) * request.record_dt_ms * 1e-3
        out = {"x": xs, "x2": xs * xs, "up": torch.stack(ups, dim=-1).to(request.dtype)}
        return RunResult(t, {v: out[v] for v in request.record}, status)


def install_toy(monkeypatch, tmp_path):
    """Register ``toy`` and point the parameter loader at a folder holding ``toy.toml``."""
    pdir = tmp_path / "params"
    (pdir / "presets").mkdir(parents=True)
    (pdir / "toy.toml").write_text(TOY_TOML)
    monkeypatch.setattr(loader, "PACKAGE_DIR", pdir)
    monkeypatch.setitem(models._REGISTRY, "toy", f"{__name__}:ToyModel")


def store_arrays(path) -> dict:
    """Every array of a store (``progress`` excluded) as numpy, and its attributes sans layout."""
    import numpy as np
    import zarr

    root = zarr.open_group(path, mode="r", use_consolidated=False)
    out = {name: np.asarray(a[...]) for name, a in root.arrays()}
    attrs = {k: v for k, v in root.attrs.items() if k != "chunk_size"}
    return out, attrs


def assert_stores_identical(a, b) -> None:
    """Bitwise equality of two stores' arrays (NaN patterns included) and attributes."""
    import numpy as np

    xa, aa = store_arrays(a)
    xb, ab = store_arrays(b)
    assert aa == ab
    assert xa.keys() == xb.keys()
    for name in xa:
        u, v = xa[name], xb[name]
        assert u.dtype == v.dtype and u.shape == v.shape, name
        if u.dtype.kind == "f":
            assert np.array_equal(u.view(np.uint8), v.view(np.uint8)), name
        else:
            assert np.array_equal(u, v), name


def write_spec(path, text: str):
    path.write_text(text)
    return path
