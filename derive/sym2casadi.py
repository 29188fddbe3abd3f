"""SymPy -> CasADi SX conversion with common-subexpression elimination.

``sympy.cse`` runs over all expressions of a batch at once, so subexpressions shared between
(say) the mass matrix and the forcing become one SX node each. Unknown SymPy node types are
an error, never a silent approximation.
"""

from __future__ import annotations

import casadi as ca
import sympy as sp
from sympy.core.function import AppliedUndef

_UNARY = {
    sp.sin: ca.sin, sp.cos: ca.cos, sp.tan: ca.tan, sp.asin: ca.asin, sp.acos: ca.acos,
    sp.atan: ca.atan, sp.exp: ca.exp, sp.log: ca.log, sp.sinh: ca.sinh, sp.cosh: ca.cosh,
    sp.tanh: ca.tanh, sp.Abs: ca.fabs, sp.sign: ca.sign, sp.floor: ca.floor, sp.ceiling: ca.ceil,
}


class ConversionError(TypeError):
    """A SymPy expression contains something CasADi cannot represent here."""


class SympyToCasADi:
    """Convert SymPy expressions in given symbols to CasADi SX.

    Parameters
    ----------
    mapping : dict
        SymPy symbol -> scalar SX expression (usually an entry of an ``SX.sym`` vector).
    """

    def __init__(self, mapping: dict) -> None:
        self.mapping = dict(mapping)

    def matrices(self, mats: list) -> list[ca.SX]:
        """Convert a list of SymPy matrices/scalars jointly (shared CSE); returns SX matrices."""
        shapes, flat = [], []
        for mt in mats:
            mt = sp.Matrix(mt) if not isinstance(mt, sp.MatrixBase) else mt
            shapes.append(mt.shape)
            flat.extend(list(mt))  # row-major
        replacements, reduced = sp.cse(flat, symbols=sp.numbered_symbols("cse"), order="canonical")
        memo: dict = {}
        env = dict(self.mapping)
        for sym, expr in replacements:
            env[sym] = self._convert(expr, env, memo)
        values = [self._convert(e, env, memo) for e in reduced]
        out, k = [], 0
        for rows, cols in shapes:
            block = values[k:k + rows * cols]
            k += rows * cols
            m = ca.SX(rows, cols)
            for i in range(rows):
                for j in range(cols):
                    m[i, j] = block[i * cols + j]
            out.append(m)
        return out

    def _convert(self, expr, env: dict, memo: dict):
        if expr in env:
            return env[expr]
        if expr in memo:
            return memo[expr]
        val = self._node(expr, env, memo)
        memo[expr] = val
        return val

    def _node(self, e, env, memo):
        conv = lambda a: self._convert(a, env, memo)  # noqa: E731
        if e.is_Number:
            if not e.is_finite:
                raise ConversionError(f"non-finite number {e} in expression")
            return ca.SX(float(e))
        if e is sp.pi:
            return ca.SX(float(sp.pi))
        if e is sp.E:
            return ca.SX(float(sp.E))
        if e.is_Symbol:
            raise ConversionError(f"symbol {e} is not an input of the function being emitted (not a coordinate, "
                                  "speed, input or parameter)")
        if isinstance(e, AppliedUndef) or isinstance(e, sp.Derivative):
            raise ConversionError(f"{e} is a function of time that is not a coordinate of the model (or its rate)")
        if e.is_Add:
            args = [conv(a) for a in e.args]
            total = args[0]
            for a in args[1:]:
                total = total + a
            return total
        if e.is_Mul:
            args = [conv(a) for a in e.args]
            prod = args[0]
            for a in args[1:]:
                prod = prod * a
            return prod
        if e.is_Pow:
            base, ex = e.args
            b = conv(base)
            if ex == sp.Rational(1, 2):
                return ca.sqrt(b)
            if ex == -1:
                return 1 / b
            if ex.is_Integer and ex < 0:
                return 1 / (b ** int(-ex))
            if ex.is_Integer:
                return b ** int(ex)
            return b ** conv(ex)
        if e.func in _UNARY:
            return _UNARY[e.func](conv(e.args[0]))
        if e.func is sp.atan2:
            return ca.atan2(conv(e.args[0]), conv(e.args[1]))
        if e.func is sp.Min:
            return _fold(ca.fmin, [conv(a) for a in e.args])
        if e.func is sp.Max:
            return _fold(ca.fmax, [conv(a) for a in e.args])
        raise ConversionError(f"cannot convert SymPy node {e.func.__name__} ({e}) to CasADi")


def _fold(op, args):
    acc = args[0]
    for a in args[1:]:
        acc = op(acc, a)
    return acc
