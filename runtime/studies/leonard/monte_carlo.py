"""Closed-loop Monte Carlo of the nonlinear generated Leonard model (Fig. 4.25)."""

from __future__ import annotations

import math
import shutil
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from runtime.casadi_tools import make_function
from runtime.parallel import Block, Chunk, Parallel, PortableFunction, run_rng
from runtime.plant import rk4

from .navigation import (
    Leonard,
)
from .plant import forward_speed_rates, speeds_of_C
from .setup import (
    DEFAULT,
    IX,
    POS_S,
    Case,
    Variant,
)


# --------------------------------------------------------------------------- Monte Carlo
class MonteCarlo:
    """Closed-loop Monte Carlo of the **nonlinear** generated model (Fig. 4.25).

    Plant: ``forward_dynamics_motor`` (the constrained KKT accelerations with the motor
    model) plus the kinematics in the forward-speed chart of :mod:`runtime.studies.leonard.plant`, integrated with
    RK4 substeps under a zero-order-held voltage. The deviation state
    ``[v - V, phidot, x, y - V t, phi]`` is integrated directly (the dynamics do not depend on
    y); ``v`` is the linear model's ``ydot`` at ``phi = 0``. A run that spins out stays finite
    and is counted, see :meth:`statistics`.

    Noise as the thesis models it: at the end of every period the state jumps by
    ``T Gamma_d w`` (eq. 87 at the axle A moved to C by ``T``, Section 4.1.3) with
    ``w ~ N(0, diag(5 deg, 10 deg)^2)``, on all five components (the speed row on ``v``),
    and the measurements (nonlinear ``sensor`` and ``wheel_rates``, taken at the start of the
    period) get white Gaussian noise of covariance V.  Controller: the linear LQG of the same
    configuration about the nominal voltage (the one that holds ``V``), in the form of
    ``variant.estimator``, from ``x = x_hat = 0``.

    One closed-loop period is one CasADi SX function; ``mapaccum`` rolls it out over time and
    ``map`` over runs, so a whole Monte Carlo is one CasADi call (no Python loop per run or
    step).  :meth:`plant_function`, :meth:`measurement_function` and :meth:`draws` are the
    same pieces for loops with another controller (the MPC study).

    Parameters
    ----------
    study : Leonard
    case : Case
        Must have ``motor=True``.
    variant : Variant
    substep : float
        Largest RK4 substep [s].
    jit : bool or 'auto'
        Compile the period function to C with CasADi's JIT (gcc; a compilation once, then
        several times faster).  ``'auto'``: when a C compiler is found and a rollout has more than
        ``JIT_ABOVE`` periods in total.  Falls back to CasADi's virtual machine on failure.
    limit : float, optional
        Clip the regulator's voltage correction to ``+-limit`` [V] (``None``: unbounded, the
        thesis' linear LQG).
    """

    JIT_ABOVE = 300_000
    DIVERGED_PHI = np.pi / 2   # a run that turns more than 90 deg off the line has spun out

    def __init__(self, study: Leonard, case: Case, variant: Variant = DEFAULT,
                 substep: float = 0.02, jit: bool | str = "auto",
                 limit: float | None = None) -> None:
        if jit not in (True, False, "auto"):
            raise ValueError(f"MonteCarlo: jit must be True, False or 'auto', got {jit!r}")
        if not case.motor:
            raise ValueError("MonteCarlo: the closed loop is designed on the motor model (case.motor=True)")
        if limit is not None and not (math.isfinite(limit) and limit > 0):
            raise ValueError(f"MonteCarlo: limit must be None or finite and positive, got {limit!r}")
        if not (math.isfinite(substep) and substep > 0):
            raise ValueError(f"MonteCarlo: substep must be finite and positive, got {substep!r}")
        self.jit, self.limit = jit, limit
        self.study, self.case, self.variant = study, case, variant
        self.n_sub = max(1, int(math.ceil(case.Ts / substep - 1e-9)))
        self.m = 4 if case.encoders else 2
        self._fd = study.model.function("forward_dynamics_motor").sx
        self._sensor = study.model.function("sensor").sx
        self._wheels = study.model.function("wheel_rates").sx
        self._rollouts: dict[tuple[int, int], ca.Function] = {}

    # per-run constants, packed in one column
    def _sizes(self) -> dict[str, tuple[int, int]]:
        m, n_p = self.m, len(self.study.model.params)
        return {"p": (n_p, 1), "u0": (2, 1), "K": (2, 5), "L": (5, m), "Phi": (5, 5),
                "Gamma": (5, 2), "H": (m, 5), "Gd": (5, 2), "Rf": (m, 1), "scale": (1, 1)}

    @property
    def n_cfg(self) -> int:
        """Length of a packed configuration column (:meth:`config`)."""
        return sum(r * c for r, c in self._sizes().values())

    def config(self, c: float, s: float = POS_S, p: np.ndarray | None = None
               ) -> tuple[np.ndarray, dict]:
        """Packed per-run constants for C at ``c`` (or the parameter vector ``p``) and the design.

        The design dict is :meth:`Leonard.lqg_design`'s plus ``u0`` (nominal voltages),
        ``Rf`` (sensor noise sigmas) and ``scale`` (encoder rows' factor).
        """
        d = self.study.lqg_design(c, s, case=self.case, variant=self.variant, p=p)
        d["u0"] = self.nominal_voltage(d["p"])
        d["Rf"] = np.sqrt(np.diag(d["R"]))
        d["scale"] = np.array(self.study._const["N"] if self.variant.encoder_noise == "shaft" else 1.0)
        cols = [np.asarray(d[k], float).reshape(shape, order="F").ravel(order="F")
                for k, shape in self._sizes().items()]
        return np.concatenate(cols), d

    def nominal_voltage(self, p: np.ndarray) -> np.ndarray:
        """Equal voltages that hold the nominal speed (the generated ``nominal_input_motor``)."""
        return self.study.model.nominal_input_motor(p)

    def _unpack(self, cfg: ca.SX) -> dict[str, ca.SX]:
        out, k = {}, 0
        for name, (r, cc) in self._sizes().items():
            out[name] = ca.reshape(cfg[k:k + r * cc], r, cc)
            k += r * cc
        return out

    def _plant_rhs(self, z: ca.SX, u: ca.SX, p: ca.SX, ix: dict) -> ca.SX:
        """Rates of the deviation state ``[v - V, phid, x, y - V t, phi]``."""
        V, LA = p[ix["V"]], p[ix["L_A"]]
        vd, phidd, qd = forward_speed_rates(self._fd, z[2:5], V + z[0], z[1], u, p, LA)
        return ca.vertcat(vd, phidd, qd[0], qd[1] - V, qd[2])

    def _measure(self, z: ca.SX, p: ca.SX, ix: dict, scale: ca.SX) -> ca.SX:
        V, LA, LS, R = p[ix["V"]], p[ix["L_A"]], p[ix["L_S"]], p[ix["R"]]
        q = ca.vertcat(z[2], z[3], z[4])
        gps = self._sensor(q, p) - ca.vertcat(0, LS)
        if self.m == 2:
            return gps
        wheels = self._wheels(q, ca.vertcat(*speeds_of_C(V + z[0], z[1], z[4], LA)), p) - V / R
        return ca.vertcat(gps, scale * wheels)

    def _plant_expr(self, x: ca.SX, du: ca.SX, w: ca.SX, d: dict) -> ca.SX:
        """RK4 over one period under ``u0 + du``, then the eq. 87 jump ``Gd w``."""
        ix, u, h = self.study._ix, d["u0"] + du, self.case.Ts / self.n_sub
        x = rk4(lambda z: self._plant_rhs(z, u, d["p"], ix), x, h, self.n_sub)  # unrolled into the graph
        return x + d["Gd"] @ w

    def _measure_expr(self, x: ca.SX, v: ca.SX, d: dict) -> ca.SX:
        return self._measure(x, d["p"], self.study._ix, d["scale"]) + d["Rf"] * v

    def plant_function(self) -> ca.Function:
        """One plant period ``(x, du, w, cfg) -> x_next`` on the deviation state.

        ``du`` is the voltage correction about ``u0`` (held over the period), ``w`` the two
        standard-normal draws of the jump (``Gd`` carries the sigmas), ``cfg`` from :meth:`config`.
        """
        x, du, w = ca.SX.sym("x", 5), ca.SX.sym("du", 2), ca.SX.sym("w", 2)
        cfg = ca.SX.sym("cfg", self.n_cfg)
        return ca.Function("leonard_plant", [x, du, w, cfg],
                           [self._plant_expr(x, du, w, self._unpack(cfg))],
                           ["x", "du", "w", "cfg"], ["x_next"])

    def measurement_function(self) -> ca.Function:
        """Noisy measurement ``(x, v, cfg) -> y`` (GPS deviation, wheel rates about ``V/R``).

        ``v`` are standard-normal draws, scaled by the sensor sigmas.
        """
        x, v, cfg = ca.SX.sym("x", 5), ca.SX.sym("v", self.m), ca.SX.sym("cfg", self.n_cfg)
        return ca.Function("leonard_measure", [x, v, cfg],
                           [self._measure_expr(x, v, self._unpack(cfg))],
                           ["x", "v", "cfg"], ["y"])

    def step_function(self, jit: bool = False) -> ca.Function:
        """One closed-loop period ``(z, e, cfg) -> (z_next, du)``, z = [plant; x(k|k-1)].

        ``e = [w; v]``: the jump's and the sensors' standard-normal draws of the period.
        """
        z = ca.SX.sym("z", 10)
        e = ca.SX.sym("e", 2 + self.m)
        cfg = ca.SX.sym("cfg", self.n_cfg)
        d = self._unpack(cfg)
        x, xh = z[:5], z[5:]
        innov = self._measure_expr(x, e[2:], d) - d["H"] @ xh
        xf = xh + d["L"] @ innov if self.variant.estimator == "current" else xh
        du = -d["K"] @ xf
        if self.limit is not None:
            du = ca.fmin(ca.fmax(du, -self.limit), self.limit)
        if self.variant.estimator == "current":
            xh_next = d["Phi"] @ xf + d["Gamma"] @ du
        else:
            xh_next = d["Phi"] @ xh + d["Gamma"] @ du + d["L"] @ innov
        outs = [ca.vertcat(self._plant_expr(x, du, e[:2], d), xh_next), du]
        return make_function("leonard_lqg_step", [z, e, cfg], outs, jit=jit, dense=False)

    def rollout(self, n_steps: int, n_runs: int) -> ca.Function:
        """``(z0 (10, runs), E (2+m, steps*runs), CFG (nc, runs)) -> (Z, U)`` in one call."""
        key = (int(n_steps), int(n_runs))
        if key not in self._rollouts:
            jit = self._compiled(key[0] * key[1])
            self._rollouts[key] = rollout_function(self.step_function(jit=bool(jit)), *key)
        return self._rollouts[key]

    def _compiled(self, periods: int) -> bool:
        """Whether a rollout of ``periods`` periods in total runs compiled (``jit``)."""
        if self.jit != "auto":
            return bool(self.jit)
        return periods > self.JIT_ABOVE and shutil.which("gcc") is not None

    def draws(self, n_runs: int, n_steps: int, seed: int = 0, noise_scale: float = 1.0,
              start: int = 0) -> np.ndarray:
        """Standard-normal draws ``(2 + m, n_steps * n_runs)`` times ``noise_scale``.

        Rows ``[w (2); v (m)]``; run ``j`` owns columns ``j n_steps .. (j + 1) n_steps - 1``,
        drawn from its own stream ``runtime.parallel.run_rng(seed, start + j)``, so a run's
        noise depends on its index only (not on how many runs are drawn with it).
        :meth:`simulate` and :meth:`run` use exactly these for ``seed``.
        """
        if not (math.isfinite(noise_scale) and noise_scale >= 0.0):
            raise ValueError(f"MonteCarlo: noise_scale must be finite and >= 0, got {noise_scale}")
        return noise_scale * run_draws(range(int(start), int(start) + int(n_runs)), 2 + self.m, n_steps, seed)

    def simulate(self, c: Sequence[float], *, n_runs: int, n_steps: int, seed: int = 0,
                 s: float = POS_S, noise_scale: float = 1.0,
                 p: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, list[dict]]:
        """Raw closed-loop histories, all runs of all C in one CasADi call.

        Parameters
        ----------
        c : sequence of float
            Abscissae of C from the back [m] (ignored, one configuration, when ``p`` is given).
        n_runs, n_steps : int
        seed : int
        s : float
            Antenna abscissa.
        noise_scale : float
        p : (n_p,) array_like, optional
            Parameter vector (see :meth:`Leonard.lqg_design`).

        Returns
        -------
        X : (5, len(c), n_runs, n_steps) ndarray
            Deviation state after each period (``t = Ts, 2 Ts, ..``).
        DU : (2, len(c), n_runs, n_steps) ndarray
            Voltage corrections applied in each period.
        designs : list of dict
            :meth:`config`'s design per C.
        """
        c = [0.0] if p is not None else [float(v) for v in c]
        if int(n_runs) < 1 or int(n_steps) < 1:
            raise ValueError(f"MonteCarlo.simulate: need n_runs, n_steps >= 1, got {n_runs}, {n_steps}")
        packed = [self.config(ck, s, p) for ck in c]
        total = len(c) * int(n_runs)
        E = self.draws(total, n_steps, seed, noise_scale)
        CFG = np.repeat(np.stack([q[0] for q in packed], axis=1), n_runs, axis=1)
        Z, U = self.rollout(n_steps, total)(np.zeros((10, total)), E, CFG)
        # runs are consecutive blocks of n_steps columns
        X = np.asarray(Z)[:5].reshape(5, len(c), n_runs, n_steps)
        DU = np.asarray(U).reshape(2, len(c), n_runs, n_steps)
        return X, DU, [q[1] for q in packed]

    @classmethod
    def statistics(cls, X: np.ndarray, burn_in: int) -> dict:
        """Ensemble statistics of histories ``X (5, n_c, n_runs, n_steps)`` after ``burn_in``.

        A run *diverged* when ``|phi|`` ever exceeded ``DIVERGED_PHI`` or a value is not
        finite; such runs are left out of every statistic and counted.

        Returns
        -------
        dict
            ``std`` (n_c, 5): sample sigma about the ensemble mean at each period, pooled
            over the kept periods; ``mean`` (n_c, 5): ensemble mean over the kept periods;
            ``rms`` (n_c, 5): about zero; ``x_std_t`` (n_c, n_steps); ``diverged`` (n_c,)
            number of runs left out; ``keep`` (n_c, n_runs) bool.
        """
        X = np.asarray(X, float)
        if X.ndim != 4 or X.shape[0] != 5 or not (0 <= burn_in < X.shape[3]):
            raise ValueError(f"MonteCarlo.statistics: need X (5, n_c, n_runs, n_steps) and "
                             f"0 <= burn_in < n_steps, got {X.shape}, {burn_in}")
        # NaN compares False, so a non-finite phi also fails the bound
        keep = np.isfinite(X).all(axis=(0, 3)) & (np.abs(X[IX["phi"]]) <= cls.DIVERGED_PHI).all(axis=-1)
        w = keep[None, :, :, None]
        n_ok = keep.sum(axis=1)[None, :, None]                           # (1, n_c, 1)
        kept = slice(burn_in, None)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean_t = np.where(w, X, 0.0).sum(axis=2) / n_ok               # (5, n_c, n_steps)
            dev = np.where(w, X - mean_t[:, :, None], 0.0)
            var_t = (dev**2).sum(axis=2) / (n_ok - 1)
            sq = np.where(w, X, 0.0)[..., kept] ** 2
            rms = np.sqrt(sq.sum(axis=(2, 3)) / (n_ok[..., 0] * sq.shape[-1]))
            return {"std": np.sqrt(var_t[..., kept].mean(axis=-1)).T,
                    "mean": mean_t[..., kept].mean(axis=-1).T, "rms": rms.T,
                    "x_std_t": np.sqrt(var_t[IX["x"]]),
                    "diverged": (~keep).sum(axis=1), "keep": keep}

    def run(self, c: Sequence[float], *, n_runs: int = 200, n_steps: int = 600,
            burn_in: int = 100, seed: int = 0, s: float = POS_S,
            noise_scale: float = 1.0, parallel: Parallel | None = None, name: str = "monte_carlo",
            chunk_size: int = 50) -> dict:
        """Monte Carlo for each C in ``c``, in chunks of runs (in process or on Dask).

        Run ``k n_runs + j`` is run ``j`` at ``c[k]``; its noise is that index's stream
        (:meth:`draws`). A chunk returns per-C partial sums (ensemble means and squared
        deviations per period, combined in chunk order), so memory does not grow with the
        number of runs and the numbers do not depend on the executor. What a worker gets:
        the closed-loop period as a serialized CasADi function (compiled there once when the
        rollout is long, see ``jit``), the packed configurations and the seed.

        Parameters
        ----------
        c : sequence of float
            Abscissae of C from the back [m].
        n_runs, n_steps, burn_in : int
            Runs per C, periods per run, first periods left out of the statistics.
        seed : int
            Root seed of the standard normal draws (:meth:`draws`).
        s : float
            Antenna abscissa.
        noise_scale : float
            Multiplies every noise draw (1 = the thesis' levels); small values check the
            linearization against the Lyapunov covariance.
        parallel : runtime.parallel.Parallel, optional
            Executor, chunk folder and resume (default: in process, no progress bar).
        name : str
            Folder of the chunks under ``parallel.folder``.
        chunk_size : int
            Runs per chunk.

        Returns
        -------
        dict
            :meth:`statistics` (``std``, ``mean``, ``rms``, ``x_std_t``, ``diverged``) plus
            ``x_traj`` (len(c), 5, n_steps) five cross-track histories; ``t``; ``u0``;
            ``u_rms`` (len(c),) RMS voltage correction of the kept runs after ``burn_in``;
            and the run sizes.
        """
        if not (n_runs >= 2 and 0 <= burn_in < n_steps):
            raise ValueError(f"MonteCarlo.run: need n_runs >= 2 and 0 <= burn_in < n_steps, "
                             f"got {n_runs}, {n_steps}, {burn_in}")
        if not (math.isfinite(noise_scale) and noise_scale >= 0.0):
            raise ValueError(f"MonteCarlo.run: noise_scale must be finite and >= 0, got {noise_scale}")
        c = [float(v) for v in c]
        packed = [self.config(ck, s) for ck in c]
        total = len(c) * int(n_runs)
        step = PortableFunction(self.step_function(), compile=self._compiled(total * int(n_steps)))
        shared = McChunks(step, np.stack([q[0] for q in packed], axis=1), int(n_runs), int(n_steps),
                          int(burn_in), 2 + self.m, seed, float(noise_scale), self.DIVERGED_PHI)
        parallel = parallel or Parallel(progress=False)
        res = parallel.run(name, mc_chunk, total, chunk_size=chunk_size, shared=shared,
                           signature={"c": c, "s": s, "variant": self.variant.name, "case": repr(self.case),
                                      "seed": seed, "noise_scale": noise_scale, "n_steps": n_steps,
                                      "burn_in": burn_in, "limit": self.limit, "step": step.key},
                           describe=lambda i: f"C = {c[i // n_runs]} m, run {i % n_runs}, seed {seed}",
                           label=f"{name}: {total} runs")
        out = combine_chunks(res.totals, len(c), int(n_runs), int(n_steps), int(burn_in))
        out.update({
            "t": self.case.Ts * np.arange(1, n_steps + 1),
            "c": np.array(c), "u0": [d["u0"] for _, d in packed],
            "n_runs": n_runs, "n_steps": n_steps, "burn_in": burn_in, "n_sub": self.n_sub,
        })
        return out


