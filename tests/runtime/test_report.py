"""Tests for runtime.report: the verdict rules, declared computations, checks and the written files."""

from __future__ import annotations

import json

import numpy as np
import pytest

from runtime.report import (
    NOT_REPRODUCIBLE,
    Choice,
    Computation,
    Entry,
    Report,
    ReportBuilder,
    half_unit,
    judge,
    load_thesis,
    new_figure,
    printed_tolerance,
    rel_diff,
)


# ------------------------------------------------------------------ rule
@pytest.mark.parametrize("printed, unit", [("0.0305", 5e-5), ("0.02", 5e-3), ("3.0", 0.05), ("25", 0.5),
                                           ("0.200", 5e-4), ("0.8297", 5e-5), ("1e-5", 5e-6),
                                           ("87.59", 5e-3), (".30", 5e-3), ("1.2e-3", 5e-5)])
def test_half_unit_of_last_printed_digit(printed, unit):
    assert half_unit(printed) == pytest.approx(unit, rel=1e-12)


def test_half_unit_needs_the_printed_text():
    with pytest.raises(TypeError, match="printed text"):
        half_unit(0.2)       # the float has lost the trailing zeros of "0.200"
    with pytest.raises(ValueError, match="not a printed number"):
        half_unit("one-third")


def test_printed_tolerance_in_the_value_unit():
    assert printed_tolerance("0.3000", 3e-4) == pytest.approx(5e-8)     # printed in mm, value in m
    assert printed_tolerance("0.200", 0.2) == pytest.approx(5e-4)
    assert printed_tolerance("nearly one-third", 1 / 3) == 0.0          # words: no digit


def test_rel_diff():
    assert rel_diff(1.1, 1.0) == pytest.approx(0.1)
    assert rel_diff(-1.1, -1.0) == pytest.approx(-0.1)
    assert rel_diff(None, 1.0) is None and rel_diff(1.0, None) is None
    assert rel_diff(1.0, 0.0) is None and rel_diff(float("nan"), 1.0) is None


def test_judge_equal_relation_5_percent_or_printed_precision():
    assert judge(0.0305, 0.0305 * 1.049, printed="0.0305")[0] == "reproduced"
    assert judge(0.0305, 0.0305 * 1.051, printed="0.0305")[0] == "differs"
    # 0.02 printed with two decimals: 0.0249 rounds to 0.02, +24 % is still within precision
    assert judge(0.02, 0.0249, printed="0.02")[0] == "reproduced"
    assert judge(0.02, 0.0251, printed="0.02")[0] == "differs"
    # "0.200" has three decimals: +24 % is not within its precision (the float 0.2 would say 0.05)
    assert judge(0.2, 0.249, printed="0.200")[0] == "differs"
    assert judge(0.2, 0.2004, printed="0.200")[1].startswith("within the printed precision")
    assert "-28.2 %" in judge(0.007363, 0.005288, printed="0.007363")[1]
    assert judge(0.02, 0.0249)[0] == "differs"      # without the printed text: 5 % only


def test_judge_about_uses_10_percent():
    assert judge(0.4064, 0.43, "~", printed="0.4064")[0] == "reproduced"   # +5.8 %
    assert judge(0.4064, 0.43, "=", printed="0.4064")[0] == "differs"
    assert judge(0.3, 0.34, "~", printed="0.3")[0] == "reproduced"      # within half a unit of "0.3"
    assert judge(0.3, 0.36, "~", printed="0.3")[0] == "differs"         # +20 %, beyond 0.05
    assert judge(3.0, 7.0, "~", printed="3")[0] == "differs"


def test_judge_bounds_and_missing_values():
    assert judge(0.1, 0.07, "<")[0] == "reproduced"
    assert judge(0.1, 0.12, "<")[0] == "differs"
    assert judge(0.0, -5.0, "<")[0] == "reproduced"
    assert judge(0.0, 5.0, ">")[0] == "reproduced"
    assert judge(0.0, 0.0, ">=")[0] == "reproduced"
    assert judge(0.1, None, "<") == ("differs", "no finite value computed")
    assert judge(0.1, float("inf"), printed="0.1")[0] == "differs"
    with pytest.raises(ValueError, match="relation"):
        judge(1.0, 1.0, "!=")
    with pytest.raises(ValueError, match="qualitative"):
        judge(None, 1.0)


