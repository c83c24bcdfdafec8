"""Test session set-up: one BLAS thread, as every ``ddfsim`` process runs.

pytest loads this before any test module, so before numpy loads OpenBLAS. With OpenBLAS's
default (one thread per core) estimates are not reproducible from the inputs alone: with an
experimental member split, ``bench/mrclam_reassociate.py`` gave robot 3 a local RMSE of
2.752 m in a run of all five robots and 0.150 m in a run of robots 3 and 4 (the robots do
not interact there: the same detections, the same code), and 0.150 m in both with one
thread.
"""

import ddfsim  # noqa: F401  # sets OPENBLAS_NUM_THREADS / OMP_NUM_THREADS (ddfsim/__init__.py)

# xdist groups by their cost, longest first (a full MRCLAM replay each, about a minute).
LONGEST_GROUPS = ("mrclam_unlabeled", "mrclam_known")


def pytest_collection_modifyitems(config, items):
    """The tests of an xdist group first, the longest groups first of all, then the other
    slow tests (collection order otherwise): each group shares one fixture too long to make
    twice, so started first the long runs go beside the rest of the suite on the other
    workers instead of after it, and the suite ends on short tests."""

    def rank(item):
        group = item.get_closest_marker("xdist_group")
        if group is None:
            return len(LONGEST_GROUPS) + (1 if item.get_closest_marker("slow") else 2)
        name = group.args[0] if group.args else group.kwargs.get("name")
        return LONGEST_GROUPS.index(name) if name in LONGEST_GROUPS else len(LONGEST_GROUPS)

    items.sort(key=rank)
