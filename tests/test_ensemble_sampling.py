"""Ensemble designs and distributions: the properties scipy/SALib document, and the inverse CDFs."""

import numpy as np
import pytest
from scipy import stats

from ngvu_torch.ensemble.sampling import parse_distribution, unit_design


@pytest.mark.parametrize("n,d", [(64, 3), (1000, 6)])
def test_lhs_one_point_per_stratum(n, d):
    u = unit_design("lhs", n, d, seed=7)
    assert u.shape == (n, d) and (u >= 0).all() and (u < 1).all()
    for j in range(d):  # Latin hypercube: every column has exactly one point in each [k/n, (k+1)/n)
        assert np.array_equal(np.sort(np.floor(u[:, j] * n)), np.arange(n))


def test_sobol_balance_and_bounds():
    m, d = 8, 5
    u = unit_design("sobol", 2**m, d, seed=1)
    assert u.shape == (2**m, d) and (u >= 0).all() and (u < 1).all()
    for j in range(d):  # scrambled Sobol' with n = 2^m: a (0, m, 1)-net in every coordinate
        assert np.array_equal(np.sort(np.floor(u[:, j] * 2**m)), np.arange(2**m))
    def most_per_box(j, k):  # elementary boxes 2^-a x 2^-(m-a) of volume 1/n (a = 1 .. m-1)
        return max(np.bincount((np.floor(u[:, j] * 2**a) * 2 ** (m - a) + np.floor(u[:, k] * 2 ** (m - a)))
                               .astype(int), minlength=2**m).max() for a in range(1, m))

    assert most_per_box(0, 1) == 1  # the first two coordinates form a (0, m, 2)-net
    assert max(most_per_box(j, k) for j in range(d) for k in range(j + 1, d)) <= 2  # t <= 1 for the rest
    assert not np.array_equal(u, unit_design("sobol", 2**m, d, seed=2))  # seed scrambles


@pytest.mark.parametrize("second_order,rows", [(True, lambda n, d: n * (2 * d + 2)), (False, lambda n, d: n * (d + 2))])
def test_saltelli_rows_and_cross_structure(second_order, rows):
    n, d = 16, 6
    x = unit_design("saltelli", rows(n, d), d, seed=5, second_order=second_order)
    assert x.shape == (rows(n, d), d) and (x >= 0).all() and (x <= 1).all()
    step = 2 * d + 2 if second_order else d + 2
    a, b = x[0::step], x[step - 1::step]
    for j in range(d):  # AB_j = A with column j from B (Saltelli 2010), in SALib's row order
        ab = x[1 + j::step]
        assert np.array_equal(ab[:, j], b[:, j])
        assert np.array_equal(np.delete(ab, j, 1), np.delete(a, j, 1))
        if second_order:
            ba = x[1 + d + j::step]
            assert np.array_equal(ba[:, j], a[:, j]) and np.array_equal(np.delete(ba, j, 1), np.delete(b, j, 1))


def test_montecarlo_reproducible_and_uniform():
    u = unit_design("montecarlo", 4000, 2, seed=11)
    assert np.array_equal(u, unit_design("montecarlo", 4000, 2, seed=11))
    assert stats.kstest(u[:, 0], "uniform").pvalue > 1e-3


def _dist(**kw):
    return parse_distribution(kw, "test")


def test_inverse_cdfs_against_scipy():
    u = unit_design("lhs", 20000, 1, seed=3)[:, 0]
    cases = [
        (_dist(dist="uniform", low=2.0, high=4.0), stats.uniform(2.0, 2.0)),
        (_dist(dist="normal", mean=1.0, std=0.2), stats.norm(1.0, 0.2)),
        (_dist(dist="lognormal", median=3.0, sigma=0.5), stats.lognorm(0.5, scale=3.0)),
        (_dist(dist="truncnormal", mean=0.0, std=1.0, low=-0.5, high=2.0), stats.truncnorm(-0.5, 2.0)),
    ]
    for dist, ref in cases:
        x = dist.ppf(u)
        lo, hi = dist.support()
        assert (x >= lo).all() and (x <= hi).all()
        assert stats.kstest(x, ref.cdf).pvalue > 0.01, dist.describe()
        assert abs(x.mean() - ref.mean()) < 5 * ref.std() / np.sqrt(x.size)
    assert np.isfinite(_dist(dist="normal", mean=0.0, std=1.0).ppf(np.array([0.0, 1.0]))).all()


def test_choice_frequencies():
    d = _dist(dist="choice", values=[1.0, 5.0, 9.0], weights=[1.0, 2.0, 1.0])
    x = d.ppf(unit_design("lhs", 4000, 1, seed=2)[:, 0])
    assert d.support() == (1.0, 9.0)
    # LHS strata give the weights exactly (to one stratum)
    counts = np.array([(x == v).sum() for v in (1.0, 5.0, 9.0)])
    assert np.abs(counts - np.array([1000, 2000, 1000])).max() <= 1
