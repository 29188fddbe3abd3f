"""Command line: ``python -m runtime`` or ``eomc``."""

from __future__ import annotations

import argparse
import importlib.util
import keyword
import os
import re
import shlex
import string
import subprocess
import sys
from importlib import resources
from pathlib import Path

from . import build as build_defaults
from .parallel import DaskMissing
from .studies import Option, OptionError, available


def _demo(args: argparse.Namespace) -> int:
    from . import demo

    demo.main()
    return 0


def _info(args: argparse.Namespace) -> int:
    from . import demo
    from .model import load

    demo.summary(load(args.model))
    return 0


def _report(args: argparse.Namespace) -> int:
    studies = available()
    if args.model not in studies:
        return _fail(f"report: no study {args.model!r}; studies: {', '.join(studies)}")
    study = studies[args.model]
    if args.only is not None and args.only not in study.parts:
        args.parser.error(f"--only for {study.name} must be one of {list(study.parts)}, got {args.only!r}")
    declared = {o.name for o in study.options}
    given = {o.name: getattr(args, o.name) for o in _options(studies)  # 0 is a value, not "not given"
             if getattr(args, o.name) is not None and getattr(args, o.name) is not False}
    foreign = sorted(set(given) - declared)
    if foreign:
        args.parser.error(f"{', '.join('--' + n for n in foreign)}: not an option of {study.name} "
                          f"(its options: {', '.join('--' + n for n in sorted(declared)) or 'none'})")
    out = args.out or Path("reports") / args.model
    try:
        study.run_report(out=Path(out), quick=args.quick, only=args.only, **given)
    except (OptionError, DaskMissing) as exc:
        args.parser.error(str(exc))
    except KeyboardInterrupt:
        return 130
    return 0


def _options(studies) -> list[Option]:
    """Every option some study declares, once (a name must mean the same in every study)."""
    seen: dict[str, Option] = {}
    for s in studies.values():
        for o in s.options:
            if seen.setdefault(o.name, o) != o:
                raise ValueError(f"study {s.name}: option --{o.name} differs from another study's")
    return list(seen.values())


def _bench(args: argparse.Namespace) -> int:
    if args.what == "mpc":
        from .studies.mpc import bench as bench_mpc

        return bench_mpc.main(args.rest) or 0
    return 2


REPO = Path(__file__).resolve().parent.parent
MODEL_NAME = re.compile(r"^[a-z][a-z0-9_]*$")


def _derive(args: argparse.Namespace) -> int:
    if importlib.util.find_spec("sympy") is None:
        return _fail("derive needs the derive extra (SymPy): pip install 'eomc[derive]'")
    # a subprocess keeps SymPy and derive/ out of the runtime's interpreter; it runs in the working
    # directory, so relative paths and the default output (./generated for a file outside the
    # source tree) mean what they say
    models = [str(Path(m).resolve()) if m.endswith((".py", ".urdf")) or os.sep in m or "/" in m else m
              for m in args.models]
    cmd = [sys.executable, "-m", "derive", *models, *(["--force"] if args.force else []),
           *(["--out", str(args.out.resolve())] if args.out else []), *(["--name", args.name] if args.name else []),
           *(["--mimic", args.mimic] if args.mimic else []), *(["--floating"] if args.floating else []),
           *(f"--set={o}" for o in args.options)]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
    return subprocess.call(cmd, env=env)


def _build(args: argparse.Namespace) -> int:
    from .build import BuildError, build

    for folder in args.folders:
        try:
            build(folder, jobs=args.jobs, compiler=args.cc, flags=shlex.split(args.cflags), dry_run=args.dry_run)
        except BuildError as exc:
            return _fail(str(exc), 1)
    return 0


def model_skeleton(name: str) -> str:
    """Source of a commented model skeleton named ``name`` (the tutorial's template).

    Parameters
    ----------
    name : str
        Model name: lower case letters, digits and underscores, starting with a letter.

    Raises
    ------
    ValueError
        ``name`` is not a valid model (and Python module) name.
    """
    if not MODEL_NAME.match(name) or keyword.iskeyword(name):
        raise ValueError(f"model name {name!r} must be lower case letters, digits and underscores, starting "
                         "with a letter (it names the model file <name>.py and the generated folder <name>/)")
    template = resources.files("runtime").joinpath("templates/model.py.tmpl").read_text(encoding="utf-8")
    return string.Template(template).substitute(name=name)


