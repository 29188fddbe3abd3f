"""QP layout of the LTV-MPC: row and column offsets, sparsity patterns fixed at setup,
the shift maps of the warm start and the fixed Ruiz equilibration."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.sparse as sp


def _pattern(m) -> tuple[np.ndarray, np.ndarray]:
    """Structural (row, col) of a CasADi matrix, in its nonzero order (by column)."""
    sparsity = m.sparsity()
    return np.array(sparsity.row(), np.int64), np.array(sparsity.get_col(), np.int64)


# --------------------------------------------------------------------------- QP pattern


def _blocks(N: int, pattern, row0: int, row_step: int, col0: int, col_step: int):
    """Rows/cols of a block pattern repeated over N stages, ordered stage, nonzero."""
    r, c = pattern
    k = np.arange(N)[:, None]
    return (row0 + k * row_step + r).ravel(), (col0 + k * col_step + c).ravel()


def _csc_from_entries(rows, cols, vals, tags, shape):
    """CSC matrix keeping every listed entry (zeros included) and tag -> slot map.

    ``tags[e] >= 0`` marks entry ``e`` as variable number ``tags[e]``; the
    returned ``pos`` gives the data-array slot of each variable.
    """
    rows, cols = np.asarray(rows, np.int64), np.asarray(cols, np.int64)
    order = np.lexsort((rows, cols))
    r, c = rows[order], cols[order]
    dup = (np.diff(r) == 0) & (np.diff(c) == 0)
    if np.any(dup):
        raise RuntimeError("internal: duplicate QP matrix entry")
    indptr = np.zeros(shape[1] + 1, np.int64)
    np.cumsum(np.bincount(c, minlength=shape[1]), out=indptr[1:])
    mat = sp.csc_matrix((np.asarray(vals, float)[order], r, indptr), shape=shape)
    t = np.asarray(tags)[order]
    pos = np.empty(int(t.max()) + 1 if t.size and t.max() >= 0 else 0, np.int64)
    pos[t[t >= 0]] = np.flatnonzero(t >= 0)
    return mat, pos


@dataclass(frozen=True)
class _Layout:
    """Row and column offsets of the QP (derived values cached: read every step)."""

    N: int
    nx: int
    nu: int
    ng: int
    u_idx: np.ndarray  # input components with a finite bound
    x_idx: np.ndarray  # state components with a finite bound
    # Structural (rows, cols) of A_k, B_k, Gx_k, Gu_k, known once the stage function is built.
    pat: tuple = ()

    @cached_property
    def n(self) -> int:
        return (self.N + 1) * self.nx + self.N * self.nu

    @cached_property
    def ucol(self) -> int:
        return (self.N + 1) * self.nx

    @cached_property
    def row_dyn(self) -> int:
        return self.nx

    @cached_property
    def row_ub(self) -> int:
        return self.nx + self.N * self.nx

    @cached_property
    def row_xb(self) -> int:
        return self.row_ub + self.N * self.u_idx.size

    @cached_property
    def row_g(self) -> int:
        return self.row_xb + self.N * self.x_idx.size

    @cached_property
    def m(self) -> int:
        return self.row_g + self.N * self.ng

    @cached_property
    def block_offsets(self) -> list[int]:
        """Start of each block's nonzeros within a stage's values (and the end)."""
        return [0] + list(np.cumsum([p[0].size for p in self.pat]))

    @cached_property
    def stage_len(self) -> int:
        """Structural nonzeros per stage of A_k, B_k, Gx_k, Gu_k (in that order)."""
        return int(self.block_offsets[-1])


def _dense_blocks(V: np.ndarray, L: _Layout, shapes) -> list[np.ndarray]:
    """Stage values ``V`` (stages, stage_len) -> dense blocks, one (stages, r, c) per shape."""
    off, out = L.block_offsets, []
    for b, shape in enumerate(shapes):
        M = np.zeros((V.shape[0], *shape))
        M[:, L.pat[b][0], L.pat[b][1]] = V[:, off[b]:off[b + 1]]
        out.append(M)
    return out


def _constraint_pattern(L: _Layout):
    """Constraint matrix pattern (constant entries filled) and variable slots."""
    N, nx, nu, ng, S = L.N, L.nx, L.nu, L.ng, L.stage_len
    off = L.block_offsets
    ent = []  # (rows, cols, vals, tags)

    def var(b, row0, row_step, col0, col_step):
        r, c = _blocks(N, L.pat[b], row0, row_step, col0, col_step)
        tags = (np.arange(N)[:, None] * S + off[b] + np.arange(L.pat[b][0].size)).ravel()
        ent.append((r, c, np.zeros(r.size), tags))

    def const(r, c, v):
        ent.append((r, c, np.full(np.size(r), float(v)), np.full(np.size(r), -1)))

    const(np.arange(nx), np.arange(nx), 1.0)  # x_0 = x_measured
    var(0, L.row_dyn, nx, 0, nx)  # A_k on x_k
    var(1, L.row_dyn, nx, L.ucol, nu)  # B_k on u_k
    k, i = np.meshgrid(np.arange(N), np.arange(nx), indexing="ij")
    const((L.row_dyn + k * nx + i).ravel(), ((k + 1) * nx + i).ravel(), -1.0)  # -x_{k+1}
    nb = L.u_idx.size
    k, i = np.meshgrid(np.arange(N), np.arange(nb), indexing="ij")
    const((L.row_ub + k * nb + i).ravel(), (L.ucol + k * nu + L.u_idx[i]).ravel(), 1.0)
    nb = L.x_idx.size
    k, i = np.meshgrid(np.arange(N), np.arange(nb), indexing="ij")
    const((L.row_xb + k * nb + i).ravel(), ((k + 1) * nx + L.x_idx[i]).ravel(), 1.0)
    if ng:
        var(2, L.row_g, ng, 0, nx)
        var(3, L.row_g, ng, L.ucol, nu)
    rows, cols, vals, tags = (np.concatenate(p) for p in zip(*ent))
    return _csc_from_entries(rows, cols, vals, tags, (L.m, L.n))


def _cost_pattern(L: _Layout, Q: np.ndarray, R: np.ndarray, P: np.ndarray):
    """Upper-triangular cost matrix ``2 blkdiag(Q,..,Q,P,R,..,R)`` and slots of P.

    Q and R blocks keep their own nonzero pattern; the terminal block is a
    dense upper triangle so :meth:`LTVMPC.set_terminal_weight` can change it.
    """
    N, nx, nu = L.N, L.nx, L.nu
    qi, qj = np.nonzero(np.triu(Q) != 0)
    ri, rj = np.nonzero(np.triu(R) != 0)
    pi, pj = np.triu_indices(nx)
    k = np.arange(N)[:, None]
    rows = [(k * nx + qi).ravel(), N * nx + pi, (L.ucol + k * nu + ri).ravel()]
    cols = [(k * nx + qj).ravel(), N * nx + pj, (L.ucol + k * nu + rj).ravel()]
    vals = [np.tile(2 * Q[qi, qj], N), 2 * P[pi, pj], np.tile(2 * R[ri, rj], N)]
    tags = [np.full(N * qi.size, -1), np.arange(pi.size), np.full(N * ri.size, -1)]
    r, c, v, t = (np.concatenate(a) for a in (rows, cols, vals, tags))
    mat, pos = _csc_from_entries(r, c, v, t, (L.n, L.n))
    return mat, pos, (pi, pj)


def _shift_maps(L: _Layout):
    """Gather indices (and signs) that shift a primal/dual solution by one stage."""
    N, nx, nu = L.N, L.nx, L.nu
    xs = (np.minimum(np.arange(N + 1) + 1, N)[:, None] * nx + np.arange(nx)).ravel()
    us = L.ucol + (np.minimum(np.arange(N) + 1, N - 1)[:, None] * nu + np.arange(nu)).ravel()
    zmap = np.concatenate([xs, us])

    def stage_rows(row0, width):
        nxt = np.minimum(np.arange(N) + 1, N - 1)
        return (row0 + nxt[:, None] * width + np.arange(width)).ravel()

    # The new initial-state multiplier is minus the old first dynamics multiplier
    # (stationarity in x_1 of the old problem, which becomes x_0).
    ymap = np.concatenate([np.arange(nx) + L.row_dyn, stage_rows(L.row_dyn, nx),
                           stage_rows(L.row_ub, L.u_idx.size), stage_rows(L.row_xb, L.x_idx.size),
                           stage_rows(L.row_g, L.ng)]).astype(np.int64)
    ysign = np.ones(L.m)
    ysign[:nx] = -1.0
    return zmap, ymap, ysign


def _limit_scaling(v: np.ndarray) -> np.ndarray:
    """OSQP's limits: tiny norms are left alone, huge ones are capped."""
    v = np.where(v < 1e-4, 1.0, v)
    return np.minimum(v, 1e4)


