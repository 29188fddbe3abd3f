"""The robustness Monte Carlo (Figs. 5-6): mass/inertia error x noise x latency grid."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from runtime.closed_loop import Results, Run
from runtime.studies import OptionError

from .setup import (
    HomerStudy,
)


# =========================================================================== robustness
@dataclass(frozen=True)
class Combination:
    """One cell of Figs. 5-6: latency [s], noise multiple of Table II, true/model mass and inertia."""

    latency: float
    noise: float
    mass: float


def robustness_grid(quick: bool) -> tuple[list[Combination], int]:
    """Combinations of Figs. 5-6 and runs per combination (100; quick: 4)."""
    combos = [Combination(lat, n, s) for lat in (0.0, 0.24) for n in (0.0, 1.0, 2.0)
              for s in (0.8, 0.9, 1.0, 1.1, 1.2)]
    return combos, (4 if quick else 100)


def robustness_run(study: HomerStudy, combos: Sequence[Combination], n_runs: int, index: int, Ts: float = 0.04,
                   latency_model: str = "stamped", seed: int = 0) -> Run:
    """Run ``index`` of the study: replicate ``index % n_runs`` of combination ``index // n_runs``.

    Its noise seed ``(seed, combination, replicate)`` depends on nothing else, so a run is the
    same whichever chunk or worker simulates it.
    """
    ic, i = divmod(int(index), int(n_runs))
    if not 0 <= ic < len(combos):
        raise IndexError(f"robustness_run: index {index} outside {len(combos)} combinations x {n_runs} runs")
    c = combos[ic]
    Kp, Kd = study.gains_table3(c.latency)
    return Run(Kp=Kp, Kd=Kd, plant=study.scaled(c.mass), sigma=c.noise * study.sigma, seed=(seed, ic, i),
               latency_steps=int(round(c.latency / Ts)), latency_model=latency_model)


def robustness_runs(study: HomerStudy, combos: Sequence[Combination], n_runs: int, Ts: float = 0.04,
                    latency_model: str = "stamped", seed: int = 0) -> list[Run]:
    """The runs of the robustness study, combination after combination (:func:`robustness_run`)."""
    return [robustness_run(study, combos, n_runs, j, Ts, latency_model, seed) for j in range(len(combos) * n_runs)]


def runs_per_combination(total: int | None, combos: Sequence[Combination], default: int) -> int:
    """Runs per combination for ``--runs total`` over the table (``default`` when None)."""
    if total is None:
        return default
    if int(total) != total or total < len(combos) or total % len(combos):
        raise OptionError(f"--runs {total}: the robustness table has {len(combos)} combinations; "
                         f"give a positive multiple of {len(combos)}")
    return int(total) // len(combos)


def robustness_rows(combos: Sequence[Combination], n_runs: int, res: Results) -> list[dict[str, Any]]:
    """One row per combination (the layout of report.json's ``robustness``)."""
    rows = []
    for ic, c in enumerate(combos):
        sl = slice(ic * n_runs, (ic + 1) * n_runs)
        pos, ori = res.error_max[sl, 0], res.error_max[sl, 1]
        ddof = 1 if n_runs > 1 else 0
        rows.append({"latency_s": c.latency, "noise_scale": c.noise, "mass_scale": c.mass, "runs": n_runs,
                     "position_max_m_mean": float(pos.mean()), "position_max_m_std": float(pos.std(ddof=ddof)),
                     "orientation_max_rad_mean": float(ori.mean()),
                     "orientation_max_rad_std": float(ori.std(ddof=ddof)),
                     "diverged": int(res.diverged[sl].sum())})
    return rows