# ------------------------------------------------------------------ entries
def test_entry_validation():
    with pytest.raises(ValueError, match="default variant"):
        Entry("a.b", {"v": 1.0}, default="w", thesis=1.0, printed="1")
    with pytest.raises(ValueError, match="needs the thesis' value"):
        Entry("a.b", {"v": 1.0}, default="v")
    with pytest.raises(TypeError, match="verdict"):   # no verdict is set by hand
        Entry("a.b", {"v": 1.0}, default="v", thesis=1.0, printed="1", verdict=NOT_REPRODUCIBLE)  # type: ignore[call-arg]
    with pytest.raises(ValueError, match="holds or fails"):
        Entry("a.b", {"v": 1.0}, default="v", kind="check", baseline=1.0, not_reproducible="why")
    with pytest.raises(ValueError, match="printed text"):
        Entry("a.b", {"v": 1.0}, default="v", thesis=1.0)
    with pytest.raises(ValueError, match="not a thesis value"):
        Entry("a.b", {"v": 1.0}, default="v", kind="check", thesis=1.0, baseline=1.0)
    with pytest.raises(ValueError, match="makes the entry a check"):
        Entry("a.b", {"v": 1.0}, default="v", thesis=1.0, printed="1", baseline=1.0)
    with pytest.raises(ValueError, match="needs a baseline"):
        Entry("a.b", {"v": 1.0}, default="v", kind="check")
    e = Entry("tab.x", {"v": np.float64(np.nan)}, default="v", thesis=1.0, printed="1.0")
    assert e.values == {"v": None} and e.group == "tab"


def test_computation_validation():
    with pytest.raises(ValueError, match="required"):
        Computation("loop", "a", " ")
    with pytest.raises(ValueError, match="required"):
        Choice("o", "a", "")
    with pytest.raises(TypeError, match="tuple of ids"):
        Choice("o", "a", "fitted", fitted_to="u.")  # type: ignore[arg-type]
    o_a, p_b = Choice("o", "a", "the text"), Choice("p", "b", "fitted", fitted_to=("u.",))
    assert Computation("loop", "o=a,p=b", "why", choices=(o_a, p_b)).choices == (o_a, p_b)
    with pytest.raises(ValueError, match="does not name its choice 'p=b'"):
        Computation("loop", "o=a,p=c", "why", choices=(o_a, p_b))
    with pytest.raises(ValueError, match="either a choice or inert"):   # p acts or not: say which
        Computation("loop", "o=a,p=b", "why", choices=(o_a,))
    assert Computation("loop", "o=a,p=b", "why", choices=(o_a,), inert=("p",)).inert == ("p",)


def test_fitted_choices_propagate_to_consumers():
    o_a, p_b = Choice("o", "a", "the text"), Choice("p", "b", "fitted to u", fitted_to=("u.",))
    rep = Report("toy", "Toy")
    with pytest.raises(ValueError, match="consumes"):
        rep.declare(Computation("late", "x", "why", consumes=("filter",)))
    rep.declare(Computation("filter", "o=a,p=b", "why", choices=(o_a, p_b)),
                Computation("loop", "o=a,p=b", "why", choices=(o_a,), inert=("p",)),
                Computation("late", "x", "why", consumes=("filter",)))
    assert rep.fitted_choices("filter") == rep.fitted_choices("late") == (p_b,)
    assert rep.fitted_choices("loop") == ()
    with pytest.raises(ValueError, match="declared twice, differently"):
        rep.declare(Computation("other", "p=b", "why", choices=(Choice("p", "b", "another why"),)))
    with pytest.raises(ValueError, match="names no computation"):   # computed under p=b, silently
        rep.add(Entry("t.x", {"o=a,p=b": 1.0}, default="o=a,p=b", thesis=1.0, printed="1"))


