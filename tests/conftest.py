"""Test session set-up: one BLAS thread, as every ``ddfsim`` process runs.

pytest loads this before any test module, so before numpy loads OpenBLAS. With OpenBLAS's
default (one thread per core) estimates are not reproducible from the inputs alone: with an
experimental member split, ``bench/mrclam_reassociate.py`` gave robot 3 a local RMSE of
2.752 m in a run of all five robots and 0.150 m in a run of robots 3 and 4 (the robots do
not interact there: the same detections, the same code), and 0.150 m in both with one
thread.
"""

import ddfsim  # noqa: F401  # sets OPENBLAS_NUM_THREADS / OMP_NUM_THREADS (ddfsim/__init__.py)


def pytest_collection_modifyitems(config, items):
    """The tests of an xdist group first (in collection order otherwise): each group shares
    one long fixture (a full MRCLAM replay, minutes), so started first they run beside the
    rest of the suite on the other workers instead of after it."""
    items.sort(key=lambda item: item.get_closest_marker("xdist_group") is None)
