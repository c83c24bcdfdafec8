"""One BLAS thread for a bench script, as every ``ddfsim`` process runs (ddfsim/__init__.py).

Imported first by each bench (the script's own folder is on ``sys.path``), before anything
loads numpy; it imports nothing of the project, so a bench run from another checkout (the
A/B method of ``bench/bench_cpu.py``) still runs that checkout's code. A variable the user
set wins.
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
