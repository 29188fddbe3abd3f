"""Parameter domains as one emitted function the runtime evaluates when the parameters change.

``parameter_domain(p) -> (inside, margins, inertia)``: ``inside`` is 1 when every margin
holds; each margin is >= 0 (> 0 when strict) inside the domain. Margins, in order:

* each bounded end of a parameter's interval: ``p - lo`` or ``hi - p``;
* each body's mass (> 0), an expression in the parameters; >= 0 for a body massless at the
  defaults (a frame between joints, :meth:`derive.model.Model.massless`);
* each body's central inertia: physical when ``S = tr(I)/2 E - I`` (the second moment of the
  mass distribution, ``int r r^T dm``) is positive semi-definite, which holds exactly when
  ``I`` is positive semi-definite and its principal moments obey the triangle inequality
  (the eigenvalues of ``S`` are ``(I_j + I_k - I_i) / 2``). The margins are the seven
  principal minors of ``S / tr(S)`` (dimensionless; ``>= 0`` is positive semi-definiteness)
  shifted by :data:`derive.model.INERTIA_TOL` so that a thin disc given exactly
  (``I_axle = 2 I_diameter``) is not rejected by rounding. A planar inertia (only ``I_zz``
  given) needs ``I_zz >= 0``.

One compiled function, rather than checks the runtime would rebuild from the manifest: the
inertia conditions are polynomials in expressions of the parameters (Leonard's inertia is
``m (L^2 + W^2) / 12``), which the runtime cannot form without SymPy, and one call of a
small compiled function is cheaper than a handful of numpy reductions. ``inertia`` (the
bodies' 3 x 3 inertias side by side, in the order of the manifest) lets an error message
give the principal moments.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import casadi as ca
import sympy as sp

from .model import INERTIA_TOL, Model, Parameter, domain_text, is_planar_inertia
from .sym2casadi import SympyToCasADi

FUNCTION = "parameter_domain"


@dataclass(frozen=True)
class Margin:
    """One condition: ``kind`` parameter (``name`` its name), mass or inertia (``name`` the body)."""

    kind: str
    name: str
    strict: bool
    parameters: tuple[str, ...]
    what: str  # "lower"/"upper" for a parameter, the principal minor for an inertia ("zz": planar)

    def entry(self) -> dict:
        return {"kind": self.kind, "name": self.name, "what": self.what, "strict": self.strict,
                "parameters": list(self.parameters)}


def _names(expr) -> tuple[str, ...]:
    return tuple(sorted(s.name for s in sp.sympify(expr).free_symbols))


def build(md: Model, p: ca.SX) -> tuple[ca.Function, list[Margin], list[str]]:
    """The domain function of ``md`` on the parameter symbols ``p``, its margins and the bodies
    whose inertias it returns."""
    conv = SympyToCasADi({s: p[i] for i, s in enumerate(md.param_symbols)})
    values: list = []
    margins: list[Margin] = []
    for i, par in enumerate(md.parameters):
        dom = par.domain
        if dom.left != -sp.oo:
            values.append(p[i] - float(dom.left))
            margins.append(Margin("parameter", par.name, bool(dom.left_open), (par.name,), "lower"))
        if dom.right != sp.oo:
            values.append(float(dom.right) - p[i])
            margins.append(Margin("parameter", par.name, bool(dom.right_open), (par.name,), "upper"))
    bodies = [(b, md.inertia_matrix(b)) for b in md.bodies]
    bodies = [(b, I) for b, I in bodies if I is not None]
    converted = conv.matrices([sp.Matrix([b.mass for b in md.bodies])] + [I for _, I in bodies]) if md.bodies else []
    for b, mass in zip(md.bodies, ca.vertsplit(converted[0]) if md.bodies else []):
        values.append(mass)
        margins.append(Margin("mass", b.name, not md.massless(b), _names(b.mass), "mass"))
    inertias = converted[1:]
    for (b, I_sym), I in zip(bodies, inertias):
        used = _names(I_sym)
        if is_planar_inertia(I_sym):
            values.append(I[2, 2])
            margins.append(Margin("inertia", b.name, False, used, "zz"))
            continue
        S = ca.trace(I) / 2 * ca.SX.eye(3) - I
        S = S / ca.fmax(ca.trace(S), ca.DM(2.2250738585072014e-308))
        for k in (1, 2, 3):
            for rows in combinations(range(3), k):
                values.append(ca.det(S[list(rows), list(rows)]) + INERTIA_TOL)
                margins.append(Margin("inertia", b.name, False, used, "".join("xyz"[r] for r in rows)))
    m = ca.vertcat(*values) if values else ca.SX(0, 1)
    conds = [m[k] > 0 if mg.strict else m[k] >= 0 for k, mg in enumerate(margins)]
    inside = ca.logic_all(ca.vertcat(*conds)) if conds else ca.SX(1)
    stacked = ca.horzcat(*inertias) if inertias else ca.SX(3, 0)
    f = ca.Function(FUNCTION, [p], [inside, m, ca.densify(stacked)], ["p"], ["inside", "margins", "inertia"],
                    {"cse": True})
    return f, margins, [b.name for b, _ in bodies]


def manifest_entry(margins: list[Margin], bodies: list[str]) -> dict:
    """The manifest's description of the domain function's outputs."""
    return {"function": FUNCTION, "margins": [mg.entry() for mg in margins], "inertia_bodies": bodies}


def parameter_entry(par: Parameter) -> dict:
    """A parameter's manifest entry: name, default, unit, doc and domain (interval notation)."""
    return {"name": par.name, "default": par.default, "unit": par.unit, "doc": par.doc,
            "domain": domain_text(par.domain)}
