"""Figures of a coupled 3D-1D-0D run (the store of ``ngvu run``): the results section of Hermann et al.
2025 (arXiv:2504.02540), as PNGs.

The store schema (dims, units) is the contract of :mod:`ngvu_torch.coupled`; the figures are, by name
(file ``<name>.png``, or ``<name>_<case>.png`` for each case of a stimulus store with ``--control``):

============  ===================================================================================
synapse       stored (releasable) and free (effective) vesicle resources, cleft Glu and GABA
bouton        bouton IP3 and ER Ca2+ of the Glu and GABA boutons
spikes        bouton membrane potentials (spikes), EPSC, IPSC
psp           postsynaptic potential
astrocyte     astrocytic IP3 and Ca2+
smc_ec        SMC and EC Ca2+ and IP3
radius        radius of the representative unit, and every segment's radius (thin lines)
arterial      pressure and flow of the periodic beat on the arterial path heart -> vessel 37 (PICA)
slice_flow    tissue Darcy speed on the central horizontal slice, 2 x 3 times
slice_po2     tissue pO2 on the central horizontal slice, 2 x 3 times
hyperemia     activated segments against the control run (``case`` stores only, one file)
============  ===================================================================================

Synapse-scale panels take the fine traces ``trace_<name>`` (every 0.1 ms over a short window, time
axis in ms) where every variable of the panel has one, else the unit records ``unit_<name>``.
A figure whose variables are absent from the store (not chosen with ``--record``) is skipped with a
line naming the variables it needs.

Members: those with a fatal status (:func:`ngvu_torch.integrate.status.fatal`; ``no_pole`` and
``not_periodic`` keep their outputs, as in ``ngvu summarize``) are left out of every mean and band,
and the title says how many. With more than one member left, a line is the member mean with the
5-95 % band (percentiles across members); with one, it is that member's line. The slice figures
show the member mean field.

Hyperemia (per member m, against the control run of the same member, over the activated segments
A = {s : activated[s]}, |A| their number):

    dilation(t)      = 100 / |A| sum_{s in A} (R_stim(s, t) / R_ctrl(s, t) - 1)            [%]
    flow increase(t) = 100 / |A| sum_{s in A} (|Q_stim(s, t)| / |Q_ctrl(s, t)| - 1)        [%]
    pO2 change(t)    = pO2_tissue_mean,stim(t) - pO2_tissue_mean,ctrl(t)                     [mmHg]

Every PNG carries the text chunk :data:`MARKER`; :func:`make_figures` overwrites only such files.
Drawing uses :class:`matplotlib.figure.Figure` on the Agg canvas (no pyplot state).
"""

from __future__ import annotations

import json
import os
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import xarray as xr
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from .errors import ConfigError
from .integrate import status as st
from .models import CASES

MARKER = "ngvu_torch_figure"  # PNG text key of every figure written here (value: the figure name)
PERCENTILES = (5, 95)  # the ensemble band
TRACE_NAMES = frozenset({"v_pre_glu", "v_pre_gaba", "epsc", "ipsc", "psp", "glu_cleft", "gaba_cleft",
                         "glu_free", "gaba_free"})  # unit variables that also have fine traces
TIME_DIMS = ("time", "unit_time", "trace_time")
SLICE_TIMES_S = (10.0, 20.0, 30.0, 40.0, 50.0, 60.0)  # the paper's slice panels
DPI = 110


@dataclass(frozen=True)
class _Panel:
    """One axes of a line figure: the quantity on the y axis and its (unit variable, legend label) lines."""

    quantity: str
    lines: tuple[tuple[str, str], ...]


