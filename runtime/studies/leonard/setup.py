"""Leonard study setup: the thesis' geometry, noise levels, interpretation variants and cases."""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass

import numpy as np

from runtime.report import Choice

# --------------------------------------------------------------------------- constants
POS_A, POS_B, POS_S, BODY = 0.2032, 0.4064, 0.4064, 0.8128  # from the back (Table 3.4)
V_NOMINAL = 4.3542            # 9.7401 mph (erratum L9: Table 3.4's "1.3542" is a misprint)
GRAVITY = 9.81                # not in the thesis; standard value (the oracle uses the same)
SIGMA_GPS = 0.02              # Section 4.1.1
SIGMA_THETA = np.deg2rad([5.0, 10.0])  # ground slope, wheel slip (Section 4.1.2)
AZIMUTH = np.pi / 4           # A_z = 45 deg
RESOLUTION = 1000.0           # encoder pulses per revolution
K_E_SI = 22.4 * 60.0 / (2.0 * np.pi * 1000.0)  # 22.4 V/krpm in V s/rad (erratum L1)
Q1 = np.diag([0.0, 50.0, 400.0, 0.01, 100.0])  # eq. 96 weights (Section 4.4.1)
Q2 = np.diag([0.0017, 0.0017])
STATES = ("ydot", "phidot", "x", "y", "phi")
IX = {name: k for k, name in enumerate(STATES)}
UNITS = {"xdot": "m/s", "ydot": "m/s", "phidot": "rad/s", "x": "m", "y": "m", "phi": "rad"}

OPTIONS: dict[str, tuple[str, str]] = {  # first value = default
    "ke": ("printed", "si"),
    "process_noise": ("printed", "physical"),
    "encoder_noise": ("wheel", "shaft"),
    "estimator": ("predictor", "current"),
    "covariance": ("posterior", "prior"),
}

# The defaults as declared choices: how each was chosen, and for a fitted one the thesis numbers it
# was fitted to (every number computed under it counts as fitted).
CHOICES: dict[str, Choice] = {c.option: c for c in (
    Choice("ke", "printed", "k_E = 1.344 as Table 3.4 prints it, what the thesis computed with (erratum L1)"),
    Choice("process_noise", "printed", "Gamma_d of eq. 87 as printed (erratum L3)"),
    Choice("encoder_noise", "wheel", "sigma_ENC on the wheel rate, as in the vehicle-only output eq. 47 "
           "(eqs. 61/73 put it on the motor shaft, erratum L4): chosen because it fits Table 4.1",
           fitted_to=("table4_1.",)),
    Choice("estimator", "predictor", "the regulator on the one-step prediction x(k|k-1), Matlab's discrete "
           "lqgreg default (the thesis works in Matlab, Section 3.4)"),
    Choice("covariance", "posterior", "P-hat of eq. 88, the estimate-error covariance the text tabulates "
           "(erratum L5)"),
)}
if [CHOICES[k].value for k in OPTIONS] != [v[0] for v in OPTIONS.values()]:
    raise ValueError("leonard setup: CHOICES must declare each option's default (its first value)")


@dataclass(frozen=True)
class Variant:
    """One reading of the thesis' ambiguities (module docstring)."""

    ke: str = "printed"
    process_noise: str = "printed"
    encoder_noise: str = "wheel"
    estimator: str = "predictor"
    covariance: str = "posterior"

    def __post_init__(self) -> None:
        for key, allowed in OPTIONS.items():
            if getattr(self, key) not in allowed:
                raise ValueError(f"Variant: {key} must be one of {allowed}, got {getattr(self, key)!r}")

    @property
    def name(self) -> str:
        """``ke=...,process_noise=...,encoder_noise=...,estimator=...,covariance=...``."""
        return ",".join(f"{k}={getattr(self, k)}" for k in OPTIONS)

    @classmethod
    def parse(cls, name: str) -> Variant:
        """Inverse of :attr:`name` (missing options take their defaults)."""
        kw = {}
        for part in filter(None, name.split(",")):
            key, sep, val = part.partition("=")
            if not sep or key not in OPTIONS:
                raise ValueError(f"Variant.parse: bad option {part!r} in {name!r}")
            kw[key] = val
        return cls(**kw)

    def replace(self, **kw: str) -> Variant:
        return dataclasses.replace(self, **kw)

    @classmethod
    def grid(cls, *options: str) -> list[Variant]:
        """All variants over the named options, the others at their defaults (default first)."""
        for o in options:
            if o not in OPTIONS:
                raise ValueError(f"Variant.grid: unknown option {o!r}; options: {list(OPTIONS)}")
        return [cls(**dict(zip(options, vals)))
                for vals in itertools.product(*(OPTIONS[o] for o in options))]


DEFAULT = Variant()


@dataclass(frozen=True)
class Case:
    """A family of configurations: model, direction, sample time and sensors.

    Attributes
    ----------
    motor : bool
        Voltage inputs with the DC-motor model (Section 3.3) instead of wheel torques.
    forward : bool
        ``V = +V_NOMINAL`` (back to front) or ``-V_NOMINAL``.
    encoders : bool
        Wheel encoders besides the GPS.
    Ts : float
        Sample period [s].
    resolution : float
        Encoder pulses per revolution.
    """

    motor: bool = True
    forward: bool = True
    encoders: bool = False
    Ts: float = 0.5
    resolution: float = RESOLUTION

    def __post_init__(self) -> None:
        for name in ("Ts", "resolution"):
            val = getattr(self, name)
            if not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
                raise ValueError(f"Case: {name} must be finite and positive, got {val!r}")

    @property
    def V(self) -> float:
        """Signed nominal speed [m/s]."""
        return V_NOMINAL if self.forward else -V_NOMINAL


@dataclass(frozen=True)
class Sweep:
    """Steady-state Kalman standard deviations over a grid of configurations.

    Attributes
    ----------
    std : (..., 5) numpy.ndarray
        Standard deviations of [ydot, phidot, x, y, phi] (the covariance the variant picks);
        NaN where no stabilizing filter exists (an unstable unobservable mode).
    xdot : (...) numpy.ndarray
        sigma_xdot by the thesis' formula (Section 4.2.1): the covariance of
        ``xdot = V phi - L_A phidot`` with the product of the sigmas off the diagonal,
        i.e. ``|V sigma_phi - L_A sigma_phidot|``.
    xdot_exact : (...) numpy.ndarray
        The same from the full covariance (for comparison).
    failed : (...) numpy.ndarray of bool
    """

    std: np.ndarray
    xdot: np.ndarray
    xdot_exact: np.ndarray
    failed: np.ndarray

    def __getitem__(self, state: str) -> np.ndarray:
        if state == "xdot":
            return self.xdot
        return self.std[..., IX[state]]


