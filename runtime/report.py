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
* **fitted**: an option value chosen by fitting thesis numbers is declared so where it is
  declared (:class:`Choice` with ``fitted_to``); every number computed under it, in any
  computation, and every number of a computation that consumes such a computation's numbers,
  counts as "reproduced (fitted)", naming the fitted choice, not as an independent reproduction;
* **checks** are not reproductions: a comparison with one of our own baselines (a "baseline"
  column, never "thesis") or a bound that holds by construction. They hold or fail and are
  counted apart.

A study never sets a verdict: every scored thesis number comes from the study's ``thesis.json``
with its printed text (and, for a number the thesis makes unreproducible, the reason), and the
rule above scores it; a claim that no number states becomes a check.  The summary counts:
reproduced (independent), reproduced (fitted), differs, not reproducible; and the checks that
hold and fail.

The JSON layout::

    {"model": ..., "title": ..., "verdict_rule": ..., "counts": {...}, "check_counts": {...},
     "computations": [{"name", "variant", "why", "choices": [{"option", "value", "why",
     "fitted_to"}], "inert", "consumes", "fitted"}],
     "entries": [{"id", "kind", "thesis", "printed", "baseline", "values", "default",
     "computation", "fitted", "fitted_by", "verdict", "count", "rel_diff", "relation", "unit",
     "where", "reason", "note", "group"}], "figures": [{"file", "caption"}], "sections": [...], "meta": {...}}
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
    "VERDICTS", "COUNTS", "VERDICT_RULE", "Choice", "Computation", "Entry", "Report", "ReportBuilder",
    "judge", "rel_diff", "half_unit", "printed_tolerance", "new_figure", "load_thesis", "thesis_entry",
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
    "numbers are inconsistent or its inputs are missing (reason given in the thesis file). An "
    "option value chosen by fitting thesis numbers is declared as fitted; every reproduction "
    "computed under it, or derived from numbers computed under it, counts as 'reproduced "
    "(fitted)', naming the fitted choice, not as independent. Verdicts are never set by hand. "
    "Checks (our own baselines, bounds that hold by construction) are not "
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
class Choice:
    """One option's value a study computes under, declared once with how it was chosen.

    Attributes
    ----------
    option, value : str
        The option (``encoder_noise``) and the value taken (``wheel``).
    why : str
        How it was chosen (the thesis text, a tool's convention, or the numbers it was fitted to).
    fitted_to : tuple of str
        Ids, or id prefixes ending in ``.``, of the thesis numbers the value was chosen by
        fitting (empty: not fitted). Every number computed under the value counts as fitted,
        whichever computation it comes from.
    """

    option: str
    value: str
    why: str
    fitted_to: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not self.option or not self.value or not self.why.strip():
            raise ValueError(f"Choice {self.option!r}: option, value and why are required")
        if isinstance(self.fitted_to, str):
            raise TypeError(f"Choice {self.label!r}: fitted_to is a tuple of ids, not the string "
                            f"{self.fitted_to!r}")
        object.__setattr__(self, "fitted_to", tuple(self.fitted_to))  # a list read from a thesis file

    @property
    def label(self) -> str:
        """``option=value``, as variant names spell it."""
        return f"{self.option}={self.value}"

    @property
    def fitted(self) -> bool:
        return bool(self.fitted_to)

    def to_json(self) -> dict[str, Any]:
        return {"option": self.option, "value": self.value, "why": self.why, "fitted_to": list(self.fitted_to)}


@dataclass(frozen=True)
class Computation:
    """One computation of a study and the variant all its numbers are scored under.

    Attributes
    ----------
    name : str
        Short name (``lqg_loop``); entries refer to it.
    variant : str
        The declared variant (``option=value,...`` or one name).
    why : str
        Why this computation is done this way.
    choices : tuple of Choice
        The option values its numbers are computed under. A variant spelled ``option=value,...``
        must name each of them; its other options go in ``inert``.
    inert : tuple of str
        Options named in the variant that do not act on this computation's numbers.
    consumes : tuple of str
        Names of the computations whose numbers this one is computed from: their fitted choices
        are this one's too.
    """

    name: str
    variant: str
    why: str
    choices: tuple[Choice, ...] = ()
    inert: tuple[str, ...] = ()
    consumes: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not self.name or not self.variant or not self.why.strip():
            raise ValueError(f"Computation {self.name!r}: name, variant and why are required")
        named = dict(p.partition("=")[::2] for p in self.variant.split(",")) if "=" in self.variant else {}
        options = [c.option for c in self.choices]
        if len(set(options)) != len(options):
            raise ValueError(f"Computation {self.name!r}: an option chosen twice in {options}")
        for c in self.choices:
            if named and named.get(c.option) != c.value:
                raise ValueError(f"Computation {self.name!r}: its variant {self.variant!r} does not "
                                 f"name its choice {c.label!r}")
        if named and set(named) != set(options) | set(self.inert):
            raise ValueError(f"Computation {self.name!r}: every option of its variant is either a "
                             f"choice or inert; choices {options}, inert {list(self.inert)}, "
                             f"variant options {list(named)}")

    def to_json(self, fitted: Iterable[Choice]) -> dict[str, Any]:
        return {"name": self.name, "variant": self.variant, "why": self.why,
                "choices": [c.to_json() for c in self.choices], "inert": list(self.inert),
                "consumes": list(self.consumes), "fitted": [c.label for c in fitted]}


