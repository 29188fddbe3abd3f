"""Command line: ``python -m runtime`` or ``eomc``."""

from __future__ import annotations

import argparse
from pathlib import Path

from .studies import available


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
    study = available()[args.model]
    if args.only is not None and args.only not in study.parts:
        args.parser.error(f"--only for {study.name} must be one of {list(study.parts)}, got {args.only!r}")
    out = args.out or Path("reports") / args.model
    study.run_report(out=Path(out), quick=args.quick, only=args.only)
    return 0


def _bench(args: argparse.Namespace) -> int:
    if args.what == "mpc":
        from .studies.mpc import bench as bench_mpc

        return bench_mpc.main(args.rest) or 0
    return 2


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="eomc", description="eomc runtime: generated models, studies and benchmarks.")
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
    p.add_argument("model", choices=list(studies), help="the study to run")
    p.add_argument("--quick", action="store_true", help="reduced grids and run counts (what `make demo` uses)")
    p.add_argument("--only", default=None, help="run one part of the study only")
    p.add_argument("--out", type=Path, default=None, help="output folder (default reports/<model>)")
    p.set_defaults(func=_report, parser=p)
    p = sub.add_parser("bench", help="benchmarks that live in the runtime (mpc: ours vs CasADi qpsol vs do-mpc)")
    p.add_argument("what", choices=["mpc"])
    p.add_argument("rest", nargs=argparse.REMAINDER, help="options of that benchmark (e.g. --json FILE)")
    p.set_defaults(func=_bench)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)
