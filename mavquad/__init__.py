"""mavquad: offboard MPC/LQR quadcopter control over MAVLink, with its own SITL."""

import os

# One BLAS thread unless the user chose otherwise, set before numpy is first imported: the
# controller's matrices are small, so OpenBLAS's threads only contend for the cores with the
# other daemon and a campaign's workers (tools/bench_campaign.py, 16 draws on 2 idle cores:
# 4.3-5.0 in-process flights/s with two threads, 5.5-5.6 with one; on 2 Dask workers 4.9-5.0
# against 8.6-9.5).
for _variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

__version__ = "0.1.0"
