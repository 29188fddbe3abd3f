"""The plant on a Lie group: RKMK4 with the generated integrate and lie_bracket (a free body, quaternions)."""

from __future__ import annotations

import numpy as np
import pytest

import runtime
from derive.emit import write
from derive.pipeline import derive
from runtime.plant import ConstrainedPlant
from tests.models import free_body


@pytest.fixture(scope="module")
def plant(tmp_path_factory):
    root = tmp_path_factory.mktemp("lie")
    write(derive(free_body.build(pendulum=True), samples=8), root)
    return ConstrainedPlant(runtime.load("free_body", root=root))


def _state(rng):
    quats = [x / np.linalg.norm(x) for x in rng.normal(size=(2, 4))]
    return np.concatenate([rng.normal(size=3), quats[0], quats[1], rng.normal(size=9)])


def test_the_step_is_fourth_order_on_the_group(plant):
    """Errors against a fine solution fall 16-fold per halved step (2nd-order schemes: 4-fold)."""
    rng = np.random.default_rng(0)
    z0, u, p = _state(rng), np.array([0.3, -0.2, 0.1]), {"g": 0.0}
    T = 0.4
    ref = plant.rollout(z0, np.tile(u, (1, 1)), p, Ts=T, substeps=256)["z"][-1]
    errs = []
    for n in (8, 16, 32):
        z = plant.rollout(z0, np.tile(u, (1, 1)), p, Ts=T, substeps=n)["z"][-1]
        errs.append(np.max(np.abs(plant.model.difference(ref[:plant.n_q], z[:plant.n_q]))) +
                    np.max(np.abs(z[plant.n_q:] - ref[plant.n_q:])))
    rates = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(rates > 3.6), (errs, rates)


def test_unforced_motion_keeps_energy_and_unit_quaternions(plant):
    rng = np.random.default_rng(1)
    z0 = _state(rng)
    out = plant.rollout(z0, np.zeros((200, 3)), {"g": 0.0}, Ts=0.01, substeps=2)
    E = out["energy"]
    assert np.max(np.abs(E - E[0])) < 1e-6 * E[0]  # RK4's error at this step, far above round-off
    Z = out["z"]
    for a in (3, 7):
        assert np.max(np.abs(np.linalg.norm(Z[:, a:a + 4], axis=1) - 1)) < 1e-13
