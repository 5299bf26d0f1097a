"""mavquad: offboard MPC/LQR quadcopter control over MAVLink, with its own SITL."""

import os

# One BLAS thread unless the user chose otherwise: the controller's matrices are small, so
# OpenBLAS's threads only contend for the cores with the other daemon (docs/CAMPAIGNS.md,
# "Speed": in-process flights/s with one thread and two).  It takes effect only where mavquad
# is imported before numpy (the `mavquad` commands and daemons; Dask's workers get one thread
# from Dask's own nanny settings); the tests import numpy first and keep OpenBLAS's default.
for _variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

__version__ = "0.1.0"