def _matches_any(pattern: str, ids: Iterable[str]) -> bool:
    """Whether an id, or an id prefix ending in ``.``, names one of ``ids``."""
    return any(i == pattern or (pattern.endswith(".") and i.startswith(pattern)) for i in ids)


# what a thesis entry takes from the thesis file: entry attribute -> file key, default
_FROM_FILE = {"thesis": ("value", None), "printed": ("printed", None), "relation": ("relation", "="),
              "not_reproducible": ("not_reproducible", "")}


def _agrees_with_file(entry: Entry, targets: Mapping[str, Mapping[str, Any]]) -> None:
    """A scored thesis number is the thesis file's: its id, value, printed text, relation."""
    t = targets.get(entry.id)
    if t is None:
        raise ValueError(f"Report: thesis entry {entry.id!r} is not in the study's thesis file; a thesis "
                         f"number lives there with its printed text (a claim of ours is a check)")
    for attr, (key, default) in _FROM_FILE.items():
        if getattr(entry, attr) != t.get(key, default):
            raise ValueError(f"Report: thesis entry {entry.id!r}: {attr} {getattr(entry, attr)!r} is not "
                             f"the thesis file's {t.get(key, default)!r}")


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
        The thesis' value (None for a check, and for a number the thesis makes unreproducible).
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
    not_reproducible : str, optional
        Why the thesis' number cannot be reproduced (its own numbers are inconsistent, or inputs
        it does not give are needed): the verdict is then ``not reproducible``. A study takes it
        from its thesis file.
    rtol, atol : float, optional
        Tolerances overriding the rule's.
    verdict, reason : str
        Filled by :meth:`finalize` from the rule (never given).
    fitted_by : tuple of str
        The fitted choices (``option=value``) this number was computed under, filled by
        :meth:`Report.add` from its computation and the ones it consumes.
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
    not_reproducible: str = ""
    rtol: float | None = None
    atol: float | None = None
    printed: str | None = None
    kind: str = "thesis"
    baseline: float | None = None
    computation: str = ""
    verdict: str | None = field(default=None, init=False)
    reason: str = field(default="", init=False)
    fitted_by: tuple[str, ...] = field(default=(), init=False)
    auto_note: str = field(default="", init=False)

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
        if self.baseline is None:
            raise ValueError(f"Entry {self.id!r}: a check needs a baseline")
        if self.not_reproducible:
            raise ValueError(f"Entry {self.id!r}: a check holds or fails; 'not reproducible' is for "
                             f"thesis numbers")

    def _thesis_fields(self) -> None:
        if self.baseline is not None:
            raise ValueError(f"Entry {self.id!r}: a baseline makes the entry a check (kind='check')")
        if self.not_reproducible:
            return
        if self.thesis is None:
            raise ValueError(f"Entry {self.id!r}: a thesis entry needs the thesis' value (a claim "
                             f"that states no number is a check)")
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

    @property
    def fitted(self) -> bool:
        """Whether it was computed under a choice fitted to thesis numbers."""
        return bool(self.fitted_by)

    def finalize(self) -> None:
        """Fill the verdict of the scored variant (idempotent): ``not reproducible`` with the
        thesis file's reason, otherwise :func:`judge` on the declared variant's value."""
        if self.verdict is not None:
            return
        if self.not_reproducible:
            self.verdict, self.reason = NOT_REPRODUCIBLE, self.not_reproducible
            return
        self.verdict, self.reason = self._judge(self.ours())
        self.auto_note = self._others() if len(self.values) > 1 else ""

    @property
    def count(self) -> str:
        """The summary count this entry falls in (a check: ``holds``/``fails``)."""
        if self.kind == "check" or self.verdict != REPRODUCED:
            return self.verdict or ""
        return FITTED if self.fitted_by else INDEPENDENT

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
                "computation": self.computation, "fitted": self.fitted,
                "fitted_by": list(self.fitted_by), "verdict": self.verdict,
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
    targets: Mapping[str, Mapping[str, Any]] | None = None  # the thesis file's entries by id

    def declare(self, *computations: Computation) -> None:
        """Declare computations (each name once; a consumed computation first)."""
        for c in computations:
            if c.name in self.computations and self.computations[c.name] != c:
                raise ValueError(f"Report: computation {c.name!r} declared twice, differently")
            missing = [n for n in c.consumes if n not in self.computations]
            if missing:
                raise ValueError(f"Report: computation {c.name!r} consumes {missing}, not declared "
                                 f"before it; declared: {sorted(self.computations)}")
            for choice in c.choices:
                self._declared_choice(choice)
            self.computations[c.name] = c

    def _declared_choice(self, choice: Choice) -> None:
        """One declaration per option value; its fitted ids must be thesis numbers."""
        for other in self.computations.values():
            for o in other.choices:
                if o.label == choice.label and o != choice:
                    raise ValueError(f"Report: choice {choice.label!r} declared twice, differently "
                                     f"(computation {other.name!r})")
        if self.targets is not None:
            for f in choice.fitted_to:
                if not _matches_any(f, self.targets):
                    raise ValueError(f"Report: choice {choice.label!r} is fitted to {f!r}, which names "
                                     f"no number of the thesis file")

    def fitted_choices(self, name: str) -> tuple[Choice, ...]:
        """The fitted choices a computation's numbers are computed under: its own and those of
        every computation it consumes, transitively (declaration order, each once)."""
        comp = self.computations[name]
        out: dict[str, Choice] = {}
        for n in comp.consumes:
            out.update((c.label, c) for c in self.fitted_choices(n))
        out.update((c.label, c) for c in comp.choices if c.fitted)
        return tuple(out.values())

    def add(self, entry: Entry) -> Entry:
        """Add one entry (ids unique; several variants need a declared computation; a thesis
        number of a study with a thesis file is the file's)."""
        if entry.kind == "thesis" and self.targets is not None:
            _agrees_with_file(entry, self.targets)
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
            entry.fitted_by = tuple(c.label for c in self.fitted_choices(comp.name))
        else:
            if len(entry.values) > 1:
                raise ValueError(f"Report: entry {entry.id!r} has variants {sorted(entry.values)} but "
                                 f"no declared computation to choose among them")
            named = [c.label for comp in self.computations.values() for c in comp.choices
                     if c.label in entry.default.split(",")]
            if named:
                raise ValueError(f"Report: entry {entry.id!r} is computed under the declared choices "
                                 f"{named} (its variant {entry.default!r}) but names no computation")
        self.entries.append(entry)
        return entry

    def _choices(self) -> list[Choice]:
        """Every declared choice once, in declaration order."""
        return list({c.label: c for comp in self.computations.values() for c in comp.choices}.values())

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
                "computations": [c.to_json(self.fitted_choices(c.name)) for c in self.computations.values()],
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
                      "| computation | scored variant | why | computed from | fitted choices (its numbers "
                      "count as fitted) |", "|---|---|---|---|---|"]
            for c in self.computations.values():
                fitted = "; ".join(f"`{f.label}` (fitted to {', '.join(f'`{i}`' for i in f.fitted_to)})"
                                   for f in self.fitted_choices(c.name))
                lines.append(f"| {c.name} | `{c.variant}` | {c.why} | "
                             f"{', '.join(c.consumes) or '-'} | {fitted or '-'} |")
            if self._choices():
                lines += ["", "| option value | how it was chosen | fitted to |", "|---|---|---|"]
            for choice in self._choices():
                lines.append(f"| `{choice.label}` | {choice.why} | "
                             f"{', '.join(f'`{i}`' for i in choice.fitted_to) or '-'} |")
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