CA, IP3 = "Ca$^{2+}$", "IP$_3$"
LINE_FIGURES = {  # name -> (title, panels): figures of the representative unit
    "synapse": ("synapse: vesicle resources and cleft transmitters", (
        _Panel("stored vesicle resources", (("glu_stored", "Glu"), ("gaba_stored", "GABA"))),
        _Panel("free vesicle resources", (("glu_free", "Glu"), ("gaba_free", "GABA"))),
        _Panel("cleft concentration", (("glu_cleft", "Glu"), ("gaba_cleft", "GABA"))))),
    "bouton": (f"presynaptic boutons: {IP3} and ER {CA}", (
        _Panel(f"bouton {IP3}", (("ip3_bouton_glu", "Glu bouton"), ("ip3_bouton_gaba", "GABA bouton"))),
        _Panel(f"ER {CA}", (("ca_er_glu", "Glu bouton"), ("ca_er_gaba", "GABA bouton"))))),
    "spikes": ("presynaptic spikes and postsynaptic currents", (
        _Panel("bouton membrane potential", (("v_pre_glu", "Glu bouton"), ("v_pre_gaba", "GABA bouton"))),
        _Panel("EPSC", (("epsc", "EPSC"),)),
        _Panel("IPSC", (("ipsc", "IPSC"),)))),
    "psp": ("postsynaptic potential", (_Panel("PSP", (("psp", "PSP"),)),)),
    "astrocyte": (f"astrocyte: {IP3} and {CA}", (
        _Panel(f"astrocytic {IP3}", (("ip3_astro", "astrocyte"),)),
        _Panel(f"astrocytic {CA}", (("ca_astro", "astrocyte"),)))),
    "smc_ec": (f"smooth muscle (SMC) and endothelial (EC) cells: {CA} and {IP3}", (
        _Panel(CA, (("ca_smc", "SMC"), ("ca_ec", "EC"))),
        _Panel(IP3, (("ip3_smc", "SMC"), ("ip3_ec", "EC"))))),
}
FIXED_NEEDS = {  # name -> the variables (or coordinates) it needs
    "radius": ("unit_radius", "radius"),
    "arterial": ("arterial_pressure", "arterial_flow", "vessel_name", "sample_phase"),
    "slice_flow": ("velocity_tissue_slice",),
    "slice_po2": ("po2_tissue_slice",),
    "hyperemia": ("radius", "flow", "po2_tissue_wall", "po2_tissue_mean", "activated"),
}
NAMES = (*LINE_FIGURES, *FIXED_NEEDS)


# --- members, requirements, the plan ------------------------------------------------------------


@dataclass(frozen=True)
class Members:
    """Positions (along ``member``) of the members that enter means and bands, out of ``total``."""

    ok: np.ndarray
    total: int

    def describe(self, statistic: str = f"mean and {PERCENTILES[0]}-{PERCENTILES[1]} % band") -> str:
        n = len(self.ok)
        text = f"{n} member" if n == 1 else f"{n} members, {statistic}"
        left = self.total - n
        return text + (f"; {left} of {self.total} left out (failed status)" if left else "")


def ok_members(ds: xr.Dataset) -> Members:
    """The members whose ``status`` is not fatal (in every case, where ``status`` has a ``case`` dim);
    ConfigError if there are none."""
    if "status" not in ds:
        raise ConfigError("STORE: no status variable (member status codes); not a store written by ngvu run")
    codes = ds["status"].transpose("member", ...).values.reshape(ds.sizes["member"], -1)
    bad = st.fatal(torch.as_tensor(codes.astype(np.int64))).any(dim=1).numpy()
    if bad.all():
        raise ConfigError(f"STORE: all {len(bad)} members failed (status{st.summary(codes)}); nothing to plot")
    return Members(np.flatnonzero(~bad), len(bad))


def _panel_variables(ds: xr.Dataset, panel: _Panel) -> list[str]:
    """The stored names of a panel's lines: ``trace_<name>`` if every line has a trace, else ``unit_<name>``."""
    trace = all(n in TRACE_NAMES and f"trace_{n}" in ds for n, _ in panel.lines)
    return [f"trace_{n}" if trace else f"unit_{n}" for n, _ in panel.lines]


def _has_cases(ds: xr.Dataset) -> bool:
    return "case" in ds.dims and set(CASES) <= {str(c) for c in ds["case"].values}


def cases(ds: xr.Dataset, name: str) -> list[str | None]:
    """The cases figure ``name`` is drawn for: every ``case`` value where one of its variables has the
    ``case`` dim (the hyperemia figure compares them in one), else ``[None]`` (one figure)."""
    if name == "hyperemia" or "case" not in ds.dims:
        return [None]
    names = ([v for panel in LINE_FIGURES[name][1] for v in _panel_variables(ds, panel)]
             if name in LINE_FIGURES else FIXED_NEEDS[name])
    if any(n in ds and "case" in ds[n].dims for n in names):
        return [str(c) for c in ds["case"].values]
    return [None]


