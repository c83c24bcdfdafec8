"""ddfsim, the application: CLI, runner, launcher, sweeps and figures.

One BLAS thread per process unless the user chose otherwise. Set here, before anything
imports numpy (``ddfsim`` and ``python -m ddfsim`` import this package first): the
matrices of this simulation are small (tens to a few hundred unknowns), where OpenBLAS's
worker threads cost more than they give, and a sweep or the pool runs several processes on
the few cores anyway. Measured on this 2-core machine, paper_50 for 120 steps in memory
mode beside one other busy process: the same 109 s wall either way, but 188 s of CPU with
the default threads against 109 s with one (the idle workers spin), CPU a parallel sweep's
other runs lose. The launcher sets the same for its children (ddfsim/launcher.py).
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

# The fallback of ``ddfsim --version`` when the package is not installed (pyproject.toml's
# version is the one importlib.metadata reports; a test keeps the two equal).
__version__ = "0.1.0"
