"""Tests for runtime.ahp: generic AHP properties and Leonard's Table 2.1."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from runtime import ahp

LEONARD = Path(__file__).resolve().parents[2] / "runtime" / "studies" / "leonard" / "thesis.json"


def ratio_matrix(w: np.ndarray) -> np.ndarray:
    """Perfectly consistent matrix a_ij = w_i / w_j."""
    return np.outer(w, 1.0 / w)


def random_reciprocal(rng: np.random.Generator, n: int) -> np.ndarray:
    """Random reciprocal matrix on Saaty's 1/9..9 scale."""
    scale = np.r_[1.0 / np.arange(9, 1, -1), np.arange(1, 10)]
    a = np.ones((n, n))
    for i in range(n):
        for j in range(i + 1, n):
            a[i, j] = rng.choice(scale)
            a[j, i] = 1.0 / a[i, j]
    return a


# --------------------------------------------------------------------------- generic properties
@pytest.mark.parametrize("n", [1, 2, 3, 5, 7])
@pytest.mark.parametrize("method", ["eigen", "geometric"])
def test_consistent_matrix_recovers_weights_and_cr_zero(n: int, method: str) -> None:
    rng = np.random.default_rng(n)
    w = rng.uniform(0.1, 5.0, n)
    a = ratio_matrix(w)
    np.testing.assert_allclose(ahp.priority_vector(a, method), w / w.sum(), rtol=1e-12)
    c = ahp.consistency(a)
    assert c.lambda_max == pytest.approx(n, abs=1e-10)
    assert c.ci == pytest.approx(0.0, abs=1e-10)
    assert c.cr == pytest.approx(0.0, abs=1e-10)


def test_saaty_1977_optics_example() -> None:
    # Saaty (1977), J. Math. Psych. 15: relative brightness of four chairs; published
    # eigenvector (0.61, 0.24, 0.10, 0.05) and lambda_max = 4.39.
    a = np.array([[1, 5, 6, 7], [1 / 5, 1, 4, 6], [1 / 6, 1 / 4, 1, 4], [1 / 7, 1 / 6, 1 / 4, 1]])
    np.testing.assert_allclose(ahp.priority_vector(a), [0.61, 0.24, 0.10, 0.05], atol=0.01)
    c = ahp.consistency(a)
    assert c.lambda_max == pytest.approx(4.39, abs=0.005)
    assert c.ci == pytest.approx((c.lambda_max - 4) / 3)
    assert c.cr == pytest.approx(c.ci / 0.90)
    assert c.cr > 0.10  # Saaty's own example is above the usual 10 % threshold


def test_three_by_three_closed_form() -> None:
    # For n = 3: lambda_max = 1 + c + 1/c with c = (a13 / (a12 a23))^(1/3), and the
    # eigenvector equals the normalized row geometric means (Crawford & Williams 1985).
    a12, a13, a23 = 3.0, 1.0 / 2.0, 1.0 / 4.0
    a = np.array([[1, a12, a13], [1 / a12, 1, a23], [1 / a13, 1 / a23, 1]])
    c = (a13 / (a12 * a23)) ** (1.0 / 3.0)
    lam, w = ahp.principal_eigen(a)
    assert lam == pytest.approx(1 + c + 1 / c, rel=1e-12)
    np.testing.assert_allclose(w, ahp.priority_vector(a, "geometric"), rtol=1e-12)
    assert ahp.consistency(a).cr == pytest.approx((lam - 3) / 2 / 0.58, rel=1e-12)


def test_eigenvector_matches_power_iteration() -> None:
    rng = np.random.default_rng(7)
    a = random_reciprocal(rng, 6)
    x = np.ones(6)
    for _ in range(500):  # independent route: power iteration on the positive matrix
        x = a @ x
        x /= x.sum()
    lam, w = ahp.principal_eigen(a)
    np.testing.assert_allclose(w, x, rtol=1e-10)
    np.testing.assert_allclose(a @ w, lam * w, rtol=1e-10)
    assert lam > 6.0  # a random matrix is inconsistent: lambda_max > n strictly


def test_random_matrices_mean_ci_near_random_index() -> None:
    # Monte Carlo: RI(n) is the mean CI of random reciprocal matrices on the 17-value scale.
    # Large modern samples (Alonso & Lamata 2006) give 0.5245 / 0.8815 / 1.1086 for n = 3/4/5;
    # Saaty's early table (0.58 / 0.90 / 1.12) is within 0.06 of them.
    rng = np.random.default_rng(0)
    for n, modern in ((3, 0.5245), (4, 0.8815), (5, 1.1086)):
        ci = np.array([ahp.consistency(random_reciprocal(rng, n)).ci for _ in range(4000)])
        assert ci.mean() == pytest.approx(modern, abs=4 * ci.std() / np.sqrt(ci.size))
        assert ci.mean() == pytest.approx(ahp.RANDOM_INDEX[n], abs=0.06)