def thesis_entry(targets: Mapping[str, Mapping[str, Any]], key: str, values: dict, default: str,
                 **kw: Any) -> Entry:
    """A thesis entry whose value, printed text, relation and not-reproducible reason are the
    thesis file's (never given here); unit and location from the file unless given."""
    if key not in targets:
        raise ValueError(f"thesis_entry: {key!r} is not in the thesis file")
    given = sorted(set(kw) & set(_FROM_FILE))
    if given:
        raise ValueError(f"thesis_entry({key!r}): {given} come from the thesis file")
    t = targets[key]
    kw.update({attr: t.get(k, d) for attr, (k, d) in _FROM_FILE.items()})
    kw.setdefault("unit", t.get("unit", ""))
    kw.setdefault("where", t.get("where", ""))
    return Entry(id=key, values=values, default=default, **kw)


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
        report.targets = thesis

    def entry(self, key: str, values: dict, default: str | None = None, *,
              computation: str = "", **kw: Any) -> Entry:
        """Add a thesis entry (:func:`thesis_entry`); the scored variant is the computation's
        declared one."""
        if default is None:
            default = (self.rep.computations[computation].variant if computation in self.rep.computations
                       else next(iter(values)))
        return self.rep.add(thesis_entry(self.thesis, key, values, default, computation=computation, **kw))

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
            _count_cell(e), _others_cell(e), why.replace("|", "/")]) + " |")
    return "\n".join(rows)


def _count_cell(e: Entry) -> str:
    """The count, naming the fitted choices a fitted reproduction was computed under."""
    if e.count == FITTED:
        return f"{FITTED[:-1]}: {', '.join(f'`{c}`' for c in e.fitted_by)})"
    return e.count


def _md_checks(checks: list[Entry]) -> str:
    rows = ["| id | bound or baseline | ours | verdict | where it comes from | other variants | note |",
            "|" + "---|" * 7]
    for e in checks:
        rows.append("| " + " | ".join([
            f"`{e.id}`", _fmt(e.baseline, e.relation) + _unit(e), _fmt(e.ours()), e.verdict or "",
            e.where.replace("|", "/"), _others_cell(e),
            "; ".join(x for x in (e.reason, e.notes) if x).replace("|", "/")]) + " |")
    return "\n".join(rows)
