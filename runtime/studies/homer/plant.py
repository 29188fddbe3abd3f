"""HOMER plant options: effects the thesis names but its simulation model leaves out.

The thesis' simulation (Ch. II-IV) exerts the commanded wheel forces through the voltage
limiter on an ideal floor with exact caster encoders. Its hardware chapters name what that
leaves out: the motors are driven by voltages through the motor model (Ch. II.D, eq. 2.43;
'the motors are being commanded ... at 50 Hz', Ch. VI.B), 'friction in the motors and gear
boxes have not been modeled' and 'the slope of the floor played a large role' (Ch. V-VI), and
the caster angles come from encoders (Ch. III.B). Each is an option here:

``drive``
    ``force`` (the simulation's model), ``voltage`` (the voltages of eq. 2.43 at the speeds the
    controller knows, turned into force by the motors at the true speeds), ``voltage_open``
    (voltages without the back-EMF term: the back-EMF acts as a viscous drag).
``rolling_resistance``
    Coefficient mu of a Coulomb force at each wheel against its rolling (motor and gearbox
    friction seen at the wheel, and rolling resistance): ``mu m g / 6`` per wheel, smoothed over
    1 mm/s.
``floor_slope_deg``, ``slope_direction_deg``
    A plane floor tilted by the slope towards the direction (world frame): ``m g sin(slope)``
    on the base, in the input space of the wheels modulo the constraint forces.
``caster_counts``
    Encoder counts per caster revolution: the caster angles the controller sees are quantized,
    their rates are count differences over one control period.

The thesis gives none of the magnitudes, so every option is off by default; the hardware
computations (Figs. 10-17, Table IV, Figs. 20-21) use the voltage drive the thesis describes.
The report's ``plant_options`` part shows what each option does to each number.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import casadi as ca

from runtime.model import GeneratedModel

G = 9.81           # m/s^2
SMOOTHING = 1e-3   # m/s: the Coulomb force's sign is tanh(v / SMOOTHING)
DRIVES = ("force", "voltage", "voltage_open")


@dataclass(frozen=True)
class PlantOptions:
    """One reading of what the simulation model leaves out (module docstring).

    Parameters
    ----------
    drive : {'force', 'voltage', 'voltage_open'}
    rolling_resistance : float
        Coulomb coefficient mu (>= 0).
    floor_slope_deg, slope_direction_deg : float
        Floor tilt and its downhill direction in the world frame.
    caster_counts : int
        Encoder counts per caster revolution (0: exact angles and rates).
    """

    drive: str = "force"
    rolling_resistance: float = 0.0
    floor_slope_deg: float = 0.0
    slope_direction_deg: float = 0.0
    caster_counts: int = 0

    def __post_init__(self) -> None:
        if self.drive not in DRIVES:
            raise ValueError(f"PlantOptions.drive must be one of {DRIVES}, got {self.drive!r}")
        if not (self.rolling_resistance >= 0.0 and math.isfinite(self.rolling_resistance)):
            raise ValueError(f"PlantOptions.rolling_resistance must be finite and >= 0, got "
                             f"{self.rolling_resistance!r}")
        if not (abs(self.floor_slope_deg) < 45.0):
            raise ValueError(f"PlantOptions.floor_slope_deg must be below 45 deg, got {self.floor_slope_deg!r}")
        if int(self.caster_counts) != self.caster_counts or self.caster_counts < 0:
            raise ValueError(f"PlantOptions.caster_counts must be an integer >= 0, got {self.caster_counts!r}")

    @property
    def label(self) -> str:
        """Short name: the options that differ from the simulation model's."""
        parts = [] if self.drive == "force" else [f"drive={self.drive}"]
        if self.rolling_resistance:
            parts.append(f"mu={self.rolling_resistance:g}")
        if self.floor_slope_deg:
            parts.append(f"slope={self.floor_slope_deg:g}deg@{self.slope_direction_deg:g}")
        if self.caster_counts:
            parts.append(f"counts={self.caster_counts}")
        return ",".join(parts) or "simulation model"

    def replace(self, **kw: Any) -> PlantOptions:
        return replace(self, **kw)

    @property
    def needs_disturbance(self) -> bool:
        return bool(self.rolling_resistance or self.floor_slope_deg)

    @property
    def encoder_quantum(self) -> float:
        """Caster-angle quantum [rad] (0: exact)."""
        return 2.0 * math.pi / self.caster_counts if self.caster_counts else 0.0


SIMULATION = PlantOptions()                    # Ch. II-IV: forces through the limiter
HARDWARE = PlantOptions(drive="voltage")       # Ch. V-VII: the motors get voltages (eq. 2.43)


def disturbance_function(model: GeneratedModel, opts: PlantOptions) -> ca.Function | None:
    """``(q, qd, p) -> u_d``: wheel forces equivalent to the options' floor and friction forces.

    Rolling resistance acts along each wheel's rolling direction, so it is a wheel force
    ``-mu N tanh(v_w / SMOOTHING)`` with ``v_w = D^T qd`` (spec: the wheel speeds). The slope's
    force ``m g sin(slope)`` on the base (all masses move with it in translation) is the
    generalized force ``Q = [F_x, F_y, 0...]``; the wheel forces ``u_d`` with ``D u_d + A^T l = Q``
    (least norm) give the same constrained motion.
    """
    if not opts.needs_disturbance:
        return None
    n_q = model.function("input_matrix").sx.size1_in(0)
    q, qd = ca.SX.sym("q", n_q), ca.SX.sym("qd", n_q)
    p = ca.SX.sym("p", len(model.param_names))
    D = model.function("input_matrix").sx(q, p)
    mass = p[model.param_names.index("m1")] + 3 * p[model.param_names.index("m2")]
    u_d = ca.SX.zeros(D.size2())
    if opts.rolling_resistance:
        v_w = ca.mtimes(D.T, qd)
        u_d -= opts.rolling_resistance * mass * G / D.size2() * ca.tanh(v_w / SMOOTHING)
    if opts.floor_slope_deg:
        s, d = math.radians(opts.floor_slope_deg), math.radians(opts.slope_direction_deg)
        A = model.function("constraint_matrix").sx(q, p)
        Q = ca.vertcat(mass * G * math.sin(s) * math.cos(d), mass * G * math.sin(s) * math.sin(d),
                       ca.SX.zeros(n_q - 2))
        K = ca.horzcat(D, A.T)
        u_d += ca.mtimes(K.T, ca.solve(ca.mtimes(K, K.T), Q))[:D.size2()]
    return ca.Function("floor_and_friction", [q, qd, p], [u_d], ["q", "qd", "p"], ["u_d"])
