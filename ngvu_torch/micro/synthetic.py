"""brain99-like synthetic capillary networks (shipped default without a network file; geometric UQ).

Construction (deterministic in ``seed``, numpy PCG64):

1. ``n_interior`` nodes uniform in the box shrunk by ``margin`` (so boundary vessels have length);
2. a Euclidean minimum spanning tree over them (scipy), plus ``n_loops`` extra edges, each the
   shortest non-tree pair that keeps every degree <= ``max_degree`` and preferring tree leaves,
   which closes independent cycles as in the cast networks;
3. boundary vessels: every remaining interior leaf, then the nodes nearest to a face, get one
   segment to their projection on the nearest box face, until there are ``n_boundary`` ends;
4. radii drawn from ``radius_values_um`` with ``radius_weights``; one boundary vessel, chosen at
   random, gets ``inflow_radius_um`` so that the bed has a unique largest boundary vessel (its inflow);
5. optionally an isolated through-vessel of 3 segments from one face to an adjacent one with
   radius ``through_radius_um`` (brain99's 8-um vessel).

Default statistics follow brain99 (shared/data/brain99/README.md): 150 x 160 x 140 um box,
50 segments (47 + 3), 10 + 2 boundary ends, 3 cycles, radii mostly 2.5 um.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse.csgraph import minimum_spanning_tree
from scipy.spatial.distance import cdist

from ..errors import ConfigError
from ..units import UM_TO_M
from .network import Network

BRAIN99_RADII_UM = (2.0, 2.5, 3.0, 3.5)
BRAIN99_RADIUS_COUNTS = (3, 32, 6, 5)  # brain99 main bed without the 4.0/4.5 um vessels


def synthetic_network(seed: int, box_um=(150.0, 160.0, 140.0), n_segments: int = 47, n_boundary: int = 10,
                      n_loops: int = 3, radius_values_um=BRAIN99_RADII_UM, radius_weights=BRAIN99_RADIUS_COUNTS,
                      inflow_radius_um: float = 4.5, through_vessel: bool = True, through_radius_um: float = 4.0,
                      max_degree: int = 4, margin_um: float = 10.0) -> Network:
    """A connected capillary bed of ``n_segments`` segments (+3 for the through-vessel) in ``box_um``."""
    n_interior = n_segments - n_boundary - n_loops + 1
    if n_interior < 2 or n_boundary < 2 or n_loops < 0:
        raise ConfigError(f"synthetic network: n_segments={n_segments}, n_boundary={n_boundary}, "
                          f"n_loops={n_loops} leave {n_interior} interior nodes; need >= 2 and n_boundary >= 2")
    box = np.asarray(box_um, dtype=float)
    if box.shape != (3,) or not (box > 2 * margin_um).all():
        raise ConfigError(f"synthetic network: box_um={box_um!r} must be 3 sides > 2*margin ({2 * margin_um} um)")
    w = np.asarray(radius_weights, dtype=float)
    if len(w) != len(radius_values_um) or (w < 0).any() or w.sum() <= 0:
        raise ConfigError("synthetic network: radius_weights must be non-negative, one per radius value")
    rng = np.random.default_rng(seed)
    for _ in range(100):
        built = _bed(rng, box, n_interior, n_boundary, n_loops, max_degree, margin_um)
        if built is not None:
            break
    else:
        raise ConfigError(f"synthetic network: no bed with {n_boundary} ends and max degree {max_degree} "
                          f"found for seed {seed}; raise n_boundary or max_degree")
    nodes, edges, inflow_edge = built
    radii = rng.choice(np.asarray(radius_values_um, dtype=float), size=len(edges), p=w / w.sum())
    radii[inflow_edge] = inflow_radius_um
    if through_vessel:
        nodes, edges, radii = _add_through_vessel(rng, box, nodes, edges, radii, through_radius_um)
    return Network(nodes * UM_TO_M, edges, radii * UM_TO_M, np.zeros(3), box * UM_TO_M,
                   source=f"synthetic(seed={seed})")


def _bed(rng, box, n_int, n_bnd, n_loops, max_degree, margin):
    pts = margin + rng.random((n_int, 3)) * (box - 2 * margin)
    dist = cdist(pts, pts)
    tree = minimum_spanning_tree(dist).tocoo()
    edges = [tuple(sorted(e)) for e in zip(tree.row.tolist(), tree.col.tolist())]
    deg = np.bincount(np.array(edges).ravel(), minlength=n_int)
    if deg.max() > max_degree - 1:  # keep room for a boundary vessel at every node
        return None
    taken = set(edges)
    i, j = np.triu_indices(n_int, 1)
    leaf_pair = (deg[i] == 1).astype(int) + (deg[j] == 1)
    for k in np.lexsort((dist[i, j], -leaf_pair)):  # leaves first, then shortest
        if n_loops == 0:
            break
        a, b = int(i[k]), int(j[k])
        if (a, b) not in taken and deg[a] < max_degree - 1 and deg[b] < max_degree - 1 and dist[a, b] < 0.5 * box.min():
            edges.append((a, b))
            taken.add((a, b))
            deg[a] += 1
            deg[b] += 1
            n_loops -= 1
    if n_loops:
        return None
    face_dist = np.minimum(pts, box - pts)  # [n, 3]
    nearest = face_dist.min(axis=1)
    leaves = np.flatnonzero(deg == 1)
    if len(leaves) > n_bnd:
        return None
    others = [k for k in np.argsort(nearest) if deg[k] >= 2]
    ends = list(leaves) + others[: n_bnd - len(leaves)]
    nodes = [p for p in pts]
    for k in ends:
        axis = int(np.argmin(face_dist[k]))
        q = pts[k].copy()
        q[axis] = 0.0 if pts[k, axis] < box[axis] - pts[k, axis] else box[axis]
        nodes.append(q)
        edges.append((int(k), len(nodes) - 1))
    inflow_edge = len(edges) - len(ends) + int(rng.integers(len(ends)))
    return np.array(nodes), np.array(edges, dtype=np.int64), inflow_edge


def _add_through_vessel(rng, box, nodes, edges, radii, radius):
    """Three segments from a point on one face to a point on an adjacent face (its own component)."""
    a1, a2 = rng.choice(3, size=2, replace=False)
    start = box * (0.2 + 0.6 * rng.random(3))
    end = box * (0.2 + 0.6 * rng.random(3))
    start[a1], end[a2] = 0.0, box[a2]
    mids = [start + (end - start) * t + (rng.random(3) - 0.5) * 0.1 * box for t in (1 / 3, 2 / 3)]
    mids = [np.clip(m, 1.0, box - 1.0) for m in mids]
    base = len(nodes)
    new_nodes = np.vstack([nodes, start, mids[0], mids[1], end])
    new_edges = np.vstack([edges, [[base, base + 1], [base + 1, base + 2], [base + 2, base + 3]]])
    return new_nodes, new_edges, np.concatenate([radii, [radius] * 3])
