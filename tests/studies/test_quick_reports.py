"""The three quick reports end to end: their numbers match the values recorded before the
runtime was reorganized, and their verdict counts are the recorded ones.

``data/quick_report_values.json`` holds, per study, every entry's values (all variants) and the
verdict counts of ``python -m runtime report <study> --quick``. Entries in milliseconds are
machine timings and are not compared. Tolerance: 1e-9 relative, plus 1e-9 absolute in the
entry's unit (a nanometre, a nanovolt): the reports also list round-off measures (constraint
drift ~1e-11 m/s, a wrapper drift ~1e-17) whose last bits depend on the order of floating-point
operations, not on the model; everything physical is many orders above that floor.
Intentional changes of a number update the data file in the same commit, with the reason.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from runtime.studies import available

DATA = json.loads((Path(__file__).parent / "data" / "quick_report_values.json").read_text())
RTOL, ATOL = 1e-9, 1e-9


@pytest.fixture(scope="module", params=sorted(DATA))
def report(request, tmp_path_factory):
    name = request.param
    out = tmp_path_factory.mktemp(name)
    available()[name].run_report(out, quick=True)
    return name, json.loads((out / "report.json").read_text())


def _close(a, b) -> bool:
    if a is None or b is None:
        return a is b
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        if math.isnan(a) or math.isnan(b):
            return math.isnan(a) and math.isnan(b)
        return abs(a - b) <= RTOL * max(abs(a), abs(b)) + ATOL
    return a == b


def test_numbers_unchanged(report):
    name, doc = report
    recorded = DATA[name]["values"]
    got = {e["id"]: e["values"] for e in doc["entries"] if e["unit"] != "ms"}
    assert set(got) == set(recorded), f"{name}: entries added {set(got) - set(recorded)}, " \
                                      f"removed {set(recorded) - set(got)}"
    bad = [(i, k, recorded[i].get(k), v) for i, vals in got.items() for k, v in vals.items()
           if k not in recorded[i] or not _close(v, recorded[i][k])]
    assert not bad, f"{name}: {len(bad)} values changed, e.g. {bad[:5]}"


def test_verdict_counts(report):
    name, doc = report
    assert doc["counts"] == DATA[name]["counts"]
