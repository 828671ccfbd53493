"""Capillary network I/O, validation and the synthetic generator (brain99 from ../shared)."""

import numpy as np
import pytest

from ngvu_torch.errors import ConfigError
from ngvu_torch.micro.network import read_network
from ngvu_torch.micro.synthetic import synthetic_network


@pytest.fixture(scope="module")
def brain99(shared_dir):
    d = shared_dir / "data" / "brain99"
    return read_network(d / "secomb_GreensV4_Brain_network.dat"), read_network(d / "brain99_network.dgf")


def test_brain99_statistics_match_readme(brain99):
    for net in brain99:
        s = net.stats()
        assert (s["segments"], s["nodes"], s["boundary_nodes"], s["cycles"]) == (50, 49, 12, 3)
        assert s["degree_histogram"] == {1: 12, 2: 24, 3: 12, 4: 1}
        assert s["components"] == 2 and sorted(s["component_segments"]) == [3, 47]
        assert sorted(s["component_boundary_nodes"]) == [2, 10]
        assert s["length_um"]["total"] == pytest.approx(1840.27, abs=0.01)
        assert s["lateral_surface_um2"] == pytest.approx(31876, abs=1)
        values, counts = np.unique(net.radii_um, return_counts=True)
        assert dict(zip(values.round(2).tolist(), counts.tolist())) == {2.0: 3, 2.5: 32, 3.0: 6, 3.5: 5, 4.0: 3, 4.5: 1}
    assert brain99[0].stats()["vessel_volume_fraction"] == pytest.approx(0.0135, abs=1e-4)


def test_dgf_and_secomb_describe_the_same_network(brain99):
    sec, dgf = brain99
    # map nodes by coordinates, then compare segment sets with radii (README: identical topology)
    key = {tuple(np.round(p * 1e9).astype(int)): i for i, p in enumerate(dgf.nodes)}
    to_dgf = np.array([key[tuple(np.round(p * 1e9).astype(int))] for p in sec.nodes])
    a = {(frozenset(to_dgf[e]), round(r * 1e9)) for e, r in zip(sec.edges, sec.radii)}
    b = {(frozenset(e), round(r * 1e9)) for e, r in zip(dgf.edges, dgf.radii)}
    assert a == b
    assert np.array_equal(sec.radii_um, dgf.radii_um)  # same segment order


SECOMB = (
    "test\n 100. 100. 100. box\n 10 10 10\n 100.\n 10.\n 4\n 2 total number of segments\n"
    " name type from to diam flow hd\n"
    " 1 5 1 2 {d1} 1.0 0.4\n 2 5 2 {to} 5.0 1.0 0.4\n"
    " 3 total number of nodes\n name x y z\n 1 0. 50. 50.\n 2 50. 50. 50.\n 3 {x3} 50. 50.\n"
    " 2 total number of boundary nodes\n node bctyp value HD PO2\n 1 2 1.0 0.4 50.\n 3 0 13. 0.4 50.\n"
)


def _write(tmp_path, **kw):
    fields = {"d1": "5.0", "to": "3", "x3": "100."} | kw
    p = tmp_path / "network.dat"
    p.write_text(SECOMB.format(**fields))
    return p


def test_small_secomb_file_reads(tmp_path):
    net = read_network(_write(tmp_path))
    assert net.n_segments == 2 and list(net.boundary_nodes) == [0, 2]
    assert net.radii_um.tolist() == [2.5, 2.5]


@pytest.mark.parametrize("kw, words", [
    ({"to": "7"}, ["segment 2", "node 7", "missing"]),
    ({"d1": "0.0"}, ["segment 1 (numbered from 1)", "radius 0.0 m"]),
    ({"d1": "-4.0"}, ["segment 1 (numbered from 1)", "radius -2e-06 m"]),
    ({"x3": "130."}, ["node 2", "outside the box"]),
])
def test_bad_network_files_are_rejected_naming_the_culprit(tmp_path, kw, words):
    with pytest.raises(ConfigError) as e:
        read_network(_write(tmp_path, **kw))
    for w in words:
        assert w in str(e.value)


def test_bad_dgf_and_unknown_format(tmp_path):
    p = tmp_path / "n.dgf"
    p.write_text("DGF\nVertex\n0 0 0\n1e-5 0 0\n#\nSIMPLEX\n0 5 2e-6\n#\n")
    with pytest.raises(ConfigError, match="segment 0 refers to missing vertex"):
        read_network(p)
    p.write_text("hello world\n")
    with pytest.raises(ConfigError, match="unknown network format"):
        read_network(p)
    with pytest.raises(ConfigError, match="not found"):
        read_network(tmp_path / "nope.dat")


@pytest.mark.parametrize("seed", [0, 1, 7])
def test_synthetic_network_is_brain99_like(seed):
    net = synthetic_network(seed)
    s = net.stats()
    assert s["segments"] == 50 and s["components"] == 2 and s["cycles"] == 3
    assert sorted(s["component_boundary_nodes"]) == [2, 10]
    assert max(s["degree_histogram"]) <= 4
    # boundary nodes lie on a box face; interior nodes do not
    on_face = (np.isclose(net.nodes, net.box_lo) | np.isclose(net.nodes, net.box_hi)).any(axis=1)
    assert on_face[net.boundary_nodes].all() and on_face.sum() == 12
    # each component has a unique largest boundary vessel (its inflow)
    comp = net.components()
    for c in range(2):
        r = np.sort([net.radii[net.boundary_segment(k)] for k in net.boundary_nodes if comp[k] == c])
        assert c == comp[net.boundary_nodes].max() or r[-1] > r[-2]
    assert 20 < s["length_um"]["median"] < 50 and s["radius_um"]["median"] == 2.5


def test_synthetic_network_is_deterministic_and_seed_dependent():
    a, b, c = synthetic_network(3), synthetic_network(3), synthetic_network(4)
    assert np.array_equal(a.nodes, b.nodes) and np.array_equal(a.radii, b.radii)
    assert not np.array_equal(a.nodes, c.nodes)
    assert synthetic_network(3, through_vessel=False).stats()["components"] == 1
