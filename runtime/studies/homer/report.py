"""The HOMER report: every thesis number beside ours."""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from runtime import trajectories as tr
from runtime.closed_loop import Backend, Results, Run
from runtime.control import ziegler_nichols
from runtime.parallel import Parallel
from runtime.report import Computation, ReportBuilder

from .plant import HARDWARE, PlantOptions
from .robustness import (
    Combination,
    robustness_grid,
    robustness_rows,
    robustness_run,
    runs_per_combination,
)
from .setup import (
    ASSUMPTIONS,
    GROUP_OF,
    LIMITS,
    PARTS,
    TUNING_WORKSPACE,
    WORKSPACE,
    HomerStudy,
)
from .tuning import (
    growth_rate,
    oscillation_period,
    ultimate_gain,
)

# =========================================================================== the report
COMPUTATIONS = (
    Computation("latency_model", "stamped", "Ch. IV: the latency is of the measurements ('latent "
                "measurements'), so the late pose is compared with the reference of its own time stamp; "
                "the caster encoders are onboard and current (Ch. V)"),
    Computation("experiments", "no_latency", "Ch. V: the onboard EKF propagates each measurement to the "
                "time the control is applied, so the controller sees no latency; the motors get the voltages "
                "of eq. 2.43 (hardware drive); no friction or slope (magnitudes not in the thesis)"),
    Computation("tuning", "voltage", "Ch. VI.B tuned on the hardware, whose motors are 'commanded ... at "
                "50 Hz' with the voltages of the motor model (eq. 2.43, Ch. II.D) at the speeds the controller "
                "knows; no friction or slope (magnitudes not in the thesis; see the plant options)"),
    Computation("frequency", "naive", "Ch. VII.A: the acceleration 'was simply truncated' and the "
                "experiments ran on that reference (its inconsistency is the thesis' explanation of "
                "the knee; the consistent one is the fix it proposes)"),
)


TUNING_DRIVES = {"voltage": ("voltage", 0), "force": ("force", 0), "backemf": ("voltage_open", 0),
                 "backemf_delay": ("voltage_open", 1)}   # drive and extra latency steps
TUNING_VARIANTS = tuple(TUNING_DRIVES)
OPTION_SWEEP = (HARDWARE, PlantOptions(drive="force"), PlantOptions(drive="voltage_open"),
                HARDWARE.replace(rolling_resistance=0.005), HARDWARE.replace(rolling_resistance=0.01),
                HARDWARE.replace(rolling_resistance=0.02), HARDWARE.replace(floor_slope_deg=0.5),
                HARDWARE.replace(floor_slope_deg=1.0), HARDWARE.replace(caster_counts=4096),
                HARDWARE.replace(caster_counts=1024))


