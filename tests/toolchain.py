"""The C toolchain the compiled tests need: a C compiler (``$CC``, default gcc) and make.

Without it the suite stops before collecting anything and says what to install, unless
``EOMC_TESTS_WITHOUT_C=1`` asks for a run without the compiled tests (they are then skipped,
each saying why).
"""

from __future__ import annotations

import os
import shutil

import pytest

OPT_OUT = "EOMC_TESTS_WITHOUT_C"


def missing() -> list[str]:
    """The tools of the C toolchain that are not on PATH (a ``$CC`` path must exist)."""
    cc = os.environ.get("CC") or "gcc"
    return [tool for tool in (cc, "make") if shutil.which(tool) is None]


def message(absent: list[str]) -> str:
    return (f"the compiled tests need a C compiler and make; not found: {', '.join(absent)}. Install them "
            f"(Debian/Ubuntu: apt-get install gcc make; or point CC to your compiler), or set {OPT_OUT}=1 to "
            "run the suite without the compiled tests")


needs_c = pytest.mark.skipif(bool(missing()), reason=f"no C toolchain ({OPT_OUT}=1 was set)")
