"""The interval maths against published values (Newcombe 1998, Table I; Student-t tables)."""

import math

import pytest

from cerl_deploy.stats import (
    format_percent_interval,
    overlap,
    pooled_wilson,
    seed_summary,
    successes_of,
    t_cdf_two_sided,
    t_quantile,
    wilson_interval,
)


# Newcombe (1998), "Two-sided confidence intervals for the single proportion", Table I, method 3
# (score interval without continuity correction), to 4 decimals; 44/100, 0/100, 100/100 by hand.
@pytest.mark.parametrize("successes, n, low, high", [
    (81, 263, 0.2553, 0.3662),
    (15, 148, 0.0624, 0.1605),
    (0, 20, 0.0, 0.1611),
    (1, 29, 0.0061, 0.1718),
    (29, 29, 0.8830, 1.0),
    (44, 100, 0.3467, 0.5377),
    (0, 100, 0.0, 0.0370),
    (100, 100, 0.9630, 1.0),
])
def test_wilson_matches_published_values(successes, n, low, high):
    lo, hi = wilson_interval(successes, n)
    assert lo == pytest.approx(low, abs=5e-5) and hi == pytest.approx(high, abs=5e-5)


def test_wilson_is_exact_at_the_ends_and_symmetric():
    assert wilson_interval(0, 100)[0] == 0.0 and wilson_interval(100, 100)[1] == 1.0
    lo, hi = wilson_interval(30, 100)
    mirror = wilson_interval(70, 100)
    assert (lo, hi) == pytest.approx((1 - mirror[1], 1 - mirror[0]))
    wide = wilson_interval(44, 100, 0.99)
    assert wide[0] < wilson_interval(44, 100)[0] and wide[1] > wilson_interval(44, 100)[1]  # 99% is wider


def test_wilson_rejects_impossible_counts():
    with pytest.raises(ValueError):
        wilson_interval(5, 0)
    with pytest.raises(ValueError):
        wilson_interval(101, 100)


# two-sided 95% and 99% critical values of Student's t (any textbook table)
@pytest.mark.parametrize("df, t95, t99", [
    (1, 12.7062, 63.6567), (2, 4.3027, 9.9248), (3, 3.1824, 5.8409), (4, 2.7764, 4.6041),
    (5, 2.5706, 4.0321), (9, 2.2622, 3.2498), (10, 2.2281, 3.1693), (29, 2.0452, 2.7564),
    (30, 2.0423, 2.7500), (100, 1.9840, 2.6259),
])
def test_t_quantile_matches_tables(df, t95, t99):
    assert t_quantile(0.975, df) == pytest.approx(t95, abs=1e-4)
    assert t_quantile(0.995, df) == pytest.approx(t99, abs=1e-4)


def test_t_tends_to_the_normal_and_its_cdf_inverts():
    assert t_quantile(0.975, 100_000) == pytest.approx(1.959964, abs=1e-4)
    for df in (1, 2, 7, 8):
        assert t_cdf_two_sided(t_quantile(0.9, df), df) == pytest.approx(0.8, abs=1e-12)
    assert t_cdf_two_sided(1.0, 1) == pytest.approx(0.5)  # Cauchy: P(|T| < 1) = 1/2


def test_seed_summary_by_hand():
    s = seed_summary([0.98, 1.00, 0.98])
    assert s.n == 3 and s.mean == pytest.approx(0.986667, abs=1e-6)
    assert s.std == pytest.approx(0.011547, abs=1e-6)  # sample std (ddof 1)
    half = 4.302653 * 0.011547 / math.sqrt(3)
    assert (s.low, s.high) == pytest.approx((0.986667 - half, 0.986667 + half), abs=1e-5)
    assert seed_summary([0.98, 1.00, 0.98], bounds=(0, 1)).high == 1.0


def test_seed_summary_of_one_seed_has_no_spread():
    s = seed_summary([0.44])
    assert s.mean == 0.44 and math.isnan(s.std) and math.isnan(s.low) and math.isnan(s.high)
    assert format_percent_interval(s.low, s.high) == "-"


def test_pooled_wilson_counts_every_episode():
    assert pooled_wilson([0.44, 0.46], [100, 100]) == wilson_interval(90, 200)
    assert successes_of(0.44, 100) == 44
    with pytest.raises(ValueError):
        successes_of(0.445, 100)


def test_overlap_and_format():
    assert overlap((0.1, 0.2), (0.2, 0.3)) and not overlap((0.1, 0.2), (0.21, 0.3))
    assert format_percent_interval(0.34672, 0.53772) == "[34.7, 53.8]"