def _new(args: argparse.Namespace) -> int:
    as_path = args.name.endswith(".py") or os.sep in args.name or "/" in args.name
    if as_path and args.dir is not None:
        return _fail(f"new {args.name}: give a path, or a NAME with --dir, not both")
    from . import model

    if not as_path and args.dir is None and not model.SOURCE_TREE:
        return _fail(f"new {args.name}: give the model file's path (eomc new {args.name}.py); a bare NAME writes "
                     "derive/models/NAME.py of a source checkout")
    target = Path(args.name) if as_path else Path(args.dir or REPO / "derive" / "models") / f"{args.name}.py"
    if target.suffix != ".py":
        return _fail(f"new {args.name}: a model file ends in .py")
    try:
        text = model_skeleton(target.stem)
    except ValueError as exc:
        return _fail(str(exc))
    if not target.parent.is_dir():
        return _fail(f"{target.parent} is not a folder" + ("" if as_path else " (give --dir, or run from a "
                                                               "source checkout)"))
    if target.exists() and not args.force:
        return _fail(f"{target} exists; nothing written (--force overwrites)", 1)
    target.write_text(text, encoding="utf-8")
    how = f"eomc derive {target}` writes generated/{target.stem}/" if as_path else \
        f"eomc derive {target.stem}` writes generated/{target.stem}/"
    print(f"wrote {target}: edit it, then `{how}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="eomc", description="eomc: derive models, compile them, inspect them, run the "
                                                         "studies and benchmarks.")
    sub = ap.add_subparsers(dest="command", required=True)
    p = sub.add_parser("demo", help="summary of the generated models and a short run of the main studies")
    p.set_defaults(func=_demo)
    p = sub.add_parser("info", help="functions, signatures and cross-check residuals of a generated model")
    p.add_argument("model", metavar="NAME|DIR/NAME", help="a model of generated/, or a generated folder's path")
    p.set_defaults(func=_info)
    studies = available()
    p = sub.add_parser("report", help="reproduce a thesis: report.md, report.json and figures",
                       description="Registered studies: " + "; ".join(f"{s.name}: {s.title} (parts: "
                                                                     f"{', '.join(s.parts)})" for s in studies.values()))
    p.add_argument("model", metavar="{" + ",".join(studies) + "}", help="the study to run")
    p.add_argument("--quick", action="store_true", help="reduced grids and run counts (what `make demo` uses)")
    p.add_argument("--only", default=None, help="run one part of the study only")
    p.add_argument("--out", type=Path, default=None, help="output folder (default reports/<model>)")
    for o in _options(studies):
        users = ", ".join(s.name for s in studies.values() if o in s.options)
        if o.flag:
            p.add_argument(f"--{o.name.replace('_', '-')}", dest=o.name, action="store_true",
                           help=f"{o.help} [{users}]")
        else:
            p.add_argument(f"--{o.name.replace('_', '-')}", dest=o.name, type=o.type, default=None,
                           metavar=o.metavar, help=f"{o.help} [{users}]")
    p.set_defaults(func=_report, parser=p)
    p = sub.add_parser("bench", help="benchmarks that live in the runtime (mpc: ours vs CasADi qpsol vs do-mpc)")
    p.add_argument("what", choices=["mpc"])
    p.add_argument("rest", nargs=argparse.REMAINDER, help="options of that benchmark (e.g. --json FILE)")
    p.set_defaults(func=_bench)
    p = sub.add_parser("derive", help="derive, cross-check and emit models (python -m derive)",
                       description="Derive, cross-check and emit models: each goes to OUT/<its name>/.")
    p.add_argument("models", nargs="*", metavar="MODEL",
                   help="a shipped model's name, a model file PATH.py (anywhere) or a ROBOT.urdf (default: all "
                        "shipped models)")
    p.add_argument("--set", dest="options", action="append", default=[], metavar="NAME=VALUE",
                   help="keyword option of the model file's build(), VALUE a Python literal (repeatable)")
    p.add_argument("--force", action="store_true", help="regenerate even when OUT/<name> is current")
    p.add_argument("--out", type=Path, default=None,
                   help="output root (default: generated/ for shipped models and files in the source tree, "
                        "./generated for files elsewhere)")
    p.add_argument("--name", default=None, help="model name of a URDF file (default: the robot's name)")
    p.add_argument("--mimic", choices=["error", "independent"], default=None,
                   help="URDF <mimic> joints: refuse them (default), or derive them as independent joints")
    p.add_argument("--floating", action="store_true",
                   help="URDF: a free-flying base (Pinocchio's free-flyer: position, quaternion x y z w; body-frame speeds)")
    p.set_defaults(func=_derive)
    p = sub.add_parser("build", help="compile generated models' C into the library the runtime loads",
                       description="Compile each folder's generated C (one object per function, only those whose "
                                   "C changed, in parallel) into lib<name>.so with the stamp the runtime checks.")
    p.add_argument("folders", nargs="+", type=Path, metavar="DIR/NAME", help="generated model folders")
    p.add_argument("--jobs", "-j", type=_positive, default=None, help="compilers at once (default: the cores)")
    p.add_argument("--cc", default=build_defaults.CC, help=f"C compiler (default: {build_defaults.CC})")
    p.add_argument("--cflags", default=" ".join(build_defaults.CFLAGS),
                   help=f"compiler flags (default: {' '.join(build_defaults.CFLAGS)!r})")
    p.add_argument("--dry-run", "-n", action="store_true", help="print the commands, run none")
    p.set_defaults(func=_build)
    p = sub.add_parser("new", help="write a commented model skeleton to PATH.py (or derive/models/NAME.py)")
    p.add_argument("name", metavar="PATH.py|NAME",
                   help="the model file to write (its name, lower case, digits and underscores, names the model); "
                        "a bare NAME writes derive/models/NAME.py of a source checkout")
    p.add_argument("--dir", type=Path, default=None, help="folder for a bare NAME (default: derive/models/)")
    p.add_argument("--force", action="store_true", help="overwrite an existing file")
    p.set_defaults(func=_new)
    return ap


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def _fail(message: str, status: int = 2) -> int:
    """One line on stderr, and the exit status."""
    print(f"eomc: error: {message}", file=sys.stderr)
    return status


def main(argv: list[str] | None = None) -> int:
    """Run one command; its errors about models and parameters are one line and a non-zero exit."""
    from .model import GeneratedModelError, ParameterDomainError, UnknownModelError

    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except UnknownModelError as exc:
        return _fail(str(exc))
    except (GeneratedModelError, ParameterDomainError) as exc:
        return _fail(str(exc), 1)
