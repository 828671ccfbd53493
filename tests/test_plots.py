"""The figures of ``ngvu micro``, ``ngvu cell`` and ``ngvu summarize`` show what they claim (issue 16)."""

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import xarray as xr  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from ngvu_torch.cli import main  # noqa: E402
from ngvu_torch.commands.micro import near_slice  # noqa: E402
from ngvu_torch.ensemble.summary import _histogram  # noqa: E402


@pytest.fixture
def figures(monkeypatch):
    """Every figure saved, by file name."""
    saved = {}
    real = Figure.savefig

    def keep(self, path, *a, **kw):
        saved[str(path).rsplit("/", 1)[-1]] = self
        return real(self, path, *a, **kw)

    monkeypatch.setattr(Figure, "savefig", keep)
    return saved


def test_near_slice_keeps_segments_that_reach_the_plane():
    pos = np.array([[0, 0, 0], [0, 0, 10], [0, 0, 20], [0, 0, 50], [0, 0, 51]], dtype=float)
    seg = np.array([[0, 1], [1, 2], [3, 4], [2, 3]])
    assert near_slice(pos, seg, 12.0, 1.0).tolist() == [False, True, False, False]
    assert near_slice(pos, seg, 30.0, 1.0).tolist() == [False, False, False, True]  # crosses, ends far
    assert near_slice(pos, seg, 48.5, 2.0).tolist() == [False, False, True, True]


def test_micro_po2_figure_colours_vessels_by_po2_near_the_slice(tmp_path, figures):
    out = tmp_path / "m.zarr"
    assert main(["micro", "--synthetic", "2", "--grid", "8", "--out", str(out), "--plot"]) == 0
    ds = xr.open_zarr(out)
    pos, seg = ds["node_position"].values, ds["segment_nodes"].values
    k = ds.sizes["z"] // 2
    dz = float(ds["z"][1] - ds["z"][0])
    near = near_slice(pos, seg, float(ds["z"][k]), 2 * dz)
    assert 0 < near.sum() < len(seg)  # the slice, not the whole network
    po2 = figures["m_po2.png"].axes[0]
    (lines,) = [c for c in po2.collections if isinstance(c, LineCollection)]
    np.testing.assert_allclose(lines.get_array(), ds["po2_vessel"].values[0][seg[near]].mean(axis=1))
    labels = [a.get_ylabel() for a in figures["m_po2.png"].axes[1:]]
    assert labels == ["tissue pO2 (mmHg)", "vessel pO2 (mmHg)"]
    speed = [a.get_ylabel() for a in figures["m_velocity.png"].axes[1:]]
    assert speed == ["tissue Darcy speed (mm/s)", "vessel |velocity| (mm/s)"]
    img = figures["m_velocity.png"].axes[0].collections[0].get_array()
    expect = np.sqrt((ds["darcy_velocity"].isel(member=0, z=k) ** 2).sum("axis")).values  # mm/s, as stored
    np.testing.assert_allclose(np.asarray(img).ravel(), expect.ravel())


def test_cell_plots_have_legend_title_and_segment_radius(tmp_path, figures):
    out = tmp_path / "c.zarr"
    assert main(["cell", "--preset", "dormanns2015", "--duration", "0.5", "--units", "2", "--radius-um", "18",
                 "--out", str(out), "--plot", "--no-progress"]) == 0  # the vascular block alone: cheap
    ax = figures["c_radius.png"].axes[0]
    assert ax.get_title() == "ngvu cell, preset dormanns2015, member 0"
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["unit 0", "unit 1", "segment radius"]
    dashed = [ln for ln in ax.get_lines() if ln.get_linestyle() == "--"]
    assert len(dashed) == 1 and list(dashed[0].get_ydata()) == [18.0, 18.0]
    assert figures["c_calcium.png"].axes[0].get_legend() is not None
    many = tmp_path / "m.zarr"  # beyond 10 units: the median and the 5-95 % band, not a line per unit
    assert main(["cell", "--preset", "dormanns2015", "--duration", "0.1", "--units", "12", "--radius-um", "18",
                 "--out", str(many), "--plot", "--no-progress"]) == 0
    ax = figures["m_radius.png"].axes[0]
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["5-95 % of 12 units", "median over the units",
                                                                   "segment radius"]


def test_histogram_of_a_constant_is_one_bar_at_its_value():
    fig = Figure()
    ax = fig.subplots()
    _histogram(ax, np.full(7, 2.5e-3))
    assert len(ax.patches) == 1 and ax.patches[0].get_height() == 7
    assert [t.get_text() for t in ax.get_xticklabels()] == ["0.0025"]
    lo, hi = ax.get_xlim()
    assert lo < 2.5e-3 < hi and hi - lo == pytest.approx(2.5e-3 * 0.2)
    assert ax.get_title() == "constant: all 7 = 0.0025"
    ax2 = fig.subplots()
    _histogram(ax2, np.arange(10.0))
    assert len(ax2.patches) > 1
