"""ParaView output through meshio: the capillary network as polylines, the tissue as hexahedra,
and a time series with ``.pvd`` collection files.

Geometry is written in um (the model computes in m: ``x_um = 1e6 x_m``, :mod:`ngvu_torch.units`);
field values are written as given, in the units of the outputs (:mod:`ngvu_torch.commands.micro`):
radius um, flow cm^3/s, pressure and pO2 mmHg, velocity um/s.

* :func:`write_network`: one VTK line cell per segment ``e`` between points ``edges[e]``
  (points = node coordinates), per-segment ``cell_data`` (e.g. ``radius``, ``flow``, ``po2``) and
  optional per-node ``node_data`` (e.g. the vessel pressure at the nodes); an ``UnstructuredGrid``
  ``.vtu`` file.
* :func:`write_tissue`: the :class:`~ngvu_torch.micro.grid.Grid3D` box as ``nx ny nz`` VTK
  hexahedra on the ``(nx+1)(ny+1)(nz+1)`` grid points ``lo + (i, j, k) h``; cell ``(ix, iy, iz)`` is
  cell number ``(iz ny + iy) nx + ix`` as in the model, so a flat field is written unchanged. An
  ``UnstructuredGrid`` ``.vtu`` (meshio 5 writes no ``ImageData`` ``.vti``); ParaView treats it like
  any grid (slices, volume rendering after "Resample To Image").
* :class:`VtkSeries`: ``network_0000.vtu``, ``tissue_0000.vtu``, ... in one directory with
  ``network.pvd`` / ``tissue.pvd`` rewritten (atomically) after every step, so the series of a run
  that crashed opens up to its last complete step.

Field arrays may be numpy arrays or torch tensors (any device). A network field has shape
``[n_segments]`` (or ``[n_nodes]`` for node data) or ``[n, k]`` for a k-vector; a tissue field
``[n_cells]``, ``[n_cells, k]``, grid-shaped ``[nz, ny, nx]`` or axis-first ``[k, nz, ny, nx]``
(the layout of ``darcy_velocity`` in ``ngvu micro`` stores). Anything else raises ConfigError
naming the field, before a file is written.
"""

from __future__ import annotations

import json
import math
import os
import re
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from .errors import ConfigError
from .units import M_TO_UM

_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_.\-]*$")
MARKER = ".ngvu-vtk-series"  # written first into a series directory: the proof that it is ours
_OURS = re.compile(r"^(network|tissue)(_[0-9]{4,}\.vtu|\.pvd)(\.tmp)?$")
# VTK_HEXAHEDRON corner order: the bottom face (k) counter-clockwise seen from +z, then the top face (k+1)
_HEX_CORNERS = ((0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1))


def _as_array(value, name: str) -> np.ndarray:
    if hasattr(value, "detach"):  # torch.Tensor on any device
        value = value.detach().cpu().numpy()
    a = np.asarray(value)
    if a.dtype == bool:
        return a.astype(np.uint8)
    if a.dtype.kind not in "iuf":
        raise ConfigError(f"field {name!r}: dtype {a.dtype} cannot be written; allowed: integer or real numbers")
    return a


def _fields(data, n: int, what: str, grid_zyx=None) -> dict[str, np.ndarray]:
    """Validated ``{name: [n] or [n, k] array}`` from ``data`` (``grid_zyx`` admits grid-shaped fields)."""
    out = {}
    for name, value in (data or {}).items():
        if not isinstance(name, str) or not _NAME.match(name):
            raise ConfigError(f"field name {name!r}: allowed: letters, digits, '_', '.', '-' starting with a "
                              f"letter or '_'")
        a = _as_array(value, name)
        if grid_zyx is not None and a.shape == tuple(grid_zyx):
            a = a.reshape(n)
        elif grid_zyx is not None and a.ndim == 4 and a.shape[1:] == tuple(grid_zyx):
            a = a.reshape(a.shape[0], n).T
        if not (a.ndim in (1, 2) and a.shape[0] == n and (a.ndim == 1 or a.shape[1] >= 1)):
            allowed = f"[{n}] or [{n}, k]" + (f", {list(grid_zyx)} or [k, *{list(grid_zyx)}]" if grid_zyx else "")
            raise ConfigError(f"field {name!r}: shape {list(a.shape)}; allowed {allowed} ({n} {what})")
        out[name] = np.ascontiguousarray(a)
    return out


def network_mesh(net, cell_data=None, node_data=None):
    """The network as a ``meshio.Mesh``: points = ``net.nodes`` in um, one ``line`` cell per segment."""
    import meshio

    cells = _fields(cell_data, net.n_segments, "segments")
    points = _fields(node_data, net.n_nodes, "nodes")
    return meshio.Mesh(net.nodes * M_TO_UM, [("line", np.asarray(net.edges, dtype=np.int64))],
                       point_data=points, cell_data={k: [v] for k, v in cells.items()})


