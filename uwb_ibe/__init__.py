"""uwb-ibe: the CLI and the closed-loop runner (wires ``sim`` to ``onboard``).

BLAS runs single-threaded in our processes unless the user says otherwise: the estimators'
matrices are small (≤ 100 × 100), compare/results run one process per core, and a multi-threaded
BLAS call that waits for a busy second core costs milliseconds per 200 Hz step (measured: SBE on
setup B at 2× real time instead of ~15×). Must run before numpy is imported.
"""
import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
