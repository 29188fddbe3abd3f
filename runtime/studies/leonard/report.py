"""The Leonard report: every thesis number beside ours."""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.optimize

from runtime import ahp
from runtime.parallel import Parallel
from runtime.report import Choice, Computation, ReportBuilder, load_thesis
from runtime.studies import OptionError

from .monte_carlo import (
    MonteCarlo,
)
from .navigation import (
    Leonard,
)
from .setup import (
    BODY,
    CHOICES,
    DEFAULT,
    IX,
    OPTIONS,
    POS_A,
    POS_B,
    POS_S,
    STATES,
    UNITS,
    Case,
    Sweep,
    Variant,
)

# =========================================================================== the report
THESIS_FILE = Path(__file__).resolve().parent / "thesis.json"
PARTS = ("ahp", "structure", "sweeps", "table4_1", "table4_2", "monte_carlo")
VARIANTS_DOC = """\
A variant is named by its five options; the first value of each is the reading the computations
declare (see above for how each was chosen).

| option | values | erratum | default and why |
|---|---|---|---|
| `ke` | `printed`, `si` | L1 | `printed` k_E = 1.344 (what the thesis computed with); `si` = 0.2139 V s/rad |
| `process_noise` | `printed`, `physical` | L3 | `printed` Gamma_d of eq. 87; `physical` flips its x-row to eq. 84's sign |
| `encoder_noise` | `wheel`, `shaft` | L4 | `wheel`: sigma_ENC on the wheel rate as in the vehicle-only output eq. 47, chosen by fitting Table 4.1 (so every number computed with encoders counts as fitted); `shaft`: on the motor-shaft rate N omega (eqs. 61, 73 read literally) |
| `estimator` | `predictor`, `current` | L5 | `predictor`: the regulator uses x(k|k-1) (Matlab's discrete `lqgreg` default); `current`: x(k|k). Closed loop only |
| `covariance` | `posterior`, `prior` | L5 | `posterior`: P-hat of eq. 88, the estimate-error covariance the text describes; `prior`: P-bar of eq. 89. Kalman tables only |

Options that do not act on a number keep their default in its variant names. Fixed choices
(not options): V = 4.3542 m/s (erratum L9), g = 9.81 m/s^2, A_z = 45 deg, sigma_GPS = 2 cm,
sigma_theta = 5 and 10 deg, sigma_ENC = 3 * 2 pi / (resolution Ts), zero-order hold,
B* and S in the middle unless swept, C swept over the body (0 to 0.8128 m from the back),
and sigma_xdot by the thesis' formula |V sigma_phi - L_A sigma_phidot| (Section 4.2.1).
"""


def _progress():
    """tqdm when available (auto-disabled off a terminal)."""
    try:
        from tqdm.auto import tqdm
    except ImportError:  # pragma: no cover - tqdm is a dependency
        return lambda it, **kw: it
    return lambda it, **kw: tqdm(it, leave=False, disable=None, **kw)


@dataclass
class _Grids:
    """Grid sizes of the full and the quick report."""

    n_c: int
    n_s: int
    n_s_fine: int
    n_b: int
    n_c_loop: int
    mc_runs: int
    mc_steps: int
    mc_burn: int
    mc_c: tuple[float, ...]

    @classmethod
    def make(cls, quick: bool) -> _Grids:
        if quick:
            return cls(41, 41, 161, 21, 11, 40, 400, 150, (0.0, BODY))
        return cls(101, 101, 481, 61, 101, 200, 1000, 200, (0.0, POS_S, BODY))


_CUR = DEFAULT.replace(estimator="current").name
_AHP = json.loads(THESIS_FILE.read_text())["ahp"]
SYNTHESIS = Choice("synthesis", **_AHP["synthesis"])  # declared in the thesis file beside the ratings


def _computation(name: str, why: str, acts: tuple[str, ...], consumes: tuple[str, ...] = ()) -> Computation:
    """A computation scored under the default variant; ``acts``: the options acting on its numbers."""
    return Computation(name, DEFAULT.name, why, choices=tuple(CHOICES[o] for o in acts),
                       inert=tuple(o for o in OPTIONS if o not in acts), consumes=consumes)


COMPUTATIONS = (
    Computation("ahp_synthesis", SYNTHESIS.label, "the goodness and overall scores of Table 2.1 from the "
                "global weights and the ratings", choices=(SYNTHESIS,)),
    _computation("model", "the vehicle model of Chapter 3 (poles, controllability, observability scans)",
                 ("ke",)),
    _computation("kalman_gps", "the steady-state Kalman filter of eqs. 88-89 with the GPS alone (Figs. "
                 "4.5-4.19, torque and motor models)", ("ke", "process_noise", "covariance")),
    _computation("kalman", "the steady-state Kalman filter of eqs. 88-89, with and without encoders "
                 "(Table 4.1, Figs. 4.20, 4.22)", ("ke", "process_noise", "encoder_noise", "covariance")),
    _computation("lqg_loop", "one LQG loop for Table 4.2, the mean closed-loop sigma and Fig. 4.25: the "
                 "Kalman filter of Table 4.1 with the regulator of eq. 96", ("ke", "process_noise",
                                                                            "encoder_noise", "estimator"),
                 consumes=("kalman",)),
)
_COMP = {c.name: c for c in COMPUTATIONS}


