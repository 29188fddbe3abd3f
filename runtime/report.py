"""Generic thesis-reproduction report: thesis value, ours, relative difference, verdict.

A study fills a :class:`Report` with :class:`Entry` objects (one number the thesis states,
our value for each interpretation variant), figures (matplotlib, Agg, no pyplot state) and
free text, then calls :meth:`Report.write`, which produces ``report.md``, ``report.json``
and the PNG files in one folder.  Nothing here knows about a particular model.

Verdict rule (:func:`judge`, stated in every report):

* relation ``=`` (value as printed): **reproduced** when ``|ours - thesis| <= 5 %`` of the
  thesis value or within half a unit of its last printed digit; **differs** otherwise;
* relation ``~`` ("about"): the same with 10 %;
* relations ``<``, ``<=``, ``>``, ``>=`` (a bound the thesis claims): **reproduced** when ours
  satisfies the bound, **differs** otherwise;
* **not reproducible**: set by the study, with a one-line reason, when the thesis' own numbers
  are inconsistent or the inputs needed are not in the thesis.

A study may also set a verdict and reason itself for a qualitative claim (thesis value
``None``).  The *best* variant of a group of entries (default: the id's first component, e.g.
``table4_1``) is the one under which the rule reproduces most of the group's entries (forced
verdicts left out), ties broken by the smaller root-mean-square ``log(ours / thesis)`` over
its ``=`` and ``~`` entries, then by the default.  One variant per group, so a table is never
assembled cell by cell from different readings.

The JSON layout::

    {"model": ..., "title": ..., "verdict_rule": ..., "entries": [{"id", "thesis", "values":
     {variant: number}, "default", "best", "verdict", "verdict_best", "rel_diff",
     "rel_diff_best", "relation", "unit", "where", "reason", "note", "group"}], "figures":
     [{"file", "caption"}], "sections": [...], "meta": {...}}
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

__all__ = [
    "VERDICTS", "VERDICT_RULE", "Entry", "Report", "judge", "rel_diff", "half_unit",
    "new_figure", "load_thesis",
]

REPRODUCED, DIFFERS, NOT_REPRODUCIBLE = "reproduced", "differs", "not reproducible"
VERDICTS = (REPRODUCED, DIFFERS, NOT_REPRODUCIBLE)
RELATIONS = ("=", "~", "<", "<=", ">", ">=")
RTOL = {"=": 0.05, "~": 0.10}
VERDICT_RULE = (
    "reproduced: relation '=' within 5 % of the thesis value or half a unit of its last printed "
    "digit; '~' (about) within 10 % or half a unit; '<', '>' bounds satisfied. differs: "
    "otherwise. not reproducible: the thesis' own numbers are inconsistent or its inputs are "
    "missing (reason given). Best variant: one per group (table), the one the rule reproduces "
    "most entries with, ties broken by the smaller RMS log(ours/thesis), then the default.")


# --------------------------------------------------------------------------- verdicts
def half_unit(value: float) -> float:
    """Half a unit of the last printed digit of ``value`` (from its shortest repr).

    ``0.0305 -> 5e-5``, ``0.02 -> 0.005``, ``3.0 -> 0.05``, ``25 -> 0.5``.
    """
    text = repr(float(value))
    if "e" in text or "E" in text:
        mant, exp = text.lower().split("e")
        decimals = (len(mant.split(".")[1]) if "." in mant else 0) - int(exp)
    else:
        decimals = len(text.split(".")[1]) if "." in text else 0
    return 0.5 * 10.0 ** (-decimals)


def rel_diff(ours: float | None, thesis: float | None) -> float | None:
    """``(ours - thesis) / |thesis|``; None when either is missing, non-finite or thesis is 0."""
    if ours is None or thesis is None or not (math.isfinite(ours) and math.isfinite(thesis)):
        return None
    if thesis == 0.0:
        return None
    return (ours - thesis) / abs(thesis)


def judge(thesis: float | None, ours: float | None, relation: str = "=",
          rtol: float | None = None, atol: float | None = None) -> tuple[str, str]:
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
        Absolute tolerance (default half a unit of the thesis' last printed digit).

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
    atol = half_unit(thesis) if atol is None else atol
    diff = abs(ours - thesis)
    if diff <= atol:
        return REPRODUCED, f"within the printed precision (+-{atol:g})"
    if thesis != 0.0 and diff <= rtol * abs(thesis):
        return REPRODUCED, f"within {rtol:.0%}"
    return DIFFERS, f"off by {100 * (ours - thesis) / abs(thesis):+.1f} %" if thesis else "differs"


# --------------------------------------------------------------------------- entries
@dataclass
class Entry:
    """One thesis number beside ours.

    Attributes
    ----------
    id : str
        Dotted id (``table4_1.encoders.x.max``).
    values : dict
        Variant name -> our value (None when not computed).
    default : str
        The variant the study defaults to; must be a key of ``values``.
    thesis : float or None
        The thesis' value (None for a qualitative claim; then ``verdict`` is required).
    relation : str
        ``=``, ``~``, ``<``, ``<=``, ``>``, ``>=``.
    unit, where, note : str
        Unit, location in the thesis, free remark.
    group : str
        Group for the best-variant choice (default: first id component).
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
    best: str | None = None
    verdict_best: str | None = None
    reason_best: str = ""
    auto_note: str = field(default="", init=False)
    _judged: bool = field(default=False, init=False, repr=False)

    def __post_init__(self) -> None:
        if not self.values or self.default not in self.values:
            raise ValueError(f"Entry {self.id!r}: default variant {self.default!r} not in values")
        if self.relation not in RELATIONS:
            raise ValueError(f"Entry {self.id!r}: relation must be one of {RELATIONS}")
        if self.verdict is not None and self.verdict not in VERDICTS:
            raise ValueError(f"Entry {self.id!r}: verdict must be one of {VERDICTS}")
        if self.verdict is None and self.thesis is None:
            raise ValueError(f"Entry {self.id!r}: a qualitative entry (thesis None) needs a verdict")
        if self.verdict == NOT_REPRODUCIBLE and not self.reason:
            raise ValueError(f"Entry {self.id!r}: 'not reproducible' needs a reason")
        self.values = {k: _clean(v) for k, v in self.values.items()}
        self.group = self.group or self.id.split(".")[0]

    def ours(self, variant: str | None = None) -> float | None:
        return self.values.get(variant or self.default)

    def finalize(self) -> None:
        """Fill the verdicts of the default and the best variant (idempotent).

        A forced verdict (set by the study) holds for every variant; otherwise each variant's
        verdict follows :func:`judge`.
        """
        if self.best not in self.values:
            self.best = self.default
        if self.verdict is None:
            v, why = judge(self.thesis, self.ours(), self.relation, self.rtol, self.atol)
            self.verdict, self.reason = v, "; ".join(x for x in (self.reason, why) if x)
            self._judged = True
        if self.best == self.default or not self._judged:
            self.verdict_best, self.reason_best = self.verdict, self.reason
        else:
            self.verdict_best, self.reason_best = judge(
                self.thesis, self.ours(self.best), self.relation, self.rtol, self.atol)
        self.auto_note = (self._closest() if self._judged and self.verdict == DIFFERS
                          and len(self.values) > 1 else "")

    @property
    def notes(self) -> str:
        """The study's note and the computed one."""
        return "; ".join(x for x in (self.note, self.auto_note) if x)

    def _closest(self) -> str:
        """Whether any variant reproduces the number, for a 'differs' entry."""
        hits = [k for k, v in self.values.items()
                if judge(self.thesis, v, self.relation, self.rtol, self.atol)[0] == REPRODUCED]
        if hits:
            return f"{len(hits)} of {len(self.values)} variants reproduce it"
        finite = {k: v for k, v in self.values.items() if v is not None}
        if not finite or self.thesis is None or self.relation not in ("=", "~"):
            return "no variant reproduces it"
        thesis = self.thesis
        k = min(finite, key=lambda k: abs(finite[k] - thesis))
        return f"no variant reproduces it (closest {_fmt(finite[k])}: `{k}`)"

    def to_json(self) -> dict[str, Any]:
        return {"id": self.id, "thesis": self.thesis, "values": self.values,
                "default": self.default, "best": self.best, "verdict": self.verdict,
                "verdict_best": self.verdict_best, "reason": self.reason,
                "reason_best": self.reason_best,
                "rel_diff": rel_diff(self.ours(), self.thesis),
                "rel_diff_best": rel_diff(self.ours(self.best), self.thesis),
                "relation": self.relation, "unit": self.unit, "where": self.where,
                "note": self.notes, "group": self.group}


