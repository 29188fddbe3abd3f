"""Linear time-varying MPC on OSQP, real-time-iteration style.

The plant is a CasADi ``Function`` ``f(x, u) -> xdot`` (continuous time) or
``F(x, u) -> x_next`` (discrete step), with parameters already bound. At every
step the controller

1. picks the linearization points: the previous accepted plan shifted by one
   stage with the measured state as its first point (real-time iteration, the
   default), or the reference window itself (classical LTV MPC; on a
   reference along which the model is time-invariant, e.g. a straight line at
   constant speed, the stage matrices then repeat bit for bit and the matrix
   update and OSQP refactorization are skipped);
2. makes ONE call of a compiled CasADi function (the stage linearization mapped
   over the horizon, evaluated through ``Function.buffer`` so no argument
   conversion happens) that returns every stage's ``A_k``, ``B_k``, ``c_k`` and
   the linearized constraint rows;
3. scatters those values into the CSC data array of the QP constraint matrix
   through positions computed once at setup (only the structural nonzeros of
   the stage matrices, as CasADi proves them, are in the pattern), updates
   ``q``, ``l``, ``u`` and ``Ax`` of the OSQP problem in place (the pattern
   never changes, so OSQP keeps its symbolic factorization; the
   equilibration is fixed at setup, see ``MPCSettings.equilibration``), warm
   starts from the shifted previous primal/dual solution and solves;
4. returns the first move, or a documented fallback when OSQP did not solve.

QP (variables ``z = [x_0, ..., x_N, u_0, ..., u_{N-1}]``)::

    min  sum_{k<N} |x_k - xr_k|_Q^2 + |u_k - ur_k|_R^2  +  |x_N - xr_N|_P^2
    s.t. x_0 = x_measured
         x_{k+1} = A_k x_k + B_k u_k + c_k                     k = 0..N-1
         u_min <= u_k <= u_max                                   k = 0..N-1
         x_min <= x_k <= x_max                                   k = 1..N
         lg - g_off_k <= Gx_k x_k + Gu_k u_k <= ug - g_off_k     k = 0..N-1

where ``g(x, u) ~ g(xb, ub) + Gx (x - xb) + Gu (u - ub)`` is the stage
linearization of the optional constraint function (``g_off = g(xb, ub) -
Gx xb - Gu ub``). OSQP minimises ``1/2 z'Pz + q'z``; ``P`` holds twice the
weights so that the OSQP objective plus a constant equals the cost above.
The initial state is an equality row (not a substitution), so the matrix
pattern does not depend on the data. Constraint rows, in this order: ``x_0``
(nx), dynamics (N blocks of nx), input bounds (N blocks, components with a
finite bound only), state bounds (N blocks for ``x_1..x_N``, components with
a finite bound only), constraint function (N blocks of ng). State bounds start at ``k = 1`` because
``x_0`` is measured, not decided. The terminal weight ``P`` is the stabilizing
solution of the discrete algebraic Riccati equation (``scipy.linalg.
solve_discrete_are``) of the linearization at the reference end (or at a given
point), unless ``MPCSettings.P`` provides it. With that ``P`` and no active
constraint, the MPC law of a linear plant is exactly the LQR law.

Discretization (``MPCSettings.discretization``):

``"zoh"`` (default)
    Exact zero-order hold of the stage linearization ``xdot ~ f0 + Ac dx +
    Bc du``: ``A = exp(Ac Ts)``, ``B = Gamma Bc``, ``c = xb + Gamma f0 - A xb -
    B ub`` with ``Gamma = int_0^Ts exp(Ac s) ds``; this is the top block row of
    the exponential of the augmented matrix ``[[Ac, Bc, f0], [0, 0, 0]]``
    computed without the zero rows. The exponential is built symbolically in
    CasADi by a degree-``p`` Taylor series (Horner form) of both ``exp`` and
    ``Gamma`` at ``Ts / 2**s``, followed by ``s`` squarings (``Phi(2h) =
    Phi(h)^2``, ``Gamma(2h) = (I + Phi(h)) Gamma(h)``). Unless given, ``p``
    and ``s`` are chosen at setup as the cheapest pair (``p + 2 s`` matrix
    products) whose truncation bound ``2**s theta**(p+1) / (p+1)!`` is below
    1e-15 for ``theta`` = four times the largest 1-norm of ``Ac Ts / 2**s``
    along the first linearization (at least 0.05 before the factor): the
    Jacobian may grow fourfold along the run before accuracy drops below
    ~1e-15. The scaled norm is an output of the compiled function; steps past
    that range are counted in ``MPCStats.expm_norm_exceeded`` and warned about
    once. For a linear plant this is the same matrix as ``scipy.linalg.expm``
    of the augmented matrix (Matlab's ``c2d``), which is why the MPC-equals-LQR
    test can hold to 1e-8 against a ZOH-discretized LQR. It is also cheap: one
    Jacobian of ``f`` and ``p + 2 s`` small matrix products per stage.
``"rk4"``
    The plant step is ``rk4_substeps`` classical RK4 steps (see
    :func:`rk4_step`); ``A``, ``B`` are its exact Jacobians (CasADi AD) and
    ``c = F(xb, ub) - A xb - B ub``. Use it when the plant simulator is the
    same RK4 map and the predicted model should match it exactly.
``"discrete"``
    The given function already is the step ``F``; linearized as for ``"rk4"``.

Fallback (never silently use an unsolved result): a solve is accepted when
OSQP reports ``solved`` (or ``solved inaccurate`` when ``accept_inaccurate``)
with a finite solution. Otherwise, and when the stage models come out
non-finite (status :data:`STATUS_NONFINITE_MODEL`, OSQP is then not called),
the controller applies, clipped to the input bounds,

1. the next input of the last accepted plan, shifted by the number of steps
   since that plan was computed, while the plan still has moves left
   (``N - 1`` steps at most);
2. otherwise the reference input ``u_ref[0]`` (zero when no reference input
   was given).

Each fallback is counted in ``MPCStats.fallbacks``; the OSQP status of every
step is recorded. After a failure the warm start drops the dual variables.

Package layout: :mod:`.settings` (:class:`MPCSettings`), :mod:`.discretization` (stage
models, ZOH exponential, compiled horizon map), :mod:`.layout` (QP pattern, shift maps,
equilibration), :mod:`.controller` (:class:`LTVMPC`), :mod:`.runner`
(:func:`run_closed_loop`). Every name is importable from ``runtime.mpc``.
"""

