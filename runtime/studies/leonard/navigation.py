"""The Leonard navigation analyses: linear systems from the generated model, Kalman sweeps, LQG."""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike

from runtime import lti
from runtime.control import dlqr, lqg_covariance
from runtime.estimation import (
    CovarianceHistory,
    covariance_history,
    steady_state_kalman,
    steady_state_kalman_batch,
)
from runtime.model import GeneratedModel, load

if TYPE_CHECKING:
    from runtime.parallel import Chunk

from .setup import (
    AZIMUTH,
    DEFAULT,
    GRAVITY,
    K_E_SI,
    POS_A,
    POS_B,
    POS_S,
    Q1,
    Q2,
    SIGMA_GPS,
    SIGMA_THETA,
    V_NOMINAL,
    Case,
    Sweep,
    Variant,
)

SWEEP_CHUNK = 2048   # grid points per block of a parallel Kalman sweep


# --------------------------------------------------------------------------- the study
class Leonard:
    """Builds the thesis' linear systems from the generated model and analyses them.

    Parameters
    ----------
    model : GeneratedModel, optional
        ``runtime.load("leonard")`` when omitted.
    """

    def __init__(self, model: GeneratedModel | None = None) -> None:
        self.model = model if model is not None else load("leonard")
        names = self.model.param_names
        self._ix = {n: names.index(n) for n in names}
        self._const = {n: self.model.param(n) for n in ("m", "W", "R", "N")}

    # ---- configurations -----------------------------------------------------------------
    def params(self, c: ArrayLike, s: ArrayLike, b: ArrayLike = POS_B, *,
               V: float = V_NOMINAL, variant: Variant = DEFAULT) -> np.ndarray:
        """Parameter vectors (N, n_p) for C, S, B* at abscissae ``c``, ``s``, ``b`` (broadcast)."""
        c, s, b = (np.ravel(a) for a in np.broadcast_arrays(*(np.asarray(x, float) for x in (c, s, b))))
        if not (np.all(np.isfinite(c)) and np.all(np.isfinite(s)) and np.all(np.isfinite(b))):
            raise ValueError("Leonard.params: positions c, s, b must be finite")
        P = np.tile(self.model.params, (c.size, 1))
        P[:, self._ix["L_A"]] = POS_A - c
        P[:, self._ix["L_B"]] = b - c
        P[:, self._ix["L_S"]] = s - c
        P[:, self._ix["V"]] = V
        if variant.ke == "si":
            P[:, self._ix["k_E"]] = K_E_SI
        return P

    def continuous(self, P: np.ndarray, motor: bool) -> tuple[np.ndarray, np.ndarray]:
        """Linear models (N, 5, 5), (N, 5, 2) from the generated ``linear_model[_motor]``."""
        f = self.model.linear_model_motor if motor else self.model.linear_model
        F, G = f.batch(p=P)
        return F.reshape(-1, 5, 5), G.reshape(-1, 5, 2)

    def discrete(self, P: np.ndarray, Ts: float, motor: bool) -> tuple[np.ndarray, np.ndarray]:
        """ZOH ``Phi, Gamma`` per row of ``P``; one ``expm`` per distinct (F, G)."""
        F, G = self.continuous(P, motor)
        key = np.concatenate([F.reshape(len(F), -1), G.reshape(len(G), -1)], axis=1)
        uniq, inv = np.unique(key, axis=0, return_inverse=True)
        pairs = [lti.c2d(k[:25].reshape(5, 5), k[25:].reshape(5, 2), Ts) for k in uniq]
        Phi = np.stack([p[0] for p in pairs])[inv.ravel()]
        Gam = np.stack([p[1] for p in pairs])[inv.ravel()]
        return Phi, Gam

    def gamma_d(self, P: np.ndarray, Ts: float, variant: Variant = DEFAULT) -> np.ndarray:
        """Process-noise input matrix of eq. 87 at the axle A, (N, 5, 2), w = [theta_G, theta_s].

        ``beta = W / (2 J_A)`` (eq. 38) with ``J_A`` the yaw inertia about the axle (eqs. 9-10);
        rows [ydot, phidot, x, y, phi].  ``variant.process_noise == 'physical'`` flips the x-row
        (eq. 84, erratum L3).
        """
        Ts = float(Ts)
        m, W, R = (self._const[k] for k in ("m", "W", "R"))
        V = P[:, self._ix["V"]]
        J_A = self.yaw_inertia_about_axle(P)
        beta = W / (2.0 * J_A)
        sy = np.full_like(V, GRAVITY * np.cos(AZIMUTH))
        sp = beta * m * GRAVITY * np.sin(AZIMUTH)
        sign = -1.0 if variant.process_noise == "printed" else 1.0
        col_g = np.stack([-Ts * sy, Ts * sp, sign * V * Ts**3 / 2 * sp, -Ts**2 / 2 * sy,
                          Ts**2 / 2 * sp], axis=1)
        col_s = np.stack([np.full_like(V, -R / (2 * Ts)), np.full_like(V, R / (W * Ts)),
                          sign * V * Ts * R / W, np.full_like(V, -R / 2), np.full_like(V, R / W)],
                         axis=1)
        return np.stack([col_g, col_s], axis=2)

    def yaw_inertia_about_axle(self, P: np.ndarray) -> np.ndarray:
        """``J_A`` (N,): the generated mass matrix's yaw entry with the control point moved to A."""
        at_axle = P.copy()
        at_axle[:, self._ix["L_B"]] -= at_axle[:, self._ix["L_A"]]
        at_axle[:, self._ix["L_A"]] = 0.0
        return self.model.mass_matrix.batch(np.zeros(3), p=at_axle)[:, 2, 2]

    def process_noise(self, P: np.ndarray, Ts: float, variant: Variant = DEFAULT) -> np.ndarray:
        """``Q_C = T Gamma_d W Gamma_d^T T^T`` (Section 4.1.3), (N, 5, 5)."""
        return lti.process_noise(self.gamma_d(P, Ts, variant), SIGMA_THETA**2, self.transfer(P))

    def transfer(self, P: np.ndarray) -> np.ndarray:
        """State transformation A -> C: identity with ``T[2, 4] = -L_A``, (N, 5, 5)."""
        T = np.tile(np.eye(5), (len(P), 1, 1))
        T[:, 2, 4] = -P[:, self._ix["L_A"]]
        return T

    @staticmethod
    def sigma_enc(Ts: float, resolution: float) -> float:
        """Encoder rate noise ``3 * 2 pi / (resolution Ts)`` [rad/s] (Section 4.1.1)."""
        return 3.0 * 2.0 * np.pi / (float(resolution) * float(Ts))

    def sensors(self, P: np.ndarray, case: Case, variant: Variant = DEFAULT
                ) -> tuple[np.ndarray, np.ndarray]:
        """Output matrices (N, m, 5) and the sensor covariance V (m, m).

        GPS rows [x_s, y_s]; with encoders the wheel-rate rows [omega_L, omega_R], scaled by
        the reducer ratio N for ``encoder_noise='shaft'`` (motor-shaft rates, eq. 61).
        """
        H_gps, H_enc = self.model.output_matrix.batch(p=P)
        if not case.encoders:
            return H_gps.reshape(-1, 2, 5), np.diag([SIGMA_GPS**2] * 2)
        H = H_enc.reshape(-1, 4, 5).copy()
        if variant.encoder_noise == "shaft":
            H[:, 2:] *= self._const["N"]
        se = self.sigma_enc(case.Ts, case.resolution)
        return H, np.diag([SIGMA_GPS**2, SIGMA_GPS**2, se**2, se**2])

    # ---- Kalman covariance sweeps --------------------------------------------------------
    def kalman(self, c: ArrayLike, s: ArrayLike, b: ArrayLike = POS_B, *, case: Case, variant: Variant = DEFAULT,
               want: str | None = None, parallel: Any = None) -> Sweep:
        """Steady-state Kalman standard deviations on the broadcast grid of ``c, s, b``.

        One batched Riccati solve (:func:`steady_state_kalman_batch`) for the whole grid, or,
        with ``parallel`` and more than :data:`SWEEP_CHUNK` grid points, one per block of
        that many points, on ``parallel``'s executor.

        Parameters
        ----------
        c, s, b : array_like
            Abscissae of C, S and B* from the back [m]; broadcast together.
        case : Case
        variant : Variant
        want : {'posterior', 'prior'}, optional
            Overrides ``variant.covariance``.
        parallel : runtime.parallel.Parallel, optional
            Where the grid blocks run (the values do not depend on it).
        """
        if want not in (None, "posterior", "prior"):
            raise ValueError(f"Leonard.kalman: want must be 'posterior' or 'prior', got {want!r}")
        shape = np.broadcast_shapes(np.shape(c), np.shape(s), np.shape(b))
        P = self.params(c, s, b, V=case.V, variant=variant)
        if parallel is None or len(P) <= SWEEP_CHUNK:
            cov, failed = self.kalman_covariances(P, case, variant, want)
        else:
            key = hashlib.sha256(P.tobytes() + repr((case, variant.name, want)).encode()).hexdigest()[:12]
            res = parallel.run(f"kalman-{key}", kalman_block, len(P), chunk_size=SWEEP_CHUNK,
                               signature={"case": repr(case), "variant": variant.name, "want": want, "grid": key},
                               shared=(self.model.name, case, variant, want),
                               prepare=lambda ch: P[ch.start:ch.stop], label=f"Kalman sweep, {len(P)} points", unit="points",
                               describe=lambda i: f"parameters {dict(zip(self.model.param_names, P[i]))}")
            cov, failed = res.rows["cov"], res.rows["failed"]
        return self._sweep(cov, P, failed, shape)

    def kalman_covariances(self, P: np.ndarray, case: Case, variant: Variant = DEFAULT,
                           want: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Steady-state covariances (N, 5, 5) and failure flags (N,) for parameter rows ``P``."""
        Phi, _ = self.discrete(P, case.Ts, case.motor)
        H, Rm = self.sensors(P, case, variant)
        Q = self.process_noise(P, case.Ts, variant)
        kf = steady_state_kalman_batch(Phi, H, Q, Rm, on_failure="flag")
        cov = kf.P_post if (want or variant.covariance) == "posterior" else kf.P_prior
        failed = np.zeros(len(P), dtype=bool)
        failed[kf.failed] = True
        return cov, failed

    def _sweep(self, cov: np.ndarray, P: np.ndarray, failed: np.ndarray, shape) -> Sweep:
        std = np.sqrt(np.clip(np.diagonal(cov, axis1=1, axis2=2), 0.0, None))
        LA, V = P[:, self._ix["L_A"]], P[:, self._ix["V"]]
        xdot = np.abs(V * std[:, 4] - LA * std[:, 1])
        a = np.stack([-LA, V], axis=1)
        sub = cov[:, [1, 4]][:, :, [1, 4]]
        exact = np.sqrt(np.clip(np.einsum("ni,nij,nj->n", a, sub, a), 0.0, None))
        return Sweep(std.reshape(shape + (5,)), xdot.reshape(shape), exact.reshape(shape),
                     failed.reshape(shape))

    def convergence(self, c: float, s: float, *, case: Case, n_steps: int = 12,
                    P0: np.ndarray | None = None, variant: Variant = DEFAULT) -> CovarianceHistory:
        """Covariance recursion from ``P0`` (Fig. 4.5); default ``P0 = I``."""
        P = self.params(c, s, V=case.V, variant=variant)
        Phi, _ = self.discrete(P, case.Ts, case.motor)
        H, Rm = self.sensors(P, case, variant)
        Q = self.process_noise(P, case.Ts, variant)
        P0 = np.eye(5) if P0 is None else P0
        return covariance_history(Phi[0], H[0], Q[0], Rm, P0, n_steps)

    # ---- structure -----------------------------------------------------------------------
    def observability_drops(self, c: float = 0.0, b: float = POS_B, *, case: Case,
                            variant: Variant = DEFAULT, lo: float = -2.0, hi: float = 3.0,
                            n: int = 501, discrete: bool = False) -> list[float]:
        """Antenna abscissae where GPS-only observability is lost (no closed form used).

        Rank-drop scan (:func:`runtime.lti.rank_drop_scan`) of the observability matrix along
        the antenna position.  By default the continuous pair ``(F / rho(F), H)`` is scanned:
        the unobservable subspace is F-invariant, so ZOH sampling keeps it (the discrete
        system loses rank at the same S), the time scaling by the spectral radius leaves the
        rank unchanged, and the matrix stays well conditioned.  The discrete ``(Phi, H)``
        (``discrete=True``) is not: backward, the unstable pole gives ``exp(alpha Ts) ~ 32``,
        ``Phi^4 ~ 1e6``, and the drop is then narrower (~1e-5 m) than any practical grid, so a
        grid scan misses it.
        """
        P0 = self.params(c, POS_S, b, V=case.V, variant=variant)
        if discrete:
            A = self.discrete(P0, case.Ts, case.motor)[0][0]
        else:
            F = self.continuous(P0, case.motor)[0][0]
            A = F / max(float(np.max(np.abs(np.linalg.eigvals(F)))), 1e-12)

        def obs(s: float) -> np.ndarray:
            p = P0[0].copy()
            p[self._ix["L_S"]] = s - c
            return lti.obsv(A, self.model.output_matrix(p)[0])

        return [d.param for d in lti.rank_drop_scan(obs, lo, hi, n)]

    def poles(self, case: Case, b: float = POS_B, variant: Variant = DEFAULT) -> np.ndarray:
        """Eigenvalues of the continuous model (Fig. 3.7), C at the back."""
        F, _ = self.continuous(self.params(0.0, POS_S, b, V=case.V, variant=variant), case.motor)
        return np.linalg.eigvals(F[0])

    def ctrb_rank(self, c: np.ndarray, case: Case, variant: Variant = DEFAULT) -> int:
        """Smallest rank of the discrete controllability matrix over the C positions."""
        P = self.params(c, POS_S, V=case.V, variant=variant)
        Phi, Gam = self.discrete(P, case.Ts, case.motor)
        return min(lti.rank_info(lti.ctrb(a, g)).rank for a, g in zip(Phi, Gam))

    # ---- closed loop ---------------------------------------------------------------------
    def lqg_design(self, c: float, s: float = POS_S, *, case: Case, variant: Variant = DEFAULT,
                   p: np.ndarray | None = None) -> dict:
        """Discrete LQG design of one configuration: a dict of the matrices used by the loop.

        Parameters
        ----------
        c, s : float
            Abscissae of C and S from the back [m].
        case : Case
        variant : Variant
        p : (n_p,) array_like, optional
            A full parameter vector to design for instead of the one :meth:`params` builds
            from ``c, s`` (then ``c``, ``s`` and ``case.forward`` are not used).

        Returns
        -------
        dict
            ``p, Phi, Gamma, H, R, Q, K, L, Gd`` (``Gd`` the eq. 87 jump at C, scaled by the
            noise sigmas, so that ``Q = Gd Gd^T``).
        """
        if p is None:
            P = self.params(c, s, V=case.V, variant=variant)
        else:
            P = np.asarray(p, float).reshape(1, -1)
            if P.shape[1] != len(self.model.params) or not np.all(np.isfinite(P)):
                raise ValueError(f"Leonard.lqg_design: p must be {len(self.model.params)} finite "
                                 f"values, got shape {np.shape(p)}")
        Phi, Gam = self.discrete(P, case.Ts, case.motor)
        H, Rm = self.sensors(P, case, variant)
        Q = self.process_noise(P, case.Ts, variant)
        K, _, _ = dlqr(Phi[0], Gam[0], Q1, Q2)
        kf = steady_state_kalman(Phi[0], H[0], Q[0], Rm)
        L = kf.K_filter if variant.estimator == "current" else kf.K_predictor
        Gd = (self.transfer(P) @ self.gamma_d(P, case.Ts, variant))[0] * SIGMA_THETA  # Q = Gd Gd^T
        return {"p": P[0], "Phi": Phi[0], "Gamma": Gam[0], "H": H[0], "R": Rm, "Q": Q[0],
                "K": K, "L": L, "Gd": Gd}

    def closed_loop(self, c: np.ndarray, s: float = POS_S, *, case: Case,
                    variant: Variant = DEFAULT, progress: Callable | None = None) -> Sweep:
        """Steady closed-loop state standard deviations from the Lyapunov equation (Table 4.2).

        For every C: LQR gain (:func:`dlqr`, eq. 96), steady-state Kalman gain of the form
        ``variant.estimator``, and :func:`runtime.control.lqg_covariance`.
        """
        c = np.atleast_1d(np.asarray(c, float))
        it = progress(c, desc=f"closed loop Ts={case.Ts}") if progress else c
        X = np.empty((c.size, 5, 5))
        for k, ck in enumerate(it):
            d = self.lqg_design(ck, s, case=case, variant=variant)
            X[k] = lqg_covariance(d["Phi"], d["Gamma"], d["H"], d["K"], d["Q"], d["R"],
                                  form=variant.estimator, L=d["L"]).X
        P = self.params(c, s, V=case.V, variant=variant)
        return self._sweep(X, P, np.zeros(c.size, bool), c.shape)




_STUDIES: dict[str, Leonard] = {}


def kalman_block(shared: tuple, chunk: Chunk, P: np.ndarray) -> dict:
    """One block of a Kalman sweep on a worker: ``shared = (model name, case, variant, want)``.

    The worker loads the generated model by name (once per process) and gets the block's
    parameter rows ``P``; nothing else travels.
    """
    name, case, variant, want = shared
    if name not in _STUDIES:
        _STUDIES[name] = Leonard(load(name))
    cov, failed = _STUDIES[name].kalman_covariances(np.asarray(P, float), case, variant, want)
    return {"cov": cov, "failed": failed}