def _clean(v: Any) -> float | None:
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def _choose_best(entries: list[Entry]) -> None:
    """Per group, the variant that reproduces most entries, then the smallest RMS log ratio."""
    groups: dict[str, list[Entry]] = {}
    for e in entries:
        groups.setdefault(e.group, []).append(e)
    for members in groups.values():
        judged = [e for e in members if e.verdict is None or e._judged]
        judged = [e for e in judged if e.thesis is not None]
        default = members[0].default
        common = set.intersection(*(set(e.values) for e in judged)) if judged else set()
        best, best_key = default, None
        for var in sorted(common, key=lambda v: (v != default, v)):
            key = _fit(judged, var)
            if best_key is None or key < best_key:
                best, best_key = var, key
        for e in members:
            e.best = best if best in e.values else e.default


def _fit(entries: list[Entry], var: str) -> tuple[int, float]:
    """(-number reproduced, RMS log(ours/thesis) over the '='/'~' entries) of one variant."""
    hits, logs = 0, []
    for e in entries:
        v = e.values.get(var)
        hits += judge(e.thesis, v, e.relation, e.rtol, e.atol)[0] == REPRODUCED
        if e.relation in ("=", "~") and e.thesis is not None and e.thesis != 0:
            r = v / e.thesis if v is not None else -1.0
            logs.append(math.log(r) if r > 0 else math.inf)
    rms = math.sqrt(sum(x * x for x in logs) / len(logs)) if logs else 0.0
    return -hits, rms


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
    """Thesis targets by id from a ``runtime/studies/thesis_<model>.json`` file."""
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

    def add(self, entry: Entry) -> Entry:
        """Add one entry (ids must be unique)."""
        if any(e.id == entry.id for e in self.entries):
            raise ValueError(f"Report: duplicate entry id {entry.id!r}")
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
        """Choose the best variants and fill the verdicts."""
        _choose_best(self.entries)
        for e in self.entries:
            e.finalize()

    def counts(self) -> dict[str, int]:
        return {v: sum(e.verdict == v for e in self.entries) for v in VERDICTS}

    def to_json(self) -> dict[str, Any]:
        return {"model": self.model, "title": self.title, "verdict_rule": VERDICT_RULE,
                "counts": self.counts(), "entries": [e.to_json() for e in self.entries],
                "figures": [{"file": f"{f.name}.png", "caption": f.caption} for f in self.figures],
                "sections": [{"title": t, "markdown": m} for t, m in self.sections],
                "meta": self.meta, **self.extra}

    def markdown(self) -> str:
        lines = [f"# {self.title}", ""]
        c = self.counts()
        lines += [f"{len(self.entries)} numbers: " + ", ".join(f"{n} {v}" for v, n in c.items()), "",
                  f"**Verdict rule.** {VERDICT_RULE}", ""]
        if self.variants_doc:
            lines += ["## Variants", "", self.variants_doc, ""]
        for group, members in _grouped(self.entries):
            lines += [f"## {group}", "", _md_table(members), ""]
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
        """Plain-text table for a terminal: id, thesis, ours (default), rel. diff, verdict."""
        rows = [("id", "thesis", "ours", "rel", "verdict", "best variant: ours, verdict")]
        for e in self.entries:
            best = "" if e.best == e.default else f"{_fmt(e.ours(e.best))} {e.verdict_best}"
            rows.append((e.id, _fmt(e.thesis, e.relation), _fmt(e.ours()),
                         _pct(rel_diff(e.ours(), e.thesis)), e.verdict or "", best))
        widths = [max(len(r[k]) for r in rows) for k in range(5)]
        out = ["  ".join(r[k].ljust(widths[k]) for k in range(5)) + ("  " + r[5] if r[5] else "")
               for r in rows]
        c = self.counts()
        out.append(f"{len(self.entries)} numbers: " + ", ".join(f"{n} {v}" for v, n in c.items()))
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


def _md_table(members: list[Entry]) -> str:
    head = ("| id | thesis | ours (default) | rel. diff | verdict | best variant | ours (best) "
            "| rel. diff | verdict (best) | reason / note |")
    rows = [head, "|" + "---|" * 10]
    for e in members:
        same = e.best == e.default
        why = "; ".join(x for x in (e.reason, e.notes) if x)
        rows.append("| " + " | ".join([
            f"`{e.id}`", _fmt(e.thesis, e.relation) + (f" {e.unit}" if e.unit not in ("", "1") else ""),
            _fmt(e.ours()), _pct(rel_diff(e.ours(), e.thesis)), e.verdict or "",
            "(default)" if same else f"`{e.best}`",
            "" if same else _fmt(e.ours(e.best)),
            "" if same else _pct(rel_diff(e.ours(e.best), e.thesis)),
            "" if same else (e.verdict_best or ""), why.replace("|", "/")]) + " |")
    return "\n".join(rows)
