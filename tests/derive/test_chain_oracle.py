"""The spatial n-link chain derived and emitted by eomc against Pinocchio (an independent oracle).

Mass matrix vs ``pin.crba``, forward dynamics vs ``pin.aba``, and (when emitted) inverse dynamics
vs ``pin.rnea`` and generalized gravity vs ``pin.computeGeneralizedGravity``, at random states,
through the emitted files as the runtime loads them.

Tolerances follow from conditioning. M, tau and g are sums of products of the inputs, evaluated
forwards: their error is a few ulps of their norm (``RTOL_FORWARD``). qdd solves M qdd = tau - h,
so its relative error is bounded by cond(M) times the relative errors of M and of tau - h, each a
few ulps: ``C_SOLVE * eps * cond(M)`` with a small ``C_SOLVE`` (the worst ratio seen, over 40
states at each of n = 2, 5, 12, 20, is about 4).
"""

from __future__ import annotations

import numpy as np
import pytest

pin = pytest.importorskip("pinocchio")

import runtime  # noqa: E402
from derive.crosscheck import CrossCheckError  # noqa: E402
from derive.emit import write  # noqa: E402
from derive.pipeline import derive  # noqa: E402
from tests.models import chain  # noqa: E402
from tests.oracles.pinocchio_chain import from_links, pinocchio_model  # noqa: E402

EPS = np.finfo(float).eps
RTOL_FORWARD = 1e-13
C_SOLVE = 50.0
STATES = 8
OTHER_SEED = 7  # the symbolic chain is evaluated at another draw's numbers, Pinocchio built from those


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    """Derive, emit and load a chain once per (n, symbolic) in this module."""
    root = tmp_path_factory.mktemp("chains")
    cache: dict = {}

    def get(n: int, symbolic: bool = False):
        if (n, symbolic) not in cache:
            md = chain.build(n, symbolic=symbolic)
            cache[n, symbolic] = runtime.load(write(derive(md), root).name, root=root)
        return cache[n, symbolic]

    return get


def relative(model: str, pair: str, ours: np.ndarray, theirs: np.ndarray, tol: float, where: str = "") -> float:
    """Relative residual ||ours - theirs|| / ||theirs||; an AssertionError naming model, pair and residual above tol."""
    r = float(np.linalg.norm(ours - theirs) / np.linalg.norm(theirs))
    if not r <= tol:
        raise AssertionError(f"model {model!r}: {pair} disagree{where}, relative residual {r:.2e} > {tol:.1e}")
    return r


