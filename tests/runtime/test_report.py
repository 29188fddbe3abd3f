"""Tests for runtime.report: the verdict rule, the best-variant choice and the written files."""

from __future__ import annotations

import json

import numpy as np
import pytest

from runtime.report import (
    NOT_REPRODUCIBLE,
    Entry,
    Report,
    half_unit,
    judge,
    load_thesis,
    new_figure,
    rel_diff,
)


# ------------------------------------------------------------------ rule
@pytest.mark.parametrize("value, unit", [(0.0305, 5e-5), (0.02, 5e-3), (3.0, 0.05), (25.0, 0.05),
                                         (0.8297, 5e-5), (1e-5, 5e-6), (87.59, 5e-3)])
def test_half_unit_of_last_printed_digit(value, unit):
    assert half_unit(value) == pytest.approx(unit, rel=1e-12)


def test_rel_diff():
    assert rel_diff(1.1, 1.0) == pytest.approx(0.1)
    assert rel_diff(-1.1, -1.0) == pytest.approx(-0.1)
    assert rel_diff(None, 1.0) is None and rel_diff(1.0, None) is None
    assert rel_diff(1.0, 0.0) is None and rel_diff(float("nan"), 1.0) is None


def test_judge_equal_relation_5_percent_or_printed_precision():
    assert judge(0.0305, 0.0305 * 1.049)[0] == "reproduced"
    assert judge(0.0305, 0.0305 * 1.051)[0] == "differs"
    # 0.02 printed with two decimals: 0.0249 rounds to 0.02, +24 % is still within precision
    assert judge(0.02, 0.0249)[0] == "reproduced"
    assert judge(0.02, 0.0251)[0] == "differs"
    assert "-28.2 %" in judge(0.007363, 0.005288)[1]


def test_judge_about_uses_10_percent():
    assert judge(0.4064, 0.43, "~")[0] == "reproduced"   # +5.8 %
    assert judge(0.4064, 0.43, "=")[0] == "differs"
    assert judge(0.3, 0.34, "~")[0] == "reproduced"      # within half a unit of "0.3"
    assert judge(0.3, 0.36, "~")[0] == "differs"         # +20 %, beyond 0.05
    assert judge(3.0, 7.0, "~")[0] == "differs"


def test_judge_bounds_and_missing_values():
    assert judge(0.1, 0.07, "<")[0] == "reproduced"
    assert judge(0.1, 0.12, "<")[0] == "differs"
    assert judge(0.0, -5.0, "<")[0] == "reproduced"
    assert judge(0.0, 5.0, ">")[0] == "reproduced"
    assert judge(0.0, 0.0, ">=")[0] == "reproduced"
    assert judge(0.1, None, "<") == ("differs", "no finite value computed")
    assert judge(0.1, float("inf"))[0] == "differs"
    with pytest.raises(ValueError, match="relation"):
        judge(1.0, 1.0, "!=")
    with pytest.raises(ValueError, match="qualitative"):
        judge(None, 1.0)


# ------------------------------------------------------------------ entries
def test_entry_validation():
    with pytest.raises(ValueError, match="default variant"):
        Entry("a.b", {"v": 1.0}, default="w", thesis=1.0)
    with pytest.raises(ValueError, match="needs a verdict"):
        Entry("a.b", {"v": 1.0}, default="v")
    with pytest.raises(ValueError, match="needs a reason"):
        Entry("a.b", {"v": 1.0}, default="v", thesis=1.0, verdict=NOT_REPRODUCIBLE)
    with pytest.raises(ValueError, match="verdict must be"):
        Entry("a.b", {"v": 1.0}, default="v", thesis=1.0, verdict="maybe")
    e = Entry("tab.x", {"v": np.float64(np.nan)}, default="v", thesis=1.0)
    assert e.values == {"v": None} and e.group == "tab"


def _report() -> Report:
    rep = Report("toy", "Toy")
    # group 't': variant 'b' reproduces both, the default 'a' only one
    rep.add(Entry("t.one", {"a": 1.00, "b": 1.01}, default="a", thesis=1.0))
    rep.add(Entry("t.two", {"a": 1.50, "b": 2.02}, default="a", thesis=2.0, unit="m"))
    rep.add(Entry("t.bound", {"a": 0.2, "b": 0.05}, default="a", thesis=0.1, relation="<"))
    rep.add(Entry("t.bad", {"a": 9.0, "b": 9.0}, default="a", thesis=1.0,
                  verdict=NOT_REPRODUCIBLE, reason="the printed cells are inconsistent"))
    # group 'u': the default wins ties
    rep.add(Entry("u.one", {"a": 1.0, "b": 1.0}, default="a", thesis=1.0))
    rep.add(Entry("q.claim", {"a": 0.1}, default="a", verdict="reproduced", reason="in the back"))
    return rep


def test_best_variant_per_group_and_verdicts():
    rep = _report()
    rep.finalize()
    by = {e.id: e for e in rep.entries}
    assert {by[k].best for k in ("t.one", "t.two", "t.bound", "t.bad")} == {"b"}
    assert by["t.two"].verdict == "differs" and by["t.two"].verdict_best == "reproduced"
    assert by["t.bound"].verdict == "differs" and by["t.bound"].verdict_best == "reproduced"
    assert by["t.two"].notes == "1 of 2 variants reproduce it"
    assert by["t.bad"].verdict == by["t.bad"].verdict_best == NOT_REPRODUCIBLE
    assert by["u.one"].best == "a"
    assert by["q.claim"].verdict == "reproduced" and by["q.claim"].reason == "in the back"
    assert rep.counts() == {"reproduced": 3, "differs": 2, "not reproducible": 1}
    before = [(e.verdict, e.best, e.reason, e.notes) for e in rep.entries]
    rep.finalize()   # idempotent
    assert before == [(e.verdict, e.best, e.reason, e.notes) for e in rep.entries]


def test_no_variant_reproduces_note_names_the_closest():
    rep = Report("toy", "Toy")
    rep.add(Entry("t.y", {"a": 0.0053, "b": 0.0060}, default="a", thesis=0.007363))
    rep.finalize()
    assert rep.entries[0].notes == "no variant reproduces it (closest 0.006: `b`)"


def test_duplicate_ids_rejected():
    rep = Report("toy", "Toy")
    rep.add(Entry("t.a", {"v": 1.0}, default="v", thesis=1.0))
    with pytest.raises(ValueError, match="duplicate"):
        rep.add(Entry("t.a", {"v": 1.0}, default="v", thesis=1.0))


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
    e = {x["id"]: x for x in doc["entries"]}["t.two"]
    assert set(e) >= {"id", "thesis", "values", "default", "best", "verdict", "rel_diff"}
    assert e["values"] == {"a": 1.5, "b": 2.02} and e["rel_diff"] == pytest.approx(-0.25)
    assert doc["figures"] == [{"file": "fig_a.png", "caption": "a line"}]
    assert doc["meta"]["grid"] == [0, 1, 2]
    md = (tmp_path / "out" / "report.md").read_text()
    assert "| `t.two` | 2 m | 1.5 | -25.0% | differs | `b` | 2.02 | +1.0% | reproduced |" in md
    assert "![fig_a](fig_a.png)" in md and "## Notes" in md and "Verdict rule" in md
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
