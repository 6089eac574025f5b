"""The argument checks every constructor and config shares (sdec_trl.checks)."""

import math

import pytest

from sdec_trl.checks import (
    check_int,
    check_nonnegative,
    check_positive,
    check_positive_sequence,
    check_real,
)


def test_integers_refuse_bools_floats_and_small_values():
    assert check_int("n", 3) == 3 and check_int("n", 0, 0) == 0
    assert check_int("n", None, optional=True) is None
    for bad in (True, 2.0, "2", 0, None):
        with pytest.raises(ValueError, match=r"^n must be an integer >= 1, got "):
            check_int("n", bad)
    with pytest.raises(ValueError, match=r"must be an integer >= 1 or None, got 0\."):
        check_int("n", 0, optional=True)


def test_reals_name_the_interval_with_its_brackets():
    assert check_real("a", 0, low=0.0, high=1.0, high_open=True) == 0.0
    cases = [
        (dict(low=0.0, high=1.0, high_open=True), 1.0, r"a must lie in \[0, 1\), got 1\.0\."),
        (dict(low=0.0, high=1.0, low_open=True), 0.0, r"a must lie in \(0, 1\], got 0\.0\."),
        (dict(low=0.0, low_open=True), -1, r"a must be a finite number > 0, got -1\."),
        (dict(low=0.0), math.nan, r"a must be a finite number >= 0, got nan\."),
        (dict(), math.inf, r"a must be a finite number, got inf\."),
        (dict(), True, r"a must be a finite number, got True\."),
    ]
    for bounds, value, message in cases:
        with pytest.raises(ValueError, match=message):
            check_real("a", value, **bounds)
    assert check_positive("b", 2) == 2.0 and isinstance(check_positive("b", 2), float)
    assert check_nonnegative("b", 0) == 0.0
    with pytest.raises(ValueError, match="b must be a finite number > 0"):
        check_positive("b", 0.0)


def test_positive_sequences():
    assert check_positive_sequence("s", [1, 2.5]) == (1.0, 2.5)
    for bad in ([], [1.0, 0.0], [1.0, math.inf], "12", 3, [True]):
        with pytest.raises(ValueError, match="s must be positive finite numbers"):
            check_positive_sequence("s", bad)
    with pytest.raises(ValueError, match=r"s must be 3 positive finite numbers, one each"):
        check_positive_sequence("s", [1.0, 2.0], 3, what=", one each")