def requirements(ds: xr.Dataset, name: str) -> tuple[list[str], list[str]]:
    """``(needs, missing)``: what figure ``name`` needs, in words, and which of those ``ds`` lacks."""
    if name in LINE_FIGURES:
        needs, missing = [], []
        for panel in LINE_FIGURES[name][1]:
            for (n, _), var in zip(panel.lines, _panel_variables(ds, panel)):
                needs.append(f"trace_{n} or unit_{n}" if n in TRACE_NAMES else f"unit_{n}")
                if var not in ds:
                    missing.append(needs[-1])
        return needs, missing
    needs = list(FIXED_NEEDS[name])
    missing = [n for n in needs if n not in ds]
    if name == "hyperemia":  # the tissue pO2 next to the activated segments, else the box mean
        needs = ["case (stimulus, control)", "radius", "flow", "po2_tissue_wall or po2_tissue_mean",
                 "activated (True for some segment)"]
        active = "activated" in ds and bool(np.asarray(ds["activated"].values, dtype=bool).any())
        ok = (_has_cases(ds), "radius" in ds, "flow" in ds, "po2_tissue_wall" in ds or "po2_tissue_mean" in ds, active)
        missing = [n for n, good in zip(needs, ok) if not good]
    return needs, missing


def _require(ds: xr.Dataset, name: str) -> None:
    """ConfigError unless ``ds`` has what figure ``name`` needs (:func:`requirements`)."""
    needs, missing = requirements(ds, name)
    if missing:
        raise ConfigError(f"figure {name}: needs {', '.join(needs)}; the store lacks {', '.join(missing)}")


def file_name(name: str, case: str | None) -> str:
    return f"{name}_{case}.png" if case else f"{name}.png"


def plan(ds: xr.Dataset) -> tuple[list[tuple[str, str | None]], list[str]]:
    """The figures ``ds`` gives, as ``(name, case)`` (:func:`cases`), and one line per figure skipped,
    naming the variables it needs."""
    todo, skipped = [], []
    for name in NAMES:
        needs, missing = requirements(ds, name)
        figure_cases = cases(ds, name)
        if missing:
            files = ", ".join(file_name(name, c) for c in figure_cases)
            skipped.append(f"skipped {files}: needs {', '.join(needs)}; missing {', '.join(missing)}")
        else:
            todo += [(name, c) for c in figure_cases]
    return todo, skipped


# --- drawing helpers ----------------------------------------------------------------------------


