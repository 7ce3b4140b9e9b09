"""``mono_core.stats`` (the special functions without scipy) against ``scipy.special`` (imported here only)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import special

from mono_core import stats

DOFS = (0.5, 1, 1.5, 2, 3, 4, 5, 7, 10, 17, 33, 50, 100, 250, 400)
PROBS = (1e-300, 1e-100, 1e-20, 1e-12, 4.65e-4, 1e-3, 0.01, 0.05, 0.2, 0.5, 0.7, 0.9, 0.99, 1 - 1e-6, 1 - 1e-12)
XS = (1e-8, 1e-3, 0.1, 0.5, 1.0, 2.0, 5.0, 12.25, 20.0, 50.0, 100.0, 300.0, 1000.0)
REL = 2e-13


@pytest.mark.parametrize("dof", DOFS)
def test_chi2_isf_matches_scipy(dof):
    for p in PROBS:
        assert stats.chi2_isf(p, dof) == pytest.approx(special.chdtri(dof, p), rel=REL), (dof, p)
    assert stats.chi2_median(dof) == pytest.approx(special.chdtri(dof, 0.5), rel=REL)


@pytest.mark.parametrize("dof", DOFS)
def test_chi2_cdf_and_sf_match_scipy(dof):
    for x in XS:
        pairs = ((stats.chi2_cdf(x, dof), special.chdtr(dof, x)), (stats.chi2_sf(x, dof), special.chdtrc(dof, x)))
        for mine, ref in pairs:
            if ref > 1e-300:
                assert mine == pytest.approx(ref, rel=REL), (dof, x)
    assert stats.chi2_cdf(0.0, dof) == 0.0 and stats.chi2_sf(0.0, dof) == 1.0
    assert stats.chi2_cdf(math.inf, dof) == 1.0 and stats.chi2_sf(math.inf, dof) == 0.0


def test_the_values_the_code_uses():
    """The tare gates' limits (3.5 sigma, 1-60 dof), the noise estimators' clipped mean and medians."""
    for dof in range(1, 61):
        p = 2.0 * stats.ndtr(-3.5)
        assert stats.chi2_isf(p, dof) == pytest.approx(special.chdtri(dof, 2.0 * special.ndtr(-3.5)), rel=REL)
    c = 3.5 ** 2
    mine = stats.chi2_cdf(c, 3) + c * (1.0 - stats.chi2_cdf(c, 1))
    assert mine == pytest.approx(special.chdtr(3, c) + c * (1.0 - special.chdtr(1, c)), rel=1e-14)


def test_ndtr_and_erf_match_scipy():
    for x in (-37.0, -10.0, -3.5, -1.0, 0.0, 1.0, 3.5, 10.0):
        assert stats.ndtr(x) == pytest.approx(special.ndtr(x), rel=1e-14)
    x = np.linspace(-8.0, 8.0, 1001).reshape(7, 143)
    got = stats.erf(x)
    assert got.shape == x.shape and got.dtype == np.float64
    np.testing.assert_allclose(got, special.erf(x), rtol=0, atol=4.5e-16)


def test_bad_arguments_are_refused():
    for bad in ((0.0, 3), (1.0, 3), (0.5, 0), (math.nan, 2)):
        with pytest.raises(ValueError):
            stats.chi2_isf(*bad)
    with pytest.raises(ValueError):
        stats.gammainc_lower(-1.0, 1.0)
    with pytest.raises(ValueError):
        stats.gammainc_upper(1.0, -1.0)
