"""Figures of simulated runs, labelled from the model's manifest (matplotlib conventions).

    fig, axes = runtime.plot.run(results, model=m)                  # a new figure (Agg, no pyplot state)
    fig, axes = runtime.plot.run(results, model=m, states=["x", "z"], ax=my_axes)

Every function returns ``(figure, axes)`` and accepts ``ax=`` (an Axes, or one per panel) to draw
into a figure of the caller's. The state names are the plant state's (:func:`runtime.state_feedback.state_names`:
coordinates, then the independent speeds ``<coordinate>_d``), the inputs those of the
manifest's mode; units come from the manifest's ``units`` (declared in the model file:
``md.coordinates("x z theta", units="m m rad")``), a speed's unit is its coordinate's per
second, and ``units=`` adds or overrides any.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from runtime.model import GeneratedModel

__all__ = ["run", "labels"]


def labels(model: GeneratedModel, units: Mapping[str, str] | None = None, mode: str | None = None) -> dict[str, str]:
    """Axis labels ``name [unit]`` (or ``name`` without a unit) of the plant states and inputs."""
    from runtime.state_feedback import state_names
    from runtime.trim import variable_names

    declared = model.manifest.get("units", {})
    unit = {**declared.get("coordinates", {}), **declared.get("inputs", {})}
    coords = list(model.manifest["coordinates"])
    unit.update({c + "_d": f"{unit[c]}/s" for c in coords if c in unit})
    unit.update(units or {})
    names = state_names(model) + variable_names(model, mode)[2]
    return {n: f"{n} [{unit[n]}]" if n in unit else n for n in names}


def _series(results: Any, run: int | None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """``(t (K + 1,), Z (R, K + 1, n_z), U (R, K, n_u) or None)`` of a result type."""
    trace = getattr(results, "trace", None)
    if trace is not None:  # FeedbackResults
        t, Z, U = trace["t"], trace["z"], trace["u"]
    elif hasattr(results, "x"):  # ClosedLoopRun
        t, Z, U = results.t, results.x[None], results.u[None]
    elif isinstance(results, Mapping):
        t, Z = np.asarray(results["t"]), np.asarray(results["z"] if "z" in results else results["x"])
        Z = Z[None] if Z.ndim == 2 else Z
        U = results.get("u")
        U = None if U is None else (np.asarray(U)[None] if np.ndim(U) == 2 else np.asarray(U))
    else:
        raise TypeError(f"plot.run: cannot plot a {type(results).__name__}; give a ClosedLoopRun, FeedbackResults "
                        "(simulated with trace=True) or a dict with 't', 'z' and optionally 'u'")
    if run is not None:
        if not 0 <= run < Z.shape[0]:
            raise IndexError(f"plot.run: run {run} of {Z.shape[0]}")
        Z, U = Z[run:run + 1], None if U is None else U[run:run + 1]
    return np.asarray(t, dtype=float), np.asarray(Z, dtype=float), U


def run(results: Any, *, model: GeneratedModel, states: Sequence[str] | None = None, inputs: bool = True,
        run: int | None = 0, reference: np.ndarray | None = None, units: Mapping[str, str] | None = None,
        ax: Axes | Sequence[Axes] | None = None, mode: str | None = None, **line: Any) -> tuple[Figure, np.ndarray]:
    """States (one panel each) and inputs (one panel, held over each period) of simulated runs.

    Parameters
    ----------
    results : ClosedLoopRun, FeedbackResults or dict
        A run (``t``, ``x`` the plant state, ``u``), the compiled loop's results with
        ``trace=True``, or ``{"t", "z", "u"}``.
    model : GeneratedModel
        Names and units of the states and inputs.
    states : sequence of str, optional
        Plant states to plot (default: the coordinates).
    inputs : bool
        Add a panel with the inputs.
    run : int or None
        Which run of several (None: all, overlaid).
    reference : (n_z,) array_like, optional
        Drawn as a dashed line on each state panel (e.g. a trim).
    units : mapping, optional
        Units by name, added to or overriding the manifest's.
    ax : Axes or sequence of Axes, optional
        Where to draw: one Axes per panel (states, then inputs); default a new figure.
    mode : str, optional
        Input mode of the names (default as :func:`runtime.trim.trim`).
    **line
        Passed to ``Axes.plot`` (e.g. ``color``, ``alpha``, ``label``).

    Returns
    -------
    fig : matplotlib.figure.Figure
    axes : ndarray of Axes
        The panels, in order.
    """
    from runtime.state_feedback import state_names

    names = state_names(model)
    chosen = list(states) if states is not None else list(model.manifest["coordinates"])
    bad = [s for s in chosen if s not in names]
    if bad:
        raise ValueError(f"plot.run: {bad} are not plant states of {model.name!r}; they are {', '.join(names)}")
    t, Z, U = _series(results, run)
    if Z.shape[2] != len(names):
        raise ValueError(f"plot.run: the runs have {Z.shape[2]} states, model {model.name!r} has {len(names)}")
    lab = labels(model, units, mode)
    input_names = list(lab)[len(names):]
    n_panels = len(chosen) + bool(inputs and U is not None)
    fig, axes = _axes(ax, n_panels)
    for a, s in zip(axes, chosen):
        i = names.index(s)
        for Zr in Z:
            a.plot(t[:Zr.shape[0]], Zr[:, i], **line)
        if reference is not None:
            a.axhline(float(np.asarray(reference)[i]), color="0.5", linestyle="--", linewidth=0.8)
        a.set_ylabel(lab[s])
    if inputs and U is not None:
        a = axes[len(chosen)]
        for r, Ur in enumerate(U):
            for j, name in enumerate(input_names):
                a.stairs(Ur[:, j], t[:Ur.shape[0] + 1], baseline=None, color=f"C{j}",
                         label=lab[name] if r == 0 else None)
        unit_set = {lab[n].partition("[")[2] for n in input_names}
        a.set_ylabel(f"input [{unit_set.pop()}" if len(unit_set) == 1 and "" not in unit_set else "input")
        a.legend(loc="best", fontsize="small")
    axes[-1].set_xlabel("t [s]")
    return fig, axes


def _axes(ax: Axes | Sequence[Axes] | None, n: int) -> tuple[Figure, np.ndarray]:
    """A new figure with ``n`` stacked panels sharing time, or the caller's axes (checked)."""
    if ax is None:
        fig = Figure(figsize=(6.4, 1.8 * n + 0.6), layout="constrained")
        axes = np.atleast_1d(fig.subplots(n, 1, sharex=True, squeeze=False)[:, 0])
        return fig, axes
    axes = np.atleast_1d(np.asarray(ax, dtype=object)).ravel()
    if axes.size != n:
        raise ValueError(f"plot.run: {n} panels to draw, got {axes.size} axes")
    fig = axes[0].figure
    return fig, axes
