"""The quick reports end to end: their numbers, verdicts and counts are the recorded ones,
and they follow the verdict rules.

``data/quick_report_values.json`` holds, per study, every entry's values (all variants), its
verdict (the summary count it falls in), the four counts and the check counts of
``python -m runtime report <study> --quick``. Entries in milliseconds are machine timings:
neither their values nor their verdicts are compared (performance lives in bench/). Tolerance: 1e-9 relative, plus 1e-9 absolute in the entry's unit
(a nanometre, a nanovolt): the reports also list round-off measures (constraint drift ~1e-11
m/s, a wrapper drift ~1e-17) whose last bits depend on the order of floating-point operations,
not on the model; everything physical is many orders above that floor.
Intentional changes of a number or a verdict update the data file in the same commit, with the
reason. The counts are also written out below, with what moved when the rules changed.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from runtime.report import COUNTS, KINDS, VERDICT_RULE
from runtime.studies import available

COUNTS_ORDER = ("reproduced (independent)", "reproduced (fitted)", "differs", "not reproducible")

DATA = json.loads((Path(__file__).parent / "data" / "quick_report_values.json").read_text())
RTOL, ATOL = 1e-9, 1e-9


@pytest.fixture(scope="module", params=sorted(DATA))
def report(request, tmp_path_factory):
    name = request.param
    out = tmp_path_factory.mktemp(name)
    available()[name].run_report(out, quick=True)
    return name, json.loads((out / "report.json").read_text()), (out / "report.md").read_text()


def _close(a, b) -> bool:
    if a is None or b is None:
        return a is b
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        if math.isnan(a) or math.isnan(b):
            return math.isnan(a) and math.isnan(b)
        return abs(a - b) <= RTOL * max(abs(a), abs(b)) + ATOL
    return a == b


def test_numbers_unchanged(report):
    name, doc, _ = report
    recorded = DATA[name]["values"]
    got = {e["id"]: e["values"] for e in doc["entries"] if e["unit"] != "ms"}
    assert set(got) == set(recorded), f"{name}: entries added {set(got) - set(recorded)}, " \
                                      f"removed {set(recorded) - set(got)}"
    bad = [(i, k, recorded[i].get(k), v) for i, vals in got.items() for k, v in vals.items()
           if k not in recorded[i] or not _close(v, recorded[i][k])]
    assert not bad, f"{name}: {len(bad)} values changed, e.g. {bad[:5]}"


def test_verdicts_and_the_four_counts(report):
    name, doc, md = report
    assert doc["counts"] == DATA[name]["counts"] and list(doc["counts"]) == list(COUNTS)
    untimed = [e for e in doc["entries"] if e["unit"] != "ms"]
    checks = [e["count"] for e in untimed if e["kind"] == "check"]
    assert {c: checks.count(c) for c in ("holds", "fails")} == DATA[name]["check_counts"]
    got = {e["id"]: e["count"] for e in untimed}
    changed = {i: (DATA[name]["verdicts"].get(i), v) for i, v in got.items() if DATA[name]["verdicts"].get(i) != v}
    assert not changed, f"{name}: verdicts changed (recorded, now): {changed}"
    thesis = [e for e in doc["entries"] if e["kind"] == "thesis"]
    assert sum(doc["counts"].values()) == len(thesis)
    head = md.split("\n## ")[0]  # the rules and the counts come before any table
    assert VERDICT_RULE in head and all(c in head for c in COUNTS)


# The four counts (independent, fitted, differs, not reproducible) and the checks (hold, fail) of
# each quick report, written out here. Leonard's were 64, 22, 14, 7 before the fitted choices were
# declared where they are made: 12 reproductions then moved from independent to fitted, the AHP's
# two overall scores (computed under the raw synthesis, fitted to Table 2.1) and ten of Table 4.2
# (computed with the encoder-noise reading fitted to Table 4.1). HOMER's EKF-better claim for the
# zero-latency gains, which the thesis does not make, became a check (13 -> 12 independent).
BY_HAND = {"leonard": ((52, 34, 14, 7), (0, 0)), "homer": ((12, 0, 16, 0), (3, 0)),
          "mpc": ((0, 0, 0, 0), (19, 1)), "whipple": ((20, 0, 0, 0), (2, 0))}
# Where the fitted reproductions are: per study, id prefix -> how many.
FITTED = {"leonard": {"ahp": 4, "table4_1": 20, "table4_2": 10}, "homer": {}, "mpc": {}, "whipple": {}}
# The fitted choices each computation's numbers are computed under (declared or consumed).
FITTED_CHOICES = {"leonard": {"ahp_synthesis": ["synthesis=raw"], "model": [], "kalman_gps": [],
                              "kalman": ["encoder_noise=wheel"], "lqg_loop": ["encoder_noise=wheel"]},
                  "homer": {"latency_model": [], "experiments": [], "tuning": [], "frequency": [],
                            "onboard_feedback": [], "zero_jerk": []},
                  "mpc": {"law": [], "noise_law": []}, "whipple": {}}


def test_the_counts_written_out(report):
    name, doc, _ = report
    counts, checks = BY_HAND[name]
    assert tuple(doc["counts"][c] for c in COUNTS_ORDER) == counts
    untimed = [e["count"] for e in doc["entries"] if e["kind"] == "check" and e["unit"] != "ms"]
    assert (untimed.count("holds"), untimed.count("fails")) == checks
    fitted: dict[str, int] = {}
    for e in doc["entries"]:
        if e["count"] == "reproduced (fitted)":
            fitted[e["id"].split(".")[0]] = fitted.get(e["id"].split(".")[0], 0) + 1
    assert fitted == FITTED[name]


def test_fitted_choices_per_computation(report):
    name, doc, _ = report
    comps = {c["name"]: c for c in doc["computations"]}
    assert {n: c["fitted"] for n, c in comps.items()} == FITTED_CHOICES[name]
    for e in doc["entries"]:
        assert e["kind"] in KINDS
        if e["computation"]:   # scored under its computation's one variant, with its fitted choices
            c = comps[e["computation"]]
            assert e["default"] == c["variant"] and e["fitted_by"] == c["fitted"], e["id"]
        else:
            assert len(e["values"]) == 1 and not e["fitted_by"], e["id"]
        if e["kind"] == "check":
            assert e["thesis"] is None and e["count"] in ("holds", "fails"), e["id"]