def _ruiz(P_upper: sp.csc_matrix, A: sp.csc_matrix, q: np.ndarray, passes: int):
    """Ruiz equilibration as in OSQP: ``(D, E, c)`` with the scaled QP
    ``c D P D``, ``c D q``, ``E A D``, ``E l``, ``E u``."""
    n, m = A.shape[1], A.shape[0]
    Ps = (P_upper + sp.triu(P_upper, 1).T).tocsc()
    As, qs = A.tocsc(copy=True), np.array(q, float)
    D, E, c = np.ones(n), np.ones(m), 1.0
    for _ in range(passes):
        col = np.maximum(abs(Ps).max(axis=0).toarray().ravel(),
                         abs(As).max(axis=0).toarray().ravel())
        dt = 1.0 / np.sqrt(_limit_scaling(col))
        et = 1.0 / np.sqrt(_limit_scaling(abs(As).max(axis=1).toarray().ravel()))
        Ps = sp.diags(dt) @ Ps @ sp.diags(dt)
        As = sp.diags(et) @ As @ sp.diags(dt)
        qs, D, E = dt * qs, D * dt, E * et
        mean_col = abs(Ps).max(axis=0).toarray().mean() if n else 0.0
        ct = 1.0 / float(_limit_scaling(np.array([max(mean_col, np.abs(qs).max(initial=0.0))]))[0])
        Ps, qs, c = Ps * ct, qs * ct, c * ct
    return D, E, c


def _entry_weights(M: sp.csc_matrix, left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """``left[i] * right[j]`` for every stored entry (i, j) of a CSC matrix."""
    cols = np.repeat(np.arange(M.shape[1]), np.diff(M.indptr))
    return left[M.indices] * right[cols]