def rollout_function(step: ca.Function, n_steps: int, n_runs: int) -> ca.Function:
    """``(z0 (10, runs), E (., steps*runs), CFG (nc, runs)) -> (Z, U)``: ``step`` rolled out and mapped."""
    acc = step.mapaccum("acc", n_steps)
    z0 = ca.MX.sym("z0", step.size1_in(0))
    E = ca.MX.sym("E", step.size1_in(1), n_steps)
    cfg = ca.MX.sym("cfg", step.size1_in(2))
    Z, U = acc(z0, E, ca.repmat(cfg, 1, n_steps))
    return ca.Function("run", [z0, E, cfg], [Z, U]).map(n_runs)


def run_draws(indices: Iterable[int], rows: int, n_steps: int, seed: int | Sequence[int]) -> np.ndarray:
    """``(rows, n_steps len(indices))`` standard normals, run ``indices[j]``'s from its own stream."""
    indices = list(indices)
    E = np.empty((rows, int(n_steps) * len(indices)))
    for j, i in enumerate(indices):
        E[:, j * n_steps:(j + 1) * n_steps] = run_rng(seed, i).standard_normal((rows, n_steps))
    return E


@dataclass(frozen=True)
class McChunks:
    """What every worker gets once for :meth:`MonteCarlo.run`."""

    step: Any               # PortableFunction of the closed-loop period
    cfg: np.ndarray         # (n_cfg, n_c) packed configurations
    n_runs: int             # runs per C
    n_steps: int
    burn_in: int
    rows: int               # noise draws per period
    seed: Any
    noise_scale: float
    diverged_phi: float


