"""The node executables (``ros2 run carry_follower <name>``).

Each node is one process doing small linear algebra at 20-100 Hz, where a
second BLAS thread has nothing to do but spin beside the control loop:
numpy's OpenBLAS is limited to one thread here, before numpy is loaded,
unless ``OPENBLAS_NUM_THREADS`` is already set.  (Its worker thread spun
for about 0.13 s of CPU at every node's start, measured on 2 cores.)"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