def states(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    for _ in range(STATES):
        yield rng.uniform(-np.pi, np.pi, n), rng.normal(size=n), rng.normal(scale=5.0, size=n), rng.normal(size=n)


def crba(pm, data, q) -> np.ndarray:
    M = pin.crba(pm, data, q)
    return np.triu(M) + np.triu(M, 1).T  # Pinocchio fills the upper triangle


def compare(ours, pm, p=None) -> dict[str, float]:
    """Every emitted function Pinocchio has a counterpart for, at random states; worst residuals."""
    data, name, n = pm.createData(), ours.name, pm.nq
    worst: dict[str, float] = {}

    def keep(key: str, r: float) -> None:
        worst[key] = max(worst.get(key, 0.0), r)

    for k, (q, qd, tau, qdd) in enumerate(states(n)):
        at = f" at state {k} (q = {np.array2string(q, precision=3)})"
        M = crba(pm, data, q)
        keep("M", relative(name, "mass_matrix~pin.crba", ours.mass_matrix(q, p), M, RTOL_FORWARD, at))
        tol = C_SOLVE * EPS * np.linalg.cond(M)
        keep("qdd/(eps cond M)", relative(name, "forward_dynamics~pin.aba", ours.forward_dynamics(q, qd, tau, p),
                                          pin.aba(pm, data, q, qd, tau), tol, at) / (EPS * np.linalg.cond(M)))
        if "inverse_dynamics" in ours.functions:
            keep("tau", relative(name, "inverse_dynamics~pin.rnea", ours.inverse_dynamics(q, qd, qdd, p),
                                 pin.rnea(pm, data, q, qd, qdd), RTOL_FORWARD, at))
        if "generalized_gravity" in ours.functions:
            keep("g", relative(name, "generalized_gravity~pin.computeGeneralizedGravity",
                               ours.generalized_gravity(q, p), pin.computeGeneralizedGravity(pm, data, q),
                               RTOL_FORWARD, at))
    return worst


def test_the_two_chains_agree_at_q_zero(generated):
    """Same geometry and conventions at the reference configuration (every frame parallel to N)."""
    n = 5
    pm = pinocchio_model(n)
    q = np.zeros(n)
    ours = generated(n)
    relative(ours.name, "mass_matrix~pin.crba", ours.mass_matrix(q), crba(pm, pm.createData(), q), RTOL_FORWARD)
    # gravity alone, no torque: a check of the gravity direction and of the mass-centre offsets
    relative(ours.name, "forward_dynamics~pin.aba", ours.forward_dynamics(q, q, q),
             pin.aba(pm, pm.createData(), q, q, q), C_SOLVE * EPS * np.linalg.cond(crba(pm, pm.createData(), q)))


def test_chain_numbers_are_physical():
    for lk in chain.links(12):
        assert 0.1 <= np.linalg.norm(lk.offset) <= 0.5 and np.all(lk.offset != 0) and np.all(lk.com != 0)
        assert 0.5 <= lk.mass <= 5.0
        I = lk.inertia
        assert np.all(I != 0) and np.allclose(I, I.T)
        e = np.linalg.eigvalsh(I)
        assert e[0] > 0 and e[0] + e[1] >= e[2]


@pytest.mark.parametrize("n", [2, 5, 12])
def test_chain_equals_pinocchio(generated, n):
    worst = compare(generated(n), pinocchio_model(n))
    assert set(worst) >= {"M", "qdd/(eps cond M)"}


@pytest.mark.parametrize("n", [2, 5])
def test_symbolic_chain_at_other_numbers_equals_pinocchio(generated, n):
    """Parameters are the model's: evaluated at another draw's numbers it is that draw's chain."""
    other = chain.links(n, seed=OTHER_SEED)
    ours = generated(n, symbolic=True)
    vals = chain.parameter_values(other, g=9.5)
    assert sorted(vals) == sorted(ours.param_names)
    compare(ours, from_links(other, g=9.5), p=vals)


@pytest.mark.parametrize("function", ["inverse_dynamics", "generalized_gravity"])
def test_recursive_functions_are_emitted_and_checked(generated, function):
    """inverse_dynamics and generalized_gravity are compared in :func:`compare` when they exist."""
    ours = generated(2)
    if function not in ours.functions:
        pytest.skip(f"{function} is not emitted (have: {', '.join(ours.functions)})")
    key = {"inverse_dynamics": "tau", "generalized_gravity": "g"}[function]
    assert key in compare(ours, pinocchio_model(2))


@pytest.mark.slow
@pytest.mark.parametrize("n", [20])
def test_long_chain_equals_pinocchio(generated, n):
    compare(generated(n), pinocchio_model(n))


def test_crosscheck_fails_a_chain_whose_joint_axis_disagrees_with_its_kinematics():
    """Newton-Euler reads the joint axis, Lagrange and Kane the kinematics: a wrong axis is caught."""
    md = chain.build(3)
    j = md.joints[1]
    other = next(f for f in "yz" if getattr(md.bodies[0].frame, f) != j.axis)
    j.axis = getattr(md.bodies[0].frame, other)
    with pytest.raises(CrossCheckError, match=r"model 'chain3'.*newton_euler.*relative residual"):
        derive(md, samples=20)


def test_pinocchio_fails_a_chain_without_reaction_torques(tmp_path):
    """A load error every method shares (no reaction of the joint torques on the parent) passes the
    internal cross-check, and the oracle names the model, the pair and the residual."""
    md = chain.build(3)
    md.name = "chain3_no_reaction"
    md.loads = [ld for ld in md.loads if ld.body == f"link{_joint_of(md, ld)}"]  # drop each load on link i-1
    ours = runtime.load(write(derive(md), tmp_path).name, root=tmp_path)
    with pytest.raises(AssertionError, match=r"model 'chain3_no_reaction': forward_dynamics~pin.aba disagree at "
                                             r"state 0 .*relative residual"):
        compare(ours, pinocchio_model(3))


def _joint_of(md, load) -> int:
    """The joint whose torque ``tau<i>`` a load applies."""
    (tau,) = load.vector.to_matrix(md.inertial).free_symbols & set(md.inputs)
    return int(tau.name.removeprefix("tau"))