def _new_figure(rows: int, cols: int = 1, size=None) -> tuple[Figure, np.ndarray]:
    fig = Figure(figsize=size or (7.5, 2.3 * rows + 0.9), layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.subplots(rows, cols, squeeze=False)


def _title(ds: xr.Dataset, what: str, members: Members, case: str | None, **describe) -> str:
    preset = ds.attrs.get("preset")
    where = ", ".join(x for x in (f"preset {preset}" if preset else "", members.describe(**describe),
                                  f"case {case}" if case else "") if x)
    return f"{what}\n{where}"


def _units(da: xr.DataArray) -> str:
    return str(da.attrs.get("units", "?"))


def _time_axis(ds: xr.Dataset, da: xr.DataArray) -> tuple[np.ndarray, str, str]:
    """``(t, label, dim)`` of ``da``'s time-like dim; the fine traces in ms."""
    (dim,) = [d for d in da.dims if d in TIME_DIMS]
    t = np.asarray(ds[dim].values, dtype=float)
    if dim == "trace_time":
        return t * 1e3, "time (ms)", dim
    return t, f"time ({ds[dim].attrs.get('units', 's')})", dim


def _band(ax, x, values: np.ndarray, label: str | None, **style) -> None:
    """``values`` [member, n]: the mean line with the 5-95 % band (several members) or the one line."""
    if values.shape[0] > 1:
        (line,) = ax.plot(x, values.mean(axis=0), label=label, **style)
        lo, hi = np.percentile(values, PERCENTILES, axis=0)
        ax.fill_between(x, lo, hi, color=line.get_color(), alpha=0.25, linewidth=0)
    else:
        ax.plot(x, values[0], label=label, **style)


def _member_values(da: xr.DataArray, members: Members, *dims: str) -> np.ndarray:
    """The values of the ok members, dims ``(member, *dims)``, as float."""
    return np.asarray(da.transpose("member", *dims).isel(member=members.ok).values, dtype=float)


def _set_labels(ax, xlabel: str, quantity: str, units: list[str]) -> None:
    ax.set_xlabel(xlabel)
    ax.set_ylabel(f"{quantity} ({', '.join(dict.fromkeys(units))})")
    ax.legend(fontsize=7, loc="best")


def _representative(ds: xr.Dataset) -> str:
    seg = ds.attrs.get("representative_segment")
    return "representative unit" + (f" (segment {int(seg)})" if seg is not None else "")


# --- the figures --------------------------------------------------------------------------------


def _line_figure(ds, name, members, case) -> Figure:
    title, panels = LINE_FIGURES[name]
    fig, axes = _new_figure(len(panels))
    for ax, panel in zip(axes[:, 0], panels):
        units = []
        for var, (_, label) in zip(_panel_variables(ds, panel), panel.lines):
            t, xlabel, dim = _time_axis(ds, ds[var])
            _band(ax, t, _member_values(ds[var], members, dim), label)
            units.append(_units(ds[var]))
        _set_labels(ax, xlabel, panel.quantity, units)
    fig.suptitle(_title(ds, f"{title}: {_representative(ds)}", members, case), fontsize=9)
    return fig


def _radius_figure(ds, name, members, case) -> Figure:
    fig, axes = _new_figure(2)
    unit = ds["unit_radius"]
    t, xlabel, dim = _time_axis(ds, unit)
    _band(axes[0, 0], t, _member_values(unit, members, dim), _representative(ds))
    _set_labels(axes[0, 0], xlabel, "radius", [_units(unit)])
    ax, net = axes[1, 0], ds["radius"]
    t, xlabel, _ = _time_axis(ds, net)
    r = _member_values(net, members, "segment", "time").mean(axis=0)  # [segment, time]
    rep = ds.attrs.get("representative_segment")
    ax.plot(t, r.T, color="tab:blue", linewidth=0.6, alpha=0.6)[0].set_label(f"each of {r.shape[0]} segments")
    if rep is not None:
        (k,) = np.flatnonzero(ds["segment"].values == int(rep))
        ax.plot(t, r[k], color="black", linewidth=1.8, label=f"segment {int(rep)} (representative)")
    how = "member mean" if len(members.ok) > 1 else f"member {int(ds['member'].values[members.ok[0]])}"
    _set_labels(ax, xlabel, f"segment radius, {how}", [_units(net)])
    fig.suptitle(_title(ds, "vessel radius", members, case), fontsize=9)
    return fig


def _arterial_figure(ds, name, members, case) -> Figure:
    fig, axes = _new_figure(2, size=(9.0, 6.0))
    phase = np.asarray(ds["sample_phase"].values, dtype=float)
    names = [str(v) for v in ds["vessel_name"].values]
    colours = [_colour(i, len(names)) for i in range(len(names))]
    for ax, var, quantity in ((axes[0, 0], "arterial_pressure", "pressure"), (axes[1, 0], "arterial_flow", "flow")):
        v = _member_values(ds[var], members, "vessel", "sample")
        for k, (vessel, colour) in enumerate(zip(ds["vessel"].values, colours)):
            _band(ax, phase, v[:, k], f"{int(vessel)} {names[k]}", color=colour)
        ax.set(xlabel=f"beat phase (t - t_beat) / T ({ds['sample_phase'].attrs.get('units', '1')})",
               ylabel=f"{quantity} ({_units(ds[var])})")
    axes[0, 0].legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.0), title="vessel (heart first)",
                      title_fontsize=7)
    fig.suptitle(_title(ds, "arterial pressure and flow over one beat, path heart -> vessel 37 (PICA-like)",
                        members, case), fontsize=9)
    return fig


def _colour(i: int, n: int):
    return colormaps["viridis"](i / max(n - 1, 1))


def slice_times(t: np.ndarray) -> np.ndarray:
    """Indices into the stored times ``t`` (s) of the slice panels: the stored times nearest to 10, 20,
    ... 60 s, or, for a run shorter than 60 s, to k t_end / 6, k = 1 ... 6."""
    t = np.asarray(t, dtype=float)
    want = np.array(SLICE_TIMES_S) if t[-1] >= SLICE_TIMES_S[-1] else t[-1] * np.arange(1, 7) / 6
    return np.abs(t[None, :] - want[:, None]).argmin(axis=1)


def _extent(c: np.ndarray) -> tuple[float, float]:
    half = 0.5 * float(c[1] - c[0]) if len(c) > 1 else 0.5
    return float(c[0]) - half, float(c[-1]) + half


