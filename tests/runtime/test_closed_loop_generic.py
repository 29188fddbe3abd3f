"""The compiled computed-torque closed loop on a model that is not HOMER: a planar double
pendulum built in the test, unconstrained, torque on the first link only, the first angle
tracked (q1 = [th1]) and the second link free (q2 = [th2], an unactuated independent speed).

Checks that can fail: the compiled loop equals the step-by-step Python loop (the assembly of
delay line, law and plant), the tracking error obeys the computed-torque error dynamics
e'' + Kd e' + Kp e = 0 (sampled: the error of a well-resolved loop decays like the continuous
one), and a partition that does not put the tracked coordinate first is refused.
"""

from __future__ import annotations

import numpy as np
import pytest

import runtime
from derive.emit import write
from derive.model import Partition
from derive.pipeline import derive
from runtime.closed_loop import ClosedLoop, Run
from tests.derive.test_generality import pendulum

TS = 0.002
KP, KD = 25.0, 10.0  # critically damped: e(t) = (e0 + (5 e0) t) exp(-5 t) from rest


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    root = tmp_path_factory.mktemp("chain")
    write(derive(pendulum(2), samples=12), root)
    return runtime.load("pendulum2", root=root)


def _reference(K: int, th1: float) -> np.ndarray:
    return np.tile([th1, 0.0, 0.0], (K, 1))  # [q1r, q1dr, q1ddr]: hold th1


def _step_response(loop: ClosedLoop, Ts: float, e0: float = 0.1):
    K = int(round(3.0 / Ts))
    q0 = np.array([-np.pi / 2 + e0, -np.pi / 2])  # hanging, first link e0 off the reference
    ref = _reference(K, -np.pi / 2)
    res = loop.simulate(q0, ref, [Run(Kp=KP, Kd=KD)], Ts=Ts, trace=True, workspace=10.0)
    t = res.trace["t"]
    exact = (e0 + 5 * e0 * t) * np.exp(-5 * t)
    return res, q0, ref, np.abs(res.trace["e"][0, :, 0] - exact).max()


def test_compiled_loop_equals_the_python_loop_and_tracks(chain):
    loop = ClosedLoop(chain, substeps=2, max_latency_steps=2, law="pd", backend="sx", threads=1)
    res, q0, ref, dev_2ms = _step_response(loop, 0.002)
    py = loop.simulate_python(q0, ref, Run(Kp=KP, Kd=KD), Ts=0.002)
    e_c, e_py = res.trace["e"][0, :, 0], py.extra["e"][:, 0]
    assert np.abs(e_c - e_py).max() <= 1e-12 * 0.1 * len(e_c)  # same arithmetic, round-off over K steps
    assert not res.diverged[0]
    # the free link swings (the loop is not trivially decoupled) ...
    assert np.ptp(res.trace["q"][0, :, 1]) > 1.0
    # ... and the tracked error follows the continuous computed-torque error dynamics up to the
    # sample-and-hold of the law: a first-order effect in Ts, so halving Ts halves the deviation
    _, _, _, dev_1ms = _step_response(loop, 0.001)
    assert 1.8 < dev_2ms / dev_1ms < 2.2
    assert dev_1ms < 0.02 * 0.1


def test_latency_and_noise_are_the_same_in_both_loops(chain):
    loop = ClosedLoop(chain, substeps=2, max_latency_steps=3, law="pid", backend="sx", threads=1)
    K = 300
    q0 = np.array([-np.pi / 2 + 0.05, -np.pi / 2 + 0.02])
    run = Run(Kp=KP, Kd=KD, Ki=0.01, sigma=[1e-3, 1e-2], seed=7, latency_steps=2)
    res = loop.simulate(q0, _reference(K, -np.pi / 2), [run], Ts=TS, trace=True, workspace=10.0)
    py = loop.simulate_python(q0, _reference(K, -np.pi / 2), run, Ts=TS)
    np.testing.assert_allclose(res.trace["u"][0], py.u, rtol=0, atol=1e-10 * np.abs(py.u).max())


def test_tracked_coordinates_must_come_first(tmp_path):
    md = pendulum(2)
    md.partition = Partition(q1=[md.q[1]], q2=[md.q[0]])
    write(derive(md, samples=12), tmp_path)
    with pytest.raises(ValueError, match="tracked coordinates first"):
        ClosedLoop(runtime.load("pendulum2", root=tmp_path), backend="sx")


def test_python_loop_refuses_a_singular_configuration(chain, monkeypatch):
    """The reference loop's PD law is the guarded one: where B B^T is singular it raises
    (here forced by a conditioning above any threshold), instead of returning a huge input."""
    from runtime.control_laws import SingularConfigurationError

    loop = ClosedLoop(chain, substeps=1, max_latency_steps=0, law="pd", backend="sx", threads=1)
    monkeypatch.setattr(type(chain.control_conditioning), "__call__", lambda self, *a, **k: 1e30)
    with pytest.raises(SingularConfigurationError, match="singular at q"):
        loop.simulate_python([-1.0, -1.0], _reference(3, -1.0), Run(Kp=KP, Kd=KD), Ts=TS)
