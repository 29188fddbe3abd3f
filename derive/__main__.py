"""``python -m derive [models...] [--out DIR]``: derive, cross-check and emit models (what `make models` runs)."""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def main(argv: list[str] | None = None) -> int:
    # SymPy's term order depends on Python's string hashing; a fixed seed makes the output
    # byte-reproducible, so re-run ourselves with it when it is not set.
    if os.environ.get("PYTHONHASHSEED") != "0":
        env = dict(os.environ, PYTHONHASHSEED="0")
        os.execve(sys.executable, [sys.executable, "-m", "derive", *(argv if argv is not None else sys.argv[1:])], env)
    from .emit import write
    from .model import ModelError
    from .pipeline import available_models, derive, load_model

    ap = argparse.ArgumentParser(prog="python -m derive", description=__doc__)
    ap.add_argument("models", nargs="*", help=f"models to derive (default: all of {', '.join(available_models())})")
    ap.add_argument("--out", type=Path, default=REPO / "generated", help="output root (default: generated/)")
    ap.add_argument("--samples", type=int, default=24, help="random states for the cross-check (>= 20)")
    ap.add_argument("--force", action="store_true",
                    help="regenerate even when generated/<model> was made from the current derive/ sources")
    ap.add_argument("--name", help="model name of a URDF file (default: the robot's name)")
    ap.add_argument("--mimic", choices=["error", "independent"], default="error",
                    help="URDF <mimic> joints: refuse them, or derive them as independent joints (Pinocchio's default)")
    ap.add_argument("--floating", action="store_true",
                    help="URDF: a free-flying base (Pinocchio's free-flyer: position, quaternion x y z w; body-frame speeds)")
    args = ap.parse_args(argv)
    if args.samples < 20:
        ap.error("--samples must be at least 20")
    urdfs = [m for m in args.models if m.endswith(".urdf")]
    if args.name and len(urdfs) != 1:
        ap.error("--name names the model of one URDF file")
    for name in args.models or available_models():
        t0 = time.perf_counter()
        source = Path(name) if name.endswith(".urdf") else None
        if source is not None and not source.is_file():
            print(f"error: no URDF file {source}", file=sys.stderr)
            return 1
        if source is None and not args.force and _current(args.out / name, name):
            print(f"{name}: up to date with derive/ (use --force to regenerate)")
            continue
        try:
            t_build = time.perf_counter()
            if source is not None:
                from . import urdf

                model = urdf.load(source, name=args.name, mimic=args.mimic, floating=args.floating)
                name = model.name
            else:
                model = load_model(name)
            t_build = time.perf_counter() - t_build
            d = derive(model, samples=args.samples)
            d.timings = {"model description": t_build, **d.timings}
            folder = write(d, args.out)
        except ModelError as exc:
            print(f"error: {exc}", file=sys.stderr)
            print(f"generated/ left unchanged for {name!r}", file=sys.stderr)
            return 1
        except Exception as exc:  # a broken model file: say which one, keep the traceback short
            print(f"error: model {name!r} failed: {type(exc).__name__}: {exc}", file=sys.stderr)
            print(f"generated/ left unchanged for {name!r}", file=sys.stderr)
            return 1
        for method, why in d.skipped.items():
            print(f"{name}: warning: {method} skipped: {why}", file=sys.stderr)
        worst = max(r.residual for r in d.residuals)
        print(f"{name}: {len(d.residuals)} cross-checks, worst relative residual {worst:.1e}; "
              f"wrote {folder} in {time.perf_counter() - t0:.1f} s")
        print(f"{name}: stages " + ", ".join(f"{k} {v:.2f} s" for k, v in d.timings.items()))
    return 0


def _current(folder: Path, name: str) -> bool:
    """True when folder's manifest records the present derive/ sources and CasADi/SymPy versions."""
    import json

    import casadi
    import sympy

    from .emit import source_hashes

    try:
        man = json.loads((folder / "manifest.json").read_text())
    except (OSError, ValueError):
        return False
    return (man.get("sources") == source_hashes(name)
            and man.get("versions") == {"casadi": casadi.__version__,  # type: ignore[attr-defined]
                                        "sympy": sympy.__version__})


if __name__ == "__main__":
    raise SystemExit(main())
