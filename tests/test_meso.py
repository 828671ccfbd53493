"""Mesoscale Murray tree: the paper's inflows and the tree's own consistency."""

import numpy as np
import pytest

from ngvu_torch.errors import ConfigError
from ngvu_torch.meso import MurrayTree


def test_paper_inflows_from_q0_and_gamma3():
    tree = MurrayTree(r0=0.8e-3, q0=0.46, gamma=3.0)  # cm^3/s, R0_37 = 0.08 cm
    q = tree.inflow(np.array([4.5e-6, 4.0e-6]))
    assert q == pytest.approx([8.19e-8, 5.75e-8], rel=0.01)


@pytest.mark.parametrize("gamma", [2.0, 2.7, 3.0, 3.5])
def test_tree_is_murray_and_conserves_flow(gamma):
    tree = MurrayTree(r0=0.8e-3, q0=1.0, gamma=gamma)
    levels = np.arange(0, 40)
    r, q = tree.radius(levels), tree.flow(levels)
    assert r[:-1] ** gamma == pytest.approx(2 * r[1:] ** gamma, rel=1e-12)  # Murray: r_l^g = 2 r_(l+1)^g
    assert q[:-1] == pytest.approx(2 * q[1:], rel=1e-12)  # a parent feeds two children
    rc = np.array([2.0e-6, 4.5e-6])
    assert tree.radius(tree.generation(rc)) == pytest.approx(rc, rel=1e-12)
    assert tree.inflow(rc) == pytest.approx(tree.flow(tree.generation(rc)), rel=1e-12)


def test_gamma_outside_range_is_rejected():
    with pytest.raises(ConfigError, match="gamma"):
        MurrayTree(0.8e-3, 0.46, gamma=4.0)