def _report() -> Report:
    rep = Report("toy", "Toy")
    rep.declare(Computation("loop", "a", "the text names it",
                            choices=(Choice("drive", "a", "fitted to table u", fitted_to=("u.",)),)))
    # computation 'loop': every number scored under 'a', though 'b' would reproduce more
    rep.add(Entry("t.one", {"a": 1.00, "b": 1.01}, default="a", thesis=1.0, printed="1.00", computation="loop"))
    rep.add(Entry("t.two", {"a": 1.50, "b": 2.02}, default="a", thesis=2.0, printed="2.00", unit="m",
                  computation="loop"))
    rep.add(Entry("t.bound", {"a": 0.2, "b": 0.05}, default="a", thesis=0.1, relation="<", computation="loop"))
    rep.add(Entry("t.bad", {"a": 9.0, "b": 9.0}, default="a", thesis=1.0, printed="1", computation="loop",
                  not_reproducible="the printed cells are inconsistent"))
    # the variant was fitted to table 'u': every reproduction under it is not independent
    rep.add(Entry("u.one", {"a": 1.0, "b": 1.0}, default="a", thesis=1.0, printed="1", computation="loop"))
    rep.add(Entry("q.claim", {"a": 0.1}, default="a", thesis=0.2709, relation="<"))
    rep.add(Entry("c.base", {"a": 0.9}, default="a", kind="check", baseline=1.0, relation="<=",
                  where="our baseline"))
    rep.add(Entry("c.bound", {"a": 25.0}, default="a", kind="check", baseline=24.0, relation="<=",
                  where="by construction"))
    return rep


def test_declared_variant_scores_every_number_and_the_four_counts():
    rep = _report()
    rep.finalize()
    by = {e.id: e for e in rep.entries}
    assert by["t.two"].verdict == "differs" and by["t.bound"].verdict == "differs"
    assert by["t.two"].notes.startswith("1 of 1 other variants would pass it")
    assert by["t.bad"].verdict == NOT_REPRODUCIBLE
    assert by["u.one"].fitted and by["u.one"].count == "reproduced (fitted)"
    assert by["t.one"].count == "reproduced (fitted)" and by["t.one"].fitted_by == ("drive=a",)
    assert by["q.claim"].count == "reproduced (independent)" and not by["q.claim"].fitted
    assert rep.counts() == {"reproduced (independent)": 1, "reproduced (fitted)": 2, "differs": 2,
                            "not reproducible": 1}
    assert rep.check_counts() == {"holds": 1, "fails": 1}
    before = [(e.verdict, e.reason, e.notes) for e in rep.entries]
    rep.finalize()   # idempotent
    assert before == [(e.verdict, e.reason, e.notes) for e in rep.entries]


def test_variants_need_a_declared_computation():
    rep = Report("toy", "Toy")
    with pytest.raises(ValueError, match="no declared computation"):
        rep.add(Entry("t.x", {"a": 1.0, "b": 2.0}, default="b", thesis=1.0, printed="1"))
    with pytest.raises(ValueError, match="undeclared computation"):
        rep.add(Entry("t.x", {"a": 1.0, "b": 2.0}, default="b", thesis=1.0, printed="1", computation="loop"))
    rep.declare(Computation("loop", "a", "the text names it"))
    with pytest.raises(ValueError, match="declares 'a'"):   # a variant chosen for this number alone
        rep.add(Entry("t.x", {"a": 1.0, "b": 2.0}, default="b", thesis=1.0, printed="1", computation="loop"))
    with pytest.raises(ValueError, match="declared twice"):
        rep.declare(Computation("loop", "b", "another reason"))


def test_no_variant_passes_note_names_the_closest():
    rep = Report("toy", "Toy")
    rep.declare(Computation("f", "a", "why"))
    rep.add(Entry("t.y", {"a": 0.0053, "b": 0.0060}, default="a", thesis=0.007363, printed="0.007363",
                  computation="f"))
    rep.finalize()
    assert rep.entries[0].notes == "no other variant passes it (closest 0.006: `b`)"


