"""Generic thesis-reproduction report: thesis value, ours, relative difference, verdict.

A study fills a :class:`Report` with :class:`Entry` objects (one number the thesis states,
our value for each interpretation variant), figures (matplotlib, Agg, no pyplot state) and
free text, then calls :meth:`Report.write`, which produces ``report.md``, ``report.json``
and the PNG files in one folder.  Nothing here knows about a particular model;
:class:`ReportBuilder` is the part every study's builder shares.

Verdict rules (:data:`VERDICT_RULE`, stated at the top of every report):

* **one interpretation per computation.** Where the thesis leaves a modelling choice open, a
  number carries one value per variant. The study declares each computation (one loop, one
  filter, one table) with :class:`Computation`: the variant every number from it is scored
  under and how that variant was chosen. Other variants are shown beside it, never scored;
* relation ``=`` (value as printed): **reproduced** when ``|ours - thesis| <= 5 %`` of the
  thesis value or within half a unit of its last printed digit, read from the printed text
  (``"0.200"`` gives 0.0005, not 0.05); **differs** otherwise;
* relation ``~`` ("about"): the same with 10 %;
* relations ``<``, ``<=``, ``>``, ``>=`` (a bound the thesis claims): **reproduced** when ours
  satisfies the bound, **differs** otherwise;
* **not reproducible**: set by the study, with a one-line reason, when the thesis' own numbers
  are inconsistent or the inputs needed are not in the thesis;
* **fitted**: a computation whose variant was chosen by fitting some of the thesis' numbers
  names them; their reproductions count as "reproduced (fitted)", not as independent ones;
* **checks** are not reproductions: a comparison with one of our own baselines (a "baseline"
  column, never "thesis") or a bound that holds by construction. They hold or fail and are
  counted apart.

A study may also set a verdict and reason itself for a qualitative claim (thesis value
``None``).  The summary counts: reproduced (independent), reproduced (fitted), differs, not
reproducible; and the checks that hold and fail.

The JSON layout::

    {"model": ..., "title": ..., "verdict_rule": ..., "counts": {...}, "check_counts": {...},
     "computations": [{"name", "variant", "why", "fitted"}],
     "entries": [{"id", "kind", "thesis", "printed", "baseline", "values", "default",
     "computation", "fitted", "verdict", "rel_diff", "relation", "unit", "where", "reason",
     "note", "group"}], "figures": [{"file", "caption"}], "sections": [...], "meta": {...}}
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from decimal import Decimal, InvalidOperation
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

__all__ = [
    "VERDICTS", "COUNTS", "VERDICT_RULE", "Computation", "Entry", "Report", "ReportBuilder",
    "judge", "rel_diff", "half_unit", "printed_tolerance", "new_figure", "load_thesis",
]

REPRODUCED, DIFFERS, NOT_REPRODUCIBLE = "reproduced", "differs", "not reproducible"
VERDICTS = (REPRODUCED, DIFFERS, NOT_REPRODUCIBLE)
INDEPENDENT, FITTED = "reproduced (independent)", "reproduced (fitted)"
COUNTS = (INDEPENDENT, FITTED, DIFFERS, NOT_REPRODUCIBLE)
HOLDS, FAILS = "holds", "fails"
KINDS = ("thesis", "check")
RELATIONS = ("=", "~", "<", "<=", ">", ">=")
RTOL = {"=": 0.05, "~": 0.10}
VERDICT_RULE = (
    "One interpretation per computation: each loop, filter or table is scored under the one "
    "variant the study declares for it (listed with how it was chosen); other variants are "
    "shown, never scored. reproduced: relation '=' within 5 % of the thesis value or half a "
    "unit of its last printed digit (from the printed text); '~' (about) within 10 % or half a "
    "unit; '<', '>' bounds satisfied. differs: otherwise. not reproducible: the thesis' own "
    "numbers are inconsistent or its inputs are missing (reason given). A reproduction of a "
    "number the declared variant was chosen by fitting counts as 'reproduced (fitted)', not "
    "as independent. Checks (our own baselines, bounds that hold by construction) are not "
    "reproductions: they hold or fail and are counted apart.")


# --------------------------------------------------------------------------- verdicts
def half_unit(printed: str) -> float:
    """Half a unit of the last digit of a number as printed.

    ``"0.0305" -> 5e-5``, ``"0.200" -> 5e-4``, ``"3.0" -> 0.05``, ``"25" -> 0.5``,
    ``"1.2e-3" -> 5e-5``.
    """
    if not isinstance(printed, str):
        raise TypeError(f"half_unit: give the printed text, not {type(printed).__name__} "
                        f"{printed!r} (a float has lost its trailing zeros)")
    try:
        exponent = Decimal(printed.strip()).as_tuple().exponent
    except InvalidOperation:
        raise ValueError(f"half_unit: {printed!r} is not a printed number") from None
    if not isinstance(exponent, int):
        raise ValueError(f"half_unit: {printed!r} is not a finite number")
    return 0.5 * 10.0 ** exponent


def printed_tolerance(printed: str, value: float) -> float:
    """Half a unit of the last printed digit, in the unit of ``value``.

    The thesis may print a number in another unit (``"0.3000"`` mm for ``value = 3e-4`` m);
    the scale is ``value / float(printed)`` (1 when the printed number is zero). A number
    stated in words has no printed digit: 0.
    """
    if not _is_number(printed):
        return 0.0  # stated in words ("one-third", "ten times"): no printed digit to round to
    shown = float(printed)
    scale = 1.0 if shown == 0.0 else abs(value / shown)
    return half_unit(printed) * scale


def _is_number(text: str) -> bool:
    try:
        return Decimal(text.strip()).is_finite()
    except InvalidOperation:
        return False


def rel_diff(ours: float | None, thesis: float | None) -> float | None:
    """``(ours - thesis) / |thesis|``; None when either is missing, non-finite or thesis is 0."""
    if ours is None or thesis is None or not (math.isfinite(ours) and math.isfinite(thesis)):
        return None
    if thesis == 0.0:
        return None
    return (ours - thesis) / abs(thesis)


def judge(thesis: float | None, ours: float | None, relation: str = "=",
          rtol: float | None = None, atol: float | None = None,
          printed: str | None = None) -> tuple[str, str]:
    """Verdict and a one-line reason for one number (module docstring).

    Parameters
    ----------
    thesis : float or None
        The thesis' value (a bound for ``<``, ``>``).
    ours : float or None
        Our value; None or NaN counts as "not computed" (``differs`` with that reason).
    relation : {'=', '~', '<', '<=', '>', '>='}
    rtol : float, optional
        Relative tolerance (default 5 % for ``=``, 10 % for ``~``).
    atol : float, optional
        Absolute tolerance (default half a unit of the last digit of ``printed``; 0 without it).
    printed : str, optional
        The thesis' number as printed.

    Returns
    -------
    (verdict, reason) : tuple of str
    """
    if relation not in RELATIONS:
        raise ValueError(f"judge: relation must be one of {RELATIONS}, got {relation!r}")
    if thesis is None:
        raise ValueError("judge: no thesis value; set the verdict explicitly for a qualitative claim")
    if ours is None or not math.isfinite(ours):
        return DIFFERS, "no finite value computed"
    if relation in ("<", "<=", ">", ">="):
        ok = {"<": ours < thesis, "<=": ours <= thesis, ">": ours > thesis,
              ">=": ours >= thesis}[relation]
        return (REPRODUCED if ok else DIFFERS), f"bound {relation} {thesis:g} {'holds' if ok else 'violated'}"
    rtol = RTOL[relation] if rtol is None else rtol
    if atol is None:
        atol = printed_tolerance(printed, thesis) if printed is not None else 0.0
    diff = abs(ours - thesis)
    if atol > 0.0 and diff <= atol:
        return REPRODUCED, f"within the printed precision (+-{atol:g})"
    if thesis != 0.0 and diff <= rtol * abs(thesis):
        return REPRODUCED, f"within {rtol:.0%}"
    return DIFFERS, f"off by {100 * (ours - thesis) / abs(thesis):+.1f} %" if thesis else "differs"


# --------------------------------------------------------------------------- computations
@dataclass(frozen=True)
class Computation:
    """One computation of a study and the variant all its numbers are scored under.

    Attributes
    ----------
    name : str
        Short name (``lqg_loop``); entries refer to it.
    variant : str
        The declared variant.
    why : str
        How it was chosen (the thesis text, a tool's convention, or the numbers it was fitted to).
    fitted : tuple of str
        Ids, or id prefixes ending in ``.``, of the thesis numbers the variant was chosen by
        fitting; their reproductions are not independent.
    """

    name: str
    variant: str
    why: str
    fitted: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not self.name or not self.variant or not self.why.strip():
            raise ValueError(f"Computation {self.name!r}: name, variant and why are required")

    def fits(self, entry_id: str) -> bool:
        """Whether the variant was chosen by fitting this number."""
        return any(entry_id == f or (f.endswith(".") and entry_id.startswith(f)) for f in self.fitted)


# --------------------------------------------------------------------------- entries
@dataclass
class Entry:
    """One thesis number (or one check) beside ours.

    Attributes
    ----------
    id : str
        Dotted id (``table4_1.encoders.x.max``).
    values : dict
        Variant name -> our value (None when not computed).
    default : str
        The scored variant: the declared variant of ``computation``; a key of ``values``.
    thesis : float or None
        The thesis' value (None for a qualitative claim, then ``verdict`` is required, and for
        a check).
    printed : str, optional
        The thesis' number as printed (required for ``=`` and ``~``): its last digit sets the
        printed precision.
    relation : str
        ``=``, ``~``, ``<``, ``<=``, ``>``, ``>=``.
    kind : {'thesis', 'check'}
        A check compares with ``baseline`` (one of our own results, or a bound that holds by
        construction) and is not a reproduction.
    baseline : float, optional
        The value a check compares with.
    computation : str
        Name of the declared :class:`Computation` (required when ``values`` has several variants).
    unit, where, note : str
        Unit, location in the thesis (or what the baseline is), free remark.
    group : str
        Table the entry is listed in (default: first id component).
    verdict, reason : str, optional
        A forced verdict (``not reproducible``, or a qualitative check) and its reason.
    rtol, atol : float, optional
        Tolerances overriding the rule's.
    """

    id: str
    values: dict[str, float | None]
    default: str
    thesis: float | None = None
    relation: str = "="
    unit: str = ""
    where: str = ""
    note: str = ""
    group: str = ""
    verdict: str | None = None
    reason: str = ""
    rtol: float | None = None
    atol: float | None = None
    printed: str | None = None
    kind: str = "thesis"
    baseline: float | None = None
    computation: str = ""
    fitted: bool = False
    auto_note: str = field(default="", init=False)
    _judged: bool = field(default=False, init=False, repr=False)

    def __post_init__(self) -> None:
        if not self.values or self.default not in self.values:
            raise ValueError(f"Entry {self.id!r}: default variant {self.default!r} not in values")
        if self.relation not in RELATIONS:
            raise ValueError(f"Entry {self.id!r}: relation must be one of {RELATIONS}")
        if self.kind not in KINDS:
            raise ValueError(f"Entry {self.id!r}: kind must be one of {KINDS}")
        if self.kind == "check":
            self._check_fields()
        else:
            self._thesis_fields()
        self.values = {k: _clean(v) for k, v in self.values.items()}
        self.group = self.group or self.id.split(".")[0]

    def _check_fields(self) -> None:
        if self.thesis is not None:
            raise ValueError(f"Entry {self.id!r}: a check compares with a baseline, not a thesis value")
        if self.baseline is None and self.verdict is None:
            raise ValueError(f"Entry {self.id!r}: a check needs a baseline (or a verdict)")
        if self.verdict is not None and self.verdict not in (HOLDS, FAILS):
            raise ValueError(f"Entry {self.id!r}: a check's verdict must be {HOLDS!r} or {FAILS!r}")

    def _thesis_fields(self) -> None:
        if self.baseline is not None:
            raise ValueError(f"Entry {self.id!r}: a baseline makes the entry a check (kind='check')")
        if self.verdict is not None and self.verdict not in VERDICTS:
            raise ValueError(f"Entry {self.id!r}: verdict must be one of {VERDICTS}")
        if self.verdict is None and self.thesis is None:
            raise ValueError(f"Entry {self.id!r}: a qualitative entry (thesis None) needs a verdict")
        if self.verdict == NOT_REPRODUCIBLE and not self.reason:
            raise ValueError(f"Entry {self.id!r}: 'not reproducible' needs a reason")
        if (self.thesis is not None and self.relation in ("=", "~") and self.printed is None
                and self.atol is None):
            raise ValueError(f"Entry {self.id!r}: relation {self.relation!r} needs the printed text "
                             f"of the thesis value (its last digit sets the precision)")

    def ours(self, variant: str | None = None) -> float | None:
        return self.values.get(variant or self.default)

    def _judge(self, value: float | None) -> tuple[str, str]:
        if self.kind == "check":
            v, why = judge(self.baseline, value, self.relation, self.rtol, self.atol)
            return (HOLDS if v == REPRODUCED else FAILS), why
        return judge(self.thesis, value, self.relation, self.rtol, self.atol, self.printed)

    def finalize(self) -> None:
        """Fill the verdict of the scored variant (idempotent).

        A forced verdict (set by the study) holds for every variant; otherwise the verdict
        follows :func:`judge` on the declared variant's value.
        """
        if self.verdict is None:
            v, why = self._judge(self.ours())
            self.verdict, self.reason = v, "; ".join(x for x in (self.reason, why) if x)
            self._judged = True
        self.auto_note = self._others() if self._judged and len(self.values) > 1 else ""

    @property
    def count(self) -> str:
        """The summary count this entry falls in (a check: ``holds``/``fails``)."""
        if self.kind == "check" or self.verdict != REPRODUCED:
            return self.verdict or ""
        return FITTED if self.fitted else INDEPENDENT

    @property
    def notes(self) -> str:
        """The study's note and the computed one."""
        return "; ".join(x for x in (self.note, self.auto_note) if x)

    def _others(self) -> str:
        """What the other variants give (shown, not scored)."""
        ok = REPRODUCED if self.kind == "thesis" else HOLDS
        others = {k: v for k, v in self.values.items() if k != self.default}
        hits = [k for k, v in others.items() if self._judge(v)[0] == ok]
        if self.verdict == ok:
            return ""
        if hits:
            return (f"{len(hits)} of {len(others)} other variants would pass it (not scored: "
                    f"the computation's variant is declared)")
        finite = {k: v for k, v in others.items() if v is not None}
        if not finite or self.thesis is None or self.relation not in ("=", "~"):
            return "no other variant passes it"
        thesis = self.thesis
        k = min(finite, key=lambda k: abs(finite[k] - thesis))
        return f"no other variant passes it (closest {_fmt(finite[k])}: `{k}`)"

    def to_json(self) -> dict[str, Any]:
        return {"id": self.id, "kind": self.kind, "thesis": self.thesis, "printed": self.printed,
                "baseline": self.baseline, "values": self.values, "default": self.default,
                "computation": self.computation, "fitted": self.fitted, "verdict": self.verdict,
                "count": self.count, "reason": self.reason,
                "rel_diff": rel_diff(self.ours(), self.thesis if self.kind == "thesis" else self.baseline),
                "relation": self.relation, "unit": self.unit, "where": self.where,
                "note": self.notes, "group": self.group}


