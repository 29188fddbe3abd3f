"""Export Leonard's lane-change MPC as C for the embed_mpc example (run by its Makefile).

    python export.py [--horizon 50] [--steps 150] [--out build]

Writes ``OUT/controller/`` (the exported controller, :func:`runtime.mpc_export.export_c`) and
``OUT/lane_change.h`` (the 3.5 m lane-change reference over ``steps + horizon + 1`` samples,
the model parameters, the start state and the plant's RK4 substeps). The controller is the
study's :func:`runtime.studies.mpc.leonard_mpc` (thesis weights, +-24 V about the nominal
voltage, ZOH, real-time iteration), set up at the first reference window exactly as the
Python controller's first step sets itself up.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from runtime import load  # noqa: E402
from runtime.mpc_export import export_c  # noqa: E402
from runtime.studies.mpc import leonard_mpc, leonard_reference  # noqa: E402

PLANT_SUBSTEPS = 10  # RK4 substeps per period of the study's plant


def _c_array(name: str, values) -> str:
    vals = ", ".join(float(v).hex() for v in np.asarray(values, float).ravel())
    return f"static const double {name}[] = {{{vals}}};\n"


def reference_header(model, ref, steps: int, horizon: int) -> str:
    """``lane_change.h``: everything model-side the C program needs, exact (hex floats)."""
    p = model.param_vector()
    la = p[model.param_names.index("L_A")]
    return ("/* Leonard lane change for examples/embed_mpc (written by export.py). */\n"
            "#ifndef LANE_CHANGE_H\n#define LANE_CHANGE_H\n"
            f"#define LC_STEPS {steps}\n#define LC_ROWS {ref.x.shape[0]}\n"
            f"#define LC_SUBSTEPS {PLANT_SUBSTEPS}\n#define LC_L_A {float(la).hex()}\n"
            + _c_array("LC_XREF", ref.x) + _c_array("LC_UREF", ref.u) + _c_array("LC_P", p)
            + "#endif\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Export Leonard's lane-change MPC and reference "
                                             "as C for examples/embed_mpc")
    ap.add_argument("--horizon", type=int, default=50, help="MPC horizon horizon (default 50)")
    ap.add_argument("--steps", type=int, default=150, help="closed-loop steps (default 150)")
    ap.add_argument("--out", type=Path, default=Path("build"), help="output folder")
    args = ap.parse_args(argv)
    if args.horizon < 1 or args.steps < 1:
        ap.error("--horizon and --steps must be >= 1")
    model = load("leonard")
    horizon = args.horizon
    ref = leonard_reference(model, "lane_change", args.steps + horizon + 1)
    mpc = leonard_mpc(model, horizon, jit=False)
    mpc.setup(ref.x[0], ref.x[:horizon + 1], ref.u[:horizon])
    args.out.mkdir(parents=True, exist_ok=True)
    export_c(mpc, args.out / "controller")
    (args.out / "lane_change.h").write_text(reference_header(model, ref, args.steps, horizon))
    print(f"exported a horizon-{horizon} controller and a {args.steps}-step lane change "
          f"to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