from __future__ import annotations

from runtime.casadi_tools import function_dims as _function_dims
from runtime.casadi_tools import symbol_type as _symbol_type
from runtime.closed_loop import ClosedLoopRun
from runtime.validation import as_bound as _as_bound

from .controller import _ACCEPT, _INACCURATE, LTVMPC, STATUS_NONFINITE_MODEL, MPCStats, StageData, status_name
from .discretization import (
                         _EXPM_HEADROOM,
                         _EXPM_MIN_NORM,
                         _EXPM_TOL,
                         _compiled_map,
                         _constraint_dims,
                         _expm_plan,
                         _zoh_blocks,
                         rk4_step,
)
from .layout import (
                         _blocks,
                         _constraint_pattern,
                         _cost_pattern,
                         _csc_from_entries,
                         _dense_blocks,
                         _entry_weights,
                         _Layout,
                         _limit_scaling,
                         _pattern,
                         _ruiz,
                         _shift_maps,
)
from .runner import _padded, run_closed_loop
from .settings import MPCSettings

ClosedLoopResult = ClosedLoopRun  # the closed-loop result type of every runner

__all__ = [
    "MPCSettings",
    "MPCStats",
    "StageData",
    "ClosedLoopRun",
    "LTVMPC",
    "rk4_step",
    "run_closed_loop",
    "status_name",
    "STATUS_NONFINITE_MODEL",
]

# Internals importable from runtime.mpc as before the split (code generation for the controller
# builds on the QP layout, the patterns and the stage function).
INTERNALS = (_ACCEPT, _INACCURATE, _function_dims, _symbol_type, _EXPM_HEADROOM, _EXPM_MIN_NORM,
             _EXPM_TOL, _compiled_map, _constraint_dims, _expm_plan, _zoh_blocks, _blocks,
             _constraint_pattern, _cost_pattern, _csc_from_entries, _dense_blocks, _entry_weights,
             _Layout, _limit_scaling, _pattern, _ruiz, _shift_maps, _padded, _as_bound)