def _clean(v: Any) -> float | None:
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


# --------------------------------------------------------------------------- figures
def new_figure(ncols: int = 1, nrows: int = 1, *, width: float = 6.4, height: float = 4.2,
               **kw: Any) -> tuple[Figure, Any]:
    """A matplotlib ``Figure`` (Agg, no pyplot state) and its axes (``subplots`` layout)."""
    fig = Figure(figsize=(width * ncols, height * nrows), layout="constrained")
    axes = fig.subplots(nrows, ncols, squeeze=True, **kw)
    return fig, axes


@dataclass
class _Figure:
    name: str
    fig: Figure
    caption: str


def load_thesis(path: Path | str) -> dict[str, dict[str, Any]]:
    """Thesis targets by id from a study's ``thesis.json`` file."""
    with Path(path).open(encoding="utf-8") as fh:
        doc = json.load(fh)
    return {e["id"]: e for e in doc["entries"]}


# --------------------------------------------------------------------------- the report
@dataclass
class Report:
    """Entries, figures and text of one study; :meth:`write` produces the files.

    Parameters
    ----------
    model : str
        Model (study) name.
    title : str
        Heading of ``report.md``.
    """

    model: str
    title: str
    entries: list[Entry] = field(default_factory=list)
    figures: list[_Figure] = field(default_factory=list)
    sections: list[tuple[str, str]] = field(default_factory=list)
    meta: dict[str, Any] = field(default_factory=dict)
    variants_doc: str = ""
    extra: dict[str, Any] = field(default_factory=dict)  # further top-level keys of report.json
    computations: dict[str, Computation] = field(default_factory=dict)

    def declare(self, *computations: Computation) -> None:
        """Declare computations (each name once)."""
        for c in computations:
            if c.name in self.computations and self.computations[c.name] != c:
                raise ValueError(f"Report: computation {c.name!r} declared twice, differently")
            self.computations[c.name] = c

    def add(self, entry: Entry) -> Entry:
        """Add one entry (ids unique; several variants need a declared computation)."""
        if any(e.id == entry.id for e in self.entries):
            raise ValueError(f"Report: duplicate entry id {entry.id!r}")
        if entry.computation:
            comp = self.computations.get(entry.computation)
            if comp is None:
                raise ValueError(f"Report: entry {entry.id!r} names the undeclared computation "
                                 f"{entry.computation!r}; declared: {sorted(self.computations)}")
            if entry.default != comp.variant:
                raise ValueError(f"Report: entry {entry.id!r} scores {entry.default!r}, but its "
                                 f"computation {comp.name!r} declares {comp.variant!r}")
            entry.fitted = comp.fits(entry.id)
        elif len(entry.values) > 1:
            raise ValueError(f"Report: entry {entry.id!r} has variants {sorted(entry.values)} but no "
                             f"declared computation to choose among them")
        self.entries.append(entry)
        return entry

    def add_figure(self, name: str, fig: Figure, caption: str) -> None:
        """Add a figure, saved as ``<name>.png``."""
        if not name or "/" in name:
            raise ValueError(f"Report.add_figure: bad name {name!r}")
        self.figures.append(_Figure(name, fig, caption))

    def add_section(self, title: str, markdown: str) -> None:
        """Free markdown shown after the tables."""
        self.sections.append((title, markdown))

    def finalize(self) -> None:
        """Fill the verdicts."""
        for e in self.entries:
            e.finalize()

    def counts(self) -> dict[str, int]:
        """The four counts over the thesis numbers."""
        self.finalize()
        thesis = [e for e in self.entries if e.kind == "thesis"]
        return {c: sum(e.count == c for e in thesis) for c in COUNTS}

    def check_counts(self) -> dict[str, int]:
        """Checks that hold and fail."""
        self.finalize()
        checks = [e for e in self.entries if e.kind == "check"]
        return {c: sum(e.verdict == c for e in checks) for c in (HOLDS, FAILS)}

    def to_json(self) -> dict[str, Any]:
        return {"model": self.model, "title": self.title, "verdict_rule": VERDICT_RULE,
                "counts": self.counts(), "check_counts": self.check_counts(),
                "computations": [{"name": c.name, "variant": c.variant, "why": c.why,
                                  "fitted": list(c.fitted)} for c in self.computations.values()],
                "entries": [e.to_json() for e in self.entries],
                "figures": [{"file": f"{f.name}.png", "caption": f.caption} for f in self.figures],
                "sections": [{"title": t, "markdown": m} for t, m in self.sections],
                "meta": self.meta, **self.extra}

    def headline(self) -> str:
        """One line: the four counts and the checks."""
        n = sum(e.kind == "thesis" for e in self.entries)
        text = f"{n} thesis numbers: " + ", ".join(f"{k} {v}" for v, k in self.counts().items())
        cc = self.check_counts()
        if sum(cc.values()):
            text += f"; {sum(cc.values())} checks: {cc[HOLDS]} hold, {cc[FAILS]} fail"
        return text

    def markdown(self) -> str:
        self.finalize()
        lines = [f"# {self.title}", "", self.headline(), "", f"**Verdict rules.** {VERDICT_RULE}", ""]
        if self.computations:
            lines += ["## Computations and their declared variants", "",
                      "| computation | scored variant | how it was chosen | fitted to |", "|---|---|---|---|"]
            for c in self.computations.values():
                lines.append(f"| {c.name} | `{c.variant}` | {c.why} | "
                             f"{', '.join(f'`{f}`' for f in c.fitted) or '-'} |")
            lines.append("")
        if self.variants_doc:
            lines += ["## Variants", "", self.variants_doc, ""]
        for group, members in _grouped(e for e in self.entries if e.kind == "thesis"):
            lines += [f"## {group}", "", _md_table(members), ""]
        checks = [e for e in self.entries if e.kind == "check"]
        if checks:
            lines += ["## Checks (not reproductions)", "", _md_checks(checks), ""]
        for title, md in self.sections:
            lines += [f"## {title}", "", md.strip(), ""]
        if self.figures:
            lines += ["## Figures", ""]
            for f in self.figures:
                lines += [f"**{f.name}.** {f.caption}", "", f"![{f.name}]({f.name}.png)", ""]
        if self.meta:
            lines += ["## Run", "", "```", json.dumps(self.meta, indent=1, default=str), "```", ""]
        return "\n".join(lines)

    def summary(self) -> str:
        """Plain-text table for a terminal: id, thesis (or baseline), ours, rel. diff, verdict."""
        self.finalize()
        rows = [("id", "thesis or [check] bound", "ours", "rel", "verdict")]
        for e in self.entries:
            ref = e.thesis if e.kind == "thesis" else e.baseline
            label = _fmt(ref, e.relation) + ("" if e.kind == "thesis" else " [check]")
            rows.append((e.id, label, _fmt(e.ours()), _pct(rel_diff(e.ours(), ref)), e.count))
        widths = [max(len(r[k]) for r in rows) for k in range(5)]
        out = ["  ".join(r[k].ljust(widths[k]) for k in range(5)).rstrip() for r in rows]
        out.append(self.headline())
        return "\n".join(out)

    def write(self, out: Path | str, dpi: int = 110) -> dict[str, Path]:
        """Write ``report.md``, ``report.json`` and the PNGs into ``out`` (created)."""
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        self.finalize()
        paths = {}
        for f in self.figures:
            p = out / f"{f.name}.png"
            f.fig.savefig(p, dpi=dpi)
            paths[f.name] = p
        paths.update(self.write_text(out))
        return paths

    def write_text(self, out: Path | str) -> dict[str, Path]:
        """Write (or rewrite) only ``report.json`` and ``report.md``."""
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        self.finalize()
        (out / "report.json").write_text(json.dumps(self.to_json(), indent=1, default=_json_default))
        (out / "report.md").write_text(self.markdown())
        return {"report.json": out / "report.json", "report.md": out / "report.md"}


