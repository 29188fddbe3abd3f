"""Bad model descriptions fail with errors that say what and where; generated/ is untouched."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import sympy as sp

from derive.model import Model, ModelError, T
from derive.pipeline import derive

REPO = Path(__file__).resolve().parents[2]


def cart(mass: float = 2.0, izz=None, constraints: int = 1, extra_symbol: bool = False) -> Model:
    """A one-body planar vehicle, broken on request."""
    md = Model("cart")
    m = md.parameter("m", mass, "kg", "mass")
    a = md.parameter("a", 0.3, "m", "axle offset")
    x, y, th = md.coordinates("x y th")
    md.independent_speeds = [y.diff(T), th.diff(T)][: 3 - constraints]
    N, O = md.inertial_frame("N")
    B = N.orientnew("B", "Axis", [th, N.z])
    G = O.locatenew("G", x * N.x + y * N.y)
    md.body("body", G, B, m, izz=m * a**2 if izz is None else izz)
    axle = G.locatenew("A", a * B.x)
    for k in range(constraints):
        md.no_slip(f"c{k}", axle if k == 0 else G, B.y if k == 0 else B.x, "body")
    (F,) = md.input("F")
    ghost = sp.Symbol("k_ghost") if extra_symbol else 1
    md.force(G, ghost * F * B.x, "body")
    return md


def test_a_good_cart_derives():
    d = derive(cart(), samples=20)
    assert max(r.residual for r in d.residuals) < 1e-10


def test_undefined_symbol_is_named():
    with pytest.raises(ModelError, match=r"model 'cart'.*load on body 'body'.*undefined symbol\(s\) k_ghost"):
        cart(extra_symbol=True).validate()


def test_more_constraints_than_speeds():
    with pytest.raises(ModelError, match=r"model 'cart': 3 constraints for 3 speeds"):
        cart(constraints=3).validate()


def test_negative_mass():
    with pytest.raises(ModelError, match=r"body 'body' has a negative mass -1.0"):
        cart(mass=-1.0).validate()


def test_singular_mass_matrix():
    # no rotational inertia and the mass centre on the axle: the heading carries no inertia
    md = cart(izz=0)
    md.parameters[1] = type(md.parameters[1])(md.parameters[1].symbol, 0.0, "m", "axle offset")
    with pytest.raises(ModelError, match=r"model 'cart': the mass matrix is singular"):
        derive(md, samples=20)


def test_failing_model_fails_make_models_and_keeps_generated(tmp_path):
    """`python -m derive` on a broken model exits non-zero with the reason and writes nothing."""
    models = REPO / "derive" / "models"
    bad = models / "zz_broken_test_model.py"
    bad.write_text("from tests.derive.test_bad_models import cart\n\ndef build():\n    return cart(mass=-1.0)\n")
    try:
        res = subprocess.run([sys.executable, "-m", "derive", "zz_broken_test_model", "--out", str(tmp_path)],
                             cwd=REPO, capture_output=True, text=True)
    finally:
        bad.unlink()
    assert res.returncode == 1
    assert "negative mass" in res.stderr and "left unchanged" in res.stderr
    assert not any(tmp_path.iterdir())


def test_undefined_symbol_in_a_frame_orientation_is_named():
    md = cart()
    th = md.q[2]
    C = md.bodies[0].frame.orientnew("C", "Axis", [th + sp.Symbol("k_tilt"), md.inertial.z])
    md.force(md.bodies[0].masscenter, md.inputs[0] * C.x, "body")
    with pytest.raises(ModelError, match=r"model 'cart'.*orientation of frame C relative to B.*undefined symbol\(s\) "
                                         r"k_tilt"):
        md.validate()


def test_undefined_symbol_in_a_point_offset_is_named():
    md = cart()
    G = md.bodies[0].masscenter
    P = G.locatenew("P", sp.Symbol("k_arm") * md.bodies[0].frame.x)
    md.force(P, md.inputs[0] * md.inertial.x, "body")
    with pytest.raises(ModelError, match=r"model 'cart'.*offset of point P from G.*undefined symbol\(s\) k_arm"):
        md.validate()


def test_derivation_validates_once(monkeypatch):
    from derive.model import Model as M
    from derive.pipeline import load_model

    calls = []
    original = M.validate
    monkeypatch.setattr(M, "validate", lambda self: (calls.append(self.name), original(self))[1])
    derive(load_model("leonard"), samples=20)
    assert calls == ["leonard"]


def test_default_outside_its_domain_is_named():
    md = cart()
    md.parameter("c", -0.2, "N s/m", "drag coefficient", domain="nonnegative")
    with pytest.raises(ModelError, match=r"model 'cart': parameter 'c' default -0.2 N s/m lies outside its domain "
                                         r"\[0, inf\)"):
        md.validate()
    md = cart()
    md.parameter("e", 1.5, "1", "restitution", domain=(0, 1))
    with pytest.raises(ModelError, match=r"parameter 'e' default 1.5 1 lies outside its domain \[0, 1\]"):
        md.validate()
    md = cart()
    md.parameter("e", 0.0, "1", "efficiency", domain=sp.Interval.Lopen(0, 1))
    with pytest.raises(ModelError, match=r"parameter 'e' default 0 1 lies outside its domain \(0, 1\]"):
        md.validate()


def test_unknown_domain_is_refused():
    with pytest.raises(ModelError, match=r"model 'cart': parameter 'c': parameter domain 'postive' is not one of "
                                         r"real, positive, nonnegative"):
        cart().parameter("c", 1.0, "N s/m", "drag", domain="postive")
    with pytest.raises(ModelError, match=r"must be an interval of the reals"):
        cart().parameter("c", 1.0, "N s/m", "drag", domain=sp.FiniteSet(1, 2))


def test_inertia_entries_are_keyword_only_in_sympys_order():
    """md.body(name, G, frame, m, ixx, ...) positionally would risk mistaking izz for ixx (the
    order used to start with izz): the entries are keywords, as SymPy's inertia() orders them."""
    import inspect

    md = cart()
    params = inspect.signature(md.body).parameters
    entries = ["ixx", "iyy", "izz", "ixy", "iyz", "izx"]
    assert [n for n in params if n in entries] == entries
    assert all(params[n].kind is inspect.Parameter.KEYWORD_ONLY for n in entries)
    b = md.bodies[0]
    with pytest.raises(TypeError):
        md.body("other", b.masscenter, b.frame, 1.0, 0.2)  # type: ignore[misc]


def test_units_must_match_the_names():
    from derive.model import Model, ModelError

    md = Model("units")
    with pytest.raises(ModelError, match="coordinates 'x y': 1 units for 2 names"):
        md.coordinates("x y", units="m")
    with pytest.raises(ModelError, match="inputs 'F': 2 units for 1 names"):
        md.input("F", units=["N", "N"])