def _slice_figure(ds, name, members, case) -> Figure:
    var = "velocity_tissue_slice" if name == "slice_flow" else "po2_tissue_slice"
    da = ds[var]
    k = slice_times(ds["time"].values)
    fields = _member_values(da.isel(time=k), members, "time", "y", "x").mean(axis=0)  # [6, y, x]
    x, y = np.asarray(ds["x"].values, dtype=float), np.asarray(ds["y"].values, dtype=float)
    fig, axes = _new_figure(2, 3, size=(11.0, 6.4))
    lo, hi = np.nanmin(fields), np.nanmax(fields)
    for ax, field, i in zip(axes.ravel(), fields, k):
        im = ax.imshow(field, origin="lower", extent=(*_extent(x), *_extent(y)), vmin=lo, vmax=hi,
                       cmap="viridis" if name == "slice_flow" else "magma", aspect="equal")
        ax.set(title=f"t = {float(ds['time'].values[i]):g} s", xlabel=f"x ({_units(ds['x'])})",
               ylabel=f"y ({_units(ds['y'])})")
    fig.colorbar(im, ax=axes.ravel().tolist(), label=f"{da.attrs.get('long_name', var)} ({_units(da)})")
    what = "blood flow: tissue Darcy speed" if name == "slice_flow" else "tissue pO2"
    fig.suptitle(_title(ds, f"{what}, central horizontal slice", members, case, statistic="mean field"), fontsize=9)
    return fig


def hyperemia(ds: xr.Dataset) -> xr.Dataset:
    """Activated segments against the control run, per member and time (module docstring): ``dilation``
    and ``flow_increase`` (%), means over the activated segments, and ``po2_change`` (mmHg)."""
    from .coupled import RESPONSES

    _require(ds, "hyperemia")
    act = np.asarray(ds["activated"].values, dtype=bool)
    stim, ctrl = ds.sel(case="stimulus"), ds.sel(case="control")
    seg = {"segment": np.flatnonzero(act)}

    def response(name):  # the model's own response (coupled.RESPONSES), averaged over the activated segments
        _, var, how = RESPONSES[name]
        return how(stim[var].isel(seg), ctrl[var].isel(seg)).mean("segment")

    r, q = response("dilation_vs_control"), response("flow_increase_vs_control")
    if "po2_tissue_wall" in ds:  # tissue pO2 around the activated segments
        o = response("po2_change_vs_control")
    else:
        o = RESPONSES["po2_change_vs_control"][2](stim["po2_tissue_mean"], ctrl["po2_tissue_mean"])
    return xr.Dataset({
        "dilation": r.transpose("member", "time").assign_attrs(units="%", long_name="dilation"),
        "flow_increase": q.transpose("member", "time").assign_attrs(units="%",
                                                                    long_name="flow increase"),
        "po2_change": o.transpose("member", "time").assign_attrs(units="mmHg", long_name="tissue pO2 change"),
    })


def _stimulus_window(ds) -> tuple[float, float] | None:
    """(start, end) of the stimulus train in s, from the run's resolved options (``config`` attribute)."""
    try:
        stim = json.loads(ds.attrs["config"])["options"]["stimulus"]
        return float(stim["start_s"]), float(stim["start_s"]) + float(stim["duration_s"])
    except (KeyError, TypeError, ValueError):
        return None


def _hyperemia_figure(ds, name, members, case) -> Figure:
    h = hyperemia(ds)
    fig, axes = _new_figure(3)
    t, xlabel, _ = _time_axis(ds, ds["radius"])
    train = _stimulus_window(ds)
    for ax, (var, da) in zip(axes[:, 0], h.data_vars.items()):
        _band(ax, t, _member_values(da, members, "time"), "stimulus vs control")
        ax.axhline(0.0, color="grey", linewidth=0.6)
        if train is not None:
            ax.axvspan(*train, color="orange", alpha=0.15, label="stimulus train")
            ax.legend(loc="upper left", fontsize=7)
        _set_labels(ax, xlabel, da.attrs["long_name"], [da.attrs["units"]])
    n = int(np.asarray(ds["activated"].values, dtype=bool).sum())
    fig.suptitle(_title(ds, f"functional hyperemia: {n} of {ds.sizes['segment']} segments activated, stimulus vs "
                        f"control\ntissue pO2 {'next to them' if 'po2_tissue_wall' in ds else '(box mean)'}",
                        members, None), fontsize=9)
    return fig


