"""The MPC report."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from runtime.model import GeneratedModel, load
from runtime.report import Computation, Report, ReportBuilder

from .homer import (
    _homer_case,
    homer_functions,
    homer_loop,
)
from .leonard import (
    NOISE_LAWS,
    SMALL_NOISE,
    leonard_loop,
    leonard_lqg_monte_carlo,
    leonard_reference,
)
from .setup import (
    LEONARD_LIMIT,
    LEONARD_TS,
    Reference,
)


# =========================================================================== report
def _figure_leonard(res: dict, ref_lane: Reference):
    from runtime.report import new_figure

    fig, ax = new_figure(2, 2, width=5.4, height=3.6)
    for row, name in enumerate(("line", "lane_change")):
        for ctrl, style in (("mpc", "-"), ("lqr", "--")):
            r = res[name][ctrl]
            ax[row, 0].plot(r.t, r.extra["cross_track"], style, label=ctrl.upper())
            ax[row, 1].step(r.t[:-1], r.u[:, 0] - r.metrics["nominal_voltage_V"], style,
                            where="post", label=f"{ctrl.upper()} u_R - u0")
        ax[row, 0].set(xlabel="t [s]", ylabel="cross-track [m]", title=f"Leonard {name}")
        ax[row, 1].axhline(LEONARD_LIMIT, color="k", lw=0.8)
        ax[row, 1].axhline(-LEONARD_LIMIT, color="k", lw=0.8)
        ax[row, 1].set(xlabel="t [s]", ylabel="voltage correction [V]")
        ax[row, 0].legend()
        ax[row, 1].legend()
    ax[1, 0].plot(ref_lane.t[: res["lane_change"]["mpc"].t.size],
                  ref_lane.x[: res["lane_change"]["mpc"].t.size, 2], ":", color="gray",
                  label="x_ref")
    ax[1, 0].legend()
    return fig


def _figure_homer(res: dict):
    from runtime.report import new_figure

    fig, ax = new_figure(3, len(res), width=4.6, height=3.4)
    ax = np.atleast_2d(ax)
    for row, (name, pair) in enumerate(res.items()):
        for ctrl, style in (("mpc", "-"), ("pd", "--")):
            r = pair[ctrl]
            ax[row, 0].plot(r.x[:, 0], r.x[:, 1], style, label=ctrl.upper())
            ax[row, 1].semilogy(r.t, np.maximum(r.extra["pos_error"], 1e-9), style,
                                label=ctrl.upper())
            ax[row, 2].step(r.t[:-1], np.abs(r.extra["voltage"]).max(axis=1), style, where="post",
                            label=ctrl.upper())
        ax[row, 0].set(aspect="equal", xlabel="x [m]", ylabel="y [m]", title=f"HOMER {name}")
        ax[row, 1].set(xlabel="t [s]", ylabel="position error [m]")
        ax[row, 2].axhline(24.0, color="k", lw=0.8)
        ax[row, 2].set(xlabel="t [s]", ylabel="max |motor voltage| [V]")
        for a in ax[row]:
            a.legend()
    return fig


def _figure_lqg(mc: dict):
    from runtime.report import new_figure

    laws = mc.get("laws", NOISE_LAWS)
    fig, ax = new_figure(len(laws), 1, width=4.4, height=3.4, sharey=True)
    ax = np.atleast_1d(ax)
    t = np.arange(1, mc["n_steps"] + 1) * LEONARD_TS
    for a, ctrl in zip(ax, laws):
        for j, xr in enumerate(mc[ctrl]["x_traj"]):
            a.plot(t, xr, color=f"C{j}", lw=0.9)
        for sgn in (1, -1):
            a.axhline(sgn * 0.1, color="k", ls=":", lw=0.8)
        a.set(xlabel="t [s]", title=f"{ctrl}: sigma_x {100 * mc[ctrl]['sigma_x_m']:.1f} cm")
    ax[0].set_ylabel("cross-track x [m]")
    return fig


COMPUTATIONS = (
    Computation("law", "mpc", "the study is about the MPC; the law it is compared with (clipped LQR, "
                "PD with the limiter) is shown beside it"),
    Computation("noise_law", "mpc_linear", "the MPC on the LQG's own linear model and Kalman predictor: "
                "like with like against the Leonard loop; the nonlinear-model MPC is shown beside it"),
)
BY_CONSTRUCTION = "holds by construction: "
BASELINE = "baseline (ours): "
TARGET = "target: "


def _report(res: dict) -> Report:
    """The MPC report's entries. Every number of the MPC study is a check: the MPC against our own
    baselines, bounds that hold by construction, and targets (none reproduces a thesis number)."""
    rep = Report("mpc", "Model predictive control with OSQP on the generated models (Leonard, HOMER)")
    rep.declare(*COMPUTATIONS)
    b = ReportBuilder(rep, {})
    _leonard_checks(b, res)
    _noise_checks(b, res)
    _homer_checks(b, res)
    return rep


def _leonard_checks(b: ReportBuilder, res: dict) -> None:
    lin, lane = res["leonard"]["line"], res["leonard"]["lane_change"]
    both = lambda r, key: {"mpc": r["mpc"].metrics[key], "lqr": r["lqr"].metrics[key]}
    b.check("mpc.leonard.line.final_cross_track", both(lin, "final_abs_cross_track_m"), 0.01, "<",
            TARGET + "converges to the line (1 cm)", computation="law", unit="m",
            note="straight line from 1 m offset, noise free; +-24 V correction limits")
    b.check("mpc.leonard.line.rms_cross_track", {"mpc": lin["mpc"].metrics["rms_cross_track_m"]},
            lin["lqr"].metrics["rms_cross_track_m"], "<=", BASELINE + "the clipped LQR of the same weights",
            unit="m", note="MPC no worse than the clipped LQR")
    b.check("mpc.leonard.lane_change.max_cross_track", both(lane, "max_abs_cross_track_m"), 0.1, "<",
            TARGET + "3.5 m lane change at V within 10 cm", computation="law", unit="m")
    for name, r in (("line", lin), ("lane_change", lane)):
        m = r["mpc"].metrics
        b.check(f"mpc.leonard.{name}.max_correction", {"mpc": m["max_abs_correction_V"]}, LEONARD_LIMIT + 1e-6,
                "<=", BY_CONSTRUCTION + "the QP's input bound |u - u0| <= 24 V", unit="V")
        b.check(f"mpc.leonard.{name}.median_step", {"mpc": 1e3 * m["median_step_s"]}, 1.0, "<",
                TARGET + "per-step time below 1 ms, N = 20, linearization included", unit="ms")
        b.check(f"mpc.leonard.{name}.fallbacks", {"mpc": m["fallbacks"]}, 0.0, "<=",
                TARGET + "every QP solved")


def _noise_checks(b: ReportBuilder, res: dict) -> None:
    mc, ms = res.get("lqg"), res.get("lqg_small")
    if mc is not None:
        b.check("mpc.leonard.noise.sigma_x", {c: mc[c]["rms_x_m"] for c in NOISE_LAWS}, 0.1, "<",
                TARGET + "the cross-track error bound of the Leonard thesis' Fig. 4.25 (10 cm at Ts = "
                "0.2 s), applied to the MPC", computation="noise_law", unit="m",
                note=f"GPS + encoders, Kalman predictor; RMS cross-track error about zero (mean offset "
                     f"{mc['mpc_linear']['mean_x_m']:+.3f} m, spread about it "
                     f"{mc['mpc_linear']['sigma_x_m']:.3f} m); the LQG's own Lyapunov sigma is "
                     f"{mc['lyapunov_sigma_x_m']:.3f} m with this noise model")
    if ms is not None:
        b.check("mpc.leonard.noise_small.sigma_x_vs_lqg", {c: ms[c]["sigma_x_m"] for c in ("mpc_linear", "mpc")},
                ms["lqg"]["sigma_x_m"], "~", BASELINE + f"the LQG of the study, same draws, noise x "
                f"{ms['noise_scale']:g}", computation="noise_law", unit="m",
                note="MPC on the LQG's linear model equals the LQR until a limit binds")


def _homer_checks(b: ReportBuilder, res: dict) -> None:
    for name, pair in res["homer"].items():
        m, d = pair["mpc"].metrics, pair["pd"].metrics
        b.check(f"mpc.homer.{name}.max_voltage", {"mpc": m["max_abs_voltage_V"], "pd": d["max_abs_voltage_V"]},
                24.0 + 1e-6, "<=", BY_CONSTRUCTION + "the motor limit V_max (QP voltage rows; the PD's limiter)",
                computation="law", unit="V")
        b.check(f"mpc.homer.{name}.constraint_drift", {"mpc": m["max_constraint_drift"],
                                                       "pd": d["max_constraint_drift"]},
                1e-6, "<", BY_CONSTRUCTION + "the plant's caster rates solve A(q) qd = 0 (rounding only)",
                computation="law", unit="m/s")
        b.check(f"mpc.homer.{name}.wrapper_drift", {"mpc": m["wrapper_drift"]}, 1e-12, "<",
                BY_CONSTRUCTION + "A qd of the MPC's recovered caster rates (rounding only)", unit="m/s")
        b.check(f"mpc.homer.{name}.max_pos_error", {"mpc": m["max_pos_error_m"]}, d["max_pos_error_m"], "<=",
                BASELINE + "the PD law with the limiter, same reference", unit="m",
                note="MPC no worse than the PD law")
        b.check(f"mpc.homer.{name}.fallbacks", {"mpc": m["fallbacks"]}, 0.0, "<=", TARGET + "every QP solved")
    kwc1 = res["homer"].get("circle_kwc1")
    if kwc1 is not None:
        b.check("mpc.homer.circle_kwc1.max_error_1cm", {"mpc": kwc1["mpc"].metrics["max_pos_error_m"],
                                                        "pd": kwc1["pd"].metrics["max_pos_error_m"]},
                0.01, "<", TARGET + "the 1 cm target of the HOMER thesis (Ch. IV), applied to the MPC",
                computation="law", unit="m")


def _noise_table(mc: dict) -> list[str]:
    """Markdown rows of one noise Monte Carlo."""
    sensors = "GPS + encoders" if mc.get("encoders", True) else "GPS only"
    lines = ["", f"Noise x {mc['noise_scale']:g}, {sensors} (straight line, {mc['n_runs']} runs "
             f"x {mc['n_steps']} steps, statistics after {mc['burn_in']}, Kalman predictor; the "
             f"LQG's Lyapunov sigma_x {100 * mc['lyapunov_sigma_x_m']:.1f} cm):",
             "", "| law | sigma_x [cm] | mean x [cm] | RMS x [cm] | diverged | max abs x [m] | "
             "RMS corr. [V] | saturated | median [ms] | p95 [ms] | fallbacks |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]

    def ms(r: dict, key: str) -> str:
        return f"{1e3 * r[key]:.3f}" if key in r else "-"

    for c in mc.get("laws", NOISE_LAWS):
        r = mc[c]
        lines.append(f"| {c} | {100 * r['sigma_x_m']:.2f} | {100 * r['mean_x_m']:+.2f} | "
                     f"{100 * r['rms_x_m']:.2f} | {r['diverged_runs']} / {mc['n_runs']} | "
                     f"{r['max_abs_x_m']:.3f} | {r['rms_correction_V']:.2f} | "
                     f"{100 * r['saturated_fraction']:.1f} % | {ms(r, 'median_step_s')} | "
                     f"{ms(r, 'p95_step_s')} | {r.get('fallbacks', '-')} |")
    return lines


def _section(res: dict) -> str:
    lines = ["Per controller: max/RMS error, voltages, per-step time (median / p95), solver "
             "status counts. Times are wall times of the whole controller step on the machine "
             "that ran this report.", "", "| case | law | max err | RMS err | max volt. | "
             "median [ms] | p95 [ms] | fallbacks | statuses |", "|---|---|---|---|---|---|---|"
             "---|---|"]
    for name, pair in res["leonard"].items():
        for ctrl, r in pair.items():
            m = r.metrics
            lines.append(f"| leonard {name} | {ctrl} | {m['max_abs_cross_track_m']:.3g} m | "
                         f"{m['rms_cross_track_m']:.3g} m | {m['max_abs_correction_V']:.3g} V "
                         f"(corr.) | {1e3 * m['median_step_s']:.3f} | {1e3 * m['p95_step_s']:.3f}"
                         f" | {m.get('fallbacks', '-')} | {m.get('status_counts', '-')} |")
    for name, pair in res["homer"].items():
        for ctrl, r in pair.items():
            m = r.metrics
            lines.append(f"| homer {name} | {ctrl} | {m['max_pos_error_m']:.3g} m | "
                         f"{m['rms_pos_error_m']:.3g} m | {m['max_abs_voltage_V']:.3g} V "
                         f"(cmd {m['commanded_max_voltage_V']:.3g}) | "
                         f"{1e3 * m['median_step_s']:.3f} | {1e3 * m['p95_step_s']:.3f} | "
                         f"{m.get('fallbacks', '-')} | {m.get('status_counts', '-')} |")
    for key in ("lqg", "lqg_small", "lqg_gps"):
        if res.get(key) is not None:
            lines += _noise_table(res[key])
    mc, gps = res.get("lqg"), res.get("lqg_gps")
    if mc is not None:
        lines += ["", "Every law runs the Leonard study's nonlinear loop "
                  "(`runtime.studies.leonard.MonteCarlo`: its plant, the eq. 87 jumps on the "
                  "forward speed, its sensors and draws; the LQG is the study's compiled rollout "
                  "with the +-24 V clip), so `lqg` here is the Leonard report's Fig. 4.25 loop "
                  "(predictor form, C at the back). The check scores the RMS cross-track error "
                  "about zero, as that report does; sigma_x about the ensemble mean and the mean "
                  "offset (a second-order effect of the slip noise, which correlates speed and "
                  "heading jumps) are listed beside it. "
                  "`mpc_linear` uses the LQG's own linear model and matches the LQG. `mpc` "
                  "predicts with the nonlinear generated model, in which the speed moves the "
                  "cross-track error (x-dot = v sin phi); with the encoders the speed is "
                  "measured and it stays with the LQG (mean speed error "
                  f"{mc['mpc']['mean_speed_error_mps']:+.3f} m/s vs "
                  f"{mc['lqg']['mean_speed_error_mps']:+.3f} m/s)."]
    if gps is not None:
        lines += ["", "GPS only (the speed seen only through the GPS): at full noise the LQG "
                  f"leaves its linear regime (sigma_x {100 * gps['lqg']['sigma_x_m']:.1f} cm "
                  f"against the Lyapunov {100 * gps['lyapunov_sigma_x_m']:.1f} cm), and runs "
                  "may spin out (|phi| > 90 deg; left out of the statistics and counted); the "
                  "MPC uses the speed as a second steering channel, which the linear "
                  "predictor's biased heading estimate works against (mean speed error "
                  f"{gps['mpc']['mean_speed_error_mps']:+.3f} m/s)."]
    homer = res["homer"]
    drift = max(p["mpc"].metrics["max_constraint_drift"] for p in homer.values())
    wrap = max(p["mpc"].metrics["wrapper_drift"] for p in homer.values())
    lines += ["", f"HOMER constraint drift: plant max |A qd| = {drift:.2e} m/s under MPC; "
              f"the MPC's recovered caster rates give |A qd| <= {wrap:.1e}.",
              "", f"Leonard nominal voltage at V: {res['leonard']['line']['mpc'].metrics['nominal_voltage_V']:.1f} V"
              " (printed k_E): the +-24 V limit is on the correction about it."]
    return "\n".join(lines)


def _leonard_cases(model: GeneratedModel, quick: bool, horizon: int = 20) -> tuple[dict, Reference]:
    n = 60 if quick else 150
    out = {}
    ref_line = leonard_reference(model, "line", n + horizon + 1)
    z0 = ref_line.x[0] + np.array([0.0, 0.0, 1.0, 0.0, 0.1])
    out["line"] = {c: leonard_loop(model, ref_line, n, c, z0=z0, horizon=horizon)
                   for c in ("mpc", "lqr")}
    ref_lane = leonard_reference(model, "lane_change", n + horizon + 1)
    out["lane_change"] = {c: leonard_loop(model, ref_lane, n, c, horizon=horizon)
                          for c in ("mpc", "lqr")}
    return out, ref_lane


AGGRESSIVE_KWC = 8.0  # circle of 1 m: the PD law's commanded voltages exceed 24 V (tested)


def _homer_cases(model: GeneratedModel, quick: bool, horizon: int = 25) -> dict:
    hf = homer_functions(model)
    out = {}
    for name, kwc in (("circle_kwc1", 1.0), (f"circle_kwc{AGGRESSIVE_KWC:g}", AGGRESSIVE_KWC)):
        frac = 0.25 if quick and kwc <= 1.0 else 1.0  # the aggressive circle is short anyway
        ref, n = _homer_case(model, hf, kwc, horizon, frac)
        out[name] = {c: homer_loop(model, ref, n, hf, c, horizon) for c in ("mpc", "pd")}
    return out


def run(out_dir: Path, quick: bool = False) -> dict:
    """Run the MPC studies, write the PNG figures into ``out_dir``, return the report parts.

    Parameters
    ----------
    out_dir : Path
        Folder for the figures (created).
    quick : bool
        Shorter runs and fewer Monte Carlo runs (``make demo``).

    Returns
    -------
    dict
        ``entries``: list of :class:`runtime.report.Entry`; ``figures``: list of
        ``{"name", "file", "caption"}`` (PNG written); ``sections``: list of
        ``(title, markdown)``; ``metrics``: plain numbers per case and controller;
        ``seconds``: wall time.
    """
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    leo, hom = load("leonard"), load("homer")
    res = {}
    res["leonard"], ref_lane = _leonard_cases(leo, quick)
    n_runs, n_steps, burn_in = (3, 120, 30) if quick else (20, 300, 50)
    for key, noise_scale, encoders in (("lqg", 1.0, True), ("lqg_small", SMALL_NOISE, True),
                                       ("lqg_gps", 1.0, False)):
        res[key] = leonard_lqg_monte_carlo(leo, n_runs=n_runs, n_steps=n_steps, burn_in=burn_in,
                                           noise_scale=noise_scale, encoders=encoders)
    res["homer"] = _homer_cases(hom, quick)
    figs = [("mpc_leonard", _figure_leonard(res["leonard"], ref_lane),
             "Leonard, noise free: cross-track error and right-motor voltage correction, MPC "
             "(N = 20) vs the clipped LQR of the same weights; straight line from 1 m / 0.1 rad "
             "offset (top) and 3.5 m lane change (bottom); +-24 V about the nominal voltage."),
            ("mpc_leonard_noise", _figure_lqg(res["lqg"]),
             "Leonard with the study's noise (GPS + encoders, the Leonard study's Fig. 4.25 "
             "loop): cross-track x of three runs (same noise draws), the LQG, and the same "
             "Kalman predictor feeding the MPC on the nonlinear model (mpc) or on the LQG's "
             "linear model (mpc_linear); dotted: +-10 cm."),
            ("mpc_homer", _figure_homer(res["homer"]),
             "HOMER: path, position error and largest motor voltage (generated motor model), "
             "MPC (N = 25, voltage rows in the QP) vs the PD law with the generated limiter; "
             "1 m circle at KWC 1 and an aggressive KWC.")]
    figures = []
    for name, fig, cap in figs:
        fig.savefig(out_dir / f"{name}.png", dpi=110)
        figures.append({"name": name, "file": f"{name}.png", "caption": cap})
    metrics = {
        "leonard": {k: {c: r.metrics for c, r in v.items()} for k, v in res["leonard"].items()},
        "leonard_noise": {c: {k: v for k, v in res["lqg"][c].items() if k != "x_traj"}
                          for c in NOISE_LAWS},
        "leonard_noise_small": {c: {k: v for k, v in res["lqg_small"][c].items()
                                    if k != "x_traj"} for c in NOISE_LAWS},
        "leonard_noise_gps_only": {c: {k: v for k, v in res["lqg_gps"][c].items()
                                       if k != "x_traj"} for c in NOISE_LAWS},
        "homer": {k: {c: r.metrics for c, r in v.items()} for k, v in res["homer"].items()},
    }
    rep = _report(res)
    return {"report": rep, "entries": rep.entries, "figures": figures,
            "sections": [("MPC", _section(res))], "metrics": metrics,
            "seconds": time.perf_counter() - t0}


def demo() -> None:
    """One short MPC run for ``make demo``: Leonard's lane change, MPC vs clipped LQR."""
    model = load("leonard")
    n, N = 60, 20
    ref = leonard_reference(model, "lane_change", n + N + 1)
    print(f"MPC: Leonard 3.5 m lane change at V = {ref.info['V']} m/s, Ts = "
          f"{LEONARD_TS} s, N = {N}, voltage correction within +-{LEONARD_LIMIT:g} V")
    for ctrl in ("mpc", "lqr"):
        m = leonard_loop(model, ref, n, ctrl, horizon=N).metrics
        extra = (f", median step {1e3 * m['median_step_s']:.3f} ms, fallbacks "
                 f"{m['fallbacks']}, statuses {m['status_counts']}" if ctrl == "mpc" else "")
        print(f"  {ctrl.upper()}: max cross-track {100 * m['max_abs_cross_track_m']:.1f} cm, "
              f"max |u - u0| {m['max_abs_correction_V']:.1f} V, "
              f"{m['limit_active_steps']} steps at the limit{extra}")


def run_report(out: Path, quick: bool = False, only: str | None = None) -> Report:
    """``python -m runtime report mpc``: run :func:`run` and write ``report.md``/``report.json``.

    ``only`` is accepted for CLI symmetry; the MPC study has one part.
    """
    if only not in (None, "mpc"):
        raise ValueError(f"run_report: the MPC study has no part {only!r}")
    out = Path(out)
    res = run(out, quick=quick)
    rep = res["report"]
    for title, md in res["sections"]:
        rep.add_section(title, md)
    rep.add_section("Figures", "\n\n".join(f"**{f['name']}.** {f['caption']}\n\n![{f['name']}]({f['file']})"
                                           for f in res["figures"]))
    rep.meta = {"quick": quick, "seconds": round(res["seconds"], 2), "metrics": res["metrics"]}
    rep.write_text(out)
    print(rep.summary())
    print(f"wrote {out / 'report.md'} ({res['seconds']:.1f} s)")
    return rep
