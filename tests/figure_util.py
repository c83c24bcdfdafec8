"""Helpers of the figure tests (test_figures.py, test_sweep.py): independent aggregates of
table rows and the drawn series read back from matplotlib. Not a test module."""

from __future__ import annotations

from collections import defaultdict

import numpy as np


def mean_by_step(rows, column, scale=1.0) -> dict[int, float]:
    """{step: mean of the non-empty cells of column * scale}."""
    acc = defaultdict(list)
    for r in rows:
        if r[column] != "":
            acc[int(r["step"])].append(float(r[column]) * scale)
    return {s: sum(v) / len(v) for s, v in sorted(acc.items())}


def lines_of(ax) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Label -> (x, y) of every labelled line of ``ax`` (labels starting "_" excluded)."""
    return {ln.get_label(): (np.asarray(ln.get_xdata(), float), np.asarray(ln.get_ydata(), float))
            for ln in ax.lines if not ln.get_label().startswith("_")}


def assert_series(line, expected: dict[int, float]):
    """A drawn (x, y) equals ``expected`` ({step: value})."""
    x, y = line
    np.testing.assert_array_equal(x, list(expected))
    np.testing.assert_allclose(y, list(expected.values()), rtol=1e-9, atol=1e-12)