_ROLLOUTS: dict[tuple, ca.Function] = {}


def mc_chunk(shared: McChunks, chunk: Chunk, payload: None = None) -> Block:
    """One chunk of :meth:`MonteCarlo.run`: per-run kept flags, per-C partial sums.

    Totals (one entry per C present in the chunk): ``k`` (C index), ``n`` kept runs, ``mean``
    and ``m2`` (5, n_steps) ensemble mean and sum of squared deviations per period, ``sq``
    (5,) sum of squares after the burn-in, ``u_sq`` sum of squared voltage corrections after
    it; ``head`` / ``head_x``: indices and cross-track histories of the first five runs per C.
    """
    idx = chunk.indices
    n, T, b = len(idx), shared.n_steps, shared.burn_in
    key = (shared.step.key, T, n)
    if key not in _ROLLOUTS:
        if len(_ROLLOUTS) > 8:
            _ROLLOUTS.clear()
        _ROLLOUTS[key] = rollout_function(shared.step.load(), T, n)
    k_of = idx // shared.n_runs
    E = shared.noise_scale * run_draws(idx, shared.rows, T, shared.seed)
    Z, U = _ROLLOUTS[key](np.zeros((10, n)), E, shared.cfg[:, k_of])
    X = np.asarray(Z)[:5].reshape(5, n, T)
    DU = np.asarray(U).reshape(2, n, T)
    # NaN compares False, so a non-finite phi also fails the bound
    keep = np.isfinite(X).all(axis=(0, 2)) & (np.abs(X[IX["phi"]]) <= shared.diverged_phi).all(axis=-1)
    ks = np.unique(k_of)
    tot = {"k": ks, "n": np.zeros(len(ks)), "mean": np.zeros((len(ks), 5, T)), "m2": np.zeros((len(ks), 5, T)),
           "sq": np.zeros((len(ks), 5)), "u_sq": np.zeros(len(ks))}
    for a, k in enumerate(ks):
        sel = keep & (k_of == k)
        if sel.any():
            Xk = X[:, sel]
            tot["n"][a] = sel.sum()
            tot["mean"][a] = Xk.mean(axis=1)
            tot["m2"][a] = ((Xk - tot["mean"][a][:, None]) ** 2).sum(axis=1)
            tot["sq"][a] = (Xk[..., b:] ** 2).sum(axis=(1, 2))
            tot["u_sq"][a] = (DU[:, sel, b:] ** 2).sum()
    head = idx % shared.n_runs < 5
    tot.update(head=idx[head], head_x=X[IX["x"], head])
    return Block({"keep": keep}, tot)


