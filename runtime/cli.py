"""Command line: ``python -m runtime`` or ``eomc``."""

from __future__ import annotations

import argparse
import keyword
import os
import re
import string
import subprocess
import sys
from importlib import resources
from pathlib import Path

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
    # a subprocess keeps SymPy and derive/ out of the runtime's interpreter
    models = [str(Path(m).resolve()) if m.endswith(".urdf") else m for m in args.models]  # derive runs in the repo
    cmd = [sys.executable, "-m", "derive", *models, *(["--force"] if args.force else []),
           *(["--out", str(args.out.resolve())] if args.out else []), *(["--name", args.name] if args.name else []),
           *(["--mimic", args.mimic] if args.mimic else []), *(["--floating"] if args.floating else [])]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
    return subprocess.call(cmd, cwd=REPO, env=env)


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
                         "with a letter (it names derive/models/<name>.py and generated/<name>/)")
    template = resources.files("runtime").joinpath("templates/model.py.tmpl").read_text(encoding="utf-8")
    return string.Template(template).substitute(name=name)


def _new(args: argparse.Namespace) -> int:
    try:
        text = model_skeleton(args.name)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    folder = args.dir or REPO / "derive" / "models"
    target = Path(folder) / f"{args.name}.py"
    if not Path(folder).is_dir():
        print(f"error: {folder} is not a folder (give --dir, or run from a source checkout)", file=sys.stderr)
        return 2
    if target.exists() and not args.force:
        print(f"error: {target} exists; nothing written (--force overwrites)", file=sys.stderr)
        return 1
    target.write_text(text, encoding="utf-8")
    print(f"wrote {target}: edit it, then `eomc derive {args.name}` writes generated/{args.name}/")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="eomc", description="eomc: derive models into generated/, inspect them, run the studies and benchmarks.")
    sub = ap.add_subparsers(dest="command", required=True)
    p = sub.add_parser("demo", help="summary of the generated models and a short run of the main studies")
    p.set_defaults(func=_demo)
    p = sub.add_parser("info", help="functions, signatures and cross-check residuals of a generated model")
    p.add_argument("model")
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
    p = sub.add_parser("derive", help="derive, cross-check and emit models into generated/ (python -m derive)")
    p.add_argument("models", nargs="*", metavar="MODEL",
                   help="models of derive/models/, or ROBOT.urdf files (default: all models)")
    p.add_argument("--force", action="store_true", help="regenerate even when generated/<model> is current")
    p.add_argument("--out", type=Path, default=None, help="output root (default: generated/)")
    p.add_argument("--name", default=None, help="model name of a URDF file (default: the robot's name)")
    p.add_argument("--mimic", choices=["error", "independent"], default=None,
                   help="URDF <mimic> joints: refuse them (default), or derive them as independent joints")
    p.add_argument("--floating", action="store_true",
                   help="URDF: a free-flying base (Pinocchio's free-flyer: position, quaternion x y z w; body-frame speeds)")
    p.set_defaults(func=_derive)
    p = sub.add_parser("new", help="write a commented model skeleton into derive/models/NAME.py")
    p.add_argument("name", metavar="NAME", help="model name (lower case, digits, underscores)")
    p.add_argument("--dir", type=Path, default=None, help="folder to write into (default: derive/models/)")
    p.add_argument("--force", action="store_true", help="overwrite an existing file")
    p.set_defaults(func=_new)
    return ap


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