class _Builder(ReportBuilder):
    """Computes the report's parts, one method each."""

    def __init__(self, study: HomerStudy, quick: bool, report, out: Path, par: Parallel | None = None,
                 runs: int | None = None, hardware: PlantOptions = HARDWARE) -> None:
        super().__init__(report, study.thesis)
        report.declare(*COMPUTATIONS)
        self.st, self.quick, self.out = study, quick, out
        self.par, self.total_runs = par or Parallel(), runs
        self.hw = study.with_options(hardware)  # the plant of the hardware chapters (V-VII)
        self.timing: dict[str, Any] = {}
        self._pd: dict | None = None

    def entry(self, key: str, values: dict, default: str | None = None, **kw):
        """A thesis entry, listed under its figure's group."""
        kw.setdefault("group", GROUP_OF.get(key.split(".")[1], key.split(".")[1]))
        return super().entry(key, values, default, **kw)

    # ---- robustness ------------------------------------------------------------------------
    def robustness(self) -> None:
        """Figs. 5 and 6, the latency models, the drift checks and the timings."""
        st, T = self.st, 0.04
        combos, n = robustness_grid(self.quick)
        n = runs_per_combination(self.total_runs, combos, n)
        total = len(combos) * n
        traj = st.circle(st.value("robustness.circle_radius"), 1.0, T)
        t0 = time.perf_counter()
        st.loop.compiled_step()
        compile_s = time.perf_counter() - t0
        res = st.simulate_chunks(traj, lambda i: robustness_run(st, combos, n, i, T), total, T,
                                 parallel=self.par, name="robustness")
        rows = robustness_rows(combos, n, res)
        self.rep.extra["robustness"] = rows
        self.timing.update(compile_s=round(compile_s, 3), compile_cached=st.loop.compile_info.get("cached"),
                           step_instructions=st.loop.compile_info.get("instructions"),
                           robustness_runs=total, robustness_s=round(res.seconds, 3),
                           per_run_ms=round(1e3 * res.seconds / total, 3), periods=len(traj.t),
                           executor=self.par.executor.description)
        self._python_timing(traj, robustness_run(st, combos, n, total // 2, T), T, res.seconds / total)
        self._robustness_entries(rows)
        variants = self._latency_models(traj, T)
        self._fig5_6(rows)
        self._variants_section(variants)
        self._example_traces(traj, T)
        self._drift(T)
        self.rep.add_section("Robustness table (default latency model)", _robustness_summary(rows) + "\n\n"
                             + _rows_markdown(rows))

    def _python_timing(self, traj, run: Run, T: float, compiled_per_run: float) -> None:
        """The same loop step by step in Python on a part of one run, scaled."""
        K = len(traj.t) if not self.quick else 100
        t0 = time.perf_counter()
        self.st.loop.simulate_python(self.st.start(traj), self.st.stack(traj)[:K], run, Ts=T)
        per_run = (time.perf_counter() - t0) * len(traj.t) / K
        self.timing.update(python_per_run_s=round(per_run, 3), python_periods_timed=K,
                           python_3000_runs_h=round(per_run * 3000 / 3600, 2),
                           speedup=round(per_run / compiled_per_run, 1))

    def _robustness_entries(self, rows: list[dict]) -> None:
        def pick(key: str, **cond) -> list[float]:
            return [r[key] for r in rows if all(abs(r[k] - v) < 1e-9 for k, v in cond.items())]

        note = "mean over the runs of each combination of the per-run maximum; worst combination"
        for what, key in (("position", "position_max_m_mean"), ("orientation", "orientation_max_rad_mean")):
            self.entry(f"homer.fig5.{what}_error.max", {"stamped": max(pick(key, latency_s=0.0))}, note=note)
        self._fig6 = {"pos": pick("position_max_m_mean", latency_s=0.24, mass_scale=1.2, noise_scale=2.0)[0],
                      "ori": pick("orientation_max_rad_mean", latency_s=0.24, mass_scale=1.2, noise_scale=2.0)[0],
                      "below": max(pick("position_max_m_mean", latency_s=0.24, mass_scale=0.8))}

    def _latency_models(self, traj, T: float) -> dict[str, list[dict]]:
        """The three latency models at 0.24 s over mass x noise (fewer runs)."""
        st = self.st
        combos = [Combination(0.24, nz, s) for nz in (1.0, 2.0) for s in (0.8, 0.9, 1.0, 1.1, 1.2)]
        n = 2 if self.quick else 20
        out = {}
        for model in ("stamped", "current_reference", "all_late"):
            def run_at(i: int, model: str = model) -> Run:
                return robustness_run(st, combos, n, i, T, model, seed=1)

            res = st.simulate_chunks(traj, run_at, len(combos) * n, T, parallel=self.par, name=f"latency_{model}")
            out[model] = robustness_rows(combos, n, res)

        def at(model: str, key: str, mass: float, noise: float = 2.0) -> float:
            return next(r[key] for r in out[model] if r["mass_scale"] == mass and r["noise_scale"] == noise)

        pos = {m: at(m, "position_max_m_mean", 1.2) for m in out}
        ori = {m: at(m, "orientation_max_rad_mean", 1.2) for m in out}
        pos["stamped"], ori["stamped"] = self._fig6["pos"], self._fig6["ori"]
        note = "0.24 s latency, 2x noise, true inertia 120 %; variants = latency models (module docstring)"
        self.entry("homer.fig6.inertia120_noise2.position_error", pos, computation="latency_model", note=note)
        self.entry("homer.fig6.inertia120_noise2.orientation_error", ori, computation="latency_model", note=note)
        below = {m: max(at(m, "position_max_m_mean", 0.8, nz) for nz in (1.0, 2.0)) for m in out}
        below["stamped"] = self._fig6["below"]
        self.entry("homer.fig6.true_below_model.position_error", below, computation="latency_model",
                   note="0.24 s latency, true inertia 80 %: worst mean over the noise levels")
        return out

    def _fig5_6(self, rows: list[dict]) -> None:
        for lat, name, label in ((0.0, "fig5", "No latency"), (0.24, "fig6", "0.24 s latency")):
            fig, ax = self.figure(name, f"Maximum tracking error, {label} (thesis Fig. {name[-1]}): mean and "
                                  "one standard deviation over the runs of the per-run maximum, against the "
                                  "true/model mass and inertia; the 1 cm and 0.01 rad targets dashed.",
                                  ncols=2, width=5.2, height=3.6)
            for noise, mk in ((0.0, "o"), (1.0, "s"), (2.0, "^")):
                sel = sorted((r for r in rows if r["latency_s"] == lat and r["noise_scale"] == noise),
                             key=lambda r: r["mass_scale"])
                x = [100 * r["mass_scale"] for r in sel]
                for a, key, scale in ((ax[0], "position", 1e3), (ax[1], "orientation", 1e3)):
                    unit = "m" if key == "position" else "rad"
                    a.errorbar(x, [scale * r[f"{key}_max_{unit}_mean"] for r in sel],
                               [scale * r[f"{key}_max_{unit}_std"] for r in sel], marker=mk, capsize=3,
                               label=f"noise x{noise:g}")
            ax[0].set(xlabel="true / model mass and inertia [%]", ylabel="max position error [mm]", yscale="log")
            ax[1].set(xlabel="true / model mass and inertia [%]", ylabel="max orientation error [mrad]", yscale="log")
            for a in ax:
                a.axhline(10.0, ls="--", color="k", lw=0.8)
                a.legend(fontsize=7)

    def _variants_section(self, variants: dict[str, list[dict]]) -> None:
        lines = ["| latency model | noise | mass/inertia | runs | position max, mm (mean +- std) | "
                 "orientation max, mrad | diverged |", "|---|---|---|---|---|---|---|"]
        for model, rows in variants.items():
            for r in rows:
                lines.append(f"| {model} | x{r['noise_scale']:g} | {100 * r['mass_scale']:.0f} % | {r['runs']} | "
                             f"{1e3 * r['position_max_m_mean']:.3g} +- {1e3 * r['position_max_m_std']:.2g} | "
                             f"{1e3 * r['orientation_max_rad_mean']:.3g} +- {1e3 * r['orientation_max_rad_std']:.2g} | "
                             f"{r['diverged']} |")
        lead = self.st.value("table1.velocity") * 0.24
        self.rep.add_section("Latency models at 0.24 s (Table III latency gains)", (
            "`stamped` (default): the late pose against the reference at its time stamp; "
            "`current_reference`: against the current reference, which makes the base lead the "
            f"reference by about v x delay = {1e3 * lead:.0f} mm at the Table I speed; `all_late`: the caster "
            "angles and rates are 0.24 s late too, so the wheel forces are allocated for stale caster "
            "directions.\n\n" + "\n".join(lines)))

    def _example_traces(self, traj, T: float) -> None:
        st = self.st
        runs = [Run(Kp=st.gains_table3(0.24)[0], Kd=st.gains_table3(0.24)[1], latency_steps=6, latency_model=m,
                    sigma=st.sigma, seed=7) for m in ("stamped", "current_reference", "all_late")]
        Kp0, Kd0 = st.gains_table3(0.0)
        runs.append(Run(Kp=Kp0, Kd=Kd0, sigma=st.sigma, seed=7))
        runs.append(Run(Kp=Kp0, Kd=Kd0, latency_steps=6, sigma=st.sigma, seed=7))
        res = st.simulate(traj, runs, T, trace=True)
        labels = ["0.24 s, stamped", "0.24 s, current reference", "0.24 s, all late", "no latency (10, 10)",
                  "0.24 s with the zero-latency gains (10, 10)"]
        fig, ax = self.figure("latency_traces", "Position and orientation errors along the 1.5 m circle "
                              "(Table II noise, nominal inertia): the latency models with the Table III "
                              "latency gains (5, 4.5), and the zero-latency gains with and without latency.",
                              ncols=2, width=5.2, height=3.6)
        t = _trace(res)["t"]
        for i, lab in enumerate(labels):
            e = _trace(res)["e"][i]
            ax[0].semilogy(t, np.maximum(1e3 * np.hypot(e[:, 0], e[:, 1]), 1e-4), lw=0.8, label=lab)
            ax[1].semilogy(t, np.maximum(1e3 * np.abs(e[:, 2]), 1e-4), lw=0.8, label=lab)
        ax[0].set(xlabel="t [s]", ylabel="position error [mm]")
        ax[1].set(xlabel="t [s]", ylabel="orientation error [mrad]")
        ax[0].legend(fontsize=6)

    def _drift(self, T: float) -> None:
        """|A q'| and the energy balance over one simulated hour (closed loop, and coasting)."""
        st = self.st
        hour = 3600.0 if not self.quick else 600.0
        K = int(round(hour / T))
        t = T * np.arange(K)
        r, v = 1.5, st.value("table1.velocity")
        w = v / r
        ph = w * t
        ref = np.column_stack([r * np.cos(ph), r * np.sin(ph), ph + np.pi, -r * w * np.sin(ph), r * w * np.cos(ph),
                               np.full(K, w), -r * w * w * np.cos(ph), -r * w * w * np.sin(ph), np.zeros(K)])
        q0 = np.r_[ref[0, :3], 0.5 * np.pi, 0.5 * np.pi, 0.5 * np.pi]
        Kp, Kd = st.gains_table3(0.0)
        res = st.loop.simulate(q0, ref, [Run(Kp=Kp, Kd=Kd, sigma=st.sigma, seed=11)], Ts=T,
                               nu0=ref[0, 3:6], workspace=WORKSPACE)
        z0 = np.r_[q0, 0.2, -0.1, 0.3]
        coast = st.loop.plant.rollout(z0, np.zeros((K, 6)), Ts=T, substeps=4, backend=st.backend, cache=st.cache)
        E = coast["energy"]
        self.timing.update(drift_hours=hour / 3600)
        self.drift = {"closed_loop_constraint_max": float(res.constraint_max[0]),
                      "closed_loop_error_max_m": float(res.error_max[0, 0]),
                      "coasting_constraint_max": float(np.max(coast["residual"])),
                      "coasting_energy_rel_drift": float(np.max(np.abs(E - E[0])) / E[0])}
        d = self.drift
        self.rep.add_section("Constraint and energy drift", (
            f"Simulated {hour / 3600:g} h, 4 RK4 substeps of {1e3 * T / 4:g} ms. The state is [q, x_d, y_d, "
            "psi_d]; the caster rates are recovered from A(q) qd = 0 at every evaluation, so the constraint holds by "
            "construction and |A q'| measures only rounding.\n\n"
            f"* closed loop (PD 10/10, no latency, Table II noise) on a steady 1.5 m circle at {v} m/s: max |A q'| = "
            f"{d['closed_loop_constraint_max']:.3g} m/s, max position error "
            f"{1e3 * d['closed_loop_error_max_m']:.3g} mm;\n"
            f"* coasting with no input (x_d 0.2 m/s, y_d -0.1 m/s, psi_d 0.3 rad/s): max |A q'| = "
            f"{d['coasting_constraint_max']:.3g} m/s; the no-slip constraints do no work, so the kinetic energy "
            f"is conserved: max relative drift {d['coasting_energy_rel_drift']:.3g} (RK4's truncation error)."))

    # ---- PD / PID (Figs. 10-17) ---------------------------------------------------------------
    def _experiments(self) -> dict:
        """PD and PID on the 1 m circle at the three KWCs, default and latency variant."""
        if self._pd is not None:
            return self._pd
        st, T = self.hw, 0.02
        kwcs = (st.value("experiment.kwc_0_5"), st.value("experiment.kwc_0_75"), st.value("experiment.kwc_1_0"))
        radius, n = st.value("experiment.circle_radius"), (3 if self.quick else int(st.value("experiment.runs")))
        horizon = max(tr.circle(radius, k, Ts=1.0, limits=LIMITS).info["t_end"] for k in kwcs)
        trajs = [st.circle(radius, k, T, horizon) for k in kwcs]
        pid = st.gains_pid()
        laws: dict[str, dict[str, Any]] = {"pd": {"Kp": st.value("pd_hardware.Kp"), "Kd": st.value("pd_hardware.Kd")},
                                           "pid": pid}
        variants = {"no_latency": 0, "latency_0_24": 12}
        runs, refs, keys = [], [], []
        for law, g in laws.items():
            for var, L in variants.items():
                for ik, traj in enumerate(trajs):
                    for i in range(n):
                        runs.append(st.run(**g, sigma=st.sigma, seed=(2, i), latency_steps=L))
                        refs.append(traj)
                        keys.append((law, var, kwcs[ik]))
        res = st.simulate(refs, runs, T)
        out: dict = {"kwcs": kwcs, "n": n}
        for key in set(keys):
            sel = np.array([k == key for k in keys])
            out[key] = {"pos": res.error_max[sel, 0], "ori": res.error_max[sel, 1], "vel": res.rate_error_max[sel, 0],
                        "angvel": res.rate_error_max[sel, 1], "diverged": int(res.diverged[sel].sum())}
        self._pd = out
        self.timing["experiments_s"] = round(res.seconds, 3)
        return out

    def pd(self) -> None:
        """Figs. 10-13 (PD, simulated)."""
        ex = self._experiments()
        mean = {v: {k: ex[("pd", v, k)]["pos"].mean() for k in ex["kwcs"]} for v in ("no_latency", "latency_0_24")}
        omean = {v: {k: ex[("pd", v, k)]["ori"].mean() for k in ex["kwcs"]} for v in ("no_latency", "latency_0_24")}
        note = "simulated (mean over runs of the per-run maximum), worst KWC; hardware PD gains K_P 28, K_D 1"
        self.entry("homer.fig10.pd.position_error.max", {v: max(m.values()) for v, m in mean.items()},
                   computation="experiments", note=note)
        self.entry("homer.fig12.pd.orientation_error", {v: max(m.values()) for v, m in omean.items()},
                   computation="experiments", note=note + "; the hardware's orientation error came from disturbances not in the model "
                   "(floor slope, friction: Ch. V-VI)")
        self._experiment_figure("fig10_13", ("pd",), "Simulated PD experiments (thesis Figs. 10-13): mean maximum "
                                "position, velocity, orientation and angular-velocity errors over the runs with "
                                "one-sigma bars, 1 m circle, 50 Hz, Table II noise, K_P 28, K_D 1, no latency "
                                "(with 0.24 s of uncompensated latency every run diverges: see the table).")
        self.rep.add_section("PD / PID experiments (simulated)", _experiment_markdown(ex))

    def pid(self) -> None:
        """Figs. 14-17 (PID against PD, simulated)."""
        ex = self._experiments()
        k1 = ex["kwcs"][-1]

        def ratio(what: str, var: str, kwcs=None) -> float:
            kw = kwcs or ex["kwcs"]
            return float(np.mean([ex[("pid", var, k)][what].mean() / ex[("pd", var, k)][what].mean() for k in kw]))

        vs = ("no_latency", "latency_0_24")
        note = "simulated: mean over KWC of (PID mean / PD mean); no constant disturbance in the model"
        ex_ = {"computation": "experiments"}
        self.entry("homer.fig14.pid_over_pd.position", {v: ratio("pos", v) for v in vs}, note=note, **ex_)
        self.entry("homer.fig16.pid_over_pd.orientation", {v: ratio("ori", v) for v in vs}, note=note, **ex_)
        self.entry("homer.fig15.pid_over_pd.velocity", {v: ratio("vel", v) for v in vs}, note=note, **ex_)
        self.entry("homer.fig15.pid_over_pd.velocity_kwc1_0", {v: ratio("vel", v, (k1,)) for v in vs},
                   note="KWC 1.0", **ex_)
        for what, key in (("pos", "homer.pid.position_error.max"), ("ori", "homer.pid.orientation_error.max")):
            self.entry(key, {v: max(ex[("pid", v, k)][what].mean() for k in ex["kwcs"]) for v in vs},
                       note="simulated PID (Table IV gains), worst KWC", **ex_)
        self._experiment_figure("fig14_17", ("pd", "pid"), "Simulated PD and PID (thesis Figs. 14-17): as "
                                "Figs. 10-13 with the Table IV PID gains beside the PD, no latency.")
        if not any(s[0].startswith("PD / PID") for s in self.rep.sections):
            self.rep.add_section("PD / PID experiments (simulated)", _experiment_markdown(ex))

    def _experiment_figure(self, name: str, laws: Sequence[str], caption: str) -> None:
        ex = self._pd
        if ex is None:
            raise RuntimeError("the PD/PID experiments must run before their figures")
        fig, ax = self.figure(name, caption, ncols=2, nrows=2, width=4.6, height=3.2)
        spec = (("pos", "position [mm]"), ("vel", "velocity [mm/s]"), ("ori", "orientation [mrad]"),
                ("angvel", "angular velocity [mrad/s]"))
        for a, (what, lab) in zip(ax.ravel(), spec):
            for il, law in enumerate(laws):
                for var, ls in (("no_latency", "-"),):
                    m = [1e3 * ex[(law, var, k)][what].mean() for k in ex["kwcs"]]
                    s = [1e3 * ex[(law, var, k)][what].std() for k in ex["kwcs"]]
                    a.errorbar(np.array(ex["kwcs"]) + 0.01 * il, m, s, ls=ls, marker="os"[il], capsize=3,
                               color=f"C{il}", label=f"{law.upper()}, {var.replace('_', ' ')}")
            a.set(xlabel="KWC", ylabel="mean max error, " + lab, yscale="log")
            if what in ("pos", "ori"):
                a.axhline(10.0, ls="--", color="k", lw=0.8)
        ax[0, 0].legend(fontsize=6)

    # ---- tuning (Ch. VI, Table IV) --------------------------------------------------------------
    def tuning(self) -> None:
        """Ziegler-Nichols in simulation for the line and the spin, four drive variants."""
        st = self.hw
        T = 1.0 / st.value("pid.f")
        line = tr.line(2.0, 1.0, Ts=1.0, limits=LIMITS)
        spin = tr.spin(2 * np.pi, 1.0, Ts=1.0, limits=LIMITS)
        motions = {"xy": (line, 0), "psi": (spin, 2)}
        variants = dict(TUNING_DRIVES, voltage=(self.hw.options.drive, 0))  # declared: this plant's drive
        found: dict = {}
        grids: dict = {}
        tail = 10.0
        for axis, (proto, comp) in motions.items():
            t_end = proto.info["t_end"]
            traj = (tr.line if axis == "xy" else tr.spin)(2.0 if axis == "xy" else 2 * np.pi, 1.0,
                                                         t=T * np.arange(int((t_end + tail) / T) + 1), limits=LIMITS)
            rest = traj.t > t_end + 0.5
            for var, (drive, L) in variants.items():
                def rates(gains, drive=drive, L=L, traj=traj, comp=comp, rest=rest):
                    runs = [Run(Kp=g, Kd=0.0, drive=drive, latency_steps=L) for g in gains]
                    res = st.simulate(traj, runs, T, trace=True, workspace=TUNING_WORKSPACE)
                    # a run on the voltage limit at rest is in a limit cycle: unstable
                    return [math.inf if d or _trace(res)["saturated"][i, rest].any()
                            else growth_rate(_trace(res)["t"][rest], _trace(res)["e"][i, rest, comp])
                            for i, d in enumerate(res.diverged)]
                K_U, g0, r0 = ultimate_gain(rates, 5.0, 2000.0, n=12 if self.quick else 24,
                                            rounds=2 if self.quick else 3)
                P_U = math.nan
                if K_U is not None:
                    res = st.simulate(traj, [Run(Kp=K_U, Kd=0.0, drive=drive, latency_steps=L)], T, trace=True,
                                      workspace=TUNING_WORKSPACE)
                    t = _trace(res)["t"]
                    w = t > t_end + 0.5
                    P_U = oscillation_period(t[w], _trace(res)["e"][0, w, comp])
                found[(axis, var)] = (K_U, P_U)
                grids[(axis, var)] = (g0, np.asarray(r0))
        self._tuning_entries(found)
        self._tuning_figure(grids, found, T)

    def _tuning_entries(self, found: dict) -> None:
        f = self.st.value("pid.f")
        zn = {k: (ziegler_nichols(K, P, f=f) if K is not None and np.isfinite(P) else None)
              for k, (K, P) in found.items()}
        reason_exact = ("with the forces exerted exactly, or by voltages with the back-EMF compensated at the "
                        "measured speeds, the computed-torque loop under P control is a sampled double "
                        "integrator, unstable for every K_P > 0: no ultimate gain")
        for axis in ("xy", "psi"):
            vals = {v: found[(axis, v)][0] for v in TUNING_VARIANTS}
            self.entry(f"homer.table4.{axis}.Ku", vals, computation="tuning",
                       note=reason_exact if vals["voltage"] is None else "")
            for g in ("Kp", "Ki", "Kd"):
                self.entry(f"homer.table4.{axis}.{g}",
                           {v: (getattr(zn[(axis, v)], g) if zn[(axis, v)] else None) for v in vals},
                           computation="tuning",
                           note="eq. 6.11 applied to the simulated K_U, P_U (the thesis then tweaked manually)")
        self.entry("homer.pid.P_U", {v: max((found[(a, v)][1] for a in ("xy", "psi")), default=None)
                                     if all(found[(a, v)][0] is not None for a in ("xy", "psi")) else None
                                     for v in TUNING_VARIANTS}, computation="tuning",
                   group="table4",
                   note="longest of the two motions' periods at K_U")
        lines = ["| motion | variant | K_U [1/s^2] | P_U [s] | K_P | K_I | K_D | 2 pi / sqrt(K_U) [s] |",
                 "|---|---|---|---|---|---|---|---|"]
        for (axis, var), (K, P) in found.items():
            gz = zn[(axis, var)]
            lines.append(f"| {axis} | {var} | {'-' if K is None else f'{K:.4g}'} | {P:.3g} | "
                         + (" | ".join(f"{x:.3g}" for x in gz) if gz else "- | - | -")
                         + f" | {'-' if K is None else f'{2 * np.pi / np.sqrt(K):.3g}'} |")
        self.rep.add_section("Ziegler-Nichols in simulation (Table IV)", (
            "K_D = K_I = 0, K_P raised until the error oscillation after the motion (2 m line, 2 pi spin, KWC 1, "
            "50 Hz, no noise) stops decaying: K_U is where the growth rate measured over the 6 s at rest crosses "
            "zero (nested grids), P_U the oscillation period there, then eq. 6.11 with f = 50 Hz "
            "(runtime.control.ziegler_nichols).\n\n"
            "* `voltage` (the hardware's drive, declared) and `force` (the thesis' simulation model): the "
            "computed-torque law cancels the dynamics (the voltage drive compensates the back-EMF at the measured "
            "speeds), so with "
            "K_D = 0 the error obeys e'' = -K_P e sampled with a zero-order hold: the closed-loop poles satisfy "
            "z^2 + (K_P T^2/2 - 2) z + 1 + K_P T^2/2 = 0, whose product 1 + K_P T^2/2 exceeds 1 for every K_P > 0. "
            "There is no positive ultimate gain; the thesis' K_U needs damping the model does not have.\n"
            "* `backemf` (assumption, not in the thesis): the motors get the voltages for the commanded forces "
            "computed without the back-EMF term, so the back-EMF (K_e K_t gear^2 / (R_c r^2) = 86 N s/m per wheel) "
            "acts as a viscous drag; `backemf_delay` adds one 50 Hz period of latency.\n\n" + "\n".join(lines)))

    def _tuning_figure(self, grids: dict, found: dict, T: float) -> None:
        fig, ax = self.figure("tuning", "Growth rate of the error oscillation at rest after the motion vs K_P "
                              "(K_D = K_I = 0, 50 Hz); crosses: the analytic rate ln(1 + K_P T^2/2) / (2T) of the "
                              "sampled double integrator (force drive); triangles up: diverged or on the voltage "
                              "limit (unstable), down: no oscillation left (stable); dashed: K_U found.",
                              ncols=2, width=5.2, height=3.6)
        top = 3.0
        for a, axis in zip(ax, ("xy", "psi")):
            for iv, var in enumerate(TUNING_VARIANTS):
                g, r = grids[(axis, var)]
                fin = np.isfinite(r)
                a.semilogx(g[fin], r[fin], "o-", ms=3, color=f"C{iv}", label=var)
                a.semilogx(g[r == np.inf], np.full((r == np.inf).sum(), 0.95 * top), "^", color=f"C{iv}")
                a.semilogx(g[r == -np.inf], np.full((r == -np.inf).sum(), -0.95 * top), "v", color=f"C{iv}")
                K = found[(axis, var)][0]
                if K is not None:
                    a.axvline(K, color=f"C{iv}", lw=0.8, ls="--")
            g = grids[(axis, "force")][0]
            a.semilogx(g, np.log1p(g * T * T / 2) / (2 * T), "kx", ms=4, label="analytic (force)")
            a.axhline(0, color="k", lw=0.6)
            a.set(xlabel="K_P [1/s^2]", ylabel="growth rate [1/s]", title="line" if axis == "xy" else "spin",
                  ylim=(-top, top))
            a.legend(fontsize=7)

    # ---- frequency analysis (Ch. VII) -----------------------------------------------------------
    def frequency(self) -> None:
        """Figs. 20 and 21: RMS over runs of the maximum error vs frequency and amplitude."""
        st = self.hw
        T = 1.0 / st.value("pid.f")
        kwc = st.value("freq.kwc")
        n = 2 if self.quick else int(st.value("freq.runs"))
        freqs = (0.2, 0.5, 0.9) if self.quick else (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.1)
        amps = {"xy": (0.005, 0.01, 0.02, 0.04), "psi": (0.005, 0.01, 0.02, 0.04)}
        gains = st.gains_pid()
        results: dict = {}
        for axis, make, length, comp, vlim in (("xy", tr.line, 3.0, 0, st.value("table1.velocity")),
                                               ("psi", tr.spin, 2 * np.pi, 1, st.value("table1.angular_velocity"))):
            base = make(length, kwc, Ts=1.0, limits=LIMITS)
            grid = st.grid(base.info["t_end"], T)
            cases: list[tuple[float, float, tr.Truncation]] = [(0.0, 0.0, "consistent")]
            truncations: tuple[tr.Truncation, ...] = ("consistent", "naive")
            for trunc in truncations:
                for A in amps[axis]:
                    for f in freqs:
                        sin = tr.Sinusoid(f, A, truncation=trunc)
                        try:
                            probe = make(length, kwc, perturbation=sin, Ts=1.0 / (40 * f), limits=LIMITS)
                        except ValueError:
                            continue  # not a whole period in the cruise
                        if probe.info["v_max_perturbed"] <= vlim * (1 + 1e-9):
                            cases.append((f, A, trunc))
            trajs, runs, keys = [], [], []
            for case in cases:
                f, A, trunc = case
                pert = tr.Sinusoid(f, A, truncation=trunc) if A > 0 else None
                traj = make(length, kwc, perturbation=pert, t=grid, limits=LIMITS)
                for i in range(n):
                    trajs.append(traj)
                    runs.append(st.run(**gains, sigma=st.sigma, seed=(3, i)))
                    keys.append(case)
            res = st.simulate(trajs, runs, T)
            for case in cases:
                sel = np.array([k == case for k in keys])
                e = res.error_max[sel, comp]
                results[(axis,) + case] = (float(np.sqrt(np.mean(e ** 2))), int(res.diverged[sel].sum()))
        self._frequency_figures(results, freqs, amps)
        self._frequency_entries(results, freqs)

    def _frequency_figures(self, results: dict, freqs, amps) -> None:
        for axis, name, what, unit in (("xy", "fig20", "translational", "mm"), ("psi", "fig21", "rotational", "mrad")):
            fig, ax = self.figure(name, f"RMS over the runs of the maximum {what} error vs frequency of the eq. 7.1 "
                                  f"sinusoid (thesis Fig. {name[-2:]}), KWC 0.75, Table IV PID, 50 Hz, Table II "
                                  "noise; solid: acceleration truncated and integrated consistently; dotted: "
                                  "acceleration truncated only (the thesis' reference); grey: zero amplitude.",
                                  width=6.0, height=4.0)
            base = results[(axis, 0.0, 0.0, "consistent")][0]
            ax.axhline(1e3 * base, color="0.5", lw=0.8)
            for ia, A in enumerate(amps[axis]):
                for trunc, ls in (("consistent", "-"), ("naive", ":")):
                    pts = [(f, results[(axis, f, A, trunc)][0]) for f in freqs if (axis, f, A, trunc) in results]
                    if pts:
                        f, e = zip(*pts)
                        ax.semilogy(f, 1e3 * np.array(e), ls, marker="o", ms=3, color=f"C{ia}",
                                    label=f"A = {A:g} ({trunc})")
            ax.axhline(10.0, ls="--", color="k", lw=0.8)
            ax.set(xlabel="frequency [Hz]", ylabel=f"RMS of max error [{unit}]")
            ax.legend(fontsize=6, ncol=2)

    def _frequency_entries(self, results: dict, freqs: Sequence[float]) -> None:
        vals: dict[str, float | None] = {}
        base = results[("psi", 0.0, 0.0, "consistent")][0]
        for trunc in ("consistent", "naive"):
            pts = [(f, results[("psi", f, 0.02, trunc)][0]) for f in freqs if ("psi", f, 0.02, trunc) in results]
            vals[trunc] = None
            if pts:
                fs, es = (np.array(v) for v in zip(*pts))
                vals[trunc] = _knee(fs, es, base)
        self.entry("homer.fig21.A0_02.knee", vals, computation="frequency",
                   note=f"lowest frequency where the rotational RMS error at A = 0.02 rad exceeds twice the "
                   f"zero-amplitude error; none up to {max(freqs):g} Hz counts as not computed")
        lines = ["| motion | truncation | A | " + " | ".join(f"{f:g} Hz" for f in freqs) + " |",
                 "|---|---|---|" + "---|" * len(freqs)]
        for axis, unit in (("xy", "mm"), ("psi", "mrad")):
            amps = sorted({k[2] for k in results if k[0] == axis and k[2] > 0})
            for trunc in ("consistent", "naive"):
                for A in amps:
                    cells = [_cell(results.get((axis, f, A, trunc))) for f in freqs]
                    lines.append(f"| {axis} | {trunc} | {A:g} | " + " | ".join(cells) + " |")
            base = results[(axis, 0.0, 0.0, "consistent")][0]
            lines.append(f"| {axis} | zero amplitude | 0 | {1e3 * base:.3g} {unit} (all frequencies) |")
        self.rep.add_section("Frequency analysis (Figs. 20, 21)", (
            "RMS over the runs of the per-run maximum error (mm for xy, mrad for psi); '-' where the "
            "combination exceeds the Table I velocity limit or no whole period fits in the cruise; '*' "
            "where runs diverged. Acceleration truncated at the unscaled Table I limit.\n\n" + "\n".join(lines)
            + "\n\nWith the consistent truncation the reference stays a possible motion, the computed-torque "
            "feedforward follows it, and the error stays at the noise floor up to about 1 Hz. With the "
            "acceleration truncated alone (the thesis' reference) position and velocity no longer integrate the "
            "acceleration, and the error rises steeply once A (2 pi f)^2 exceeds the acceleration limit, i.e. "
            "above f = sqrt(a_max / A) / (2 pi) (0.43 Hz for the spin at A = 0.02 rad): the anomaly the thesis "
            "attributes to the truncation (Ch. VII) is reproduced in kind, at a lower frequency."))

    # ---- plant options --------------------------------------------------------------------------
    def plant_options(self, options: Sequence[PlantOptions] | None = None,
                      parts: Sequence[str] = ("pd", "pid", "tuning", "frequency")) -> dict:
        """What each plant option does to each number of the hardware chapters (full report only).

        Every option set reruns the parts on its plant into a scratch report; the table lists the
        declared variant's value of each entry and whether the verdict rule passes it. Nothing here
        is scored: the options' magnitudes are not in the thesis.
        """
        if options is None:
            if self.quick:
                self.rep.add_section("Plant options", "Not run in the quick report (`--only plant_options` "
                                     "without `--quick` shows what each option does to each number).")
                return {}
            options = OPTION_SWEEP
        table: dict[str, dict[str, Any]] = {}
        for opt in options:
            from runtime.report import Report

            scratch = Report("homer", opt.label)
            b = _Builder(self.st, self.quick, scratch, self.out, hardware=opt)
            for part in parts:
                getattr(b, part)()
            scratch.finalize()
            table[opt.label] = {e.id: e for e in scratch.entries}
        self.rep.add_section("Plant options (not scored)", _options_markdown(table))
        self.rep.extra["plant_options"] = {lab: {i: e.ours() for i, e in ents.items()} for lab, ents in table.items()}
        return table

    # ---- EKF ------------------------------------------------------------------------------------
    def ekf(self) -> None:
        """The latency study of :mod:`runtime.studies.homer.ekf`."""
        from . import ekf as homer_ekf

        got = homer_ekf.run(self.out, quick=self.quick)
        self.rep.declare(*got.get("computations", ()))
        for e in got.get("entries", []):
            self.rep.add(e)
        for f in got.get("figures", []):
            self.rep.add_figure(f["name"], f["figure"], f["caption"])
        for title, md in got.get("tables", {}).items():
            self.rep.add_section(title, md)
        self.timing["ekf"] = got.get("meta", {}).get("seconds")


def _trace(res: Results) -> dict[str, np.ndarray]:
    """The per-step record of a simulation run with ``trace=True``."""
    if res.trace is None:
        raise ValueError("the simulation was run without trace=True: no trace to read")
    return res.trace


def _options_markdown(table: dict[str, dict[str, Any]]) -> str:
    """Entries as rows, option sets as columns: value and verdict mark (+ passes, - does not)."""
    labels = list(table)
    ids = list(next(iter(table.values()))) if table else []
    lines = ["| number | thesis | " + " | ".join(labels) + " |", "|---|---|" + "---|" * len(labels)]
    for i in ids:
        e0 = table[labels[0]][i]
        cells = []
        for lab in labels:
            e = table[lab][i]
            mark = {"reproduced": "+", "differs": "-"}.get(e.verdict, "")
            v = e.ours()
            cells.append(("-" if v is None else f"{v:.4g}") + f" {mark}")
        thesis = "-" if e0.thesis is None else f"{e0.relation} {e0.thesis:.4g}"
        lines.append(f"| `{i}` | {thesis} | " + " | ".join(cells) + " |")
    return ("The hardware chapters' numbers on plants with the options of runtime.studies.homer.plant "
            "(declared variant of each computation; + the verdict rule passes it, - it does not). The "
            "first column is the plant the report scores.\n\n" + "\n".join(lines))


def _knee(f: np.ndarray, e: np.ndarray, base: float) -> float | None:
    """Lowest frequency where ``e(f)`` exceeds twice ``base`` (log-interpolated); None if never."""
    above = np.nonzero(e > 2.0 * base)[0]
    if above.size == 0:
        return None
    i = above[0]
    if i == 0:
        return float(f[0])
    x = (np.log(2.0 * base) - np.log(e[i - 1])) / (np.log(e[i]) - np.log(e[i - 1]))
    return float(f[i - 1] + x * (f[i] - f[i - 1]))


def _robustness_summary(rows: list[dict]) -> str:
    """A few sentences read off the robustness rows."""
    z = [r for r in rows if r["latency_s"] == 0.0]
    lat = [r for r in rows if r["latency_s"] > 0.0]
    worst0 = max(z, key=lambda r: r["position_max_m_mean"])
    nom0 = next(r for r in z if r["mass_scale"] == 1.0 and r["noise_scale"] == 0.0)
    bad = sorted({r["mass_scale"] for r in lat if r["diverged"]})
    good = [r for r in lat if not r["diverged"]]
    worst_good = max(good, key=lambda r: r["position_max_m_mean"]) if good else None
    within = worst0["position_max_m_mean"] < 0.01 and max(r["orientation_max_rad_mean"] for r in z) < 0.01
    text = (f"Without latency {'every combination stays within' if within else 'some combinations exceed'} the "
            f"targets: the worst mean maximum is "
            f"{1e3 * worst0['position_max_m_mean']:.3g} mm / {1e3 * worst0['orientation_max_rad_mean']:.3g} mrad "
            f"(mass/inertia {100 * worst0['mass_scale']:.0f} %, noise x{worst0['noise_scale']:g}); the model "
            f"error dominates (the feedforward is off by the mass error times the acceleration), the nominal "
            f"noise-free run stays at {1e3 * nom0['position_max_m_mean']:.2g} mm. With 0.24 s latency ")
    if bad:
        text += (f"the runs with true mass and inertia at {', '.join(f'{100 * b:.0f} %' for b in bad)} of the "
                 "model's diverge (the controller over-compensates on late measurements, as the thesis says)")
    else:
        text += "no run diverges"
    if worst_good is not None:
        text += (f"; the others stay below {1e3 * worst_good['position_max_m_mean']:.2g} mm / "
                 f"{1e3 * worst_good['orientation_max_rad_mean']:.2g} mrad")
        if any(r["mass_scale"] == 1.2 and r["noise_scale"] == 2.0 for r in good):
            text += ", including 120 % with twice the noise"
    text += "."
    return text


def _cell(result: tuple[float, int] | None) -> str:
    """A frequency-table cell: RMS in mm or mrad, '*' when runs diverged, '-' when not run."""
    if result is None:
        return "-"
    return f"{1e3 * result[0]:.3g}" + ("*" if result[1] else "")


def _rows_markdown(rows: list[dict]) -> str:
    lines = ["| latency [s] | noise | mass/inertia | runs | position max, mm (mean +- std) | "
             "orientation max, mrad (mean +- std) | diverged |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['latency_s']:g} | x{r['noise_scale']:g} | {100 * r['mass_scale']:.0f} % | {r['runs']} | "
                     f"{1e3 * r['position_max_m_mean']:.3g} +- {1e3 * r['position_max_m_std']:.2g} | "
                     f"{1e3 * r['orientation_max_rad_mean']:.3g} +- {1e3 * r['orientation_max_rad_std']:.2g} | "
                     f"{r['diverged']} |")
    return "\n".join(lines)


def _experiment_markdown(ex: dict) -> str:
    lines = ["| law | variant | KWC | runs | position, mm | velocity, mm/s | orientation, mrad | "
             "angular velocity, mrad/s | diverged |", "|---|---|---|---|---|---|---|---|---|"]
    for law in ("pd", "pid"):
        for var in ("no_latency", "latency_0_24"):
            for k in ex["kwcs"]:
                d = ex[(law, var, k)]
                cells = [f"{1e3 * d[w].mean():.3g} +- {1e3 * d[w].std():.2g}" for w in ("pos", "vel", "ori", "angvel")]
                lines.append(f"| {law.upper()} | {var} | {k:g} | {ex['n']} | " + " | ".join(cells)
                             + f" | {d['diverged']} |")
    return ("Mean +- std over the runs of the per-run maximum error (simulated; PD K_P 28, K_D 1; PID Table IV; "
            "50 Hz; Table II noise; nominal plant, voltage drive).\n\n" + "\n".join(lines) + "\n\n"
            "Without latency the model is exact, so the only error sources are the measurement noise and the "
            "sampling: the errors barely depend on the KWC, and the PID, with higher gains (K_P 53-66 against 28, "
            "K_D 4-5 against 1), passes more noise than the PD. The thesis' hardware errors came mostly from "
            "constant disturbances (floor slope, unmodelled friction: Ch. V-VI) that the integral term removes; "
            "they are not in the scored model, so the PID/PD ratios of Figs. 14-16 are not expected here (the plant "
            "options part shows them with rolling resistance or a floor slope). With 0.24 s "
            "of uncompensated latency the hardware gains are unstable (every run diverges): the onboard EKF's "
            "prediction to the control time is what makes them usable (EKF part).")


def run_report(out: Path, quick: bool = False, only: str | None = None, backend: Backend = "c",
               cache: Path | str | None = None, runs: int | None = None, workers: int | None = None,
               scheduler: str | None = None, resume: bool = False) -> object:
    """Run the HOMER study and write ``out/report.md``, ``report.json`` and the figures.

    Parameters
    ----------
    out : Path
        Output folder (created).
    quick : bool
        Fewer runs and coarser grids (what ``make demo`` uses).
    only : str, optional
        One part of :data:`PARTS`.
    backend, cache
        Loop backend and compile cache (tests use ``'sx'``).
    runs : int, optional
        Robustness runs in total over its 30 combinations (a multiple of 30; default 100 per
        combination, quick: 4).
    workers, scheduler : optional
        Run the Monte Carlo chunks on a Dask LocalCluster of ``workers`` processes or on the
        scheduler at ``scheduler`` (:mod:`runtime.parallel`); the numbers do not depend on it.
    resume : bool
        Reuse the chunks an interrupted run left in ``out/.chunks``.

    Returns
    -------
    runtime.report.Report
    """
    if only is not None and only not in PARTS:
        raise ValueError(f"run_report: only must be one of {PARTS}, got {only!r}")
    t_start = time.perf_counter()
    out = Path(out)
    from runtime.report import Report

    rep = Report("homer", "HOMER: closed-loop simulation study (thesis 001, Chapters IV-VII)",
                 extra={"robustness": []})
    rep.variants_doc = VARIANTS_DOC
    runs_per_combination(runs, robustness_grid(quick)[0], 0)  # a bad --runs fails before any work
    with Parallel.from_options(out / ".chunks", workers, scheduler, resume) as par:
        b = _Builder(HomerStudy(backend=backend, cache=cache), quick, rep, out, par, runs)
        seconds = b.run_parts(PARTS, only)
    rep.add_section("Assumptions", ASSUMPTIONS)
    if b.timing:
        rep.add_section("Timings", _timing_markdown(b.timing))
    rep.meta = {"quick": quick, "only": only, "backend": backend, "seconds": seconds, "timing": b.timing,
                "drift": getattr(b, "drift", None), "total_seconds": round(time.perf_counter() - t_start, 3)}
    rep.write(out)
    print(rep.summary())
    print(f"wrote {out / 'report.md'} ({rep.meta['total_seconds']:.1f} s)")
    return rep


def _timing_markdown(t: dict) -> str:
    lines = []
    if "robustness_s" in t:
        lines += [f"* compiled closed-loop period: {t['step_instructions']} SX instructions, C compiled in "
                  f"{t['compile_s']} s ({'from the cache' if t['compile_cached'] else 'gcc -O2'});",
                  f"* robustness study: {t['robustness_runs']} runs of {t['periods']} periods in {t['robustness_s']} s "
                  f"({t['per_run_ms']} ms per run, mapaccum + map; {t['executor']});",
                  f"* the same loop step by step in Python over the runtime's API: {t['python_per_run_s']} s per run "
                  f"(timed on {t['python_periods_timed']} periods, scaled), {t['python_3000_runs_h']} h for 3000 runs: "
                  f"{t['speedup']}x slower."]
    for k in ("experiments_s", "ekf"):
        if k in t:
            lines.append(f"* {k}: {t[k]} s")
    return "\n".join(lines)


VARIANTS_DOC = """\
Where the thesis leaves a modelling choice open, entries carry one value per variant; the scored one
is the computation's declared variant (above):

| entries | variants |
|---|---|
| Fig. 6 | latency model: `stamped` (late pose vs the reference at its stamp), `current_reference`, \
`all_late` (caster encoders late too) |
| Figs. 10-17 | `no_latency` (the EKF predicts to the control time), `latency_0_24` (0.24 s, stamped, no compensation) |
| Table IV | drive: `voltage` (eq. 2.43 voltages at the measured speeds, the hardware), `force` (forces \
exerted as commanded, the thesis' simulation), `backemf` (voltages without back-EMF compensation: viscous \
drag), `backemf_delay` (and one 50 Hz period of latency) |
| plant options | :mod:`runtime.studies.homer.plant`: drive, rolling resistance, floor slope, caster \
encoder counts; none in the scored numbers beyond the hardware drive (part `plant_options`) |
| Fig. 21 | truncation: `naive` (acceleration clipped only, as the thesis' experiments), `consistent` \
(clipped and integrated, the fix the thesis proposes) |
"""
