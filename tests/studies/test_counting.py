"""The four counts of a report, checked on a synthetic study whose correct counts are worked out
by hand below (not from :mod:`runtime.report`'s rule), and the rules that keep them honest: a
number computed under a fitted option value counts as fitted whichever computation it comes
from, and through the computations that consume it; a thesis number is its thesis file's; no
verdict is set by hand.

The synthetic study: option ``gain=hand`` (the text's), ``noise=wheel`` (fitted to table t1),
``synth=raw`` (fitted to s.goodness only). Computations: ``filter`` (under gain and noise),
``loop`` (gain; consumes filter), ``model`` (gain; noise inert), ``synth`` (synth).

=============  ==========  =================================  ===========================
entry          computed    thesis vs ours                     count, by hand
=============  ==========  =================================  ===========================
t1.a           filter      2.00 vs 2.05 (within 5 %)          reproduced (fitted)
t1.b           filter      2.00 vs 3.00                       differs
t2.a           loop        0.50 vs 0.51 (within 5 %)          reproduced (fitted): consumes filter
t2.b           loop        not reproducible in the file       not reproducible
m.a            model       10 vs 10.4 (half a unit of "10")   reproduced (independent)
m.b            model       < 1 vs 0.3                         reproduced (independent)
m.c            model       0.02 vs 0.0249 (printed "0.02")    reproduced (independent)
s.goodness     synth       6.400 vs 6.4002                    reproduced (fitted)
s.overall      synth       0.676 vs 0.6762                    reproduced (fitted): same choice,
                                                              though not in its fitted_to
c.one, c.two   model       checks: 0.5 < 1, 2 < 1             holds, fails
=============  ==========  =================================  ===========================

Counts: 3 independent, 4 fitted, 1 differs, 1 not reproducible; checks 1 hold, 1 fail.
"""

from __future__ import annotations

import json

import pytest

from runtime.report import Choice, Computation, Entry, Report, ReportBuilder

GAIN = Choice("gain", "hand", "the text prints it")
NOISE = Choice("noise", "wheel", "fits table t1", fitted_to=("t1.",))
SYNTH = Choice("synth", "raw", "fits the goodness cell", fitted_to=("s.goodness",))
V = "gain=hand,noise=wheel"
THESIS = {
    "t1.a": {"value": 2.0, "printed": "2.00", "relation": "="},
    "t1.b": {"value": 2.0, "printed": "2.00", "relation": "="},
    "t2.a": {"value": 0.5, "printed": "0.50", "relation": "="},
    "t2.b": {"value": 7.0, "printed": "7", "relation": "=", "not_reproducible": "the table's cells disagree"},
    "m.a": {"value": 10.0, "printed": "10", "relation": "="},
    "m.b": {"value": 1.0, "relation": "<"},
    "m.c": {"value": 0.02, "printed": "0.02", "relation": "="},
    "s.goodness": {"value": 6.4, "printed": "6.400", "relation": "="},
    "s.overall": {"value": 0.676, "printed": "0.676", "relation": "="},
}
OURS = {"t1.a": 2.05, "t1.b": 3.0, "t2.a": 0.51, "t2.b": 9.0, "m.a": 10.4, "m.b": 0.3, "m.c": 0.0249,
        "s.goodness": 6.4002, "s.overall": 0.6762}
COMPUTED_IN = {"t1": "filter", "t2": "loop", "m": "model", "s": "synth"}


def _synthetic() -> Report:
    rep = Report("toy", "Toy study")
    b = ReportBuilder(rep, THESIS)
    rep.declare(Computation("filter", V, "the filter", choices=(GAIN, NOISE)),
                Computation("loop", V, "the loop on the filter", choices=(GAIN,), inert=("noise",),
                            consumes=("filter",)),
                Computation("model", V, "the model alone", choices=(GAIN,), inert=("noise",)),
                Computation("synth", "synth=raw", "the synthesis", choices=(SYNTH,)))
    for key, value in OURS.items():
        b.entry(key, {V if key[0] != "s" else "synth=raw": value}, computation=COMPUTED_IN[key.split(".")[0]])
    b.check("c.one", {V: 0.5}, 1.0, "<", "our baseline", computation="model")
    b.check("c.two", {V: 2.0}, 1.0, "<", "our baseline", computation="model")
    return rep


def test_synthetic_counts_worked_out_by_hand(tmp_path):
    rep = _synthetic()
    assert rep.counts() == {"reproduced (independent)": 3, "reproduced (fitted)": 4, "differs": 1,
                            "not reproducible": 1}
    assert rep.check_counts() == {"holds": 1, "fails": 1}
    by = {e.id: e.count for e in rep.entries}
    assert by == {"t1.a": "reproduced (fitted)", "t1.b": "differs", "t2.a": "reproduced (fitted)",
                  "t2.b": "not reproducible", "m.a": "reproduced (independent)",
                  "m.b": "reproduced (independent)", "m.c": "reproduced (independent)",
                  "s.goodness": "reproduced (fitted)", "s.overall": "reproduced (fitted)",
                  "c.one": "holds", "c.two": "fails"}
    rep.write_text(tmp_path)
    doc = json.loads((tmp_path / "report.json").read_text())
    assert doc["counts"] == {"reproduced (independent)": 3, "reproduced (fitted)": 4, "differs": 1,
                             "not reproducible": 1}
    fitted_by = {e["id"]: e["fitted_by"] for e in doc["entries"]}
    assert fitted_by["t2.a"] == ["noise=wheel"] and fitted_by["s.overall"] == ["synth=raw"]
    assert fitted_by["m.a"] == [] and fitted_by["t1.b"] == ["noise=wheel"]   # fitted, though it differs
    md = (tmp_path / "report.md").read_text()
    assert ("9 thesis numbers: 3 reproduced (independent), 4 reproduced (fitted), 1 differs, "
            "1 not reproducible; 2 checks: 1 hold, 1 fail") in md
    assert "| `t2.a` | 0.5 | 0.51 | +2.0% | reproduced (fitted: `noise=wheel`) |" in md
    assert "| loop | `gain=hand,noise=wheel` | the loop on the filter | filter | `noise=wheel` (fitted to `t1.`) |" in md


def test_no_way_around_the_counts():
    rep = _synthetic()
    with pytest.raises(TypeError, match="verdict"):   # no verdict by hand
        Entry("m.a", {V: 1.0}, default=V, thesis=10.0, printed="10", verdict="reproduced")  # type: ignore[call-arg]
    with pytest.raises(ValueError, match="not in the study's thesis file"):   # a target written in code
        rep.add(Entry("m.z", {V: 1.0}, default=V, thesis=1.0, printed="1", computation="model"))
    with pytest.raises(ValueError, match="names no computation"):   # computed under noise=wheel, undeclared
        rep.add(Entry("m.a2", {V: 1.0}, default=V, kind="check", baseline=1.0, relation="<"))
    with pytest.raises(ValueError, match="either a choice or inert"):   # noise acts or not: say which
        rep.declare(Computation("model2", V, "why", choices=(GAIN,)))
    with pytest.raises(ValueError, match="fitted to 'u.'"):   # fitted to numbers the file does not have
        rep.declare(Computation("other", "x=y", "why", choices=(Choice("x", "y", "fits u", fitted_to=("u.",)),)))