# --------------------------------------------------------------------------- shared builder
class ReportBuilder:
    """What every study's report builder shares: entries from the thesis file, checks,
    figures, and running the parts.

    Parameters
    ----------
    report : Report
        The report filled.
    thesis : mapping
        Thesis targets by id (:func:`load_thesis`).
    """

    def __init__(self, report: Report, thesis: Mapping[str, dict[str, Any]]) -> None:
        self.rep, self.thesis = report, thesis

    def entry(self, key: str, values: dict, default: str | None = None, *,
              computation: str = "", **kw: Any) -> Entry:
        """Add a thesis entry; value, printed text, relation, unit and location from the thesis
        file unless given; the scored variant is the computation's declared one."""
        t = self.thesis.get(key, {})
        kw.setdefault("thesis", t.get("value"))
        kw.setdefault("printed", t.get("printed"))
        kw.setdefault("relation", t.get("relation", "="))
        kw.setdefault("unit", t.get("unit", ""))
        kw.setdefault("where", t.get("where", ""))
        if default is None:
            default = (self.rep.computations[computation].variant if computation in self.rep.computations
                       else next(iter(values)))
        return self.rep.add(Entry(id=key, values=values, default=default, computation=computation, **kw))

    def check(self, key: str, values: dict, baseline: float, relation: str, where: str,
              default: str | None = None, *, computation: str = "", **kw: Any) -> Entry:
        """Add a check: ours against one of our own baselines or a bound that holds by
        construction (``where`` says which)."""
        if default is None:
            default = (self.rep.computations[computation].variant if computation in self.rep.computations
                       else next(iter(values)))
        return self.rep.add(Entry(id=key, values=values, default=default, kind="check", baseline=baseline,
                                  relation=relation, where=where, computation=computation, **kw))

    def figure(self, name: str, caption: str, ncols: int = 1, nrows: int = 1, **kw: Any) -> tuple[Figure, Any]:
        """A new figure added to the report (see :func:`new_figure`)."""
        fig, ax = new_figure(ncols, nrows, **kw)
        self.rep.add_figure(name, fig, caption)
        return fig, ax

    def run_parts(self, parts: Iterable[str], only: str | None = None) -> dict[str, float]:
        """Call the builder's method of each part (or of ``only``); seconds per part."""
        parts = tuple(parts)
        if only is not None and only not in parts:
            raise ValueError(f"run_report: only must be one of {parts}, got {only!r}")
        seconds = {}
        for part in parts if only is None else (only,):
            t0 = time.perf_counter()
            getattr(self, part)()
            seconds[part] = round(time.perf_counter() - t0, 3)
        return seconds


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serializable: {type(o).__name__}")


