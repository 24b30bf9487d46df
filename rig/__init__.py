"""The rig runtime: node, transport, lockstep clock, link shaping, supervisor, recorder, CLI."""

import os

# Every rig process runs one service on one executor thread; BLAS worker threads only contend with
# the other services for the 2 cores (a 4-vector norm measured at 0.5 ms with them). Set before
# numpy loads; an explicit setting in the environment wins.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
