"""ParaView output (ngvu_torch.vtk): files read back with meshio give the model's geometry (um),
connectivity and values exactly; the .pvd collections list the steps; bad input is refused."""

import xml.etree.ElementTree as ET

import meshio
import numpy as np
import pytest
import torch

from ngvu_torch.errors import ConfigError
from ngvu_torch.micro.grid import Grid3D
from ngvu_torch.micro.synthetic import synthetic_network
from ngvu_torch.vtk import MARKER, VtkSeries, hexahedra, write_network, write_tissue


@pytest.fixture(scope="module")
def net():
    return synthetic_network(0)


@pytest.fixture(scope="module")
def grid():
    """A 4^3 grid on an anisotropic box (h = 10, 20, 30 um) so that axis mix-ups show."""
    return Grid3D(np.array([-20e-6, 0.0, 10e-6]), np.array([20e-6, 80e-6, 130e-6]), (4, 4, 4))


def _network_fields(net):
    rng = np.random.default_rng(1)
    return {"radius": net.radii_um, "flow": rng.normal(0, 1e-8, net.n_segments),
            "po2": torch.linspace(20.0, 90.0, net.n_segments, dtype=torch.float64)}


def test_network_round_trip(tmp_path, net):
    fields = _network_fields(net)
    node_p = np.linspace(10.0, 60.0, net.n_nodes)
    write_network(tmp_path / "net.vtu", net, fields, node_data={"pressure": node_p})
    m = meshio.read(tmp_path / "net.vtu")
    assert np.array_equal(m.points, net.nodes * 1e6)  # um
    assert 0.0 <= m.points.min() and m.points.max() <= 160.0  # inside the 150 x 160 x 140 um box
    assert [c.type for c in m.cells] == ["line"]
    assert np.array_equal(m.cells[0].data, net.edges)
    # one cell per segment: its length is the segment length in um
    seg_len = np.linalg.norm(m.points[m.cells[0].data[:, 1]] - m.points[m.cells[0].data[:, 0]], axis=1)
    assert np.allclose(seg_len, net.lengths * 1e6, rtol=1e-14)
    assert np.array_equal(m.cell_data["radius"][0], net.radii_um)
    assert np.array_equal(m.cell_data["flow"][0], fields["flow"])
    assert np.array_equal(m.cell_data["po2"][0], fields["po2"].numpy())
    assert np.array_equal(m.point_data["pressure"], node_p)


def test_tissue_round_trip(tmp_path, grid):
    nx, ny, nz = grid.shape
    po2 = np.arange(grid.n_cells, dtype=float) * 0.5  # flat (iz*ny+iy)*nx+ix order
    pressure = po2.reshape(grid.zyx) + 100.0  # grid-shaped [z, y, x]
    velocity = np.stack([pressure, 2 * pressure, -pressure])  # [axis, z, y, x], as ngvu micro stores it
    write_tissue(tmp_path / "t.vtu", grid, {"po2": po2, "pressure": pressure, "velocity": velocity})
    m = meshio.read(tmp_path / "t.vtu")
    assert m.points.shape == ((nx + 1) * (ny + 1) * (nz + 1), 3)
    for d, (lo, h) in enumerate(zip((-20.0, 0.0, 10.0), (10.0, 20.0, 30.0))):
        assert np.allclose(np.unique(m.points[:, d]), lo + h * np.arange(5), rtol=0, atol=1e-12), d
    assert [c.type for c in m.cells] == ["hexahedron"]
    hexes = m.cells[0].data
    assert np.array_equal(hexes, hexahedra(grid)[1]) and hexes.shape == (64, 8)
    # every hexahedron is the cell (ix, iy, iz) of its flat number, corners in VTK order
    corners = m.points[hexes]  # [cell, 8, 3]
    centres = corners.mean(axis=1)
    assert np.allclose(centres, grid.centres() * 1e6, rtol=0, atol=1e-12)
    h = np.array([10.0, 20.0, 30.0])
    unit = (corners - corners[:, :1]) / h
    expect = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]])
    assert np.allclose(unit, expect[None], rtol=0, atol=1e-12)
    assert np.array_equal(m.cell_data["po2"][0], po2)
    assert np.array_equal(m.cell_data["pressure"][0], po2 + 100.0)
    assert np.array_equal(m.cell_data["velocity"][0], np.outer(po2 + 100.0, [1.0, 2.0, -1.0]))
    # cell (ix=1, iy=2, iz=3) holds flat value (3*4+2)*4+1 = 57
    i = int(np.flatnonzero(np.all(np.isclose(centres, [-5.0, 50.0, 115.0]), axis=1))[0])
    assert m.cell_data["po2"][0][i] == 57 * 0.5


def _pvd(path):
    return [(float(d.get("timestep")), d.get("file")) for d in ET.parse(path).getroot().iter("DataSet")]


