"""The vectorised CSV text of the per-pose errors is exactly Python's formatting of the same values."""

from __future__ import annotations

import numpy as np

from vio.eval.csvtext import csv_rows, python_rows


def _hard_floats(rng: np.random.Generator, n: int) -> list[np.ndarray]:
    cols = [rng.standard_normal(n) * s for s in (1e-12, 1e-9, 1e-4, 1.0, 1e3, 1e6)]
    cols.append(rng.integers(-2**20, 2**20, n) / 2**10)  # exact ties at the 9th decimal (x.5e-9)
    cols.append(rng.integers(-5, 5, n) * 0.5e-9)  # near ties, the product rounded onto x.5
    cols.append(np.nextafter(rng.integers(0, 1000, n) * 1e-9 + 0.5e-9, 0.0))
    cols.append(np.where(rng.random(n) < 0.5, -0.0, 0.0))  # signed zeros print "-0.000000000"
    cols.append(np.full(n, 2.0**53 / 1e9 * (1 - 1e-15)))  # the largest magnitude taken
    return cols


def test_csv_rows_equal_python_formatting_for_ints_seconds_and_hard_floats():
    rng = np.random.default_rng(8)
    n = 20000
    ints = [rng.integers(-2**62, 2**62, n), np.array([0, 1, -1, 9, 10, -10, 999, 1000] * (n // 8))]
    stamps = [rng.integers(0, 2**62, n), rng.integers(-10**10, 10**10, n)]
    cols = ints + stamps + _hard_floats(rng, n)
    kinds = "dd" + "ss" + "f" * (len(cols) - 4)
    got = csv_rows(cols, kinds)
    assert got is not None
    want = python_rows(cols, kinds)
    assert got == want
    assert "-0.000000000" in want and ",0.000000000," in want  # the sign cases are present
    line = want.splitlines()[0].split(",")
    assert line[2] == "%d.%09d" % divmod(int(stamps[0][0]), 10**9)


def test_values_out_of_the_exact_range_are_left_to_python():
    for bad in (np.array([1.0, np.nan]), np.array([np.inf, 0.0]), np.array([0.0, 2.0**53 / 1e9])):
        assert csv_rows([bad], "f") is None
        assert python_rows([bad], "f").count("\n") == 2
    assert csv_rows([np.array([np.iinfo(np.int64).min])], "d") is None
    assert csv_rows([np.zeros(0)], "f") == ""