def test_builder_takes_thesis_fields_and_the_declared_variant():
    rep = Report("toy", "Toy")
    rep.declare(Computation("f", "b", "why"))
    b = ReportBuilder(rep, {"t.y": {"value": 0.2, "printed": "0.200", "relation": "=", "unit": "m",
                                    "where": "Table 1"},
                            "t.z": {"value": 3.0, "relation": ">", "not_reproducible": "inputs missing"}})
    e = b.entry("t.y", {"a": 0.21, "b": 0.2004}, computation="f")
    assert (e.default, e.printed, e.unit, e.where) == ("b", "0.200", "m", "Table 1")
    with pytest.raises(ValueError, match="come from the thesis file"):
        b.entry("t.z", {"b": 1.0}, computation="f", thesis=1.0)
    with pytest.raises(ValueError, match="not in the thesis file"):
        b.entry("t.w", {"b": 1.0}, computation="f")
    with pytest.raises(ValueError, match="not in the study's thesis file"):   # a target written in code
        rep.add(Entry("t.v", {"b": 1.0}, default="b", thesis=1.0, printed="1", computation="f"))
    with pytest.raises(ValueError, match="is not the thesis file's"):
        rep.add(Entry("t.y", {"b": 1.0}, default="b", thesis=0.2, printed="0.2", computation="f"))
    z = b.entry("t.z", {"b": 1.0}, computation="f")
    c = b.check("t.c", {"b": 3.0, "a": 1.0}, 2.0, "<", "our baseline", computation="f")
    rep.finalize()
    assert e.verdict == "reproduced" and c.verdict == "fails" and c.kind == "check"
    assert (z.verdict, z.reason) == (NOT_REPRODUCIBLE, "inputs missing")
    with pytest.raises(ValueError, match="only must be one of"):
        b.run_parts(("a", "b"), only="c")


def test_duplicate_ids_rejected():
    rep = Report("toy", "Toy")
    rep.add(Entry("t.a", {"v": 1.0}, default="v", thesis=1.0, printed="1"))
    with pytest.raises(ValueError, match="duplicate"):
        rep.add(Entry("t.a", {"v": 1.0}, default="v", thesis=1.0, printed="1"))


# ------------------------------------------------------------------ files
def test_write_produces_markdown_json_and_png(tmp_path):
    rep = _report()
    fig, ax = new_figure()
    ax.plot([0, 1], [1, 2])
    rep.add_figure("fig_a", fig, "a line")
    rep.add_section("Notes", "free *text*")
    rep.meta = {"seconds": np.float64(1.5), "grid": np.arange(3)}
    paths = rep.write(tmp_path / "out")
    png = (tmp_path / "out" / "fig_a.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and paths["fig_a"].exists()
    doc = json.loads((tmp_path / "out" / "report.json").read_text())
    assert doc["model"] == "toy" and doc["counts"]["not reproducible"] == 1
    assert doc["check_counts"] == {"holds": 1, "fails": 1}
    assert doc["computations"] == [{"name": "loop", "variant": "a", "why": "the text names it", "choices": [
        {"option": "drive", "value": "a", "why": "fitted to table u", "fitted_to": ["u."]}], "inert": [],
        "consumes": [], "fitted": ["drive=a"]}]
    e = {x["id"]: x for x in doc["entries"]}["t.two"]
    assert set(e) >= {"id", "kind", "thesis", "printed", "values", "default", "computation", "fitted",
                      "verdict", "count", "rel_diff"}
    assert e["values"] == {"a": 1.5, "b": 2.02} and e["rel_diff"] == pytest.approx(-0.25)
    assert doc["figures"] == [{"file": "fig_a.png", "caption": "a line"}]
    assert doc["meta"]["grid"] == [0, 1, 2]
    md = (tmp_path / "out" / "report.md").read_text()
    head = md.split("\n## ")[0]
    assert "Verdict rules" in head and "1 reproduced (independent), 2 reproduced (fitted), 2 differs" in head
    assert "2 checks: 1 hold, 1 fail" in head
    assert "| `t.two` | 2 m | 1.5 | -25.0% | differs | `b` 2.02 |" in md
    assert "## Checks (not reproductions)" in md and "| bound or baseline |" in md and "| `c.bound` | <= 24 | 25 | fails | by construction |" in md
    assert "| loop | `a` | the text names it | - | `drive=a` (fitted to `u.`) |" in md
    assert "| `t.one` | 1 | 1 | +0.0% | reproduced (fitted: `drive=a`) |" in md
    assert "![fig_a](fig_a.png)" in md and "## Notes" in md
    text = rep.summary()
    assert "t.bad" in text and "not reproducible" in text.splitlines()[-1]


def test_add_figure_rejects_paths():
    fig, _ = new_figure()
    with pytest.raises(ValueError, match="bad name"):
        Report("toy", "Toy").add_figure("a/b", fig, "x")


def test_load_thesis_reads_ids(tmp_path):
    p = tmp_path / "t.json"
    p.write_text(json.dumps({"entries": [{"id": "a.b", "value": 1.0}]}))
    assert load_thesis(p) == {"a.b": {"id": "a.b", "value": 1.0}}
