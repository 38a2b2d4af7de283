"""Imported first by the ``autopilot`` program: one BLAS thread, unless the environment says otherwise.

The controller's matrix products are small; OpenBLAS's worker threads only add hand-offs
between cores, and on a busy 2-core machine they made a product of the MPC many times
slower than the same product on one thread. OpenBLAS reads these variables when numpy
loads it, so this module is imported before anything that imports numpy.
"""

import os

for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")
