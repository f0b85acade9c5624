import pytest

from cerl_deploy.stats import wilson_interval


def test_known_values():
    # Wilson (1927) / Newcombe (1998) table: 81/263 -> 0.2553..0.3662; 0/10 -> 0..0.2775
    assert wilson_interval(81, 263) == pytest.approx((0.2553, 0.3662), abs=1e-4)
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert wilson_interval(10, 10) == pytest.approx((0.7225, 1.0), abs=1e-4)


def test_interval_holds_the_rate_and_narrows_with_n():
    for k, n in ((1, 3), (50, 100), (97, 100)):
        lo, hi = wilson_interval(k, n)
        assert 0 <= lo <= k / n <= hi <= 1
    assert wilson_interval(500, 1000)[1] - wilson_interval(500, 1000)[0] < wilson_interval(5, 10)[1] - wilson_interval(5, 10)[0]


@pytest.mark.parametrize("k, n", [(0, 0), (-1, 5), (6, 5)])
def test_bad_counts_are_refused(k, n):
    with pytest.raises(ValueError):
        wilson_interval(k, n)
