"""MPC per-step time: ours vs CasADi qpsol+osqp vs do-mpc.

    python bench/mpc.py [--horizons 10 20 50 100] [--steps 200] [--json FILE]

The same as ``python -m runtime bench mpc``; see :mod:`runtime.studies.mpc.bench`. Timings only.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from runtime.studies.mpc.bench import main  # noqa: E402

if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
