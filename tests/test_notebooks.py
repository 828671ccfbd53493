"""The notebooks run top to bottom (nbclient, a fresh kernel, cwd = notebooks/) at their small settings;
they are stored without outputs.

Notebooks 01 and 02 run at full settings by default; the kernel gets ``NGVU_NB_SMALL=1`` (their tiny
settings), ``NGVU_NB_WORK`` (where they write stores and figures, checked here), ``NGVU_CACHE_DIR`` (the
arterial cache) and ``NGVU_DATA_DIR`` (holding brain99, linked from ``../shared`` where present, else empty:
then notebook 02 must say that it uses the synthetic network). Notebook 03 has small settings of its own.
01 and 02 together: 52 s of CPU time on one core of the 2-core CI machine (wall 49-71 s at a load of
1-4), most of it eager synapse steps: 0.1 s of one unit in 01, 0.1 s of stimulus and control in 02.
"""

from pathlib import Path

import pytest

from ngvu_torch.data import BRAIN99

REPO = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((REPO / "notebooks").glob("*.ipynb"))
SHARED_BRAIN99 = REPO.parent / "shared" / "data" / "brain99" / BRAIN99.filename

# notebook -> the PNGs it writes under NGVU_NB_WORK (a subset where the set depends on the run) and the
# least number of inline images (its own plots and the figures it displays)
UNIT_FIGURES = ("synapse", "bouton", "spikes", "psp", "astrocyte", "smc_ec")
PRODUCTS = {
    "01_quickstart.ipynb": ({"coupled_figures/slice_flow.png", "coupled_figures/slice_po2.png",
                             "run_figures/slice_flow.png", "run_figures/slice_po2.png"}, 3),
    "02_paper_scenario.ipynb": ({f"figures/{n}.png" for n in UNIT_FIGURES}  # the representative unit: no case
                                | {f"figures/{n}_{c}.png" for n in ("radius", "slice_flow", "slice_po2")
                                   for c in ("stimulus", "control")} | {"figures/hyperemia.png"}, 5),
}


def _stream_text(nb) -> str:
    return "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.outputs
                   if o.output_type == "stream")


def _images(nb) -> int:
    return sum("image/png" in o.get("data", {}) for c in nb.cells if c.cell_type == "code" for o in c.outputs)


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_executes(path, tmp_path, monkeypatch):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    nb = nbformat.read(path, as_version=4)
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code"), "stored outputs in git"
    data_dir = tmp_path / "data"
    data_dir.mkdir()
    if SHARED_BRAIN99.is_file():
        (data_dir / BRAIN99.filename).symlink_to(SHARED_BRAIN99)
    for name, value in (("NGVU_NB_SMALL", "1"), ("NGVU_NB_WORK", tmp_path / "work"),
                        ("NGVU_CACHE_DIR", tmp_path / "cache"), ("NGVU_DATA_DIR", data_dir)):
        monkeypatch.setenv(name, str(value))  # the kernel inherits this process's environment
    nbclient.NotebookClient(nb, timeout=900, kernel_name="python3",
                            resources={"metadata": {"path": str(path.parent)}}).execute()
    errors = [o.get("ename") for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert not errors, f"error outputs (IPython shows a failed display without raising): {errors}"
    if path.name not in PRODUCTS:
        return
    pngs, images = PRODUCTS[path.name]
    written = {p.relative_to(tmp_path / "work").as_posix() for p in (tmp_path / "work").rglob("*.png")}
    assert pngs <= written, f"missing figures: {sorted(pngs - written)}"
    assert _images(nb) >= images, f"{_images(nb)} inline images, expected at least {images}"
    if path.name == "02_paper_scenario.ipynb":
        network = "network: brain99" if SHARED_BRAIN99.is_file() else "network: synthetic:0 (brain99 is not fetched"
        assert network in _stream_text(nb)
