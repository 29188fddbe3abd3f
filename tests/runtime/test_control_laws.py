"""computed_torque on HOMER: exact law where regular, a clear error or damped least squares where not.

Where HOMER is singular: with the nominal wheel spacing every caster is a differential drive
whose pivot can be pushed in any direction (trail rho > 0), so B = Mt^-1 Ht has rank 3 at every
caster angle (the scan below finds cond(B B^T) < 10). With one driven wheel per caster (d = 0)
each caster only pushes along c1_i through its axle; when the three lines of action meet in
the body centre (casters radial, theta_i = phi_i) no input produces a yaw acceleration, and when
they are parallel (theta_i all equal) none produces a sideways one. Those are the singular
configurations the tests drive the law into; d = 1e-6 m gives the nearly singular neighbourhood.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

import runtime
from runtime.control_laws import (
    SingularConfigurationError,
    computed_torque,
    damped_least_squares,
)
from tests.oracles import homer_thesis as ho

PHI = np.array([0.0, 2 * np.pi / 3, 4 * np.pi / 3])
SINGLE_WHEEL = {"d": 0.0}
GAINS = dict(Kp=np.array([10.0, 10.0, 12.0]), Kd=np.array([10.0, 9.0, 11.0]))


@pytest.fixture(scope="module")
def homer():
    return runtime.load("homer")


def _state(theta, params=None, seed: int = 0):
    rng = np.random.default_rng(seed)
    q = np.r_[rng.normal(size=2), rng.uniform(-np.pi, np.pi), theta]
    qd = ho.manifold_velocity(q, rng.normal(size=3) * [0.2, 0.2, 0.4], params)
    return q, qd, rng.normal(size=3) * 0.05, rng.normal(size=3) * 0.01, rng.normal(size=3) * 0.02


def _oracle_B_v(q, qd, r, e, ed, params):
    """B = Mt^-1 Ht and v = q1dd_r + Mt^-1 ft - Kp e - Kd ed from the thesis' closed forms."""
    P = ho.partitioned(q, qd, params)
    B = np.linalg.solve(P["Mt"], P["Ht"])
    v = r + np.linalg.solve(P["Mt"], P["ft"]) - GAINS["Kp"] * e - GAINS["Kd"] * ed
    return B, v


def test_nominal_geometry_has_no_singular_caster_angles(homer):
    grid = np.linspace(-np.pi, np.pi, 13)[:-1]
    Q = np.array([[0.0, 0.0, 0.4, *th] for th in itertools.product(grid, repeat=3)])
    for params in ({}, {"phi1": 0.2, "phi2": 2.3, "phi3": 4.0}):
        cond = homer.control_conditioning.batch(Q, p=homer.param_vector(params))
        assert np.all(cond >= 1 - 1e-9) and cond.max() < 10


@pytest.mark.parametrize("theta", [PHI, np.full(3, 0.7)], ids=["radial", "parallel"])
def test_single_wheel_casters_are_singular(homer, theta):
    """Independent of the runtime: B from the closed forms loses rank; the runtime reports it."""
    q, qd, *_ = _state(theta, SINGLE_WHEEL)
    B, _ = _oracle_B_v(q, qd, *np.zeros((3, 3)), SINGLE_WHEEL)
    s = np.linalg.svd(B, compute_uv=False)
    assert s[-1] < 1e-7 * s[0]
    assert not homer.control_conditioning(q, SINGLE_WHEEL) <= 1e12
    if theta is PHI:  # radial: the lines of action pass through O, no yaw authority
        assert np.abs(B[2]).max() < 1e-9 * np.abs(B).max()


def test_regular_configuration_uses_the_exact_law(homer):
    q, qd, r, e, ed = _state([0.3, -1.1, 2.0])
    u = computed_torque(homer, q, qd, r, e, ed, **GAINS)
    np.testing.assert_array_equal(u, homer.pd_control(q, qd, r, e, ed, GAINS["Kp"], GAINS["Kd"]))
    np.testing.assert_allclose(homer.forward_dynamics(q, qd, u)[:3], r - GAINS["Kp"] * e - GAINS["Kd"] * ed,
                               rtol=1e-9, atol=1e-12)
    # scalar gains broadcast to the diagonal; damping is ignored where the law is regular
    u2 = computed_torque(homer, q, qd, r, e, ed, Kp=10.0, Kd=10.0, damping=1e-3)
    np.testing.assert_array_equal(u2, homer.pd_control(q, qd, r, e, ed, np.full(3, 10.0), np.full(3, 10.0)))