def _grid(computation: str) -> list[Variant]:
    """Every variant over the options acting on a computation (its declared one first)."""
    return Variant.grid(*(c.option for c in _COMP[computation].choices))


class _Builder(ReportBuilder):
    """Computes every part of the report; one method per part."""

    def __init__(self, study: Leonard, grids: _Grids, report, par: Parallel | None = None) -> None:
        super().__init__(report, load_thesis(THESIS_FILE))
        report.declare(*COMPUTATIONS)   # after the thesis file: fitted choices name its numbers
        self.st, self.g = study, grids
        self.par = par or Parallel()
        self.progress = _progress()
        self.c = np.linspace(0.0, BODY, grids.n_c)
        self.s = np.linspace(0.0, BODY, grids.n_s)

    # ---- Table 2.1 ------------------------------------------------------------------------
    def ahp(self) -> None:
        """Table 2.1: row geometric means, local and global weights, goodness and overall score."""
        doc = _AHP
        root = ahp.Node.from_dict(doc["hierarchy"])
        one = "method=eigen"
        for node in root.walk():
            if not node.children or node.judgments is None:
                continue
            prefix = "ahp.level2" if node is root else f"ahp.level3.{node.name}"
            geo = np.exp(np.log(node.judgments).mean(axis=1))
            loc = node.local_priorities("eigen")
            for k, child in enumerate(node.children):
                self.entry(f"{prefix}.geomean.{child.name}", {one: geo[k]})
                self.entry(f"{prefix}.local.{child.name}", {one: loc[k]})
        for leaf, w in ahp.leaf_weights(root).items():
            self.entry(f"ahp.level3.global.{leaf}", {one: w})
        lw = ahp.leaf_weights(root)
        res = {mode: ahp.synthesize(lw, doc["ratings"], mode=mode)
               for mode in ("raw", "distributive", "ideal")}
        for alt in doc["alternatives"]:
            self.entry(f"ahp.goodness.{alt}", {f"synthesis={m}": r.goodness[alt] for m, r in res.items()},
                       computation="ahp_synthesis", group="ahp.overall")
            self.entry(f"ahp.{alt}", {f"synthesis={m}": r.overall[alt] for m, r in res.items()},
                       computation="ahp_synthesis", group="ahp.overall")

    # ---- poles, controllability, observability --------------------------------------------
    def structure(self) -> None:
        """Poles (Fig. 3.7), controllability, eq. 92's point, erratum L7; Figs. 4.11, 4.18."""
        st = self.st
        ke = _grid("model")
        for motor, key in ((False, "no_motors"), (True, "motors")):
            F, _ = st.continuous(st.params(0.0, POS_S), motor)
            n_zero = int(np.sum(np.abs(np.linalg.eigvals(F[0])) < 1e-9))
            self.entry(f"poles.{key}.n_zero", {DEFAULT.name: n_zero}, computation="model")
        for fwd, sense in ((True, "forward"), (False, "backward")):
            speed = Case(forward=fwd).V
            F, _ = st.continuous(st.params(0.0, POS_S, V=speed), False)
            self.entry(f"poles.no_motors.alpha.{sense}", {DEFAULT.name: F[0, 1, 1]}, computation="model")
            Fm = {v.name: st.continuous(st.params(0.0, POS_S, V=speed, variant=v), True)[0][0]
                  for v in ke}
            self.entry(f"poles.motors.alpha_prime.{sense}", {n: f[1, 1] for n, f in Fm.items()},
                       computation="model", note="" if fwd else "k_E in SI makes alpha' > 0 backward (erratum L1)")
            if fwd:
                self.entry("poles.motors.gamma", {n: f[0, 0] for n, f in Fm.items()}, computation="model")
        self.entry("poles.motors.alpha_prime.backward_C21_H_400", {DEFAULT.name: None}, computation="model")
        ranks = [st.ctrb_rank(self.c, Case(motor=mo, forward=fw)) for mo in (False, True)
                 for fw in (True, False)]
        self.entry("controllability.rank", {DEFAULT.name: min(ranks)}, computation="model",
                   note="minimum over C along the body, torque and motor models, both senses")
        self._observability()
        self._fig4_11()
        self._fig4_18()

    def _observability(self) -> None:
        """Rank-drop scans: eq. 92's point (both senses) and the motor model's loss (L7)."""
        st = self.st
        drops = {}
        for motor in (False, True):
            for fwd in (True, False):
                for v in _grid("model"):
                    drops[(motor, fwd, v.name)] = st.observability_drops(
                        case=Case(motor=motor, forward=fwd), variant=v)
        def sing(key):  # the scan's rank drop; several would be reported, not picked from
            d = drops[key]
            return (d[0] if len(d) == 1 else None), (f"; {len(d)} drops in the scan: "
                                                     + ", ".join(f"{x:.4f}" for x in d) if len(d) > 1 else "")
        for key, fwd in (("singularity.L_S", True), ("singularity.L_S_backward", False)):
            value, more = sing((False, fwd, DEFAULT.name))
            self.entry(key, {DEFAULT.name: value}, computation="model", note=f"the rank drop of the GPS-only "
                       f"observability matrix scanned over S from -2 to 3 m, torque model, C at the back, "
                       f"{'forward' if fwd else 'backward'}" + more)
        inside = lambda s: s is not None and 0.0 <= s <= BODY
        for fwd, sense in ((True, "forward"), (False, "backward")):
            found = {v.name: drops[(True, fwd, v.name)] for v in _grid("model")}
            self.entry(f"observability_loss.motor_gps.{sense}",
                       {n: sum(inside(s) for s in d) for n, d in found.items()}, computation="model",
                       note="rank drops of the GPS-only observability matrix (motor model, scanned over S from "
                            "-2 to 3 m, the same for every C) at S = " + "; ".join(
                                f"`{n.split(',')[0]}`: " + (", ".join(f"{s:.4f}" for s in d) or "none")
                                for n, d in found.items()) + " m; the body spans 0 to 0.8128 m (erratum L7)")
        any_inside = any(inside(s) for d in drops.values() for s in d)
        self.entry("observability.rank", {DEFAULT.name: 4 if any_inside else 5}, computation="model",
                   note="4 where a GPS-only rank drop lies on the body (motor model, default variant)")

    def _fig4_11(self) -> None:
        """Singularity vs the mass centre (scans) with the > 30 cm region (Kalman grid over B*, S)."""
        st, g = self.st, self.g
        b = np.linspace(0.05, BODY - 0.05, g.n_b)
        sing = []
        for bk in self.progress(b, desc="Fig. 4.11 scans"):
            d = st.observability_drops(b=bk, case=Case(motor=False, forward=False), lo=-4, hi=6, n=201)
            sing.append(min(d, key=lambda s: abs(s - BODY)) if d else np.nan)
        s = np.linspace(0.0, 1.6, g.n_s)
        sw = st.kalman(0.0, s[None, :], b[:, None], case=Case(motor=False, forward=False),
                       parallel=self.par)
        x = np.where(sw.failed, np.inf, sw["x"])
        fig, ax = self.figure("fig4_11", "Backward motion, C in the back, torque model: antenna "
                              "position of the unobservability singularity vs the mass centre B* "
                              "(rank-drop scan) and where the cross-track sigma exceeds 30 cm (grey).")
        ax.contourf(b, s, (x > 0.3).T.astype(float), levels=[0.5, 1.5], colors=["0.8"])
        ax.plot(b, sing, "k-", label="singularity (scan)")
        ax.axhline(BODY, ls="--", color="k", lw=0.8, label="front of the body")
        ax.axvspan(0.0, POS_A, hatch="//", fill=False, lw=0, label="B* behind the axle (tilts)")
        ax.set(xlabel="B* from the back [m]", ylabel="S from the back [m]", ylim=(0, 1.6), xlim=(0, BODY))
        ax.legend(loc="upper right", fontsize=8)

    def _fig4_18(self) -> None:
        """alpha' vs the mass centre, both senses, both k_E readings."""
        st = self.st
        b = np.linspace(0.0, BODY, 161)
        fig, ax = self.figure("fig4_18", "Motor model: alpha' (eq. 71) vs the mass centre B*; "
                              "negative = stable yaw-rate pole. The SI k_E (erratum L1) makes "
                              "backward motion unstable with B* in the middle.")
        for v, ls in ((DEFAULT, "-"), (Variant(ke="si"), "--")):
            for fwd, col in ((True, "C0"), (False, "C3")):
                F, _ = st.continuous(st.params(0.0, POS_S, b, V=Case(forward=fwd).V, variant=v), True)
                ax.plot(b, F[:, 1, 1], ls, color=col,
                        label=f"{'forward' if fwd else 'backward'}, k_E {v.ke}")
        ax.axhline(0.0, color="k", lw=0.8)
        ax.axvline(POS_B, color="0.5", ls=":", label="B* in the middle")
        ax.set(xlabel="B* from the back [m]", ylabel="alpha' [1/s]")
        ax.legend(fontsize=8)

    # ---- Kalman sweeps, Figs. 4.5-4.19 -------------------------------------------------------
    def optimal_antenna(self, case: Case) -> tuple[float | None, float, np.ndarray]:
        """(intersection of the C-front and C-back curves, argmin of the worst case, worst case)."""
        st, s = self.st, self.s
        ends = st.kalman(np.array([0.0, BODY])[:, None], s[None, :], case=case, parallel=self.par)
        env = st.kalman(self.c[:, None], s[None, :], case=case, parallel=self.par)["x"].max(axis=0)
        k = int(np.nanargmin(env))
        diff = lambda sk: float(np.diff(st.kalman(np.array([0.0, BODY]), sk, case=case)["x"])[0])  # 2 points
        d = np.diff(ends["x"], axis=0)[0]
        sign = np.flatnonzero(np.sign(d[:-1]) != np.sign(d[1:]))
        cross = None
        if sign.size:
            j = sign[np.argmin(np.abs(sign - k))]
            cross = scipy.optimize.brentq(diff, s[j], s[j + 1], xtol=1e-9)
        return cross, float(s[k]), env

    def sweeps(self) -> None:
        """Torque-model sweeps (Figs. 4.5-4.17) and the motor-model extremes (Fig. 4.19)."""
        st, c, s = self.st, self.c, self.s
        fwd, bwd = Case(motor=False), Case(motor=False, forward=False)
        sw = {True: st.kalman(c[:, None], s[None, :], case=fwd, parallel=self.par),
              False: st.kalman(c[:, None], s[None, :], case=bwd, parallel=self.par)}
        self._fig4_5()
        self._fig4_6_7(sw[True])
        self._fig4_12_14(sw)
        self._fig4_15(sw, fwd, bwd)
        self._fig4_17()
        self._fig4_19()

    def _fig4_5(self) -> None:
        """Convergence of the covariance recursion (Fig. 4.5)."""
        hist = self.st.convergence(0.0, POS_S, case=Case(motor=False))
        ss = self.st.kalman(0.0, POS_S, case=Case(motor=False), parallel=self.par).std
        dev = np.abs(hist.std_post / ss - 1.0).max(axis=1)
        ok = dev < 0.01
        k = next(i for i in range(len(ok)) if ok[i:].all()) + 1
        self.entry("fig4_5.iterations_to_converge", {DEFAULT.name: k}, computation="kalman_gps",
                   note="posterior sigmas within 1 % of steady state from P0 = I, C back, S middle, torque "
                        "model, GPS only")
        fig, ax = self.figure("fig4_5", "Convergence of the covariance recursion (eqs. 88-89) from "
                              "P0 = I: posterior sigmas over the updates (C back, S middle, "
                              "torque model, forward).")
        n = np.arange(1, len(dev) + 1)
        for i, name in enumerate(STATES):
            ax.semilogy(n, hist.std_post[:, i], "o-", label=name)
        ax.set(xlabel="measurement update", ylabel="sigma (SI)")
        ax.legend(fontsize=8)

    def _fig4_6_7(self, sw_f: Sweep) -> None:
        """S sweeps with C at the back, forward (Fig. 4.6) and backward through the singularity (Fig. 4.7)."""
        st, s = self.st, self.s
        x = sw_f["x"][0]
        self.entry("fig4_6.forward.x.max", {DEFAULT.name: np.nanmax(x)}, computation="kalman_gps")
        self.entry("fig4_6.forward.x.min", {DEFAULT.name: np.nanmin(x)}, computation="kalman_gps")
        s_fine = np.linspace(0.0, 1.2, self.g.n_s_fine)
        sw_b = st.kalman(0.0, s_fine, case=Case(motor=False, forward=False), parallel=self.par)
        xb = np.where(sw_b.failed, np.inf, sw_b["x"])
        self.entry("singularity.L_S_fig4_7", {DEFAULT.name: s_fine[int(np.argmax(xb))]}, computation="kalman_gps",
                   note="peak of the backward S sweep (Fig. 4.7), C at the back")
        for name, sens, grid, sweep in (("fig4_6", "forward", s, sw_f), ("fig4_7", "backward", s_fine, sw_b)):
            fig, axes = self.figure(name, f"States' standard deviations vs the antenna position, C in the "
                                    f"back, {sens} motion, torque model, GPS only "
                                    f"(Fig. {name[3]}.{name[5:]}).",
                                    ncols=3, nrows=2, width=4.0, height=3.0)
            for ax, state in zip(axes.ravel(), ("xdot",) + STATES):
                y = sweep[state][0] if sweep is sw_f else sweep[state]
                ax.semilogy(grid, y)
                ax.set(title=state, ylabel=f"sigma [{UNITS[state]}]", xlabel="S from the back [m]")

    def _fig4_12_14(self, sw: dict) -> None:
        """x vs S for three C (Fig. 4.12), the (C, S) map (4.13), all C and the worst case (4.14)."""
        c, s = self.c, self.s
        fig, ax = self.figure("fig4_12", "Cross-track sigma vs S for C in the back, middle and front "
                              "(forward, torque model, GPS only).")
        for k, lab in ((0, "C back"), (len(c) // 2, "C middle"), (-1, "C front")):
            ax.plot(s, sw[True]["x"][k], label=lab)
        ax.set(xlabel="S from the back [m]", ylabel="sigma_x [m]")
        ax.legend()
        trough = np.diagonal(sw[True]["x"]) if len(c) == len(s) else np.array([np.nan])
        self.entry("fig4_13.trough", {DEFAULT.name: np.nanmax(trough)}, computation="kalman_gps",
                   note="largest cross-track sigma along the diagonal S = C")
        fig, axes = self.figure("fig4_13", "Cross-track sigma over (C, S), forward (left) and backward "
                                "(right), torque model, GPS only; log colour scale.", ncols=2, width=5.2)
        from matplotlib.colors import LogNorm
        for ax, fw in zip(axes, (True, False)):
            m = ax.pcolormesh(s, c, sw[fw]["x"], norm=LogNorm(), shading="auto")
            fig.colorbar(m, ax=ax, label="sigma_x [m]")
            ax.set(xlabel="S from the back [m]", ylabel="C from the back [m]",
                   title="forward" if fw else "backward")
        fig, ax = self.figure("fig4_14", "Cross-track sigma vs S for every C (thin) and the worst case "
                              "over C (thick), forward, torque model.")
        ax.plot(s, sw[True]["x"].T, color="0.7", lw=0.5)
        ax.plot(s, sw[True]["x"].max(axis=0), "k", lw=2)
        ax.set(xlabel="S from the back [m]", ylabel="sigma_x [m]")

    def _fig4_15(self, sw: dict, fwd: Case, bwd: Case) -> None:
        """Optimal antenna position and the extreme-C curves of the torque model (Fig. 4.15)."""
        mid = int(np.argmin(np.abs(self.s - POS_S)))
        cross_f, argmin_f, env_f = self.optimal_antenna(fwd)
        _, argmin_b, env_b = self.optimal_antenna(bwd)
        self.entry("optimal_S.forward", {DEFAULT.name: cross_f if cross_f is not None else argmin_f},
                   computation="kalman_gps", note=f"intersection of the C-front and C-back curves (the thesis' method); "
                        f"argmin of the worst case over C: {argmin_f:.4f} m")
        self.entry("optimal_S.backward", {DEFAULT.name: argmin_b}, computation="kalman_gps",
                   note="argmin over S of the worst case over C")
        kb = int(np.nanargmin(env_b))
        self.entry("fig4_15.backward.x.total", {DEFAULT.name: env_b[kb]}, computation="kalman_gps",
                   note="worst case over C at the backward optimum")
        for key, value in (("fig4_15.backward.back_vs_middle_diff", abs(env_b[0] - env_b[mid])),
                           ("fig4_15.forward.S_back.x_max", env_f[0]), ("fig4_15.forward.S_middle.x_max", env_f[mid])):
            self.entry(key, {DEFAULT.name: value}, computation="kalman_gps")
        self._extremes_figure("fig4_15", sw, (argmin_f if cross_f is None else cross_f, argmin_b),
                              "torque model (Fig. 4.15)")

    def _extremes_figure(self, name: str, sw: dict, opt: tuple, what: str) -> None:
        """C-front and C-back curves vs S, forward and backward, with the optima marked."""
        fig, axes = self.figure(name, f"Cross-track sigma vs S for C in the front and in the back, "
                                f"forward (left) and backward (right), {what}; dotted: optimum.",
                                ncols=2, width=5.0)
        for ax, fw, so in zip(axes, (True, False), opt):
            ax.plot(self.s, sw[fw]["x"][0], label="C back")
            ax.plot(self.s, sw[fw]["x"][-1], label="C front")
            ax.axvline(so, ls=":", color="k")
            ax.set(xlabel="S from the back [m]", ylabel="sigma_x [m]", title="forward" if fw else "backward")
            ax.legend()

    def _fig4_17(self) -> None:
        """x vs C for the best torque-model configuration, both senses (Fig. 4.17)."""
        c = self.c
        f = self.st.kalman(c, POS_S, case=Case(motor=False), parallel=self.par)["x"]
        b = self.st.kalman(c, POS_S, case=Case(motor=False, forward=False), parallel=self.par)["x"]
        mid = int(np.argmin(np.abs(c - POS_B)))
        self.entry("fig4_17.C_middle.backward_over_forward", {DEFAULT.name: b[mid] / f[mid]}, computation="kalman_gps")
        fig, ax = self.figure("fig4_17", "Cross-track sigma vs C for the best torque-model "
                              "configuration (S and B* in the middle), forward and backward.")
        ax.plot(c, f, label="forward")
        ax.plot(c, b, label="backward")
        ax.set(xlabel="C from the back [m]", ylabel="sigma_x [m]")
        ax.legend()

    def _fig4_19(self) -> None:
        """Motor model: optimal antenna position in both senses and the extreme-C curves (Fig. 4.19)."""
        st, c, s = self.st, self.c, self.s
        cases = {True: Case(motor=True), False: Case(motor=True, forward=False)}
        sw = {fw: st.kalman(c[:, None], s[None, :], case=cs, parallel=self.par)
              for fw, cs in cases.items()}
        opt = {}
        for fw, key in ((True, "optimal_S.with_motors"), (False, "optimal_S.with_motors.backward")):
            cross, argmin, env = self.optimal_antenna(cases[fw])
            opt[fw] = (cross if cross is not None else argmin, env)
            self.entry(key, {DEFAULT.name: opt[fw][0]}, computation="kalman_gps",
                       note=f"intersection of the C-front and C-back curves; argmin of the worst "
                            f"case: {argmin:.4f} m")
        mid = int(np.argmin(np.abs(s - POS_S)))
        self.entry("fig4_19.backward_over_forward", {DEFAULT.name: opt[False][1][mid] / opt[True][1][mid]},
                   computation="kalman_gps", note="worst case over C at S in the middle, backward / forward")
        self._extremes_figure("fig4_19", sw, (opt[True][0], opt[False][0]), "motor model (Fig. 4.19)")

    # ---- Table 4.1 ------------------------------------------------------------------------------
    def table4_1(self) -> None:
        """Table 4.1 for every Kalman variant (motor model, S middle, Ts 0.5 s); Figs. 4.20, 4.22."""
        st, c = self.st, self.c
        variants = _grid("kalman")
        res: dict[str, dict[bool, Sweep]] = {}
        for v in self.progress(variants, desc="Table 4.1 variants"):
            res[v.name] = {enc: st.kalman(c, POS_S, case=Case(encoders=enc), variant=v)
                           for enc in (False, True)}
        cells = {}
        for enc, col in ((False, "no_encoders"), (True, "encoders")):
            for state in ("xdot",) + STATES:
                span = ("min", "max") if state in ("xdot", "x") else ("max",)
                for mm in span:
                    f = np.nanmin if mm == "min" else np.nanmax
                    vals = {n: f(r[enc][state]) for n, r in res.items()}
                    cells[(col, state, mm)] = vals
                    note = ""
                    if state == "xdot":
                        ex = f(res[DEFAULT.name][enc].xdot_exact)
                        note = f"thesis' formula; from the full covariance: {ex:.4g}"
                    self.entry(f"table4_1.{col}.{state}.{mm}", vals, computation="kalman", note=note)
        self._improvements("table4_1", cells, ("no_encoders", "encoders"))
        self._fig4_20()
        self._fig4_22(res[DEFAULT.name])

    def _improvements(self, table: str, cells: dict, cols: tuple[str, str]) -> None:
        """100 (1 - mean(second) / mean(first)), means over min and max when both are printed."""
        for state in ("xdot",) + STATES:
            spans = ("min", "max") if state in ("xdot", "x") else ("max",)
            names = cells[(cols[0], state, "max")].keys()
            vals = {}
            for n in names:
                a = np.mean([cells[(cols[0], state, mm)][n] for mm in spans])
                b = np.mean([cells[(cols[1], state, mm)][n] for mm in spans])
                vals[n] = 100.0 * (1.0 - b / a)
            self.entry(f"{table}.improvement.{state}", vals,
                       computation="kalman" if table == "table4_1" else "lqg_loop")

    def _fig4_20(self) -> None:
        """Encoder resolutions 500/1000/2000 PPR (Fig. 4.20)."""
        st, c = self.st, self.c
        fig, axes = self.figure("fig4_20", "States' sigmas vs C with encoders of 500, 1000 and "
                                "2000 PPR and without encoders (motor model, S middle, forward, Ts 0.5 s).",
                                ncols=3, nrows=2, width=4.0, height=3.0)
        curves = {"no encoders": st.kalman(c, POS_S, case=Case(encoders=False), parallel=self.par)}
        for res in (500, 1000, 2000):
            curves[f"{res} PPR"] = st.kalman(c, POS_S, case=Case(encoders=True, resolution=res),
                                             parallel=self.par)
        for ax, state in zip(axes.ravel(), ("xdot",) + STATES):
            for lab, sw in curves.items():
                ax.plot(c, sw[state], label=lab)
            ax.set(title=state, ylabel=f"sigma [{UNITS[state]}]", xlabel="C from the back [m]")
        axes.ravel()[0].legend(fontsize=7)
        x = {k: float(np.max(v["x"])) for k, v in curves.items()}
        self.rep.add_section("Fig. 4.20: encoder resolution", "Worst-case cross-track sigma over C: " +
                             ", ".join(f"{k} {v * 100:.3f} cm" for k, v in x.items()) +
                             f". 2000 PPR improves it by {100 * (1 - x['2000 PPR'] / x['1000 PPR']):.1f} % "
                             "over 1000 PPR (the thesis: 'little improvement').")

    def _fig4_22(self, res: dict) -> None:
        """Final configuration with and without encoders (Fig. 4.22)."""
        fig, axes = self.figure("fig4_22", "Final configuration (motor model, S and B* in the middle, "
                                "forward, Ts 0.5 s, 1000 PPR): states' sigmas vs C with and without "
                                "encoders (the data of Table 4.1).", ncols=3, nrows=2, width=4.0, height=3.0)
        for ax, state in zip(axes.ravel(), ("xdot",) + STATES):
            ax.plot(self.c, res[False][state], label="GPS only")
            ax.plot(self.c, res[True][state], label="GPS + encoders")
            ax.set(title=state, ylabel=f"sigma [{UNITS[state]}]", xlabel="C from the back [m]")
        axes.ravel()[0].legend(fontsize=7)

    # ---- Table 4.2 ------------------------------------------------------------------------------
    def table4_2(self) -> None:
        """Table 4.2 (Lyapunov closed loop, Ts 0.5 and 0.2 s) for every loop variant; Fig. 4.24."""
        st = self.st
        c = np.linspace(0.0, BODY, self.g.n_c_loop)
        variants = _grid("lqg_loop")
        res: dict[str, dict[float, Sweep]] = {}
        for v in self.progress(variants, desc="Table 4.2 variants"):
            res[v.name] = {Ts: st.closed_loop(c, case=Case(encoders=True, Ts=Ts), variant=v)
                           for Ts in (0.5, 0.2)}
        cells = {}
        for Ts, col in ((0.5, "ts0_5"), (0.2, "ts0_2")):
            for state in ("xdot",) + STATES:
                for mm in (("min", "max") if state in ("xdot", "x") else ("max",)):
                    f = np.min if mm == "min" else np.max
                    vals = {n: f(r[Ts][state]) for n, r in res.items()}
                    cells[(col, state, mm)] = vals
                    self.entry(f"table4_2.{col}.{state}.{mm}", vals, computation="lqg_loop")
            self.entry(f"closed_loop.{col}.x_avg", {n: np.mean(r[Ts]["x"]) for n, r in res.items()},
                       computation="lqg_loop",
                       note="mean over C of the closed-loop cross-track sigma (Lyapunov)")
        self._improvements("table4_2", cells, ("ts0_5", "ts0_2"))
        self._fig4_24(c, res)

    def _fig4_24(self, c: np.ndarray, res: dict) -> None:
        """Closed-loop sigmas vs C, both sample times, both estimator forms (Fig. 4.24)."""
        cur = DEFAULT.replace(estimator="current").name
        fig, axes = self.figure("fig4_24", "Closed-loop (LQG) state sigmas vs C from the Lyapunov "
                                "equation, Ts 0.5 s and 0.2 s; solid: default (predictor), dashed: "
                                "current estimator.", ncols=3, nrows=2, width=4.0, height=3.0)
        for ax, state in zip(axes.ravel(), ("xdot",) + STATES):
            for Ts, col in ((0.5, "C0"), (0.2, "C1")):
                ax.plot(c, res[DEFAULT.name][Ts][state], "-", color=col, label=f"Ts {Ts}")
                ax.plot(c, res[cur][Ts][state], "--", color=col)
            ax.set(title=state, ylabel=f"sigma [{UNITS[state]}]", xlabel="C from the back [m]")
        axes.ravel()[0].legend(fontsize=7)

    # ---- Monte Carlo, Fig. 4.25 -----------------------------------------------------------------
    def monte_carlo(self) -> None:
        """Fig. 4.25: the nonlinear closed loop at Ts 0.2 s, both estimator forms, against Lyapunov."""
        g, st = self.g, self.st
        case = Case(encoders=True, Ts=0.2)
        cs = list(g.mc_c)
        out, lyap = {}, {}
        for v in (DEFAULT, Variant.parse(_CUR)):
            mc = MonteCarlo(st, case, v)
            t0 = time.perf_counter()
            out[v.name] = mc.run(cs, n_runs=g.mc_runs, n_steps=g.mc_steps, burn_in=g.mc_burn, parallel=self.par,
                                 name=f"monte_carlo_{v.estimator}")
            out[v.name]["seconds"] = time.perf_counter() - t0
            lyap[v.name] = st.closed_loop(np.array(cs), case=case, variant=v).std
        x = IX["x"]
        k = int(np.argmax(out[DEFAULT.name]["rms"][:, x]))
        r0 = out[DEFAULT.name]
        self.entry("fig4_25.ts0_2.x", {n: float(np.max(r["rms"][:, x])) for n, r in out.items()},
                   computation="lqg_loop",
                   note="nonlinear Monte Carlo, RMS cross-track error about zero, worst over C in "
                        + ", ".join(f"{c:.3f}" for c in cs) + f" m; there (C = {cs[k]:.3f} m) the "
                        f"mean offset is {r0['mean'][k, x]:+.4f} m and the spread about it "
                        f"{r0['std'][k, x]:.4f} m")
        self._mc_section(cs, out, lyap)
        self._fig4_25(out[DEFAULT.name], lyap[DEFAULT.name])

    def _mc_section(self, cs: list, out: dict, lyap: dict) -> None:
        """Markdown table: Monte Carlo against Lyapunov per C and state."""
        rows = ["| variant | C [m] | state | MC sigma | Lyapunov sigma | MC / Lyapunov | MC mean | MC RMS |",
                "|---|---|---|---|---|---|---|---|"]
        for n, r in out.items():
            for k, ck in enumerate(cs):
                for state in ("x", "y", "phi"):
                    i = IX[state]
                    rows.append(f"| `{n.split(',')[3]}` | {ck:.3f} | {state} | {r['std'][k, i]:.4f} | "
                                f"{lyap[n][k, i]:.4f} | {r['std'][k, i] / lyap[n][k, i]:.3f} | "
                                f"{r['mean'][k, i]:+.4f} | {r['rms'][k, i]:.4f} |")
        r0 = out[DEFAULT.name]
        div = sum(int(np.sum(r["diverged"])) for r in out.values())
        text = (f"{r0['n_runs']} runs x {r0['n_steps']} periods of 0.2 s per C (first {r0['burn_in']} "
                f"dropped), nonlinear plant (RK4, {r0['n_sub']} substeps per period), noise injected "
                f"as eq. 87 (the speed row on the forward speed of the axle, the physical reading "
                f"of the linear model's ydot) and Section 4.1.1; {div} runs spun out (|phi| > 90 "
                f"deg, left out); {r0['seconds']:.1f} s for the default variant. "
                f"Nominal voltage {r0['u0'][0][0]:.1f} V per motor (k_E printed: the back-EMF at "
                f"4.35 m/s; erratum L1). The ensemble mean of x and y is not zero: the slip noise "
                f"correlates ydot and phidot (eq. 87's second column), which the nonlinear yaw "
                f"dynamics turn into a steady yaw bias that the regulator (no integral action) "
                f"leaves as a cross-track offset. Fig. 4.25 speaks of the cross-track error, so "
                f"the number scored is the RMS about zero (the spread about the mean and the "
                f"offset are listed beside it).\n\n")
        self.rep.add_section("Monte Carlo of the nonlinear loop (Fig. 4.25)", text + "\n".join(rows))

    def _fig4_25(self, r: dict, lyap: np.ndarray) -> None:
        """Five cross-track histories and the ensemble sigma over time (Fig. 4.25)."""
        fig, axes = self.figure("fig4_25", "Direct simulation of the nonlinear closed loop, Ts 0.2 s, "
                                "C in the back (default variant): cross-track error of five runs, the "
                                "ensemble sigma over time and the Lyapunov sigma.", ncols=2, width=5.2)
        t = r["t"]
        axes[0].plot(t, r["x_traj"][0].T, lw=0.7)
        axes[0].set(xlabel="t [s]", ylabel="x [m]", title="five runs")
        axes[1].plot(t, r["x_std_t"][0], label="Monte Carlo sigma_x")
        axes[1].axhline(lyap[0, IX["x"]], color="k", ls="--", label="Lyapunov")
        axes[1].axhline(0.1, color="C3", ls=":", label="10 cm")
        axes[1].set(xlabel="t [s]", ylabel="sigma_x [m]", title="ensemble sigma")
        axes[1].legend()


def run_report(out: Path, quick: bool = False, only: str | None = None, runs: int | None = None,
               workers: int | None = None, scheduler: str | None = None, resume: bool = False) -> object:
    """Run the Leonard study and write ``out/report.md``, ``report.json`` and the figures.

    Parameters
    ----------
    out : Path
        Output folder (created).
    quick : bool
        Coarser grids and fewer Monte Carlo runs (what ``make demo`` uses).
    only : str, optional
        One part of :data:`PARTS`.
    runs : int, optional
        Monte Carlo runs in total over its table (both estimator forms x the C positions),
        split evenly; default 200 per cell (quick: 40).
    workers, scheduler : optional
        Run the Kalman sweep blocks and the Monte Carlo chunks on a Dask LocalCluster of
        ``workers`` processes or on the scheduler at ``scheduler`` (:mod:`runtime.parallel`);
        the numbers do not depend on it.
    resume : bool
        Reuse the chunks an interrupted run left in ``out/.chunks``.

    Returns
    -------
    runtime.report.Report
    """
    from runtime.report import Report

    if only is not None and only not in PARTS:
        raise ValueError(f"run_report: only must be one of {PARTS}, got {only!r}")
    grids = _Grids.make(quick)
    if runs is not None:
        cells = 2 * len(grids.mc_c)
        if runs < 2 * cells or runs % cells:
            raise OptionError(f"--runs {runs}: the Monte Carlo table has {cells} cells (2 estimator forms x "
                             f"{len(grids.mc_c)} C positions); give a multiple of {cells}, at least {2 * cells}")
        grids = dataclasses.replace(grids, mc_runs=runs // cells)
    t_start = time.perf_counter()
    rep = Report("leonard", "Leonard: GPS navigation study (thesis 000, Chapters 2 and 4) reproduced")
    rep.variants_doc = VARIANTS_DOC
    with Parallel.from_options(Path(out) / ".chunks", workers, scheduler, resume) as par:
        b = _Builder(Leonard(), grids, rep, par)
        timings = b.run_parts(PARTS, only)
    rep.meta = {"quick": quick, "only": only, "grids": dataclasses.asdict(b.g), "seconds": timings}
    t0 = time.perf_counter()
    rep.write(out)   # figures first, then the json/md (rewritten below with the totals)
    timings["write"] = round(time.perf_counter() - t0, 3)
    rep.meta["total_seconds"] = round(time.perf_counter() - t_start, 3)
    rep.write_text(out)
    print(rep.summary())
    print(f"wrote {Path(out) / 'report.md'} ({rep.meta['total_seconds']:.1f} s)")
    return rep