def test_cyclic_judgments_are_flagged_inconsistent() -> None:
    a = np.array([[1, 9, 1 / 9], [1 / 9, 1, 9], [9, 1 / 9, 1]])  # A >> B >> C >> A
    np.testing.assert_allclose(ahp.priority_vector(a), np.full(3, 1 / 3), rtol=1e-12)
    assert ahp.consistency(a).cr > 1.0


def test_reciprocal_matrix_from_pairs() -> None:
    m = ahp.reciprocal_matrix(["a", "b", "c"], [("a", "b", 2), ("c", "a", 4), ("b", "c", 0.5)])
    np.testing.assert_allclose(m, [[1, 2, 0.25], [0.5, 1, 0.5], [4, 2, 1]])


@pytest.mark.parametrize("pairs, match", [
    ([("a", "b", 2)], "missing judgment"),
    ([("a", "b", 2), ("b", "a", 3), ("a", "c", 1), ("b", "c", 1)], "given twice"),
    ([("a", "x", 2)], "unknown element"),
    ([("a", "b", -1)], "invalid judgment"),
    ([("a", "a", 2)], "invalid judgment"),
    ([("a", "b")], "not \\(a, b, value\\)"),
])
def test_reciprocal_matrix_errors(pairs: list, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        ahp.reciprocal_matrix(["a", "b", "c"], pairs)


@pytest.mark.parametrize("a, match", [
    (np.ones((2, 3)), "square"),
    (np.ones((0, 0)), "square"),
    (np.array([[1.0, np.nan], [1.0, 1.0]]), "NaN"),
    (np.array([[1.0, 0.0], [np.inf, 1.0]]), "NaN or Inf"),
    (np.array([[1.0, -2.0], [-0.5, 1.0]]), "positive"),
    (np.array([[1.0, 2.0], [2.0, 1.0]]), "reciprocal"),
])
def test_check_pairwise_errors(a: np.ndarray, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        ahp.priority_vector(a)


def test_bad_method_mode_and_ri() -> None:
    with pytest.raises(ValueError, match="unknown method"):
        ahp.priority_vector(np.eye(1), "mean")
    with pytest.raises(ValueError, match="no random index"):
        ahp.consistency(ratio_matrix(np.arange(1.0, 12.0)))
    with pytest.raises(ValueError, match="unknown mode"):
        ahp.synthesize({"c": 1.0}, {"x": {"c": 1.0}}, mode="sum")
    with pytest.raises(ValueError, match="no score"):
        ahp.synthesize({"c": 1.0, "d": 0.0}, {"x": {"c": 1.0}})
    with pytest.raises(ValueError, match="need a judgment matrix"):
        ahp.Node("r", (ahp.Node("a"), ahp.Node("b")))
    with pytest.raises(ValueError, match="expected"):
        ahp.Node("r", (ahp.Node("a"), ahp.Node("b")), np.ones((3, 3)))
    with pytest.raises(ValueError, match="not unique"):
        ahp.global_weights(ahp.Node("r", (ahp.Node("a"), ahp.Node("a")), np.ones((2, 2))))


def test_hierarchy_weights_are_path_products() -> None:
    rng = np.random.default_rng(3)
    top = random_reciprocal(rng, 3)
    sub = random_reciprocal(rng, 4)
    root = ahp.Node("goal", (
        ahp.Node("A", tuple(ahp.Node(f"a{k}") for k in range(4)), sub),
        ahp.Node("B", (ahp.Node("b0"),)),
        ahp.Node("C"),
    ), top)
    gw = ahp.global_weights(root)
    wt, ws = ahp.priority_vector(top), ahp.priority_vector(sub)
    np.testing.assert_allclose([gw["A"], gw["B"], gw["C"]], wt, rtol=1e-12)
    np.testing.assert_allclose([gw[f"a{k}"] for k in range(4)], wt[0] * ws, rtol=1e-12)
    assert gw["b0"] == pytest.approx(wt[1])
    lw = ahp.leaf_weights(root)
    assert list(lw) == ["a0", "a1", "a2", "a3", "b0", "C"]
    assert sum(lw.values()) == pytest.approx(1.0)


def test_distributive_synthesis_equals_eigenvectors_of_ratio_matrices() -> None:
    # Independent route: compare the alternatives pairwise on each criterion with the
    # ratio matrix s_i / s_j, take its eigenvector, weight and sum (relative AHP).
    rng = np.random.default_rng(11)
    weights = dict(zip("pqrs", rng.dirichlet(np.ones(4))))
    scores = {alt: {c: float(rng.integers(1, 10)) for c in weights} for alt in ("x", "y", "z")}
    res = ahp.synthesize(weights, scores, mode="distributive")
    alts = list(scores)
    expect = np.zeros(3)
    for c, w in weights.items():
        s = np.array([scores[a][c] for a in alts])
        expect += w * ahp.priority_vector(ratio_matrix(s))
    np.testing.assert_allclose([res.overall[a] for a in alts], expect, rtol=1e-12)
    ideal = ahp.synthesize(weights, scores, mode="ideal")
    manual = {a: sum(w * scores[a][c] / max(scores[b][c] for b in alts)
                     for c, w in weights.items()) for a in alts}
    np.testing.assert_allclose([ideal.goodness[a] for a in alts], [manual[a] for a in alts])


# --------------------------------------------------------------------------- Leonard Table 2.1
@pytest.fixture(scope="module")
def leonard() -> dict:
    with LEONARD.open(encoding="utf-8") as fh:
        return json.load(fh)


@pytest.fixture(scope="module")
def printed(leonard: dict) -> dict[str, float]:
    return {e["id"]: e["value"] for e in leonard["entries"] if e["id"].startswith("ahp.")}


def test_table2_1_judgments_consistent(leonard: dict) -> None:
    root = ahp.Node.from_dict(leonard["ahp"]["hierarchy"])
    crs = ahp.hierarchy_consistency(root)
    assert set(crs) == {"design", "dyn_ctrl", "mechanics", "cost"}
    assert all(c.cr == pytest.approx(0.0, abs=1e-12) for c in crs.values())


def test_table2_1_geomean_and_local_priorities(leonard: dict, printed: dict) -> None:
    root = ahp.Node.from_dict(leonard["ahp"]["hierarchy"])
    nodes = {n.name: n for n in root.walk()}
    groups = {"design": "ahp.level2", "dyn_ctrl": "ahp.level3.dyn_ctrl",
              "mechanics": "ahp.level3.mechanics", "cost": "ahp.level3.cost"}
    for name, prefix in groups.items():
        node = nodes[name]
        geo = np.exp(np.log(node.judgments).mean(axis=1))  # spreadsheet 'Priority' column
        loc = node.local_priorities("eigen")
        for k, child in enumerate(node.children):
            assert geo[k] == pytest.approx(printed[f"{prefix}.geomean.{child.name}"], abs=5e-4)
            assert loc[k] == pytest.approx(printed[f"{prefix}.local.{child.name}"], abs=5e-4)


def test_table2_1_global_weights(leonard: dict, printed: dict) -> None:
    root = ahp.Node.from_dict(leonard["ahp"]["hierarchy"])
    lw = ahp.leaf_weights(root)
    assert len(lw) == 7
    for name, w in lw.items():
        assert w == pytest.approx(printed[f"ahp.level3.global.{name}"], abs=5e-4)


def test_table2_1_overall(leonard: dict, printed: dict) -> None:
    d = leonard["ahp"]
    lw = ahp.leaf_weights(ahp.Node.from_dict(d["hierarchy"]))
    res = ahp.synthesize(lw, d["ratings"], mode=d["synthesis"]["value"])
    for alt in d["alternatives"]:
        assert res.goodness[alt] == pytest.approx(printed[f"ahp.goodness.{alt}"], abs=5e-4)
        assert res.overall[alt] == pytest.approx(printed[f"ahp.{alt}"], abs=5e-4)
    assert res.overall["differential"] == pytest.approx(0.676, abs=5e-4)
    # "the differential drive looks twice as good as the car-like type" (line 178)
    assert res.goodness["differential"] / res.goodness["car_like"] == pytest.approx(2.09, abs=0.01)


def test_table2_1_needs_raw_synthesis(leonard: dict) -> None:
    # Normalizing each criterion's ratings first (classic relative AHP) does not give 0.324:
    # the thesis combined the raw 1-9 ratings.
    d = leonard["ahp"]
    lw = ahp.leaf_weights(ahp.Node.from_dict(d["hierarchy"]))
    dist = ahp.synthesize(lw, d["ratings"], mode="distributive").overall["car_like"]
    ideal = ahp.synthesize(lw, d["ratings"], mode="ideal").overall["car_like"]
    assert dist == pytest.approx(0.303, abs=5e-4)
    assert ideal == pytest.approx(0.313, abs=5e-4)
    assert abs(dist - 0.324) > 0.01 and abs(ideal - 0.324) > 0.01