@pytest.mark.parametrize("theta", [PHI, np.full(3, 0.7)], ids=["radial", "parallel"])
@pytest.mark.parametrize("d", [0.0, 1e-6], ids=["singular", "nearly-singular"])
def test_singular_configuration_raises_clearly(homer, theta, d):
    q, qd, r, e, ed = _state(theta, {"d": d})
    with pytest.raises(SingularConfigurationError) as info:
        computed_torque(homer, q, qd, r, e, ed, **GAINS, p={"d": d})
    err = info.value
    assert isinstance(err, np.linalg.LinAlgError) and isinstance(err, ValueError)
    assert not err.cond <= 1e8 and err.cond_max == 1e8 and err.model == "homer"
    np.testing.assert_array_equal(err.q, q)
    msg = str(err)
    assert "condition number of B B^T" in msg and "damping" in msg and f"{q[2]:.6g}, {q[3]:.6g}" in msg


def test_threshold_is_respected(homer):
    q, qd, r, e, ed = _state(PHI, {"d": 1e-6})
    cond = homer.control_conditioning(q, {"d": 1e-6})
    assert 1e8 < cond < 1e10
    u = computed_torque(homer, q, qd, r, e, ed, **GAINS, p={"d": 1e-6}, cond_max=10 * cond)
    np.testing.assert_array_equal(u, homer.pd_control(q, qd, r, e, ed, GAINS["Kp"], GAINS["Kd"], {"d": 1e-6}))


@pytest.mark.parametrize("theta", [PHI, np.full(3, 0.7)], ids=["radial", "parallel"])
@pytest.mark.parametrize("d", [0.0, 1e-6], ids=["singular", "nearly-singular"])
def test_damped_least_squares_at_singularity(homer, theta, d):
    params, lam = {"d": d}, 1e-3
    q, qd, r, e, ed = _state(theta, params)
    u = computed_torque(homer, q, qd, r, e, ed, **GAINS, p=params, damping=lam)
    B, v = _oracle_B_v(q, qd, r, e, ed, params)
    # normal equations of min |B u - v|^2 + lam^2 |u|^2 (6x6, not the 3x3 route of the code)
    np.testing.assert_allclose((B.T @ B + lam**2 * np.eye(6)) @ u, B.T @ v, rtol=1e-8, atol=1e-12 * np.abs(B.T @ v).max())
    assert np.linalg.norm(u) <= np.linalg.norm(v) / (2 * lam) * (1 + 1e-9)
    # the plant then accelerates as v minus the damped part: q1dd = r - Kp e - Kd ed - U diag(lam^2/(s^2+lam^2)) U^T v
    U, s, _ = np.linalg.svd(B, full_matrices=False)
    lost = U @ (lam**2 / (s**2 + lam**2) * (U.T @ v))
    np.testing.assert_allclose(homer.forward_dynamics(q, qd, u, params)[:3],
                               r - GAINS["Kp"] * e - GAINS["Kd"] * ed - lost, rtol=1e-7, atol=1e-9)


def test_damped_branch_tends_to_the_exact_law(homer):
    """Forced onto the damped branch at a regular state, a tiny damping gives the min-norm law."""
    q, qd, r, e, ed = _state([0.3, -1.1, 2.0], seed=4)
    u = computed_torque(homer, q, qd, r, e, ed, **GAINS, cond_max=1.0, damping=1e-7)
    np.testing.assert_allclose(u, homer.pd_control(q, qd, r, e, ed, GAINS["Kp"], GAINS["Kd"]), rtol=1e-8)


def test_damped_least_squares_helper():
    rng = np.random.default_rng(2)
    B, v = rng.normal(size=(3, 6)), rng.normal(size=3)
    np.testing.assert_allclose(damped_least_squares(B, v, 1e-9), np.linalg.pinv(B) @ v, rtol=1e-7)
    with pytest.raises(ValueError, match="damping"):
        damped_least_squares(B, v, 0.0)


def test_bad_inputs(homer):
    q, qd, r, e, ed = _state([0.3, -1.1, 2.0])
    with pytest.raises(ValueError, match=r"q must have shape \(6,\)"):
        computed_torque(homer, q[:5], qd, r, e, ed, **GAINS)
    with pytest.raises(ValueError, match="e contains NaN"):
        computed_torque(homer, q, qd, r, np.array([0, np.nan, 0]), ed, **GAINS)
    with pytest.raises(ValueError, match=r"Kp must have shape \(3,\)"):
        computed_torque(homer, q, qd, r, e, ed, Kp=np.ones(2), Kd=1.0)
    with pytest.raises(ValueError, match="damping"):
        computed_torque(homer, q, qd, r, e, ed, **GAINS, damping=-1.0)
    with pytest.raises(ValueError, match="cond_max"):
        computed_torque(homer, q, qd, r, e, ed, **GAINS, cond_max=np.nan)
    leonard = runtime.load("leonard")
    with pytest.raises(ValueError, match="partition"):
        computed_torque(leonard, np.zeros(3), np.zeros(3), np.zeros(2), np.zeros(2), np.zeros(2), 1.0, 1.0)
