"""``python -m derive [MODEL ...] [--out DIR] [--set NAME=VALUE ...]``: derive, cross-check and emit models.

A MODEL is a shipped model's name (what `make models` derives: all of them), a model file
``PATH.py`` anywhere, or a ``ROBOT.urdf``; each goes to ``OUT/<its name>/``.
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .model import Model

REPO = Path(__file__).resolve().parent.parent


def main(argv: list[str] | None = None) -> int:
    # SymPy's term order depends on Python's string hashing; a fixed seed makes the output
    # byte-reproducible, so re-run ourselves with it when it is not set.
    if os.environ.get("PYTHONHASHSEED") != "0":
        env = dict(os.environ, PYTHONHASHSEED="0")
        os.execve(sys.executable, [sys.executable, "-m", "derive", *(argv if argv is not None else sys.argv[1:])], env)
    from .emit import write
    from .model import ModelError
    from .pipeline import available_models, derive

    ap = argparse.ArgumentParser(prog="python -m derive", description=__doc__)
    ap.add_argument("models", nargs="*", metavar="MODEL",
                    help=f"shipped models (default: all of {', '.join(available_models())}), model files "
                         "(PATH.py, anywhere) or ROBOT.urdf files")
    ap.add_argument("--out", type=Path, default=None,
                    help="output root: the model goes to OUT/<name>/ (default: generated/ for the shipped models "
                         "and files in the source tree, ./generated for files elsewhere)")
    ap.add_argument("--set", dest="options", action="append", default=[], metavar="NAME=VALUE",
                    help="keyword option of the model file's build(), VALUE a Python literal (repeatable)")
    ap.add_argument("--samples", type=int, default=24, help="random states for the cross-check (>= 20)")
    ap.add_argument("--force", action="store_true",
                    help="regenerate even when OUT/<name> was made from the current sources and options")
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
    try:
        options = parse_options(args.options)
    except ValueError as exc:
        ap.error(str(exc))
    if options and urdfs:
        ap.error("--set passes options to a model file's build(); a URDF file has none")
    for item in args.models or available_models():
        t0 = time.perf_counter()
        out = args.out if args.out is not None else default_out(item)
        try:
            t_build = time.perf_counter()
            model = _describe(item, options, args)
            t_build = time.perf_counter() - t_build
        except ModelError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 1
        except Exception as exc:  # a broken model file: say which one, keep the traceback short
            print(f"error: model {item!r} failed: {type(exc).__name__}: {exc}", file=sys.stderr)
            return 1
        name = model.name
        if not args.force and _current(out / name, model):
            print(f"{name}: up to date with derive/ and {', '.join(model.source_files) or 'its source'}"
                  f"{_options_text(model.options)} (use --force to regenerate)")
            continue
        try:
            d = derive(model, samples=args.samples)
            d.timings = {"model description": t_build, **d.timings}
            folder = write(d, out)
        except ModelError as exc:
            print(f"error: {exc}", file=sys.stderr)
            print(f"{out} left unchanged for {name!r}", file=sys.stderr)
            return 1
        except Exception as exc:  # a broken model file: say which one, keep the traceback short
            print(f"error: model {name!r} failed: {type(exc).__name__}: {exc}", file=sys.stderr)
            print(f"{out} left unchanged for {name!r}", file=sys.stderr)
            return 1
        for method, why in d.skipped.items():
            print(f"{name}: warning: {method} skipped: {why}", file=sys.stderr)
        worst = max(r.residual for r in d.residuals)
        print(f"{name}: {len(d.residuals)} cross-checks, worst relative residual {worst:.1e}; "
              f"wrote {folder}{_options_text(model.options)} in {time.perf_counter() - t0:.1f} s")
        print(f"{name}: stages " + ", ".join(f"{k} {v:.2f} s" for k, v in d.timings.items()))
    return 0


def parse_options(items: list[str]) -> dict[str, Any]:
    """``["n=12", "name='arm'"]`` -> ``{"n": 12, "name": "arm"}``: each value a Python literal."""
    out: dict[str, Any] = {}
    for item in items:
        key, eq, text = item.partition("=")
        key = key.strip()
        if not eq or not key.isidentifier():
            raise ValueError(f"--set {item}: give NAME=VALUE, NAME a Python identifier")
        if key in out:
            raise ValueError(f"--set {key}: given twice")
        try:
            out[key] = ast.literal_eval(text.strip())
        except (ValueError, SyntaxError):
            raise ValueError(f"--set {item}: {text!r} is not a Python literal (numbers, True/False/None, quoted "
                             "strings, lists, tuples, dicts)") from None
    return out


def default_out(item: str) -> Path:
    """generated/ for shipped models and files in the source tree, ./generated for files elsewhere."""
    if not item.endswith((".py", ".urdf")) and "/" not in item and os.sep not in item:
        return REPO / "generated"
    inside = (REPO / "pyproject.toml").is_file() and Path(item).resolve().is_relative_to(REPO)
    return REPO / "generated" if inside else Path.cwd() / "generated"


def _describe(item: str, options: dict[str, Any], args: argparse.Namespace) -> Model:
    """The description of a shipped model, a model file or a URDF file."""
    from .model import ModelError
    from .pipeline import load_model

    if item.endswith(".urdf"):
        source = Path(item)
        if not source.is_file():
            raise ModelError(f"no URDF file {source}")
        from . import urdf

        return urdf.load(source.resolve(), name=args.name, mimic=args.mimic, floating=args.floating)
    if item.endswith(".py") and not Path(item).is_file():
        raise ModelError(f"no model file {item}")
    return load_model(item, options)


def _options_text(options: dict[str, Any]) -> str:
    return f" (options {', '.join(f'{k}={v!r}' for k, v in options.items())})" if options else ""


def _current(folder: Path, model: Model) -> bool:
    """True when folder's manifest records the model's present sources and options, and the
    present derive/ and CasADi/SymPy versions."""
    import casadi
    import sympy

    from .emit import source_hashes

    try:
        man = json.loads((folder / "manifest.json").read_text())
    except (OSError, ValueError):
        return False
    return (man.get("sources") == source_hashes(model, folder)
            and man.get("options") == json.loads(json.dumps(model.options))  # tuples read back as lists
            and man.get("versions") == {"casadi": casadi.__version__,  # type: ignore[attr-defined]
                                        "sympy": sympy.__version__})


if __name__ == "__main__":
    raise SystemExit(main())
