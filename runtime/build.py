"""Compile a generated model's C into ``lib<model>.so``, the library the runtime loads.

``eomc build DIR/NAME`` (and ``make lib``, which runs it on every model of ``generated/``)
compiles each C file the manifest lists (one per function) into its object beside it, in
parallel, and only those whose object is missing or older than its C file (a regeneration
keeps the modification time and the object of a C file whose bytes did not change). The
objects are linked into ``lib<model>.so`` and stamped, in ``lib<model>.so.sha256``, with the
``sha256sum`` of the C sources they were compiled from: the runtime uses the library only
while that stamp lists exactly the manifest's C hashes.
"""

from __future__ import annotations

import hashlib
import json
import os
import shlex
import shutil
import subprocess
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

CC = "gcc"
CFLAGS = ("-O3", "-fPIC", "-Wall")


class BuildError(RuntimeError):
    """The model's C cannot be compiled: no manifest or C sources, a C file that does not match
    its manifest hash, a missing compiler or a compiler error (its message included)."""


@dataclass
class Built:
    """What :func:`build` did (or, in a dry run, would do)."""

    library: Path
    compiled: list[str] = field(default_factory=list)  # the C files compiled, by name
    linked: bool = False


def build(folder: Path | str, jobs: int | None = None, compiler: str = CC, flags: Sequence[str] = CFLAGS,
          dry_run: bool = False, log: Callable[[str], None] = print) -> Built:
    """Compile the generated model in ``folder`` into ``folder/lib<model>.so`` with its stamp.

    Parameters
    ----------
    folder : path
        A generated model's folder (holding ``manifest.json``).
    jobs : int, optional
        Compilers run at once (default: the machine's cores).
    compiler : str
        C compiler executable.
    flags : sequence of str
        Compiler flags of every object (``-fPIC`` belongs here); linking adds ``-shared`` and ``-lm``.
    dry_run : bool
        Print the commands that would run, run none.
    log : callable
        Receives each command line and the summary.

    Returns
    -------
    Built
        The library, the C files compiled and whether it was linked.

    Raises
    ------
    BuildError
        See :class:`BuildError`; the library and its stamp are left as they were.
    """
    folder = Path(folder)
    name, sources = _c_sources(folder)
    lib, stamp = folder / f"lib{name}.so", folder / f"lib{name}.so.sha256"
    todo = [c for c in sources if _outdated(folder / c, (folder / c).with_suffix(".o"))]
    objects = [str(folder / Path(c).with_suffix(".o")) for c in sources]
    expected = "".join(f"{sha}  {c}\n" for c, sha in sources.items())
    relink = bool(todo) or not lib.is_file() or not stamp.is_file() or stamp.read_text() != expected \
        or any(_outdated(Path(o), lib) for o in objects)
    result = Built(lib, compiled=todo, linked=relink)
    if not relink:
        log(f"{lib} is current ({len(sources)} objects)")
        return result
    if shutil.which(compiler) is None:
        raise BuildError(f"C compiler {compiler!r} not found: install one, or give --cc")
    cmds = [[compiler, *flags, "-c", "-o", str(folder / Path(c).with_suffix(".o")), str(folder / c)] for c in todo]
    for cmd in cmds:
        log(shlex.join(cmd))
    link = [compiler, "-shared", "-o", str(lib), *objects, "-lm"]
    if dry_run:
        log(shlex.join(link))
        return result
    with ThreadPoolExecutor(jobs or os.cpu_count() or 1) as pool:
        list(pool.map(_compile, cmds))
    stamp.unlink(missing_ok=True)  # an interrupted link leaves no stamp, so the runtime ignores the library
    _compile(link)
    _replace_text(stamp, expected)
    log(f"built {lib} ({len(todo)} of {len(sources)} objects compiled)")
    return result


def run_compiler(cmd: Sequence[str], what: str) -> None:
    """Run one compiler command; :class:`BuildError` with the command and its stderr when it fails.

    ``cmd`` writes its output to the path after ``-o``; it is compiled to a temporary file beside
    it and renamed, so a killed compiler never leaves a half-written object or library.
    """
    out = cmd.index("-o") + 1
    final = Path(cmd[out])
    tmp = final.with_name(f".{final.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    cmd = [*cmd[:out], str(tmp), *cmd[out + 1:]]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            raise BuildError(f"{what}: {shlex.join(cmd)} failed:\n{proc.stderr[-2000:]}")
        os.replace(tmp, final)
    finally:
        tmp.unlink(missing_ok=True)


def _compile(cmd: list[str]) -> None:
    run_compiler(cmd, "eomc build")


def _c_sources(folder: Path) -> tuple[str, dict[str, str]]:
    """The model's name and its C sources with their hashes, checked against the manifest."""
    from runtime.model import regenerate_command  # (runtime.model imports this module's users)

    path = folder / "manifest.json"
    try:
        man = json.loads(path.read_text())
    except OSError:
        raise BuildError(f"{folder} is not a generated model (no manifest.json)") from None
    except ValueError as exc:
        raise BuildError(f"{path} is not valid JSON ({exc}); {regenerate_command(folder)}") from None
    if "c_sources" not in man:
        raise BuildError(f"{path} lists no C sources (written by an older derive); {regenerate_command(folder, man)}")
    for c, sha in man["c_sources"].items():
        f = folder / c
        if not f.is_file():
            raise BuildError(f"{folder}: {c}, listed in the manifest, is missing; {regenerate_command(folder, man)}")
        if hashlib.sha256(f.read_bytes()).hexdigest() != sha:
            raise BuildError(f"{folder}: {c} does not match its manifest hash (edited by hand?); "
                             f"{regenerate_command(folder, man)}")
    return man["model"], dict(sorted(man["c_sources"].items()))


def _outdated(source: Path, target: Path) -> bool:
    """``target`` is missing or older than ``source`` (make's rule)."""
    return not target.is_file() or target.stat().st_mtime_ns < source.stat().st_mtime_ns


def _replace_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
