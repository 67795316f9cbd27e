"""Fleet controller: formation math, control laws, runners, recorder, analysis and CLIs."""

import os

__version__ = "0.1.0"

# One BLAS thread per process, unless the user asks for more. The loops here multiply small
# matrices at 10 Hz; OpenBLAS's worker threads then only spin after each call. In the 100-robot
# controller, once a second (the summary's rigidity eigenvalue) a worker spun for about 100 ms
# beside the next tick: 10 % of a core, and that tick's compute 7-13 ms instead of 4. This runs
# before numpy is imported by any module of the project (emulator and robot_agent import fleet
# first).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
del _var
