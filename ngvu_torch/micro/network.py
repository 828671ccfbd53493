"""Capillary network graph: reading, validation, connected components and statistics.

A network is a graph of straight cylindrical segments between nodes inside a box. Units are SI
(m) inside; ``radii_um`` gives the segment radii in um for the 0D cell model.

Two file formats are read (auto-detected):

* Secomb's GreensV4 ``network.dat`` (um): title, box ``alx aly alz``, grid, bounds, segment
  table ``name type from to diam flow hd``, node table ``name x y z``, boundary-node table.
  The box corner is at the origin.
* DUNE Grid Format (DGF) of the authors' dune-angiogenesis code (m): ``Vertex`` block
  ``x y z P_init`` and ``SIMPLEX`` block ``v0 v1 R``. The box is the nodes' bounding box.

Boundary nodes are the degree-1 nodes (vessel ends on the box faces).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from ..errors import ConfigError
from ..units import M_TO_UM, UM_TO_M

_BOX_TOL = 1e-9  # m, tolerance for "inside the box"


@dataclass(frozen=True)
class Network:
    """Segments ``edges[e] = (i, j)`` with radius ``radii[e]`` (m) between ``nodes[i]`` (m)."""

    nodes: np.ndarray  # float64 [n_nodes, 3], m
    edges: np.ndarray  # int64 [n_segments, 2]
    radii: np.ndarray  # float64 [n_segments], m
    box_lo: np.ndarray  # float64 [3], m
    box_hi: np.ndarray  # float64 [3], m
    source: str = ""

    def __post_init__(self):
        validate(self)

    @property
    def n_nodes(self) -> int:
        return len(self.nodes)

    @property
    def n_segments(self) -> int:
        return len(self.edges)

    @property
    def radii_um(self) -> np.ndarray:
        """Segment radii in um (one 0D unit per segment)."""
        return self.radii * M_TO_UM

    @property
    def lengths(self) -> np.ndarray:
        """Segment lengths (m)."""
        return np.linalg.norm(self.nodes[self.edges[:, 1]] - self.nodes[self.edges[:, 0]], axis=1)

    @property
    def degree(self) -> np.ndarray:
        return np.bincount(self.edges.ravel(), minlength=self.n_nodes)

    @property
    def boundary_nodes(self) -> np.ndarray:
        """Degree-1 nodes (vessel ends on the box faces), sorted."""
        return np.flatnonzero(self.degree == 1)

    def boundary_segment(self, node: int) -> int:
        """The one segment that ends at boundary ``node``."""
        return int(np.flatnonzero((self.edges == node).any(axis=1))[0])

    def components(self) -> np.ndarray:
        """Connected-component label of every node (int [n_nodes], 0 = component of node 0)."""
        n = self.n_nodes
        adj = sp.coo_matrix((np.ones(self.n_segments), (self.edges[:, 0], self.edges[:, 1])), shape=(n, n))
        return connected_components(adj, directed=False)[1]

    def stats(self) -> dict:
        """Summary statistics (the brain99 README's table)."""
        lengths, comp, deg = self.lengths * M_TO_UM, self.components(), self.degree
        r = self.radii_um
        vol = self.box_hi - self.box_lo
        n_comp = int(comp.max()) + 1
        seg_comp = comp[self.edges[:, 0]]
        return {
            "segments": self.n_segments,
            "nodes": self.n_nodes,
            "boundary_nodes": int((deg == 1).sum()),
            "degree_histogram": {int(d): int((deg == d).sum()) for d in np.unique(deg)},
            "components": n_comp,
            "component_segments": [int((seg_comp == c).sum()) for c in range(n_comp)],
            "component_boundary_nodes": [int(((comp == c) & (deg == 1)).sum()) for c in range(n_comp)],
            "cycles": self.n_segments - self.n_nodes + n_comp,
            "radius_um": {"min": float(r.min()), "median": float(np.median(r)), "mean": float(r.mean()),
                          "max": float(r.max())},
            "length_um": {"min": float(lengths.min()), "median": float(np.median(lengths)),
                          "mean": float(lengths.mean()), "max": float(lengths.max()),
                          "total": float(lengths.sum())},
            "box_um": (vol * M_TO_UM).tolist(),
            "vessel_volume_fraction": float((np.pi * self.radii**2 * self.lengths).sum() / vol.prod()),
            "lateral_surface_um2": float((2 * np.pi * r * lengths).sum()),
        }


def validate(net: Network) -> None:
    """Reject unusable networks with the offending segment/node named (ConfigError); segments are
    numbered from 1 in the order of the file (the Secomb segment table counts from 1)."""
    where = net.source or "network"

    def seg(i) -> str:
        return f"segment {int(i) + 1} (numbered from 1)"

    n = len(net.nodes)
    if net.nodes.ndim != 2 or net.nodes.shape[1] != 3 or n == 0:
        raise ConfigError(f"{where}: nodes must be an [n, 3] array of coordinates, got shape {net.nodes.shape}")
    if net.edges.ndim != 2 or net.edges.shape[1] != 2 or len(net.edges) == 0:
        raise ConfigError(f"{where}: segments must be an [n, 2] array of node indices, got {net.edges.shape}")
    if len(net.radii) != len(net.edges):
        raise ConfigError(f"{where}: {len(net.radii)} radii for {len(net.edges)} segments")
    bad = np.flatnonzero(~np.isfinite(net.nodes).all(axis=1))
    if bad.size:
        raise ConfigError(f"{where}: node {bad[0]} has non-finite coordinates {net.nodes[bad[0]].tolist()}")
    bad = np.flatnonzero((net.edges < 0).any(axis=1) | (net.edges >= n).any(axis=1))
    if bad.size:
        raise ConfigError(f"{where}: {seg(bad[0])} refers to missing node(s) {net.edges[bad[0]].tolist()}"
                          f" (nodes are 0..{n - 1})")
    bad = np.flatnonzero(~(net.radii > 0) | ~np.isfinite(net.radii))
    if bad.size:
        raise ConfigError(f"{where}: {seg(bad[0])} has radius {float(net.radii[bad[0]])!r} m; radii must be > 0")
    bad = np.flatnonzero(net.edges[:, 0] == net.edges[:, 1])
    if bad.size:
        raise ConfigError(f"{where}: {seg(bad[0])} joins node {net.edges[bad[0], 0]} to itself")
    length = np.linalg.norm(net.nodes[net.edges[:, 1]] - net.nodes[net.edges[:, 0]], axis=1)
    bad = np.flatnonzero(length <= 0)
    if bad.size:
        raise ConfigError(f"{where}: {seg(bad[0])} has zero length")
    outside = ((net.nodes < net.box_lo - _BOX_TOL) | (net.nodes > net.box_hi + _BOX_TOL)).any(axis=1)
    if outside.any():
        i = int(np.flatnonzero(outside)[0])
        raise ConfigError(f"{where}: node {i} at {(net.nodes[i] * M_TO_UM).round(3).tolist()} um is outside the "
                          f"box {(net.box_lo * M_TO_UM).tolist()}..{(net.box_hi * M_TO_UM).tolist()} um")
    deg = np.bincount(net.edges.ravel(), minlength=n)
    if (deg == 0).any():
        raise ConfigError(f"{where}: node {int(np.flatnonzero(deg == 0)[0])} is not connected to any segment")
    if not (deg == 1).any():
        raise ConfigError(f"{where}: no boundary (degree-1) node; the network needs inflow and outflow ends")


def read_network(path) -> Network:
    """Read a Secomb ``network.dat`` or a DGF file (auto-detected) into a validated :class:`Network`."""
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise ConfigError(f"--network {path}: file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"--network {path}: cannot read ({e})") from None
    first = text.lstrip().split(None, 1)[0].upper() if text.strip() else ""
    if first == "DGF":
        return _read_dgf(text, str(p))
    lines = text.splitlines()
    if len(lines) > 8 and len(lines[1].split()) >= 3 and _is_float(lines[1].split()[0]):
        return _read_secomb(lines, str(p))
    raise ConfigError(f"--network {path}: unknown network format; expected Secomb network.dat "
                      f"(box dimensions on line 2) or DGF (first word 'DGF')")


def _is_float(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def _numbers(line: str, count: int, where: str) -> list[float]:
    words = line.split()
    try:
        if len(words) < count:
            raise ValueError
        return [float(w) for w in words[:count]]
    except ValueError:
        raise ConfigError(f"{where}: expected {count} numbers, got {line.strip()!r}") from None


def _read_secomb(lines: list[str], where: str) -> Network:
    box = np.array(_numbers(lines[1], 3, f"{where} line 2 (box)")) * UM_TO_M
    nseg = int(_numbers(lines[6], 1, f"{where} line 7 (number of segments)")[0])
    k = 8
    seg_rows = []
    for i in range(nseg):
        if k + i >= len(lines):
            raise ConfigError(f"{where}: file ends after {i} of {nseg} segments")
        seg_rows.append(_numbers(lines[k + i], 5, f"{where} line {k + i + 1} (segment {i + 1})"))
    k += nseg
    nnod = int(_numbers(lines[k], 1, f"{where} line {k + 1} (number of nodes)")[0])
    k += 2
    node_rows = []
    for i in range(nnod):
        if k + i >= len(lines):
            raise ConfigError(f"{where}: file ends after {i} of {nnod} nodes")
        node_rows.append(_numbers(lines[k + i], 4, f"{where} line {k + i + 1} (node {i + 1})"))
    names = {int(r[0]): i for i, r in enumerate(node_rows)}
    if len(names) != nnod:
        raise ConfigError(f"{where}: duplicate node names in the node table")
    edges = np.empty((nseg, 2), dtype=np.int64)
    for e, r in enumerate(seg_rows):
        for end, name in enumerate((int(r[2]), int(r[3]))):
            if name not in names:
                raise ConfigError(f"{where}: segment {int(r[0])} refers to node {name}, which is missing "
                                  f"from the node table")
            edges[e, end] = names[name]
    radii = np.array([r[4] / 2 for r in seg_rows]) * UM_TO_M
    nodes = np.array([r[1:4] for r in node_rows]) * UM_TO_M
    return Network(nodes, edges, radii, np.zeros(3), box, source=where)


def _read_dgf(text: str, where: str) -> Network:
    blocks, current = {}, None
    for raw in text.splitlines():
        line = raw.split("%")[0].strip()
        if not line:
            continue
        word = line.split()[0].upper()
        if word in ("VERTEX", "SIMPLEX", "BOUNDARYDOMAIN", "DGF"):
            current = word
            blocks.setdefault(current, [])
        elif line == "#":
            current = None
        elif current in ("VERTEX", "SIMPLEX") and word != "PARAMETERS":
            blocks[current].append(line)
    if not blocks.get("VERTEX") or not blocks.get("SIMPLEX"):
        raise ConfigError(f"{where}: DGF file needs a Vertex and a SIMPLEX block")
    nodes = np.array([_numbers(s, 3, f"{where} vertex {i}") for i, s in enumerate(blocks["VERTEX"])])
    seg = [_numbers(s, 3, f"{where} simplex {i}") for i, s in enumerate(blocks["SIMPLEX"])]
    edges = np.array([[int(a), int(b)] for a, b, _ in seg], dtype=np.int64)
    radii = np.array([r for _, _, r in seg])
    n = len(nodes)
    bad = np.flatnonzero((edges < 0).any(axis=1) | (edges >= n).any(axis=1))
    if bad.size:
        raise ConfigError(f"{where}: segment {bad[0]} refers to missing vertex {edges[bad[0]].tolist()} "
                          f"(the file has vertices 0..{n - 1})")
    return Network(nodes, edges, radii, nodes.min(axis=0), nodes.max(axis=0), source=where)