def test_series_pvd_lists_every_step(tmp_path, net, grid):
    out = tmp_path / "vtk"
    s = VtkSeries(out)
    s.write(0.0, net=net, network_data={"radius": net.radii_um}, grid=grid, tissue_data={"po2": np.zeros(64)})
    assert _pvd(out / "network.pvd") == [(0.0, "network_0000.vtu")]  # up to date after each write
    s.write(1.0, net=net, network_data={"radius": net.radii_um * 1.1})
    s.write(2.5, net=net, network_data={"radius": net.radii_um * 1.2}, grid=grid, tissue_data={"po2": np.ones(64)})
    assert _pvd(out / "network.pvd") == [(0.0, "network_0000.vtu"), (1.0, "network_0001.vtu"),
                                         (2.5, "network_0002.vtu")]
    assert _pvd(out / "tissue.pvd") == [(0.0, "tissue_0000.vtu"), (2.5, "tissue_0001.vtu")]
    assert np.array_equal(meshio.read(out / "network_0002.vtu").cell_data["radius"][0], net.radii_um * 1.2)
    assert np.array_equal(meshio.read(out / "tissue_0001.vtu").cell_data["po2"][0], np.ones(64))
    assert sorted(p.name for p in out.iterdir()) == sorted(
        [MARKER, "network.pvd", "tissue.pvd", "network_0000.vtu", "network_0001.vtu", "network_0002.vtu",
         "tissue_0000.vtu", "tissue_0001.vtu"])  # no temporary files left
    with pytest.raises(ConfigError, match="time_s 2.5: must be later"):
        s.write(2.5, net=net)
    with pytest.raises(ConfigError, match="earlier VTK series; use --overwrite"):
        VtkSeries(out)
    VtkSeries(out, overwrite=True)  # removes only the series' own files
    assert sorted(p.name for p in out.iterdir()) == [MARKER]


def test_series_refuses_foreign_directories(tmp_path, net):
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    for overwrite in (False, True):
        with pytest.raises(ConfigError, match=r"did not write \(notes.txt\)"):
            VtkSeries(foreign, overwrite=overwrite)
    assert (foreign / "notes.txt").read_text() == "keep me"
    assert sorted(p.name for p in foreign.iterdir()) == ["notes.txt"]
    # a series directory into which someone put a file of theirs: refused, nothing removed
    s = VtkSeries(tmp_path / "s")
    s.write(0.0, net=net)
    (tmp_path / "s" / "extra.csv").write_text("1")
    with pytest.raises(ConfigError, match="extra.csv"):
        VtkSeries(tmp_path / "s", overwrite=True)
    assert (tmp_path / "s" / "network_0000.vtu").is_file() and (tmp_path / "s" / "extra.csv").is_file()
    (tmp_path / "f").write_text("")
    with pytest.raises(ConfigError, match="not a directory"):
        VtkSeries(tmp_path / "f")
    VtkSeries(foreign.parent / "empty_dir_ok").write(0.0, net=net)  # new directories are created


def test_bad_inputs_name_the_field_and_write_nothing(tmp_path, net, grid):
    with pytest.raises(ConfigError, match=r"field 'radius': shape \[49\]; allowed \[50\] or \[50, k\]"):
        write_network(tmp_path / "a.vtu", net, {"radius": np.ones(49)})
    with pytest.raises(ConfigError, match=r"field 'pressure': shape \[50\].*49 nodes"):
        write_network(tmp_path / "a.vtu", net, node_data={"pressure": np.ones(50)})
    with pytest.raises(ConfigError, match=r"field 'po2': shape \[4, 4, 3\]; allowed \[64\]"):
        write_tissue(tmp_path / "b.vtu", grid, {"po2": np.ones((4, 4, 3))})
    with pytest.raises(ConfigError, match=r"field 'tag': dtype <U1"):
        write_network(tmp_path / "a.vtu", net, {"tag": np.array(["a"] * 50)})
    with pytest.raises(ConfigError, match="field name 'two words'"):
        write_network(tmp_path / "a.vtu", net, {"two words": np.ones(50)})
    with pytest.raises(ConfigError, match="ending in .vtu"):
        write_network(tmp_path / "a.vtk", net)
    with pytest.raises(ConfigError, match="does not exist"):
        write_tissue(tmp_path / "no" / "b.vtu", grid)
    s = VtkSeries(tmp_path / "s")
    with pytest.raises(ConfigError, match="field 'po2'"):  # the network part is valid, the tissue is not
        s.write(0.0, net=net, network_data={"radius": net.radii_um}, grid=grid, tissue_data={"po2": np.ones(63)})
    with pytest.raises(ConfigError, match="time_s nan"):
        s.write(float("nan"), net=net)
    with pytest.raises(ConfigError, match="nothing to write"):
        s.write(0.0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s"]
    assert [p.name for p in (tmp_path / "s").iterdir()] == [MARKER]