def _grouped(entries: Iterable[Entry]) -> list[tuple[str, list[Entry]]]:
    groups: dict[str, list[Entry]] = {}
    for e in entries:
        groups.setdefault(e.group, []).append(e)
    return list(groups.items())


def _fmt(v: float | None, relation: str = "=") -> str:
    if v is None:
        return "-"
    prefix = "" if relation == "=" else relation + " "
    return prefix + (f"{v:.4g}" if abs(v) < 1e4 else f"{v:.3e}")


def _pct(r: float | None) -> str:
    return "" if r is None else f"{100 * r:+.1f}%"


def _unit(e: Entry) -> str:
    return f" {e.unit}" if e.unit not in ("", "1") else ""


def _others_cell(e: Entry) -> str:
    others = [f"`{k}` {_fmt(v)}" for k, v in e.values.items() if k != e.default]
    return "; ".join(others)


def _md_table(members: list[Entry]) -> str:
    rows = ["| id | thesis | ours | rel. diff | verdict | other variants (not scored) | reason / note |",
            "|" + "---|" * 7]
    for e in members:
        why = "; ".join(x for x in (e.reason, e.notes) if x)
        thesis = _fmt(e.thesis, e.relation)
        if e.printed is not None and e.thesis is not None and (
                not _is_number(e.printed) or float(e.printed) != e.thesis):
            thesis += f" (printed {e.printed})"
        rows.append("| " + " | ".join([
            f"`{e.id}`", thesis + _unit(e), _fmt(e.ours()), _pct(rel_diff(e.ours(), e.thesis)),
            e.count, _others_cell(e), why.replace("|", "/")]) + " |")
    return "\n".join(rows)


def _md_checks(checks: list[Entry]) -> str:
    rows = ["| id | bound or baseline | ours | verdict | where it comes from | other variants | note |",
            "|" + "---|" * 7]
    for e in checks:
        rows.append("| " + " | ".join([
            f"`{e.id}`", _fmt(e.baseline, e.relation) + _unit(e), _fmt(e.ours()), e.verdict or "",
            e.where.replace("|", "/"), _others_cell(e),
            "; ".join(x for x in (e.reason, e.notes) if x).replace("|", "/")]) + " |")
    return "\n".join(rows)
