"""C code of a model: one C file and header per function, one model header that includes them all.

CasADi generates every function on its own (no code is shared between functions of one
``CodeGenerator``), so one file per function costs nothing at run time; it lets ``make lib``
compile the functions in parallel and recompile only those whose C changed, and lets a C user
compile only the functions a program calls.
"""

from __future__ import annotations

import hashlib
import os
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import casadi as ca

OPTIONS: dict[str, Any] = {"with_header": True, "casadi_real": "double", "casadi_int": "long long int"}
_EXPORTED = re.compile(r"^CASADI_SYMBOL_EXPORT [^(]*?(\w+)\(", re.M)
_INTERNAL = re.compile(r"^#define casadi_\w+ CASADI_PREFIX\((\w+)\)", re.M)


def write_c(functions: Sequence[ca.Function], model: str, folder: Path) -> dict[str, str]:
    """Write ``<f>.c`` and ``<f>.h`` for every function and ``<model>.h``.

    Parameters
    ----------
    functions : sequence of casadi.Function
        The model's functions; their names become the C entry points and file names.
    model : str
        Model name: the header ``<model>.h`` includes every function's header.
    folder : Path
        Where the files go.

    Returns
    -------
    dict
        SHA-256 of every C source file, by file name, sorted: what ``lib<model>.so`` is built from.
    """
    names = [f.name() for f in functions]
    if model in names:
        raise ValueError(f"model {model!r} has a function of the same name; its header {model}.h would be the "
                         f"model header: rename the function")
    for f in functions:
        cg = ca.CodeGenerator(f"{f.name()}.c", OPTIONS)
        cg.add(f)
        cg.generate(str(folder) + os.sep)
    _check_unique_symbols(folder, names)
    (folder / f"{model}.h").write_text(model_header(model, names))
    return {f"{n}.c": hashlib.sha256((folder / f"{n}.c").read_bytes()).hexdigest() for n in sorted(names)}


def model_header(model: str, names: Sequence[str]) -> str:
    """``<model>.h``: one include per function, so a C program includes one header."""
    guard = re.sub(r"\W", "_", model).upper() + "_H"
    lines = [f"/* {model}: every generated function, each defined in its own C file <f>.c and declared in <f>.h.",
             " * Include this header; compile and link the C files of the functions the program calls.",
             " * Written by python -m derive: do not edit. */",
             f"#ifndef {guard}", f"#define {guard}", ""]
    lines += [f'#include "{n}.h"' for n in names]
    return "\n".join(lines + ["", f"#endif /* {guard} */", ""])


def _check_unique_symbols(folder: Path, names: Sequence[str]) -> None:
    """No two C files define the same external name, so they link into one library.

    CasADi names a file's internal symbols ``<file stem>_<id>`` and its entry points ``<f>_<what>``;
    a function named like another's internal symbol would clash at link time.
    """
    owner: dict[str, str] = {}
    for n in names:
        text = (folder / f"{n}.c").read_text()
        symbols = set(_EXPORTED.findall(text)) | {f"{n}_{i}" for i in _INTERNAL.findall(text)}
        for s in sorted(symbols):
            if s in owner:
                raise ValueError(f"C symbol {s!r} is defined by both {owner[s]}.c and {n}.c: rename one of the "
                                 f"functions {owner[s]!r}, {n!r}")
            owner[s] = n