def hexahedra(grid) -> tuple[np.ndarray, np.ndarray]:
    """Grid points ``[(nx+1)(ny+1)(nz+1), 3]`` (um, x fastest) and the ``[n_cells, 8]`` VTK
    hexahedron connectivity in the model's flat cell order ``(iz ny + iy) nx + ix``."""
    nx, ny, nz = grid.shape
    axes = [(grid.lo[d] + np.arange(grid.shape[d] + 1) * grid.h[d]) * M_TO_UM for d in range(3)]
    z, y, x = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
    points = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    iz, iy, ix = (a.ravel() for a in np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij"))
    corner = [((iz + dz) * (ny + 1) + iy + dy) * (nx + 1) + ix + dx for dx, dy, dz in _HEX_CORNERS]
    return points, np.stack(corner, axis=1).astype(np.int64)


def tissue_mesh(grid, cell_data=None):
    """The tissue grid as a ``meshio.Mesh`` of ``hexahedron`` cells (points in um)."""
    import meshio

    cells = _fields(cell_data, grid.n_cells, "tissue cells", grid_zyx=grid.zyx)
    points, hexes = hexahedra(grid)
    return meshio.Mesh(points, [("hexahedron", hexes)], cell_data={k: [v] for k, v in cells.items()})


def _vtu_path(path) -> Path:
    p = Path(path)
    if p.suffix != ".vtu":
        raise ConfigError(f"VTK file {path}: allowed: a path ending in .vtu")
    if not p.parent.is_dir():
        raise ConfigError(f"VTK file {path}: directory {p.parent} does not exist")
    return p


def _write_mesh(path: Path, mesh) -> None:
    """Write ``mesh`` to ``path`` through a temporary file, so a crash never leaves half a file."""
    import meshio

    tmp = path.with_name(path.name + ".tmp")
    meshio.write(tmp, mesh, file_format="vtu")
    os.replace(tmp, path)


def write_network(path, net, cell_data=None, node_data=None) -> Path:
    """Write the capillary network ``net`` with per-segment ``cell_data`` (and per-node ``node_data``)
    to the ``.vtu`` file ``path``."""
    p = _vtu_path(path)
    _write_mesh(p, network_mesh(net, cell_data, node_data))
    return p


def write_tissue(path, grid, cell_data=None) -> Path:
    """Write the tissue grid ``grid`` with per-cell ``cell_data`` to the ``.vtu`` file ``path``."""
    p = _vtu_path(path)
    _write_mesh(p, tissue_mesh(grid, cell_data))
    return p


def write_pvd(path: Path, steps: list[tuple[float, str]]) -> None:
    """ParaView collection file listing ``(time_s, file name)`` steps, written atomically."""
    rows = "".join(f'    <DataSet timestep="{t!r}" group="" part="0" file={quoteattr(f)}/>\n' for t, f in steps)
    text = ('<?xml version="1.0"?>\n<VTKFile type="Collection" version="0.1" byte_order="LittleEndian">\n'
            f"  <Collection>\n{rows}  </Collection>\n</VTKFile>\n")
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


class VtkSeries:
    """A time series of network and tissue ``.vtu`` files with their ``.pvd`` collections in ``directory``.

    The directory must be new or empty; a directory of an earlier series (it holds :data:`MARKER`
    and only files of this module) is refused unless ``overwrite=True``, which removes those files
    first. A directory holding any other file is always refused, and nothing in it is touched.
    """

    def __init__(self, directory, overwrite: bool = False):
        d = Path(directory)
        if d.exists() and not d.is_dir():
            raise ConfigError(f"--vtk {directory}: exists and is not a directory")
        entries = sorted(e.name for e in d.iterdir()) if d.is_dir() else []
        if entries:
            foreign = [e for e in entries if e != MARKER and not _OURS.match(e)]
            if foreign or MARKER not in entries:
                shown = ", ".join((foreign or entries)[:3])
                raise ConfigError(f"--vtk {directory}: holds files that ngvu-torch did not write ({shown}); "
                                  f"allowed: a new or empty directory, or one of an earlier VTK series")
            if not overwrite:
                raise ConfigError(f"--vtk {directory}: holds an earlier VTK series; use --overwrite to replace it")
            for e in entries:
                if e != MARKER:
                    (d / e).unlink()
        d.mkdir(parents=True, exist_ok=True)
        (d / MARKER).write_text(json.dumps({"written_by": "ngvu_torch.vtk"}) + "\n")
        self.directory = d
        self.steps: dict[str, list[tuple[float, str]]] = {"network": [], "tissue": []}

    def write(self, time_s: float, net=None, network_data=None, grid=None, tissue_data=None,
              network_node_data=None) -> list[Path]:
        """Write one step at ``time_s`` (s, finite, later than the previous step of each part): the
        network (``net`` with per-segment ``network_data`` and per-node ``network_node_data``) and/or
        the tissue (``grid`` with ``tissue_data``); then rewrite the ``.pvd`` files. Every input is
        checked before a file is written. Returns the paths written."""
        if net is None and grid is None:
            raise ConfigError("VtkSeries.write: nothing to write; pass net=... and/or grid=...")
        if not (isinstance(time_s, (int, float, np.floating, np.integer)) and math.isfinite(time_s)):
            raise ConfigError(f"time_s {time_s!r}: allowed: a finite number of seconds")
        parts = {}
        if net is not None:
            parts["network"] = network_mesh(net, network_data, network_node_data)
        elif network_data is not None or network_node_data is not None:
            raise ConfigError("network_data: given without net=...")
        if grid is not None:
            parts["tissue"] = tissue_mesh(grid, tissue_data)
        elif tissue_data is not None:
            raise ConfigError("tissue_data: given without grid=...")
        for part in parts:
            if self.steps[part] and not time_s > self.steps[part][-1][0]:
                raise ConfigError(f"time_s {time_s!r}: must be later than the previous {part} step "
                                  f"({self.steps[part][-1][0]!r} s)")
        written = []
        for part, mesh in parts.items():
            name = f"{part}_{len(self.steps[part]):04d}.vtu"
            _write_mesh(self.directory / name, mesh)
            self.steps[part].append((float(time_s), name))
            write_pvd(self.directory / f"{part}.pvd", self.steps[part])
            written.append(self.directory / name)
        return written