_DRAW = {**dict.fromkeys(LINE_FIGURES, _line_figure), "radius": _radius_figure, "arterial": _arterial_figure,
         "slice_flow": _slice_figure, "slice_po2": _slice_figure, "hyperemia": _hyperemia_figure}


def figure(ds: xr.Dataset, name: str, case: str | None = None) -> Figure:
    """The figure ``name`` (one of :data:`NAMES`) of ``ds``, for ``case`` where its variables have a
    ``case`` dim (:func:`cases`), as a :class:`matplotlib.figure.Figure` on the Agg canvas."""
    if name not in _DRAW:
        raise ConfigError(f"figure {name!r}: unknown; allowed {', '.join(NAMES)}")
    _require(ds, name)
    members = ok_members(ds)
    allowed = cases(ds, name)
    if case not in allowed:
        raise ConfigError(f"figure {name}: case {case!r}; allowed {', '.join(map(str, allowed))}")
    if case is not None:
        ds = ds.sel(case=case)
    return _DRAW[name](ds, name, members, case)


# --- files --------------------------------------------------------------------------------------


def is_own_figure(path) -> bool:
    """Whether ``path`` is a PNG file (not a link) with the text chunk :data:`MARKER`."""
    from PIL import Image

    p = Path(path)
    if p.is_symlink() or not p.is_file():
        return False
    try:
        with Image.open(p) as im:
            return im.format == "PNG" and MARKER in getattr(im, "text", {})
    except (OSError, ValueError, SyntaxError):
        return False


def _prepare_dir(out: Path, files: list[str]) -> None:
    """Refuse, before any work, a directory that cannot be made or written, and any of ``files`` in it
    that exists and was not written here; then create the directory."""
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a directory")
    if not out.exists() and not out.absolute().parent.is_dir():
        raise ConfigError(f"--out {out}: {out.absolute().parent} is not an existing directory")
    foreign = [f for f in files if ((out / f).exists() or (out / f).is_symlink()) and not is_own_figure(out / f)]
    if foreign:
        raise ConfigError(f"--out {out}: {', '.join(foreign)} exist(s) and were not written by ngvu figures "
                          f"(no {MARKER} PNG text); they are never overwritten, choose another directory")
    try:
        out.mkdir(exist_ok=True)
        os.rmdir(tempfile.mkdtemp(prefix=".ngvu-figures.probe-", dir=out))
    except OSError as e:
        raise ConfigError(f"--out {out}: cannot write there ({e.strerror})") from None


def _save(fig: Figure, path: Path, name: str) -> Path:
    """Write ``fig`` to the sibling ``.NAME.tmp-<pid>``, then rename it to ``path``."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        fig.savefig(tmp, format="png", dpi=DPI, metadata={MARKER: name})
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def make_figures(ds: xr.Dataset, out_dir, report=print) -> list[Path]:
    """Every figure ``ds`` has the variables for, as PNGs in ``out_dir`` (created); returns their paths.

    Each figure skipped for missing variables gives one line to ``report``. Checked before drawing:
    some member is ok, ``ds`` has the variables of at least one figure, ``out_dir`` is writable and
    holds no file of the same name that this module did not write (ConfigError otherwise).
    """
    ok_members(ds)
    todo, skipped = plan(ds)
    if not todo:
        raise ConfigError("STORE has the variables of no figure: " + "; ".join(skipped))
    out = Path(out_dir)
    _prepare_dir(out, [file_name(n, c) for n, c in todo])
    for line in skipped:
        report(line)
    return [_save(figure(ds, name, case), out / file_name(name, case), name) for name, case in todo]


def open_store(path) -> xr.Dataset:
    """The zarr store at ``path`` (``xarray.open_zarr``), or ConfigError saying why it is not one."""
    p = Path(path)
    if not p.is_dir() or not any((p / m).is_file() for m in ("zarr.json", ".zgroup")):
        raise ConfigError(f"STORE {path}: not a zarr store (a directory with zarr.json or .zgroup); "
                          "give the store written by ngvu run")
    try:
        with warnings.catch_warnings():  # a store without consolidated metadata is read all the same
            warnings.simplefilter("ignore", RuntimeWarning)
            return xr.open_zarr(p)
    except (OSError, ValueError, KeyError) as e:
        raise ConfigError(f"STORE {path}: cannot be read as a zarr store ({e})") from None


def default_out_dir(store) -> Path:
    """``<store stem>_figures`` next to the store."""
    p = Path(store)
    return p.with_name(f"{p.stem}_figures")