def combine_chunks(totals: list[dict], n_c: int, n_runs: int, n_steps: int, burn_in: int) -> dict:
    """:meth:`MonteCarlo.statistics` from the chunks' partial sums (in chunk order: deterministic).

    Ensemble means and squared deviations are merged pairwise (Chan et al.), as exact as a
    two-pass computation over all runs.
    """
    n, mean, m2 = np.zeros(n_c), np.zeros((n_c, 5, n_steps)), np.zeros((n_c, 5, n_steps))
    sq, u_sq = np.zeros((n_c, 5)), np.zeros(n_c)
    x_traj = np.full((n_c, min(5, n_runs), n_steps), np.nan)
    for t in totals:
        for a, k in enumerate(t["k"]):
            nb = t["n"][a]
            if nb == 0:
                continue
            na, tot_n = n[k], n[k] + nb
            delta = t["mean"][a] - mean[k]
            mean[k] = mean[k] + delta * (nb / tot_n)
            m2[k] = m2[k] + t["m2"][a] + delta**2 * (na * nb / tot_n)
            n[k] = tot_n
            sq[k] += t["sq"][a]
            u_sq[k] += t["u_sq"][a]
        for i, xs in zip(t["head"], t["head_x"]):
            x_traj[i // n_runs, i % n_runs] = xs
    kept = n_steps - burn_in
    with np.errstate(invalid="ignore", divide="ignore"):
        var_t = np.where(n[:, None, None] > 0, m2, np.nan) / (n[:, None, None] - 1)
        return {"std": np.sqrt(var_t[..., burn_in:].mean(axis=-1)),
                "mean": np.where(n[:, None] > 0, mean[..., burn_in:].mean(axis=-1), np.nan),
                "rms": np.sqrt(sq / (n[:, None] * kept)), "x_std_t": np.sqrt(var_t[:, IX["x"]]),
                "diverged": (n_runs - n).astype(int), "u_rms": np.sqrt(u_sq / (n * 2 * kept)),
                "x_traj": x_traj}
