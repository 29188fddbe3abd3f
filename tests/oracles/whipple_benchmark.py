"""Independent oracle for the Whipple bicycle: the closed forms of Meijaard et al. (2007), Appendix A.

Meijaard, Papadopoulos, Ruina, Schwab, "Linearized dynamics equations for the balance and
steer of a bicycle: a benchmark and review", Proc. R. Soc. A 463 (2007) 1955-1982. Appendix A
gives M, C1, K0, K2 of ``M qdd + v C1 qd + (g K0 + v^2 K2) q = f`` (q = [phi, delta]) in terms
of the Table 1 parameters; the same formulas are implemented, e.g., by the BicycleParameters
package (``benchmark_par_to_canonical``). Written from the paper, with no use of derive/.
The published 14-digit values at the benchmark parameters (section 4 of the paper) are below.
"""

from __future__ import annotations

import math

import numpy as np

BENCHMARK = {
    "w": 1.02, "c": 0.08, "lambda": math.pi / 10, "g": 9.81, "v": 5.0,
    "r_R": 0.3, "m_R": 2.0, "I_Rxx": 0.0603, "I_Ryy": 0.12,
    "x_B": 0.3, "z_B": -0.9, "m_B": 85.0, "I_Bxx": 9.2, "I_Byy": 11.0, "I_Bzz": 2.8, "I_Bxz": 2.4,
    "x_H": 0.9, "z_H": -0.7, "m_H": 4.0, "I_Hxx": 0.05892, "I_Hyy": 0.06, "I_Hzz": 0.00708, "I_Hxz": -0.00756,
    "r_F": 0.35, "m_F": 3.0, "I_Fxx": 0.1405, "I_Fyy": 0.28,
}

# The paper's printed values (eqs. in section 4 / Table 2): 14 significant digits.
PUBLISHED = {
    "M": np.array([[80.81722, 2.31941332208709], [2.31941332208709, 0.29784188199686]]),
    "C1": np.array([[0.0, 33.86641391492494], [-0.85035641456978, 1.68540397397560]]),
    "K0": np.array([[-80.95, -2.59951685249872], [-2.59951685249872, -0.80329488458618]]),
    "K2": np.array([[0.0, 76.59734589573222], [0.0, 2.65431523794604]]),
}
WEAVE_SPEED = 4.292382536  # m/s, Table 2
CAPSIZE_SPEED = 6.024262015  # m/s, Table 2


def canonical(p: dict) -> dict:
    """M, C1, K0, K2 from the Appendix A closed forms."""
    w, c, lam = p["w"], p["c"], p["lambda"]
    rR, mR, IRxx, IRyy = p["r_R"], p["m_R"], p["I_Rxx"], p["I_Ryy"]
    xB, zB, mB = p["x_B"], p["z_B"], p["m_B"]
    IBxx, IBzz, IBxz = p["I_Bxx"], p["I_Bzz"], p["I_Bxz"]
    xH, zH, mH = p["x_H"], p["z_H"], p["m_H"]
    IHxx, IHzz, IHxz = p["I_Hxx"], p["I_Hzz"], p["I_Hxz"]
    rF, mF, IFxx, IFyy = p["r_F"], p["m_F"], p["I_Fxx"], p["I_Fyy"]
    sl, cl = math.sin(lam), math.cos(lam)

    mT = mR + mB + mH + mF  # (A1)
    xT = (xB * mB + xH * mH + w * mF) / mT  # (A2)
    zT = (-rR * mR + zB * mB + zH * mH - rF * mF) / mT  # (A3)
    ITxx = IRxx + IBxx + IHxx + IFxx + mR * rR**2 + mB * zB**2 + mH * zH**2 + mF * rF**2  # (A4)
    ITxz = IBxz + IHxz - mB * xB * zB - mH * xH * zH + mF * w * rF  # (A5)
    IRzz, IFzz = IRxx, IFxx  # (A6)
    ITzz = IRzz + IBzz + p["I_Hzz"] + IFzz + mB * xB**2 + mH * xH**2 + mF * w**2  # (A7)
    mA = mH + mF  # (A8)
    xA = (xH * mH + w * mF) / mA  # (A9)
    zA = (zH * mH - rF * mF) / mA
    IAxx = IHxx + IFxx + mH * (zH - zA) ** 2 + mF * (rF + zA) ** 2  # (A10)
    IAxz = IHxz - mH * (xH - xA) * (zH - zA) + mF * (w - xA) * (rF + zA)
    IAzz = IHzz + IFzz + mH * (xH - xA) ** 2 + mF * (w - xA) ** 2
    uA = (xA - w - c) * cl - zA * sl  # (A11)
    IAll = mA * uA**2 + IAxx * sl**2 + 2 * IAxz * sl * cl + IAzz * cl**2  # (A12)
    IAlx = -mA * uA * zA + IAxx * sl + IAxz * cl
    IAlz = mA * uA * xA + IAxz * sl + IAzz * cl
    mu = c / w * cl  # (A13)
    SR, SF = IRyy / rR, IFyy / rF  # (A14)
    ST = SR + SF
    SA = mA * uA + mu * mT * xT  # (A15)

    M = np.array([[ITxx, IAlx + mu * ITxz], [IAlx + mu * ITxz, IAll + 2 * mu * IAlz + mu**2 * ITzz]])  # (A16)
    K0 = np.array([[mT * zT, -SA], [-SA, -SA * sl]])  # (A17)
    K2 = np.array([[0.0, (ST - mT * zT) / w * cl], [0.0, (SA + SF * sl) / w * cl]])  # (A18)
    C1 = np.array([[0.0, mu * ST + SF * cl + ITxz / w * cl - mu * mT * zT],
                   [-(mu * ST + SF * cl), IAlz / w * cl + mu * (SA + ITzz / w * cl)]])  # (A19)
    return {"M": M, "C1": C1, "K0": K0, "K2": K2}


def state_matrix(mats: dict, v: float, g: float) -> np.ndarray:
    """A of x' = A x, x = [phi, delta, phidot, deltadot], from the canonical matrices."""
    Minv = np.linalg.inv(mats["M"])
    K = g * mats["K0"] + v**2 * mats["K2"]
    return np.block([[np.zeros((2, 2)), np.eye(2)], [-Minv @ K, -Minv @ (v * mats["C1"])]])


def stability_bounds(eig_of_speed, lo: float = 0.5, hi: float = 10.0) -> tuple[float, float]:
    """Weave and capsize speeds: where the largest real part of the weave pair, and of the capsize
    eigenvalue, cross zero (bisection on the sign of the largest real part between bracketing speeds)."""

    def weave(v):  # largest real part among the complex eigenvalues (the weave pair)
        ev = eig_of_speed(v)
        cplx = ev[np.abs(ev.imag) > 1e-9]
        return float(np.max(cplx.real)) if cplx.size else float("nan")

    def capsize(v):  # the real eigenvalue closest to zero from the real ones
        ev = eig_of_speed(v)
        real = ev[np.abs(ev.imag) <= 1e-9].real
        return float(real[np.argmin(np.abs(real))])

    return _bisect(weave, 3.0, 5.0), _bisect(capsize, 5.0, 7.0)


def _bisect(f, a: float, b: float, tol: float = 1e-13) -> float:
    fa = f(a)
    for _ in range(200):
        mid = 0.5 * (a + b)
        fm = f(mid)
        if (fm > 0) == (fa > 0):
            a, fa = mid, fm
        else:
            b = mid
        if b - a < tol:
            break
    return 0.5 * (a + b)
